import numpy as np
import pytest
from scipy.stats import binomtest

from bench.metrics import his, his_one, wilson
from bench.pipeline import his_metrics


def test_his_hand_computed():
    # gt keys 3, 7, 10; predicted 5, 7, 10 -> delays 2, 0, 0
    d, u = his_one(np.array([5, 7, 10]), np.array([3, 7, 10]), last=10)
    assert d.tolist() == [2, 0, 0] and not u.any()
    r = his([np.array([5, 7, 10]), np.array([10, -1])], [np.array([3, 7, 10]), np.array([4, 10])])
    assert r.per_traj.tolist() == [2.0, 6.0 + 0.0]
    assert r.mean == pytest.approx(4.0)


def test_his_order_of_predictions_is_irrelevant():
    a = his([np.array([10, 2, 6])], [np.array([1, 5, 10])]).mean
    b = his([np.array([2, 6, 10])], [np.array([1, 5, 10])]).mean
    assert a == b == 1 + 1 + 0


def test_his_undefined_case_counts_trajectory_end():
    # no predicted key at or after gt key 8 -> the end (last = 12) counts as the predicted key
    d, u = his_one(np.array([2, 4]), np.array([3, 8, 12]), last=12)
    assert d.tolist() == [1, 4, 0] and u.tolist() == [False, True, True]


def test_his_absent_gt_key_leaves_the_trajectory_out():
    r = his([np.array([5, 9])], [np.array([-1, 9])])
    assert np.isnan(r.per_traj[0]) and r.missing.tolist() == [True]
    assert np.isnan(r.delays[0, 0]) and r.delays[0, 1] == 0.0
    assert np.isnan(r.mean) and r.n_missing == 1 and r.missing_frac == 1.0


def test_his_missing_ground_truth_is_counted_not_scored_as_a_hit():
    """A predicate that never fires used to add 0 (nansum): HIS dropped from 5 to 2.5 here."""
    preds = [np.array([8, 10]), np.array([8, 10])]
    gts = [np.array([3, 10]), np.array([-1, 10])]  # the second demo never registers the grasp
    r = his(preds, gts)
    assert r.mean == 5.0  # the complete trajectory only
    assert r.n_missing == 1 and r.missing_frac == 0.5 and r.missing.tolist() == [False, True]
    assert r.key_stats()[0]["mean"] == 5.0 and r.key_stats()[1]["mean"] == 0.0
    m = his_metrics(r)
    assert m["his"] == 5.0 and m["his/missing_gt"] == 1.0 and m["his/missing_gt_frac"] == 0.5
    assert his(preds[:1], gts[:1]).missing_frac == 0.0


@pytest.mark.parametrize("convention,expected", [("cotpc", 0.0), ("infocon", 1.0)])
def test_his_stage_scores_against_the_chosen_ground_truth_convention(convention, expected):
    """The ground_truth labeller marks CoTPC's index; InfoCon's his.py puts the key one earlier."""
    from bench.labelling import get_spec
    from bench.pipeline import LabelSet, his_stage
    from bench.tasks import get_task
    from tests.conftest import synthetic_traj

    task = get_task("PickCube")
    trajs = [synthetic_traj(seed=s, flag_at=(30,)) for s in range(3)]
    gt = get_spec("ground_truth").build(task)
    labels = {t.seed: gt.label(t) for t in trajs}
    ls = LabelSet("ground_truth", task.name, gt.num_slots, labels, "k", {}, False)
    assert his_stage(ls, trajs, task, convention).mean == expected
    assert ls.to_json(trajs, task, convention)["gt_convention"] == convention


def test_his_key_stats():
    r = his([np.array([5, 10]), np.array([3, 10]), np.array([9, 10])], [np.array([2, 10])] * 3)
    st = r.key_stats()
    assert st[0] == {"mean": pytest.approx(11 / 3), "median": 3.0, "max": 7.0}
    assert st[1]["max"] == 0.0


@pytest.mark.parametrize("k,n", [(0, 10), (3, 10), (10, 10), (47, 100), (1, 2)])
def test_wilson_matches_scipy(k, n):
    ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    lo, hi = wilson(k, n)
    assert lo == pytest.approx(ci.low, abs=1e-9) and hi == pytest.approx(ci.high, abs=1e-9)


def test_wilson_empty():
    assert all(np.isnan(wilson(0, 0)))


def test_wilson_is_exact_at_the_ends():
    # a bound a rounding error past the estimate broke error bars (negative yerr) in reports
    assert wilson(0, 50)[0] == 0.0 and wilson(50, 50)[1] == 1.0
