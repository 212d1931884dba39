"""``evaluate(..., backend="ray")`` on a real two-node Ray cluster started on this machine: the
records of the local pool, a dead worker's episode run once more and counted once, folders
resumed across backends, and a clear error without Ray."""

import os
import shutil
import sys
from pathlib import Path

import pytest

import ivlr_gym
from ivlr_gym.envs.base import episode_seed
from ivlr_gym.evaluation import read_records

from policy_helpers import CountingPolicy, CrashOnEpisode

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.maniskill
ENV = "IVLR-ManiSkill-PickCube-v0"
ROOT = Path(__file__).resolve().parents[1]
FAST = {"wrist": False, "step_budget": 12}
STABLE = ("env_id", "task_id", "episode", "seed", "success", "length", "grasp", "success_once", "error")


DYING_SEED = 7
"""The base seed of the evaluation whose episode 1 loses its worker once."""


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A head and a second raylet, one CPU each: the actors spread over two nodes. Their workers
    carry the test hook that kills the worker of episode 1 of a seed-7 evaluation, once."""
    from ray.cluster_utils import Cluster

    from ivlr_gym.evaluation.ray_pool import DIE_IN_EPISODE_ENV

    marker = tmp_path_factory.mktemp("ray") / "died"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(DIE_IN_EPISODE_ENV, f"{episode_seed(DYING_SEED, 0, 1)}:{marker}")
        c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1})
        c.add_node(num_cpus=1)
    ray.init(address=c.address, include_dashboard=False, log_to_driver=False)
    yield c, marker
    ray.shutdown()
    c.shutdown()


def _stable(records):
    return sorted(tuple(getattr(r, k) for k in STABLE) for r in records)


def test_ray_records_equal_the_local_ones_and_folders_resume_across_backends(cluster, tmp_path):
    """Episode 0 runs here, 1-2 on two Ray actors (one per node) into the same folder, 3 here
    again: the records are those of a plain local run of 0-3."""
    local = ivlr_gym.evaluate(CountingPolicy(), ENV, episodes=4, out_dir=tmp_path / "local", progress=False,
                              env_kwargs=FAST)  # fmt: skip
    out = tmp_path / "mixed"
    ivlr_gym.evaluate(CountingPolicy(), ENV, episodes=1, out_dir=out, progress=False, env_kwargs=FAST)
    on_ray = ivlr_gym.evaluate(CountingPolicy(), ENV, episodes=3, workers=2, backend="ray", out_dir=out,
                               progress=False, env_kwargs=FAST)  # fmt: skip
    assert len(ray.nodes()) == 2 and len(on_ray.records) == 3
    policy = CountingPolicy()
    ivlr_gym.evaluate(policy, ENV, episodes=4, out_dir=out, progress=False, env_kwargs=FAST)
    assert policy.resets == 1  # only episode 3 ran, here
    assert _stable(read_records(out)) == _stable(local.records)
    assert (out / "config.json").read_text() == (tmp_path / "local" / "config.json").read_text()


def test_a_dead_ray_worker_costs_one_rerun_and_a_second_death_a_failed_record(cluster, tmp_path):
    """Episode 1's worker dies once (its rerun succeeds); episode 2's dies every time (recorded
    failed after its retry); every episode is recorded exactly once."""
    _, marker = cluster
    policy = CrashOnEpisode(episode_seed(DYING_SEED, 0, 2))
    result = ivlr_gym.evaluate(policy, ENV, episodes=3, workers=2, backend="ray", seed=DYING_SEED, out_dir=tmp_path,
                               on_error="record", progress=False, env_kwargs=FAST)  # fmt: skip
    assert marker.exists()  # the worker did die in episode 1
    by_episode = {r.episode: r for r in result.records}
    assert sorted(by_episode) == [0, 1, 2] and len(read_records(tmp_path)) == 3
    assert all(by_episode[e].error is None and by_episode[e].length == 12 for e in (0, 1))
    assert "Ray worker died running it (2 attempts)" in by_episode[2].error


@pytest.mark.libero
def test_ray_rollout_actors_collect_the_demos_of_one_process(cluster, tmp_path):
    """``collect_libero(..., backend="ray")``: two Ray actors (one per node) play the expert; the
    file holds the demos one local process writes, in its order, and a rerun plays nothing."""
    import numpy as np

    from ivlr_gym.data.collect.collect_libero import collect_libero
    from ivlr_gym.data.io.demo import demo_ids, read_demos

    opts = dict(inits=1, tasks=[0, 1], image_size=32, render=False, progress=False, init_states="sampled", seed=3)
    local = collect_libero("IVLR-LiberoLong-v0", tmp_path / "local.hdf5", **opts)
    on_ray = collect_libero("IVLR-LiberoLong-v0", tmp_path / "ray.hdf5", rollout_workers=2, backend="ray", **opts)
    assert on_ray.written == local.written == ["task0_seed3_0", "task1_seed3_0"]
    assert demo_ids(tmp_path / "ray.hdf5") == demo_ids(tmp_path / "local.hdf5")
    ours = {d.demo_id: d for d in read_demos(tmp_path / "ray.hdf5", keys=["ee_states"])}
    for demo in read_demos(tmp_path / "local.hdf5", keys=["ee_states"]):
        assert np.array_equal(ours[demo.demo_id].states, demo.states)
        assert np.array_equal(ours[demo.demo_id].actions, demo.actions)
    again = collect_libero("IVLR-LiberoLong-v0", tmp_path / "ray.hdf5", rollout_workers=2, backend="ray", **opts)
    assert again.attempts == 0 and again.skipped == local.written


def test_backend_ray_without_ray_names_the_extra(monkeypatch, tmp_path):
    from ivlr_gym.distributed import import_ray

    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r"pip install 'ivlr-gym\[distributed\]'"):
        import_ray()
    with pytest.raises(ValueError, match="backend must be one of 'local', 'ray'"):
        ivlr_gym.evaluate(CountingPolicy(), ENV, episodes=1, backend="slurm", progress=False, env_kwargs=FAST)
    with pytest.raises(ValueError, match="ray_address.*backend='ray'"):
        ivlr_gym.evaluate(CountingPolicy(), ENV, episodes=1, ray_address="auto", progress=False, env_kwargs=FAST)
    from ivlr_gym.data.collect.collect_libero import collect_libero

    with pytest.raises(ValueError, match="backend must be one of 'local', 'ray'"):
        collect_libero("IVLR-LiberoLong-v0", tmp_path / "x.hdf5", backend="slurm")


STALE_CLUSTER_INIT = """
import ray
from ivlr_gym.distributed import ray_init_address
ray.init(address=ray_init_address(None), include_dashboard=False)
print("STARTED", ray.cluster_resources().get("CPU"))
ray.shutdown()
"""


def test_a_cluster_a_crashed_run_left_recorded_is_not_joined():
    """Ray's temp folder still names the cluster of a killed run (here a dead address): with no
    address asked for, the pool's ``ray.init`` starts a Ray of its own instead of retrying that
    one for minutes (Ray's own ``address=None``), and ``RAY_ADDRESS`` still wins when set."""
    import subprocess
    import tempfile

    from ivlr_gym.distributed import ray_init_address

    ray_tmp = Path(tempfile.mkdtemp(prefix="ivr", dir="/tmp"))  # Ray's socket paths must stay short
    (ray_tmp / "ray").mkdir()  # Ray's temp folder under RAY_TMPDIR
    (ray_tmp / "ray" / "ray_current_cluster").write_text("127.0.0.1:9")
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"} | {"RAY_TMPDIR": str(ray_tmp)}
    try:
        proc = subprocess.run([sys.executable, "-c", STALE_CLUSTER_INIT], cwd=ROOT, env=env, capture_output=True,
                              text=True, timeout=120)  # fmt: skip
    finally:
        shutil.rmtree(ray_tmp, ignore_errors=True)
    assert proc.returncode == 0 and "STARTED" in proc.stdout, proc.stderr[-3000:]
    assert ray_init_address("ray://head:10001") == "ray://head:10001"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAY_ADDRESS", "10.0.0.5:6379")
        assert ray_init_address(None) == "10.0.0.5:6379"
