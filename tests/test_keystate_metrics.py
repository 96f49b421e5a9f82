"""Key-state precision beside HIS (issue 26): hand cases, invariances, matched-K controls."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from bench.metrics import (
    RANDOM_DRAWS,
    TOLERANCES,
    count_matches,
    discovered,
    his,
    key_metric_directions,
    key_scores,
    key_state_metrics,
    keys_one,
    matched_k_scores,
    per_traj_means,
    random_points,
    random_rng,
    slot_timing,
    uniform_points,
)

# -- matching -------------------------------------------------------------------------------


def _brute_force_matches(pred, gt, tau) -> int:
    """The largest one-to-one matching within tau, by trying every injection (tiny inputs)."""
    best = 0
    small, large = (pred, gt) if len(pred) <= len(gt) else (gt, pred)
    for perm in itertools.permutations(range(len(large)), len(small)):
        best = max(best, sum(abs(small[i] - large[j]) <= tau for i, j in enumerate(perm)))
    return best


def test_count_matches_is_the_largest_matching():
    rng = np.random.default_rng(0)
    for _ in range(300):
        pred = rng.choice(40, size=rng.integers(0, 6), replace=False)
        gt = rng.choice(40, size=rng.integers(0, 5), replace=False)
        tau = int(rng.choice([0, 2, 5, 10]))
        assert count_matches(pred, gt, tau) == _brute_force_matches(list(pred), list(gt), tau)


def test_count_matches_beats_greedy_by_distance():
    # greedy by distance pairs 13-12 (1 step) first, then 10 and 16 are 6 apart: 1 match
    assert count_matches(np.array([12, 16]), np.array([10, 13]), 3) == 2
    assert count_matches(np.array([12]), np.array([10, 13]), 3) == 1  # one-to-one
    assert count_matches(np.array([10, 11, 12]), np.array([11]), 5) == 1
    assert count_matches(np.array([4]), np.array([10]), 5) == 0  # 6 steps away


# -- hand cases of the issue ----------------------------------------------------------------


def test_labeller_equal_to_ground_truth_scores_perfectly():
    gt = np.array([12, 30, 50])
    s = keys_one(gt, gt, last=50)
    assert all(s[f"f1_{t}"] == s[f"precision_{t}"] == s[f"recall_{t}"] == 1.0 for t in TOLERANCES)
    assert s["mirror"] == 0.0 and s["two_sided"] == 0.0 and s["count"] == 2.0


def test_keys_one_step_early_his_counts_the_next_key_f1_at_2_a_match():
    gt, pred = np.array([30, 50]), np.array([29, 50])
    assert his([pred], [gt], [50]).per_traj.tolist() == [20.0]  # 30 -> next key at/after: 50
    s = keys_one(pred, gt, last=50)
    assert s["f1_2"] == s["precision_2"] == s["recall_2"] == 1.0
    assert s["mirror"] == 1.0 and s["two_sided"] == pytest.approx((20 + 1) / 2)


def test_keys_two_steps_late_is_a_match_at_2_but_not_beyond_the_tolerance():
    gt = np.array([30, 70, 100])
    s = keys_one(np.array([32, 80, 100]), gt, last=100)  # 2 and 10 steps late
    assert (s["precision_2"], s["recall_2"], s["f1_2"]) == (0.5, 0.5, 0.5)
    assert s["f1_5"] == 0.5 and s["f1_10"] == 1.0
    assert s["mirror"] == pytest.approx(6.0) and s["two_sided"] == pytest.approx(6.0)


def test_end_state_counts_on_neither_side():
    gt = np.array([20, 50])
    only_end = keys_one(np.array([50]), gt, last=50)  # last_state: nothing besides the end
    assert only_end["count"] == 0.0 and np.isnan(only_end["precision_5"])
    assert only_end["recall_5"] == 0.0 and only_end["f1_5"] == 0.0
    assert np.isnan(only_end["mirror"]) and only_end["two_sided"] == 30.0  # HIS side alone
    # predicting the end changes nothing but HIS's fallback (which equals it): same scores
    assert keys_one(np.array([21, 50]), gt, 50) == keys_one(np.array([21]), gt, 50)
    assert discovered(np.array([-1, 21, 21, 50]), 50).tolist() == [21]  # absent, repeated, end


def test_invariance_a_far_key_lowers_precision_and_never_raises_his():
    rng = np.random.default_rng(1)
    for _ in range(200):
        last = int(rng.integers(60, 120))
        gt = np.append(np.sort(rng.choice(np.arange(5, last - 5), 2, replace=False)), last)
        pred = rng.choice(np.arange(1, last), size=int(rng.integers(1, 5)), replace=False)
        far = [x for x in range(1, last) if np.abs(gt[:-1] - x).min() > max(TOLERANCES)]
        far = [x for x in far if x not in pred]
        if not far:
            continue
        more = np.append(pred, rng.choice(far))
        a, b = keys_one(pred, gt, last), keys_one(more, gt, last)
        for t in TOLERANCES:
            assert b[f"precision_{t}"] < a[f"precision_{t}"] or a[f"precision_{t}"] == 0
            assert b[f"recall_{t}"] == a[f"recall_{t}"] and b[f"f1_{t}"] <= a[f"f1_{t}"]
        assert b["mirror"] > a["mirror"] or a["mirror"] > max(TOLERANCES)
        assert his([more], [gt], [last]).per_traj[0] <= his([pred], [gt], [last]).per_traj[0]


def test_dense_keys_win_his_but_not_precision():
    """The issue's point: HIS rewards density, precision does not."""
    gt, last = np.array([37, 50]), 50
    one_early, every_step = np.array([36, 50]), uniform_points(last, 50)
    assert every_step.tolist() == list(range(1, 51))
    assert his([every_step], [gt], [last]).mean == 0.0 < his([one_early], [gt], [last]).mean == 13
    dense, sparse = keys_one(every_step, gt, last), keys_one(one_early, gt, last)
    assert dense["precision_5"] == pytest.approx(1 / 49) and sparse["precision_5"] == 1.0
    assert dense["f1_5"] == pytest.approx(2 / 50) and sparse["f1_5"] == 1.0
    assert dense["mirror"] > 10 > sparse["mirror"] == 1.0


