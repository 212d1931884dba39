"""``ivlr-gym bench eval``: the parts of an evaluation's wall time add up to it, each measured
where it happens (a short PushCube run: 1 episode of 12 steps with the shipped full policy)."""

import pytest

from ivlr_gym.bench.evaluation import CORE, PARTS, SplitTimer, bench_eval_env


def test_split_timer_is_exclusive_and_restores():
    class Thing:
        def outer(self):
            return self.inner() + 1

        def inner(self):
            return 1

    thing = Thing()
    timer = SplitTimer()
    timer.wrap(thing, "outer", "a")
    timer.wrap(thing, "inner", "b")
    assert thing.outer() == 2 and timer.calls == {"a": 1, "b": 1}
    assert timer.seconds["a"] >= 0 and timer.seconds["b"] >= 0
    timer.restore()
    assert "outer" not in vars(thing) and "inner" not in vars(thing)


def test_bench_eval_split_adds_up_to_the_wall_time():
    r = bench_eval_env("IVLR-ManiSkill-PushCube-v0", episodes=1, step_budget=12)
    parts = r["parts_s"]
    assert set(parts) == set(PARTS)
    assert all(v >= 0 for v in parts.values()), parts
    assert sum(parts.values()) == pytest.approx(r["wall_s"], rel=1e-9)
    assert r["episodes"] == 1 and r["steps"] == 12
    assert r["calls"]["physics"] == 12 and r["calls"]["policy"] == 12 and r["calls"]["trace"] == 1
    assert r["calls"]["reset"] == 1 and r["calls"]["records"] == 1 and r["calls"]["storyboard"] == 1
    # images only on the decode steps (every K = 8th) and at reset: 12 steps → reset + steps 0, 8
    assert r["calls"]["rendering"] == 3
    assert all(parts[p] > 0 for p in CORE + ("reset", "records", "storyboard"))
    assert r["ratio"] == pytest.approx(r["wall_s"] / sum(parts[p] for p in CORE))
