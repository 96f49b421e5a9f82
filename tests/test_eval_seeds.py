"""Unseen/val seeds drawn like the demos (issue 12.4) and the val split (12.3)."""

import json

import pytest

import bench.demos as demos
import bench.manifest as manifest
from bench.demos import Attempt, eval_seed_list
from bench.errors import BenchError
from bench.evaluate import eval_seeds
from bench.manifest import EVAL_SEEDS_DIR, pinned_eval_seeds, write_eval_pin
from bench.tasks import get_task


def _fake_attempts(bad: set[int], calls: list):
    def attempts(task, workers, batch, split="seen", reset_only=False):
        calls.append((split, reset_only))
        for s in task.seed_range(split):
            yield Attempt(s, "plan_failed" if s in bad else "ok")

    return attempts


def test_filter_skips_unsolvable_seeds_and_caches(tmp_path, monkeypatch):
    monkeypatch.setattr(manifest, "EVAL_SEEDS_DIR", tmp_path / "no-pins")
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


def test_a_pinned_list_is_used_without_the_planner_and_a_longer_one_is_drawn(tmp_path, monkeypatch):
    pins = tmp_path / "pins"
    monkeypatch.setattr(manifest, "EVAL_SEEDS_DIR", pins)
    task = get_task("StackCube")
    start = task.unseen_seed_start
    pinned = [start, start + 2, start + 5]
    write_eval_pin(task, "unseen", "solvable", pinned, {"ok": 3, "plan_failed": 3}, "test")
    monkeypatch.setattr(demos, "_attempts", None)  # the planner must not be asked
    assert eval_seed_list(task, "unseen", 2, "solvable", tmp_path / "a", progress=False) == (
        pinned[:2],
        {"pinned": 2},
    )
    # another filter, or more seeds than the pin holds: drawn as before
    calls: list = []
    monkeypatch.setattr(demos, "_attempts", _fake_attempts(set(), calls))
    seeds, _ = eval_seed_list(task, "unseen", 4, "solvable", tmp_path / "b", progress=False)
    assert seeds == [start + i for i in range(4)] and calls == [("unseen", False)]
    eval_seed_list(task, "unseen", 2, "not_at_reset", tmp_path / "c", progress=False)
    assert calls[-1] == ("unseen", True)


def test_a_bad_pin_is_a_one_line_error(tmp_path):
    task = get_task("PickCube")
    path = tmp_path / f"PickCube-unseen-solvable-{task.solver_version}.json"
    path.write_text(json.dumps({"seeds": [3, 1]}))
    with pytest.raises(BenchError, match="increasing ints of the unseen range"):
        pinned_eval_seeds(task, "unseen", "solvable", 1, tmp_path)
    path.write_text("{")
    with pytest.raises(BenchError, match="not an eval seed pin"):
        pinned_eval_seeds(task, "unseen", "solvable", 1, tmp_path)


def test_the_committed_pins_are_seed_lists_of_current_tasks():
    pins = sorted(EVAL_SEEDS_DIR.glob("*.json"))
    assert pins, "reports/reference/eval_seeds/ pins no list"
    for path in pins:
        doc = json.loads(path.read_text())
        task = get_task(doc["task"])
        assert (
            path.name
            == f"{task.name}-{doc['split']}-{doc['seed_filter']}-{task.solver_version}.json"
        )
        seeds = pinned_eval_seeds(task, doc["split"], doc["seed_filter"], doc["num"])
        assert seeds is not None and len(seeds) == doc["num"] == doc["status"]["ok"]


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