def test_missing_ground_truth_is_left_out_as_for_his():
    s = key_scores(
        [np.array([5, 9]), np.array([4, 9])], [np.array([-1, 9]), np.array([4, 9])], [9, 9]
    )
    assert s.missing.tolist() == [True, False]
    assert np.isnan(s.per_traj["f1_5"][0]) and s.per_traj["f1_5"][1] == 1.0
    assert s.mean("f1_5") == 1.0 and s.mean("his") == 0.0


# -- matched K -------------------------------------------------------------------------------


def _traj(seed: int, T: int = 80, flag_at=(30,)):
    from tests.conftest import synthetic_traj

    return synthetic_traj(seed=seed, T=T, flag_at=flag_at)


def _short_traj(seed: int, T: int, grasp: int):
    """A trajectory too short for synthetic_traj (fewer steps than the controls' K)."""
    from bench.types import Trajectory

    obs = np.zeros((T + 1, 9), np.float32)
    flags = {"is_grasped": np.arange(T + 1) >= grasp}
    return Trajectory(
        obs=obs, actions=np.zeros((T, 4), np.float32), seed=seed, task="PickCube", flags=flags
    )


def test_uniform_at_k_1_equals_last_state():
    from bench.labelling import get_spec
    from bench.tasks import get_task

    task = get_task("PickCube")
    trajs = [_traj(s, T=60 + s) for s in range(4)]
    uni = get_spec("uniform").build(task, "quick", {"num_slots": 1})
    last = get_spec("last_state").build(task, "quick")
    preds = [last.label(t) for t in trajs]
    assert [uni.label(t).tolist() for t in trajs] == [p.tolist() for p in preds]
    gts = [task.ground_truth_keys(t.flags) for t in trajs]
    lasts = [t.num_obs - 1 for t in trajs]
    own = his(preds, gts, lasts).per_traj
    ctl = matched_k_scores(preds, gts, lasts, [t.seed for t in trajs], seed=0)
    # last_state has K = 0 key states besides the end: both controls give it the end alone
    assert ctl["uniform"].per_traj["his"].tolist() == own.tolist()
    assert ctl["random"].per_traj["his"].tolist() == own.tolist()


