"""scripts/infocon_curve.py (issue 25 item 1): its pure parts, on hand-made rows."""

import json
from pathlib import Path

import numpy as np
import pytest

from bench.errors import BenchError


@pytest.fixture
def curve(script):
    return script("infocon_curve")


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


def test_the_public_point_fits_what_the_infocon_public_preset_fits(curve):
    from bench.spec import resolve  # noqa: PLC0415

    _, overrides = curve.GRID["public"]
    as_point = resolve("infocon", "PickCube", "cpu", overrides=overrides, seed=0)
    as_preset = resolve("infocon_public", "PickCube", "cpu", seed=0)
    assert as_point.labeller_config == as_preset.labeller_config
    assert as_point.labeller_config != resolve("infocon", "PickCube", "cpu", seed=0).labeller_config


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


def _exits_2(curve, capsys, *argv):
    """The script's standard error for `argv`, which must end it with exit status 2."""
    with pytest.raises(SystemExit) as e:
        curve.main(list(argv))
    assert e.value.code == 2
    return capsys.readouterr().err


def _fit(seed, labels, gts, lasts, name="amp0.05"):
    """A stored fit of hand-made labels (the fields summary reads)."""
    return {
        "task": "PickCube", "profile": "cpu", "seed": seed, "name": name, "samples": 24000,
        "labels": {str(i): lb for i, lb in enumerate(labels)},
        "ground_truth": {str(i): g for i, g in enumerate(gts)},
        "lasts": {str(i): n for i, n in enumerate(lasts)},
        "slots/locked": 0, "slots/used": 1,
    }  # fmt: skip


