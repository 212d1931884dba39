"""A multi-task LIBERO demo file, end to end on the real simulator: demos of several tasks in one
file keep their own instructions, their pseudo-traces describe their own task, and the training
episodes built from them never pair one task's demo with another task's trace."""

import json

import pytest

from ivlr_gym.data.annotate.pseudotrace import build_traces, default_traces_path
from ivlr_gym.data.collect.collect_libero import collect_libero
from ivlr_gym.data.io.demo import read_demos
from ivlr_gym.training.config import DataConfig
from ivlr_gym.training.data import DataError, load_episodes

pytestmark = pytest.mark.libero

TASKS = {0: "alphabet soup", 3: "black bowl"}
"""LIBERO-Long task → words its captions name (task 3 is the drawer task: put the bowl in, close it)."""


@pytest.fixture(scope="module")
def suite_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("suite") / "libero10_32.hdf5"
    report = collect_libero("IVLR-LiberoLong-v0", path, inits=1, tasks=list(TASKS), image_size=32,
                            workers=1, progress=False, init_states="sampled", seed=3)  # fmt: skip
    assert sorted(report.written) == ["task0_seed3_0", "task3_seed3_0"], report.failed
    build_traces(path, max_stages=8)
    return path


def test_demos_and_traces_of_each_task_stay_together(suite_file):
    demos = {d.demo_id: d for d in read_demos(suite_file, keys=["ee_states"])}
    assert demos["task0_seed3_0"].instruction == "put both the alphabet soup and the tomato sauce in the basket"
    assert demos["task3_seed3_0"].instruction == "put the black bowl in the bottom drawer of the cabinet and close it"
    episodes = {e.demo_id: e for e in load_episodes(DataConfig(demos=str(suite_file)))}
    for demo_id, demo in demos.items():
        ep = episodes[demo_id]
        own = TASKS[demo.metadata["task_id"]]
        other = next(words for task, words in TASKS.items() if task != demo.metadata["task_id"])
        assert ep.instruction == demo.instruction
        text = " ".join(ep.captions)
        assert own.split()[-1] in text and other.split()[-1] not in text, (demo_id, ep.captions)


def test_a_trace_made_for_another_instruction_is_refused(suite_file, tmp_path):
    lines = [json.loads(x) for x in default_traces_path(suite_file).read_text().splitlines()]
    swapped = tmp_path / "traces.jsonl"
    lines[0]["instruction"], lines[1]["instruction"] = lines[1]["instruction"], lines[0]["instruction"]
    swapped.write_text("".join(json.dumps(line) + "\n" for line in lines))
    with pytest.raises(DataError, match="was made for"):
        load_episodes(DataConfig(demos=str(suite_file), traces=str(swapped)))


def test_rollout_workers_play_the_same_demos_in_the_same_order(suite_file, tmp_path):
    """Two rollout processes (states only, no frames) give the demos of one process, in its order."""
    import numpy as np

    from ivlr_gym.data.io.demo import demo_ids

    path = tmp_path / "parallel.hdf5"
    report = collect_libero("IVLR-LiberoLong-v0", path, inits=1, tasks=list(TASKS), image_size=32, render=False,
                            rollout_workers=2, progress=False, init_states="sampled", seed=3)  # fmt: skip
    assert report.written == ["task0_seed3_0", "task3_seed3_0"] and demo_ids(path) == demo_ids(suite_file)
    ours = {d.demo_id: d for d in read_demos(path, keys=["ee_states"])}
    for demo in read_demos(suite_file, keys=["ee_states"]):
        assert np.array_equal(ours[demo.demo_id].states, demo.states)
        assert np.array_equal(ours[demo.demo_id].actions, demo.actions)
    with pytest.raises(ValueError, match="not an instance"):
        from policies.libero_expert import LiberoExpert

        collect_libero("IVLR-LiberoLong-v0", tmp_path / "x.hdf5", inits=1, tasks=[0], render=False,
                       rollout_workers=2, expert=LiberoExpert(), progress=False)  # fmt: skip
