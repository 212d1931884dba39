"""Env ids, cheap import, and the bad-input errors that name the fix."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import ivlr_gym
from ivlr_gym import SetupError, UnknownEnvError
from ivlr_gym.envs import renderers
from ivlr_gym.envs.base import SuiteEnv


def test_every_suite_is_registered():
    ids = set(ivlr_gym.ENV_IDS)
    assert {f"IVLR-Libero{s}-v0" for s in ("Spatial", "Object", "Goal", "Long", "90")} <= ids
    assert len([i for i in ids if i.startswith("IVLR-ManiSkill-")]) == 10
    assert len([i for i in ids if i.startswith("IVLR-SimplerWidowX-")]) == 4
    assert all(i in gym.registry for i in ids)


def test_import_is_cheap_and_one_directional():
    code = (
        "import sys, ivlr_gym; "
        "heavy = [m for m in ('mani_skill', 'libero', 'robosuite', 'torch', 'wrappers', 'policies') "
        "if m in sys.modules]; "
        "print(heavy)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_unknown_id_lists_known_ids():
    with pytest.raises(UnknownEnvError) as err:
        ivlr_gym.make("IVLR-LiberoLongg-v0")
    message = str(err.value)
    assert "Did you mean IVLR-LiberoLong-v0" in message and "IVLR-ManiSkill-StackCube-v0" in message


def test_cli_lists_envs():
    from ivlr_gym.cli import main

    assert main(["list-envs"]) == 0


def test_step_before_reset_and_bad_options(fake_env):
    with pytest.raises(RuntimeError, match="reset"):
        fake_env.step(np.zeros(7))
    with pytest.raises(ValueError, match="unknown reset option"):
        fake_env.reset(options={"init_state": 3})
    with pytest.raises(ValueError, match="task_id=5 out of range"):
        fake_env.reset(options={"task_id": 5})
    with pytest.raises(ValueError, match="task_id=3 is out of range"):
        SuiteEnv(["a"], 3, 16, 10)


def test_episode_walk_without_task_id(fake_env):
    seen = [fake_env.reset()[1] for _ in range(4)]
    assert [(i["task_id"], i["episode"]) for i in seen] == [(0, 0), (1, 0), (0, 1), (1, 1)]
    again = fake_env.reset(seed=9)[1]
    assert (again["task_id"], again["episode"], again["seed"]) == (0, 0, 9)


def test_wrong_action_shape_and_nan_on_env(fake_env):
    fake_env.reset(seed=0)
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        fake_env.step(np.zeros(6))
    with pytest.raises(ValueError, match="non-finite"):
        fake_env.step(np.full(7, np.nan))


def test_missing_egl_names_setup_command(monkeypatch):
    def no_lib(name):
        raise OSError(f"{name}: cannot open shared object file")

    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setattr(renderers.ctypes, "CDLL", no_lib)
    with pytest.raises(SetupError, match="scripts/setup.sh.*libegl1"):
        renderers.ensure_mujoco_gl()


def test_missing_vulkan_names_setup_command(monkeypatch):
    pytest.importorskip("mani_skill")
    from ivlr_gym.envs.maniskill import ManiSkillEnv

    def no_device(*args, **kwargs):
        raise RuntimeError("Failed to find a supported physical device (vulkan)")

    monkeypatch.setattr(gym, "make", no_device)
    env = ManiSkillEnv("StackCube-v1")  # the simulator starts on first use
    with pytest.raises(SetupError, match="Mesa >= 25 lavapipe.*scripts/setup.sh"):
        env.reset(seed=0)