def test_controls_at_their_own_k_score_what_they_scored():
    from bench.labelling import get_spec
    from bench.tasks import get_task

    task = get_task("PickCube")
    trajs = [_traj(s, T=50 + 7 * s) for s in range(5)] + [
        _short_traj(9, T=6, grasp=3)
    ]  # one shorter than K
    preds = [get_spec("uniform").build(task, "quick").label(t) for t in trajs]
    gts = [task.ground_truth_keys(t.flags) for t in trajs]
    lasts = [t.num_obs - 1 for t in trajs]
    m = key_state_metrics(preds, gts, lasts, [t.seed for t in trajs], seed=0)
    assert m["keys/uniform_k/his"].tolist() == his(preds, gts, lasts).per_traj.tolist()
    assert m["keys/uniform_k/f1_5"].tolist() == m["keys/f1_5"].tolist()


def test_random_at_matched_k_is_the_random_control_reproducibly():
    """Draw r of the matched-K `random` is the `random` labeller with num_slots K + 1 and seed
    seed * draws + r; the same seed gives the same scores, another seed others."""
    from bench.labelling import get_spec
    from bench.tasks import get_task

    task = get_task("PickCube")
    trajs = [_traj(s, T=70 + s) for s in range(4)]
    gts = [task.ground_truth_keys(t.flags) for t in trajs]
    lasts = [t.num_obs - 1 for t in trajs]
    preds = [np.array([-1, 10, 40, t.num_obs - 1]) for t in trajs]  # K = 2 besides the end
    seeds = [t.seed for t in trajs]
    a = matched_k_scores(preds, gts, lasts, seeds, seed=1)["random"].per_traj
    b = matched_k_scores(preds, gts, lasts, seeds, seed=1)["random"].per_traj
    c = matched_k_scores(preds, gts, lasts, seeds, seed=2)["random"].per_traj
    assert all(np.array_equal(a[n], b[n], equal_nan=True) for n in a)
    assert not np.array_equal(a["his"], c["his"])
    draws = []
    for r in range(RANDOM_DRAWS):
        lab = get_spec("random").build(
            task, "quick", {"num_slots": 3, "seed": 1 * RANDOM_DRAWS + r}
        )
        draws.append(his([lab.label(t) for t in trajs], gts, lasts).per_traj)
    assert a["his"] == pytest.approx(np.mean(draws, axis=0))
    # a trajectory's draws do not depend on the others: reversed order, reversed scores
    rev = matched_k_scores(preds[::-1], gts[::-1], lasts[::-1], seeds[::-1], seed=1)
    assert rev["random"].per_traj["his"].tolist() == a["his"][::-1].tolist()


def test_point_generators_are_the_controls_own():
    from methods.random_states import RandomStates
    from methods.uniform import Uniform

    assert Uniform.__module__ == "methods.uniform"
    rng_a, rng_b = random_rng(3, 7), np.random.default_rng([3, 7])
    assert random_points(50, 4, rng_a).tolist() == random_points(50, 4, rng_b).tolist()
    assert RandomStates.Config(num_slots=4, seed=3).seed == 3


