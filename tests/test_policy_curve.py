"""scripts/policy_curve.py: its summary of the curve rows, on hand-made rows."""

import json

import pytest


@pytest.fixture
def curve(script):
    return script("policy_curve")


def _row(name: str, **extra) -> dict:
    return {
        "name": name,
        "task": "PegInsertion",
        "demos": 100,
        "samples": 768000,
        "train_s": 900.0,
        "heldout_action_mse": 0.002,
        "success/seen": 0.04,
        "n/seen": 50,
        "success/unseen": 0.1,
        "n/unseen": 50,
        "reached/is_peg_grasped/seen": 0.8,
        "reached/is_peg_grasped/unseen": 0.46,
        "train": {"state_noise": 0.2},
    } | extra


def test_the_summary_says_how_each_rows_unseen_seeds_were_drawn(curve, tmp_path):
    # rows written before --seed-filter existed drew the first n unseen seeds, unfiltered
    path = tmp_path / "curves.jsonl"
    rows = [_row("old"), _row("new", seed_filter="solvable")]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    lines = curve.summarize([str(path)]).splitlines()
    old = next(ln for ln in lines if ln.startswith("| old | 100"))
    new = next(ln for ln in lines if ln.startswith("| new | 100"))
    assert "| 4 [1, 13] (n=50) | 10 [4, 21] (n=50, none) | 80 / 46 |" in old
    assert "(n=50, solvable)" in new


def test_the_summary_names_a_phased_demo_noise(curve, tmp_path):
    # a set made by scripts/phase_demos.py records where its noisy phase ended
    path = tmp_path / "curves.jsonl"
    rows = [
        _row("clean"),
        _row("phase", demo_noise=0.1, demo_noise_until="gripper"),
        _row("replan", demo_noise=0.1, demo_expert="closed_loop"),
    ]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))
    lines = curve.summarize([str(path)]).splitlines()
    assert any(ln.startswith("| clean | 100 | 0 | 0.2 |") for ln in lines)
    assert any(ln.startswith("| phase | 100 | 0.1 until gripper | 0.2 |") for ln in lines)
    assert any(ln.startswith("| replan | 100 | 0.1, closed loop | 0.2 |") for ln in lines)
