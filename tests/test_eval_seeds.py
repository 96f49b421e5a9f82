"""Unseen/val seeds drawn like the demos (issue 12.4) and the val split (12.3)."""

import pytest

import bench.demos as demos
from bench.demos import Attempt, eval_seed_list
from bench.errors import BenchError
from bench.evaluate import eval_seeds
from bench.tasks import get_task


def _fake_attempts(bad: set[int], calls: list):
    def attempts(task, workers, batch, split="seen", reset_only=False):
        calls.append((split, reset_only))
        for s in task.seed_range(split):
            yield Attempt(s, "plan_failed" if s in bad else "ok")

    return attempts


def test_filter_skips_unsolvable_seeds_and_caches(tmp_path, monkeypatch):
    task = get_task("PickCube")
    start = task.unseen_seed_start
    calls: list = []
    monkeypatch.setattr(demos, "_attempts", _fake_attempts({start + 1, start + 3}, calls))
    seeds, status = eval_seed_list(task, "unseen", 4, "solvable", tmp_path, progress=False)
    assert seeds == [start, start + 2, start + 4, start + 5]
    assert status == {"ok": 4, "plan_failed": 2}
    assert calls == [("unseen", False)]
    monkeypatch.setattr(demos, "_attempts", None)  # a second call must come from the cache
    assert eval_seed_list(task, "unseen", 4, "solvable", tmp_path, progress=False)[0] == seeds


def test_unfiltered_and_val_ranges(tmp_path):
    task = get_task("StackCube")
    assert eval_seed_list(task, "unseen", 3, "none", tmp_path)[0] == task.unseen_seeds(3)
    val = eval_seed_list(task, "val", 3, "none", tmp_path)[0]
    assert val[0] == task.val_seed_start
    assert not set(val) & set(task.unseen_seeds(10_000))
    assert not set(val) & set(range(task.max_demo_seed))
    with pytest.raises(BenchError, match="valid: solvable, not_at_reset, none"):
        eval_seed_list(task, "unseen", 3, "nope", tmp_path)


def test_eval_seeds_splits(tmp_path):
    task = get_task("PickCube")
    out = eval_seeds(task, [5, 7], 3, 2, seed_filter="none")
    assert out == {"seen": [5, 7, 5], "unseen": task.unseen_seeds(2)}
    assert list(eval_seeds(task, [5], 1, 2, splits=("val",))) == ["val"]


def test_val_range_must_be_disjoint():
    import dataclasses

    from bench.tasks import register

    t = dataclasses.replace(get_task("PickCube"), name="X", env_id="X-v0", val_seed_start=1_500_000)
    with pytest.raises(ValueError, match="val seeds overlap the unseen"):
        register(t)