def test_summary_puts_a_labeller_on_the_ground_truth_below_uniform_at_its_k(curve):
    lasts = [100 + 7 * i for i in range(12)]
    gts = [[30 + i, n] for i, n in enumerate(lasts)]  # one key state early on, then the end
    on_gt = [_fit(s, [[30 + i, -1, n] for i, n in enumerate(lasts)], gts, lasts) for s in (0, 1)]
    arrays = curve.fit_arrays(on_gt[0])
    assert np.allclose(arrays["his"], 0.0)  # every key state found where it is
    assert arrays["keys/count"].tolist() == [1.0] * 12  # K = 1 besides the end
    # uniform's one state sits at the middle, ~20 steps after the key state: HIS ~ 20
    middle = [n // 2 - (30 + i) for i, n in enumerate(lasts)]
    assert np.allclose(arrays["keys/uniform_k/his"], middle, atol=1)
    late = [_fit(2, [[n - 5, -1, n] for n in lasts], gts, lasts, name="iters1500")]
    unscored = {k: v for k, v in on_gt[0].items() if k != "ground_truth"} | {"seed": 3}
    text = curve.summary([*on_gt, *late, unscored])
    assert "1 fit(s) of PickCube stored no labels or ground truth: left out." in text
    row = next(x for x in text.splitlines() if x.startswith("| amp0.05"))
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells[2] == "0, 1" and cells[4] == "1.00" and cells[5].startswith("0.00")
    assert cells[7].startswith("✓ −") and cells[9] == "2 of 2"
    other_set = curve.summary([on_gt[0], {**on_gt[1], "demos": "0123456789abcdef"}])
    assert [x.split("|")[2:4] for x in other_set.splitlines() if x.startswith("| amp0.05")] == [
        [" 01234567 ", " 1 "],
        [" — ", " 0 "],
    ]  # fits of a point on another demo set: a row of their own
    worse = next(x for x in text.splitlines() if x.startswith("| iters1500"))
    assert "✗ +" in worse and "| 0 of 1 |" in worse
    assert cells[12] == "0, 0"  # every key state found: none runs HIS to the end
    # two steps early in every trajectory: each ground-truth key state runs HIS to the end
    early = _fit(4, [[28 + i, -1, n] for i, n in enumerate(lasts)], gts, lasts)
    assert curve.run_to_end(early) == (1.0, 1.0)
    assert curve.run_to_end(early, early=1) == (1.0, 0.0)


def test_versus_tests_one_points_matched_k_gap_against_anothers_seed_by_seed(
    curve, tmp_path, capsys
):
    lasts = [100 + 7 * i for i in range(12)]
    gts = [[30 + i, n] for i, n in enumerate(lasts)]
    on_gt = [[30 + i, -1, n] for i, n in enumerate(lasts)]
    late = [[n - 5, -1, n] for n in lasts]
    rows = [
        {**_fit(s, lb, gts, lasts, name=name), "demos": "abcdef0123456789"}
        for s in (0, 1)
        for name, lb in (("amp0.05", on_gt), ("iters1500", late))
    ]
    text = curve.summary(rows, versus="iters1500")
    assert text.splitlines()[2].endswith("| (HIS − uniform@K) − iters1500's |")
    amp, base = (
        [c.strip() for c in next(x for x in text.splitlines() if x.startswith(f"| {n}")).split("|")]
        for n in ("amp0.05", "iters1500")
    )
    assert amp[-2].startswith("✓ −") and base[-2] == "—"  # on the ground truth: further below
    # a fit without its pair (another seed, another demo set): no test
    unpaired = [rows[0], rows[1], {**rows[2], "seed": 2}, {**rows[3], "demos": "ffff"}]
    cut = curve.summary(unpaired, versus="iters1500")
    assert next(x for x in cut.splitlines() if x.startswith("| amp0.05")).endswith("| — |")
    jsonl = tmp_path / "c.jsonl"
    for r in rows:
        curve.append_line(jsonl, r)
    err = _exits_2(curve, capsys, "--summary", str(jsonl), "--versus", "nope")
    assert "--versus: no point 'nope'; valid: amp0.05, iters1500" in err
    err = _exits_2(curve, capsys, "--summary", str(jsonl), "--versus", "iters1500,nope")
    assert "--versus: no point 'nope'" in err
    err = _exits_2(curve, capsys, "--summary", str(jsonl), "--only", "nope")
    assert "--only: unknown nope; valid: amp0.05, iters1500" in err
    curve.main(["--summary", str(jsonl), "--only", "iters1500"])  # one point shown
    shown = capsys.readouterr().out
    assert "| iters1500 |" in shown and "| amp0.05 |" not in shown
    # one config under two names at different seeds is one base: seed 1's pair is found
    split = [*rows[:3], {**rows[3], "name": "cpu fit (runs)"}]
    both = curve.summary(split, versus="iters1500,cpu fit (runs)")
    assert both.splitlines()[2].endswith("| (HIS − uniform@K) − iters1500,cpu fit (runs)'s |")
    amp2 = next(x for x in both.splitlines() if x.startswith("| amp0.05")).split("|")
    assert amp2[-2].strip() == amp[-2]  # the same pairs as under one name
    one = curve.summary(split, versus="iters1500")  # seed 1's base under the other name
    assert next(x for x in one.splitlines() if x.startswith("| amp0.05")).endswith("| — |")


def test_trend_gives_the_line_through_the_budgets_and_where_it_meets_the_goal(
    curve, tmp_path, capsys
):
    """Key states 20, 10 and 0 steps late at 6 000, 12 000 and 24 000 samples (two seeds a
    budget): HIS falls by 10 a doubling, 33.2 per 10x, and meets the goal (2x the paper's 2.60)
    inside the measured range; the same labels at every budget give no slope and no budget."""
    lasts = [100 + 7 * i for i in range(12)]
    gts = [[30 + i, n] for i, n in enumerate(lasts)]
    rows = [
        {**_fit(s, [[30 + i + late, -1, n] for i, n in enumerate(lasts)], gts, lasts, name),
         "samples": samples, "demos": "abcdef0123456789"}
        for name, samples, late in (("iters375", 6000, 20), ("iters750", 12000, 10),
                                    ("iters1500", 24000, 0))
        for s in (0, 1)
    ]  # fmt: skip
    text = curve.trend(rows, ["iters375", "iters750", "iters1500"], n_boot=200)
    assert "6 fits at 3 budgets: 6,000 ×2, 12,000 ×2, 24,000 ×2; 12 trajectories" in text
    cells = [
        c.strip() for c in next(x for x in text.splitlines() if x.startswith("| HIS |")).split("|")
    ]
    assert cells[2] == "20.00, 10.00, 0.00" and cells[3].startswith("−33.22 [−33.22, −33.22]")
    assert cells[5] == "≤ 5.20" and cells[6].startswith("above 1.") and "inside" in cells[6]
    flat = [{**r, "labels": rows[0]["labels"]} for r in rows]
    text = curve.trend(flat, ["iters375", "iters750", "iters1500"], n_boot=200)
    assert "| +0.00 [+0.00, +0.00] |" in text and "no budget follows" in text
    jsonl = tmp_path / "c.jsonl"
    for r in rows:
        curve.append_line(jsonl, r)
    err = _exits_2(curve, capsys, "--summary", str(jsonl), "--trend", "iters375,nope")
    assert "--trend: no point 'nope'; valid: iters1500, iters375, iters750" in err
    err = _exits_2(curve, capsys, "--summary", str(jsonl), "--trend", "iters375")
    assert "--trend: PickCube's fits of iters375 are all at 6,000 samples; a line needs two" in err


def test_an_archived_runs_labels_score_what_the_run_logged(curve):
    runs = Path(__file__).resolve().parent.parent / "reports" / "example" / "runs"
    for path in sorted(runs.glob("*.json")):
        doc = json.loads(path.read_text())
        if "labels.json" in doc["artifacts"] and '"time_amp"' in doc["artifacts"]["labels.json"]:
            break
    else:
        pytest.fail("the example archive holds no InfoCon run")
    row = curve.labels_row(path)
    logged = doc["metrics"]["his"][-1][2]
    assert round(float(np.nanmean(curve.fit_arrays(row)["his"])), 2) == pytest.approx(logged)
    assert row["seed"] == int(json.loads(doc["artifacts"]["labels.json"])["config"]["seed"])
    with pytest.raises(BenchError, match="not a labels.json"):
        curve.labels_row(
            Path(__file__).resolve().parent.parent / "reports/reference/demos/PickCube-n100.json"
        )


def test_the_committed_curve_page_holds_the_tables_its_rows_regenerate(curve):
    """reports/infocon_curve.md's tables (the grid, the seeds, the line through the budget
    axis, bf16 against float32, the axis at 120 000 samples) come from
    reports/infocon_curve.jsonl and the `cpu` fit's archived runs (Table 1's InfoCon runs of
    PickCube and StackCube): a row added or changed without regenerating the page, or code
    that no longer prints them, fails."""
    root = Path(__file__).resolve().parent.parent
    text = (root / "reports" / "infocon_curve.md").read_text()
    lines = (root / "reports" / "infocon_curve.jsonl").read_text().splitlines()
    rows = [json.loads(x) for x in lines if x.strip()]
    assert curve.page(rows) in text
    runs = []
    for path in sorted((root / "reports" / "example" / "runs").glob("*.json")):
        tags = json.loads(path.read_text())["tags"]
        cell = (tags.get("method"), tags.get("profile"), tags.get("overrides"), tags.get("task"))
        if cell in {("infocon", "cpu", "{}", task) for task in ("PickCube", "StackCube")}:
            runs.append(path)
    assert len(runs) == 6, runs
    fits = rows + [curve.labels_row(p) for p in runs]
    assert curve.summary(fits, versus="cpu fit (runs)") in text
    budgets = ["iters375", "iters750", "iters1500", "cpu fit (runs)", "iters3750"]
    assert curve.trend(fits, budgets).rstrip("\n") + "\n\n<!-- end of the trend tables -->" in text
    precision = [r for r in fits if r["name"] in ("bf16", "fp32", "cpu fit (runs)")]
    for table in (
        curve.summary(precision, versus="fp32"),
        curve.terms_table(fits, "bf16", ["fp32"]),
        curve.terms_table(fits, "fp32", ["cpu fit (runs)"]),
    ):
        assert table.rstrip("\n") in text.split("<!-- bf16 tables -->")[1]
    beyond = text.split("<!-- iters7500 tables -->")[1].split("<!-- end of the iters7500")[0]
    budget = [r for r in fits if r["name"] in ("iters3750", "iters7500")]
    assert curve.summary(budget, versus="iters3750").rstrip("\n") in beyond
    assert curve.trend(fits, [*budgets, "iters7500"]).rstrip("\n") in beyond


def test_terms_table_pairs_each_loss_term_by_seed(curve, tmp_path, capsys):
    """--terms: a point's final loss terms beside the base's at the same seeds and demos, the
    difference paired seed by seed; an archived run's metrics give its terms."""
    metrics = {"infocon/rec": [[50, 0, 0.5], [100, 0, 0.3], [150, 0, 0.2], [200, 0, 0.1]]}
    history = curve.run_history(metrics | {"his": [[200, 0, 9.0]]})
    assert [h["step"] for h in history] == [50.0, 100.0, 150.0, 200.0]
    assert curve.final_terms(history) == {"infocon/rec": pytest.approx(0.2)}  # last three
    rows = [
        {"task": "PickCube", "name": name, "seed": s, "demos": "d", "terms": {"infocon/a": v}}
        for name, vals in (("bf16", (1.1, 2.2, 9.0)), ("iters1500", (1.0, 2.0, 3.0)))
        for s, v in enumerate(vals)
        if (name, s) != ("bf16", 2)  # seed 2 has no pair
    ]
    rows.append({**rows[-1], "seed": 2, "name": "cpu fit (runs)", "demos": "other"})
    text = curve.terms_table(rows, "bf16", ["iters1500", "cpu fit (runs)"])
    assert "(seeds 0, 1)" in text
    line = next(x for x in text.splitlines() if x.startswith("| a |"))
    # base 1.0, 2.0 (mean 1.5), ours 1.1, 2.2 (1.65): +0.15 paired, +10 %
    assert "| 1.5 (1–2) | 1.65 (1.1–2.2) |" in line
    assert "≠ +0.1500 [+0.1000, +0.2000] | +10 % |" in line
    jsonl = tmp_path / "t.jsonl"
    for r in rows:
        curve.append_line(jsonl, r)
    err = _exits_2(curve, capsys, "--summary", str(jsonl), "--terms", "bf16")
    assert "--terms needs --versus" in err
    err = _exits_2(curve, capsys, "--summary", str(jsonl), "--terms", "no", "--versus", "bf16")
    assert "--terms: no point 'no'; valid: bf16, cpu fit (runs), iters1500" in err
