"""scripts/infocon_curve.py (issue 25 item 1): its pure parts, on hand-made rows."""

import importlib
import json
from pathlib import Path

import numpy as np
import pytest

from bench.errors import BenchError

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


@pytest.fixture
def curve(monkeypatch):
    monkeypatch.syspath_prepend(str(SCRIPTS))
    return importlib.import_module("infocon_curve")


def test_final_terms_average_the_last_logged_values_of_each_loss(curve):
    history = [
        {"step": 0.0, "infocon/pretrain_reused": 1.0},
        {"step": 10.0, "infocon/pretrain_rec": 0.5},
        *(
            {"step": float(s), "infocon/a": a, "infocon/lr": 1e-3}
            for s, a in [(20, 4), (30, 3), (40, 2), (50, 1)]
        ),
        {"step": 50.0, "infocon/his": 7.0, "infocon/concepts/activated": 3.0},
    ]
    assert curve.final_terms(history) == {"infocon/pretrain_rec": 0.5, "infocon/a": 2.0}


def test_only_names_grid_points_and_rejects_others(curve):
    assert curve.pick("pre0, iters375", list(curve.GRID)) == ["pre0", "iters375"]
    with pytest.raises(BenchError, match="unknown nope; valid: iters375"):
        curve.pick("nope", list(curve.GRID))


def test_slot_summary_and_the_page(curve, tmp_path):
    lasts = [100, 120, 80]
    uniform_like = [np.array([t // 2, -1, t]) for t in lasts]
    summary = curve.slot_summary(uniform_like, lasts)
    assert summary == {"slots/used": 1, "slots/locked": 1, "slots/where": "0.50L"}
    row = {
        "task": "PickCube", "profile": "cpu", "seed": 0, "demos": "x", "name": "pre0",
        "axis": "pretraining", "overrides": {"pretrain_iters": 0}, "pretrain_iters": 0,
        "iters": 1500, "batch_size": 16, "lr": 5e-4, "samples": 24000, "pretrain_reused": False,
        "his/cotpc": 8.5, "his/infocon": 9.5, "keys/uniform_k/his": 9.8, "keys/random_k/his": 20.0,
        "keys/count": 2.0, "infocon/concepts/activated": 3.0, **summary,
        "terms": {"infocon/a": 0.004}, "fit_s": 364.0,
    }  # fmt: skip
    out = tmp_path / "c.jsonl"
    curve.append_line(out, row)
    ident = {k: row[k] for k in ("task", "profile", "seed", "demos")}
    assert curve.done_points(out, ident) == {"pre0"}
    assert curve.done_points(out, ident | {"seed": 1}) == set()  # another seed: not done
    page = curve.page([json.loads(out.read_text())])
    line = next(x for x in page.splitlines() if x.startswith("| pre0"))
    assert "| 24,000 | 8.50 | 9.50 | 9.80 | 20.00 | 2.00 | 3.00 | 1 / 1 (0.50L) | 0.004 |" in line
