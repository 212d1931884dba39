"""One writer at a time: a second evaluation, training run, collection or traces build into the
place another live process is writing is refused at once, naming the holder; the lock of a killed
writer goes with it."""

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

import ivlr_gym
from ivlr_gym.evaluation import read_records
from ivlr_gym.writer_lock import WriterBusyError, holds_writer_lock, writer_lock

from policy_helpers import CountingPolicy

HOLDER = """
import sys, time
from ivlr_gym.writer_lock import writer_lock
with writer_lock(sys.argv[1], "evaluation", folder=sys.argv[2] == "folder"):
    print("HELD", flush=True)
    time.sleep(600)
"""


def _hold(target: Path, folder: bool = True) -> subprocess.Popen:
    """Another process holding ``target``'s writer lock until it is killed."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(target), "folder" if folder else "file"], stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout.readline().strip() == "HELD"
    return proc


def test_a_second_evaluation_into_a_folder_being_written_is_refused_until_its_writer_dies(fake_env, tmp_path):
    out = tmp_path / "eval"
    holder = _hold(out)
    try:
        with pytest.raises(WriterBusyError, match=rf"{out} is being written by another evaluation \(pid {holder.pid} "):
            ivlr_gym.evaluate(CountingPolicy(), fake_env, episodes=2, out_dir=out, progress=False)
        assert read_records(out) == [] and not (out / "config.json").exists()
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    # the dead writer's lock went with it: the next run takes it without anyone clearing it
    result = ivlr_gym.evaluate(CountingPolicy(), fake_env, episodes=2, out_dir=out, progress=False)
    assert len(result.records) == 4 == len(read_records(out))  # 2 episodes of each fake task


def test_one_process_cannot_hold_one_place_twice_and_a_refusal_releases_the_lock(fake_env, tmp_path):
    out = tmp_path / "eval"
    with writer_lock(out, "evaluation"):
        with pytest.raises(WriterBusyError, match=f"pid {os.getpid()} "):
            ivlr_gym.evaluate(CountingPolicy(), fake_env, episodes=1, out_dir=out, progress=False)
    ivlr_gym.evaluate(CountingPolicy(), fake_env, episodes=1, out_dir=out, progress=False)  # released
    with pytest.raises(ValueError, match="holds results of another evaluation"):  # refused under the lock
        ivlr_gym.evaluate(CountingPolicy(), fake_env, episodes=1, out_dir=out, progress=False, seed=5)
    assert len(ivlr_gym.evaluate(CountingPolicy(), fake_env, episodes=2, out_dir=out, progress=False).records) == 4


def test_training_collection_and_traces_take_the_lock_of_what_they_write(tmp_path):
    from ivlr_gym.data.annotate.pseudotrace import build_traces
    from ivlr_gym.training.config import TrainConfig
    from ivlr_gym.training.loop import train

    run = tmp_path / "run"
    holder = _hold(run)
    try:
        with pytest.raises(WriterBusyError, match=f"another training run \\(pid {holder.pid} "):
            train(TrainConfig(out_dir=str(run)), progress=False)
    finally:
        holder.kill()
        holder.wait()

    traces = tmp_path / "demos" / "traces.jsonl"
    with writer_lock(traces, "traces build", folder=False):
        with pytest.raises(WriterBusyError, match="traces.jsonl is being written by another traces build"):
            build_traces(tmp_path / "demos" / "d.hdf5", traces)

    @holds_writer_lock("out_path", "collection", folder=False)
    def collect(env_id: str, out_path: Path, n: int = 1) -> str:
        return "written"

    demos = tmp_path / "demos" / "d.hdf5"
    with writer_lock(demos, "collection", folder=False):
        with pytest.raises(WriterBusyError, match="d.hdf5 is being written by another collection"):
            collect("E", out_path=demos)
    assert collect("E", demos) == "written"
