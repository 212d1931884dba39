"""Every former silent fallback (issue 19) now raises a clear error or records its reason.

Fast: fake envs and stand-in objects; no simulator starts.
"""

from __future__ import annotations

import json
import logging
import threading
import warnings
from types import SimpleNamespace

import gymnasium as gym
import h5py
import numpy as np
import pytest

import ivlr_gym

from conftest import FakeSuiteEnv
from policy_helpers import CountingPolicy


# ---- policies/maniskill_expert.py: the planner's exception is recorded, the episode goes on --------
class _FakeReplay:
    def __init__(self):
        self.state, self.plan = None, None
        self.unwrapped = SimpleNamespace(evaluate=lambda: {"success": False})

    def reset(self, seed=None):
        from policies.maniskill_expert import Plan

        self.plan = Plan()


def _expert_with(solver):
    from policies.maniskill_expert import ManiSkillExpert

    expert = ManiSkillExpert(attempts=2)
    expert._env = SimpleNamespace(
        backend=SimpleNamespace(get_state_dict=lambda: {}),
        episode=SimpleNamespace(seed=7),
        backend_id="PushCube-v1",
    )
    replay = _FakeReplay()
    expert._planning_env = lambda: replay
    expert._solver = lambda: solver
    expert._check_same_state = lambda harness, twin: None
    return expert


def test_maniskill_expert_records_why_the_planner_failed():
    def solver(env, seed=None, **kwargs):
        raise RuntimeError("screw motion failed: IK has no solution")

    expert = _expert_with(solver)
    with pytest.warns(RuntimeWarning, match="IK has no solution"):
        plan = expert._make_plan()
    assert not plan.success  # the episode still gets a (failed) plan: nothing crashes
    extra = expert.episode_extra()
    assert "RuntimeError: screw motion failed" in extra["expert_failure"]
    assert "attempt 1" in extra["expert_failure"] and "attempt 2" in extra["expert_failure"]
    assert "PushCube-v1 seed 7" in extra["expert_failure"]
    expert.reset()
    assert expert.episode_extra() == {}  # the reason belongs to its episode


def test_maniskill_expert_names_a_plan_that_misses_without_an_exception():
    expert = _expert_with(lambda env, seed=None, **kwargs: None)
    with pytest.warns(RuntimeWarning):
        expert._make_plan()
    failure = expert.episode_extra()["expert_failure"]
    assert "gave a plan of 0 waypoints that does not reach" in failure and "attempt 2" in failure


class _ExtraPolicy(CountingPolicy):
    def episode_extra(self):
        return {"expert_failure": "planner said no"}


def test_evaluate_puts_episode_extra_in_the_record(tmp_path):
    result = ivlr_gym.evaluate(_ExtraPolicy(), FakeSuiteEnv(tasks=1), episodes=1, out_dir=tmp_path, progress=False)
    assert result.records[0].extra["expert_failure"] == "planner said no"
    line = json.loads((tmp_path / "episodes.jsonl").read_text().splitlines()[0])
    assert line["extra"]["expert_failure"] == "planner said no"


# ---- data/io/hdf5.py: no silent empty instruction --------------------------------------------------
def _maniskill_file(path, env_id: str):
    with h5py.File(path, "w") as f:
        g = f.create_group("traj_0")
        g.create_dataset("obs/agent/qpos", data=np.zeros((3, 9), np.float32))
        g.create_dataset("obs/extra/tcp_pose", data=np.zeros((3, 7), np.float32))
        g.create_dataset("obs/sensor_data/base_camera/rgb", data=np.zeros((3, 8, 8, 3), np.uint8))
        g.create_dataset("actions", data=np.zeros((2, 7), np.float32))
        g.create_dataset("success", data=np.array([False, True]))
    meta = dict(
        env_info=dict(env_id=env_id, env_kwargs={}), episodes=[dict(episode_id=0, episode_seed=0, elapsed_steps=2)]
    )
    path.with_suffix(".json").write_text(json.dumps(meta))


def test_demo_without_a_known_instruction_warns_naming_the_file(tmp_path):
    from ivlr_gym.data.io.demo import read_demos

    path = tmp_path / "mystery.h5"
    _maniskill_file(path, "NoSuchTask-v1")
    with pytest.warns(UserWarning, match=r"mystery\.h5.*NoSuchTask-v1.*empty instruction"):
        demos = read_demos(path)
    assert demos[0].instruction == ""
    known = tmp_path / "known.h5"
    _maniskill_file(known, "PushCube-v1")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_demos(known)[0].instruction  # a known task: its instruction, no warning


# ---- envs/libero.py: only the known-harmless close errors stay quiet -------------------------------
def _libero_with_failing_close(exc):
    from ivlr_gym.envs.libero import LiberoEnv

    env = object.__new__(LiberoEnv)

    def close():
        raise exc

    env._sim, env._sim_task = SimpleNamespace(close=close), 3
    return env