def test_key_state_metrics_names_and_means():
    gts = [np.array([12, 49]), np.array([18, 39]), np.array([-1, 30])]
    preds = [np.array([10, -1, 30, 49]), np.array([5, 20, -1, 39]), np.array([3, 30])]
    m = key_state_metrics(preds, gts, [49, 39, 30], [0, 1, 2], seed=0)
    want = {f"keys/{n}" for n in ("count", "none_frac", *key_metric_directions())}
    for c in ("uniform", "random"):
        want |= {f"keys/{c}_k/{n}" for n in ("his", *key_metric_directions())}
    assert set(m) == want and all(v.shape == (3,) for v in m.values())
    assert all(np.isnan(v[2]) for v in m.values())  # incomplete ground truth: left out
    means = per_traj_means(m)
    # trajectory 0: 10 within 2 of 12, 30 matches nothing; trajectory 1: 20 within 2 of 18
    assert means["keys/precision_2"] == 0.5 and means["keys/recall_2"] == 1.0
    assert means["keys/mirror"] == pytest.approx(((2 + 18) / 2 + (13 + 2) / 2) / 2)
    assert means["keys/none_frac"] == 0.0 and means["keys/count"] == 2.0


# -- slot timing: key states at a fixed fraction of the trajectory ---------------------------------


def test_uniform_slots_are_time_locked_and_data_driven_ones_are_not():
    rng = np.random.default_rng(0)
    lasts = rng.integers(80, 160, size=50)
    uniform = [np.append(uniform_points(int(t), 4)[:-1], -1) for t in lasts]  # 3 slots + unused
    found = slot_timing(uniform, lasts)
    assert [s.slot for s in found] == [0, 1, 2]  # slot 3 is never set
    assert all(s.is_locked() and s.locked == 1.0 for s in found)
    assert [round(s.fraction, 2) for s in found] == [0.25, 0.5, 0.75]
    # a "grasp" at a step drawn independently of the length: scattered, not locked
    grasp = [np.array([int(rng.integers(20, 60)), int(t)]) for t in lasts]
    (g,) = slot_timing(grasp, lasts)  # the end (slot 1) is not a key state here
    assert g.slot == 0 and not g.is_locked() and g.locked < 0.3


def test_slot_timing_leaves_out_rarely_used_slots():
    lasts = [100] * 10
    labels = [np.array([50, 30 if i < 4 else -1]) for i in range(10)]
    assert [s.slot for s in slot_timing(labels, lasts)] == [0]
    assert [s.slot for s in slot_timing(labels, lasts, min_used=0.4)] == [0, 1]


# -- the pipeline logs them (no simulator) -------------------------------------------------------


@pytest.mark.parametrize("method", ["ground_truth", "uniform"])
def test_run_label_logs_key_state_metrics(monkeypatch, tmp_path: Path, method):
    from bench import pipeline
    from bench.demos import SetIdentity
    from bench.spec import resolve
    from bench.tracking import NullTracker
    from sweeps.objectives import get_objective

    trajs = [_traj(s, T=60 + 5 * s) for s in range(3)]
    ident = SetIdentity("synthetic", tmp_path / "none.h5", {t.seed: "x" for t in trajs}, {}, None)
    stage = pipeline.DemoStage(trajs, {}, ident)
    monkeypatch.setattr(pipeline, "demos_stage", lambda *a, **k: stage)
    tracker = NullTracker()
    spec = resolve(method, "PickCube", "quick")
    out = pipeline.run_label(spec, workdir=tmp_path, tracker=tracker)
    logged = {k: v[-1][1] for k, v in tracker.runs[out.run_id].metrics.items()}
    assert {"his", "keys/f1_5", "keys/mirror", "keys/uniform_k/his", "keys/random_k/f1_5"} <= set(
        logged
    )
    assert out.quality["keys/f1_5"] == logged["keys/f1_5"]
    if method == "ground_truth":
        assert logged["keys/f1_2"] == 1.0 and logged["keys/mirror"] == 0.0 and logged["his"] == 0.0
    else:
        assert logged["keys/uniform_k/his"] == logged["his"]
    # a sweep's objective reads the value the run logged
    assert get_objective("f1_5").value(out) == logged["keys/f1_5"]
    assert get_objective("his").value(out) == out.his.mean
