"""scripts/demo_noise_curve.py: its conditions and rows, without the simulator."""

import pytest

from bench.errors import BenchError
from bench.tasks import get_task


@pytest.fixture
def curve(script):
    return script("demo_noise_curve")


def test_conditions_parse_and_bad_ones_name_the_valid_forms(curve):
    peg = get_task("PegInsertion")
    assert curve.parse_condition("closed:0.1:is_peg_aligned", peg) == (
        "closed",
        0.1,
        "is_peg_aligned",
    )
    assert curve.parse_condition("replay:0.05", peg) == ("replay", 0.05, None)
    with pytest.raises(BenchError, match="EXPERT: replay, closed"):
        curve.parse_condition("open:0.1", peg)
    with pytest.raises(BenchError, match="is not a number"):
        curve.parse_condition("closed:lots", peg)
    with pytest.raises(BenchError, match="valid: is_peg_grasped, is_peg_aligned, gripper"):
        curve.parse_condition("closed:0.1:is_inserted", peg)


def test_rows_count_each_condition_over_the_same_seeds(curve):
    statuses = [
        {"0": "ok", "closed:0.1": "convert_failed"},
        {"0": "plan_failed", "closed:0.1": "ok"},
        {"0": "ok", "closed:0.1": "ok"},
    ]
    rows = curve.curve_rows(statuses, 12.0)
    assert [(r["condition"], r["kept"], r["attempts"]) for r in rows] == [
        ("0", 2, 3),
        ("closed:0.1", 2, 3),
    ]
    assert rows[0]["failed"] == {"plan_failed": 1} and rows[1]["failed"] == {"convert_failed": 1}