def test_libero_close_logs_unexpected_errors(caplog):
    env = _libero_with_failing_close(RuntimeError("renderer double free"))
    with caplog.at_level(logging.WARNING, logger="ivlr_gym.envs.libero"):
        env.close()
    assert "task 3 raised RuntimeError: renderer double free" in caplog.text
    assert env._sim is None


def test_libero_close_stays_quiet_on_egl_teardown(caplog):
    egl_error = type("EGLError", (Exception,), {"__module__": "OpenGL.error"})
    env = _libero_with_failing_close(egl_error("eglDestroyContext"))
    with caplog.at_level(logging.WARNING, logger="ivlr_gym.envs.libero"):
        env.close()
    assert caplog.text == "" and env._sim is None


# ---- evaluation/runner.py: a missing success key is an error naming the adapter --------------------
class _DropsSuccessOnce(gym.Wrapper):
    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = {k: v for k, v in info.items() if k != "success_once"}
        return obs, reward, terminated, truncated, info


def test_missing_success_key_is_an_error_naming_the_adapter():
    env = _DropsSuccessOnce(FakeSuiteEnv(tasks=1))
    with pytest.raises(KeyError, match=r"FakeSuiteEnv \(suite 'Fake'\).*success_once"):
        ivlr_gym.evaluate(CountingPolicy(), env, episodes=1, progress=False)


# ---- training/loop.py: no signal handler off the main thread -> a warning --------------------------
def test_stop_flag_off_the_main_thread_warns():
    from ivlr_gym.training.loop import _StopFlag

    caught: list[warnings.WarningMessage] = []

    def run():
        with warnings.catch_warnings(record=True) as got:
            warnings.simplefilter("always")
            _StopFlag().restore()
        caught.extend(got)

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    assert any("main thread" in str(w.message) and "SIGTERM" in str(w.message) for w in caught), caught


# ---- cli.py / wrappers/stress.py: a value that starts like a number must be one ------------------
@pytest.mark.parametrize("value", ["0,5", "[64", "1e", ".3x"])
def test_cli_kwarg_that_is_not_valid_json_is_an_error(value):
    from ivlr_gym.cli import parse_env_kwargs

    with pytest.raises(ValueError, match="--policy-kwarg .* is not valid JSON"):
        parse_env_kwargs([f"temperature={value}"], "--policy-kwarg")
    assert parse_env_kwargs(["stage=stand-in", "image_size=64"]) == {"stage": "stand-in", "image_size": 64}


def test_cli_kwarg_reads_python_and_json_constants_alike():
    from ivlr_gym.cli import parse_env_kwargs

    python = parse_env_kwargs(["wrist=False", "low_poly_housing=True", "step_budget=None"])
    assert python == parse_env_kwargs(["wrist=false", "low_poly_housing=true", "step_budget=null"])
    assert python == {"wrist": False, "low_poly_housing": True, "step_budget": None}


def test_cli_reports_the_bad_kwarg_in_one_line(capsys):
    from ivlr_gym.cli import main

    assert (
        main(["eval", "--env", "IVLR-ManiSkill-PushCube-v0", "--policy", "random", "--env-kwarg", "image_size=6 4"])
        == 1
    )
    assert "not valid JSON" in capsys.readouterr().err


def test_stress_value_that_is_not_a_number_is_an_error():
    from wrappers.stress import StressSpec

    with pytest.raises(ValueError, match="'0.3x' starts like a number"):
        StressSpec.parse("trace_mask:rate=0.3x")
    assert dict(StressSpec.parse("trace_mask:rate=0.3,mode=visual").params) == {"rate": 0.3, "mode": "visual"}


# ---- videos play at the suite's control frequency, not one fps for all -----------------------------
class _SlowControlEnv(FakeSuiteEnv):
    @property
    def control_freq(self) -> float:
        return 5.0


def test_video_fps_is_the_suites_control_frequency(tmp_path):
    import imageio.v2 as imageio

    assert FakeSuiteEnv().control_freq == 20.0  # SuiteEnv's default: metadata["render_fps"]
    ivlr_gym.evaluate(
        CountingPolicy(), _SlowControlEnv(tasks=1), episodes=1, out_dir=tmp_path, video=True, progress=False
    )
    (video,) = tmp_path.glob("*.mp4")
    assert imageio.get_reader(video).get_meta_data()["fps"] == pytest.approx(5.0)


class _OracleSaysWhy(gym.Wrapper):
    """Stands in for the oracle wrapper's reset info."""

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, {**info, "oracle_expert_extra": {"expert_failure": "PushCube-v1 seed 3: attempt 1: IK failed"}}


def test_oracle_experts_failure_reason_reaches_the_record():
    result = ivlr_gym.evaluate(CountingPolicy(), _OracleSaysWhy(FakeSuiteEnv(tasks=1)), episodes=1, progress=False)
    assert result.records[0].extra["oracle_expert"]["expert_failure"].endswith("IK failed")
