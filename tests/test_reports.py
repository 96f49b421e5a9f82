"""bench report: statistics on hand-checkable arrays, tables from a real (temporary) MLflow store."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from reports import figures, stats, tables
from reports.build import build_report
from reports.reference import PAPER_LABEL, load_reference
from reports.runs import RunSource, fill_episode_counts, normalise, select

ROOT = Path(__file__).resolve().parents[1]

# -- statistics ------------------------------------------------------------------------------


def test_wilson_hand_values():
    # k = 0: upper = z² / (n + z²) = 3.8415 / 13.8415
    assert stats.wilson(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-5)
    # k = 5 of 10: the classic [0.2366, 0.7634]
    assert stats.wilson(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-5)
    lo, hi = stats.wilson(3, 4)
    from bench.metrics import wilson as bench_wilson

    assert (lo, hi) == pytest.approx(bench_wilson(3, 4))
    assert all(np.isnan(stats.wilson(0, 0)))


def test_wilson_is_one_implementation_exact_at_the_ends():
    """reports and bench share one Wilson interval (they drifted apart once: 6.9e-18 at 0/50)."""
    from bench.metrics import wilson as bench_wilson

    assert stats.wilson is bench_wilson
    assert stats.wilson(0, 50)[0] == 0.0 and stats.wilson(50, 50)[1] == 1.0
    assert stats.bootstrap_runs_episodes([0], [50])[1] == 0.0  # one run: Wilson, exact too
    # other levels still work (z = 2.5758 at 5 of 10, by hand)
    assert stats.wilson(5, 10, level=0.99) == pytest.approx((0.18423, 0.81577), abs=1e-5)


def test_bootstrap_runs_episodes_degenerate_and_wilson():
    # one run: Wilson
    assert stats.bootstrap_runs_episodes([5], [10]) == pytest.approx(
        (0.5, 0.23659, 0.76341), abs=1e-5
    )
    # runs at 0/10 and 10/10: episode draws are fixed, run draws give 0, .5, 1 w.p. 1/4, 1/2, 1/4
    mean, lo, hi = stats.bootstrap_runs_episodes([0, 10], [10, 10])
    assert (mean, lo, hi) == (0.5, 0.0, 1.0)
    # identical runs at 1.0: no spread at all
    assert stats.bootstrap_runs_episodes([4, 4, 4], [4, 4, 4]) == (1.0, 1.0, 1.0)
    # the mean weighs runs, not episodes: 1/2 and 10/10 -> 0.75 (pooled would be 11/12)
    assert stats.bootstrap_runs_episodes([1, 10], [2, 10])[0] == pytest.approx(0.75)


def test_bootstrap_episode_stage_matches_resampling_rows():
    """Binomial redraw == resampling a run's 0/1 episode rows: same spread within sampling error."""
    rng = np.random.default_rng(1)
    eps = [rng.random(40) < p for p in (0.2, 0.5, 0.8)]
    k, n = stats.episode_counts(eps)
    assert list(k) == [float(e.sum()) for e in eps] and list(n) == [40.0] * 3
    _, lo, hi = stats.bootstrap_runs_episodes(k, n, n_boot=4000)
    reps = []
    for _ in range(4000):
        idx = rng.integers(0, 3, 3)
        reps.append(np.mean([eps[i][rng.integers(0, 40, 40)].mean() for i in idx]))
    lo2, hi2 = np.percentile(reps, [2.5, 97.5])
    assert abs(lo - lo2) < 0.04 and abs(hi - hi2) < 0.04


def test_bootstrap_mean():
    assert stats.bootstrap_mean([3.0])[0] == 3.0
    assert np.isnan(stats.bootstrap_mean([3.0])[1])
    assert stats.bootstrap_mean([2.0, 2.0]) == (2.0, 2.0, 2.0)
    mean, lo, hi = stats.bootstrap_mean([0.0, 10.0])
    assert (mean, lo, hi) == (5.0, 0.0, 10.0)


def test_iqm_and_stratified_bootstrap():
    assert stats.iqm(np.arange(1, 9)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert stats.iqm([1, 2, 3, 100]) == pytest.approx(2.5)  # the outlier is trimmed
    # task A always 0, task B always 1 (4 runs each): stratified resampling keeps 4 of each,
    # so every replicate's IQM is 0.5 (an unstratified bootstrap would spread over [0, 1]).
    assert stats.iqm_stratified_bootstrap([[0, 0, 0, 0], [1, 1, 1, 1]]) == (0.5, 0.5, 0.5)
    point, lo, hi = stats.iqm_stratified_bootstrap([[0.1, 0.9], [0.5, 0.5, 0.5]])
    assert point == pytest.approx(stats.iqm([0.1, 0.9, 0.5, 0.5, 0.5]))
    assert lo <= point <= hi
    assert all(np.isnan(stats.iqm_stratified_bootstrap([])))


# -- a temporary MLflow store with synthetic runs (created once for the module) ---------------

CTX: dict = {}


def _log(tr, tags, metrics, labels=None, episodes=None, status="FINISHED"):
    from bench.tracking import write_json_artifact

    base = {
        "kind": "run",
        "profile": "quick",
        "git_commit": "abc1234def",
        "git_dirty": "false",
        "stub": "",
        "data_hash": "d0",
        "task_label": "",
    }
    tags = base | tags
    rid = tr.start_run(f"{tags['method']}-{tags['task']}-{tags['seed']}", tags=tags)
    tr.log_params(rid, {"labeller": {"num_slots": 10}})
    tr.log_metrics(rid, metrics)
    if labels is not None:
        write_json_artifact(tr, rid, labels, "labels.json")
    if episodes is not None:
        p = Path(CTX["dir"]) / f"{rid}-episodes.csv"
        episodes.to_csv(p, index=False)
        shutil.copy(p, p.with_name("episodes.csv"))
        tr.log_artifact(rid, p.with_name("episodes.csv"))
    tr.end_run(rid, status)
    time.sleep(0.01)  # distinct start times for "newest wins"
    return rid


def _succ(split, k, n):
    return {f"success_once/{split}": k / n, f"episodes/{split}": n}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from bench.tracking import MlflowTracker

    d = tmp_path_factory.mktemp("mlstore")
    CTX["dir"] = d
    uri = f"sqlite:///{d / 'mlflow.db'}"
    tr = MlflowTracker(uri, artifact_root=d / "mlartifacts")
    ids = {}
    # superseded by the two newer seed-0 runs below
    ids["old_gt0"] = _log(
        tr,
        {"method": "ground_truth", "task": "PickCube", "seed": "0"},
        _succ("seen", 7, 10) | _succ("unseen", 7, 10) | {"his": 99.0},
    )
    ids["gt0"] = _log(
        tr,
        {"method": "ground_truth", "task": "PickCube", "seed": "0"},
        _succ("seen", 0, 10) | _succ("unseen", 5, 10) | {"his": 0.0},
    )
    ids["gt1"] = _log(
        tr,
        {"method": "ground_truth", "task": "PickCube-v1", "seed": "1"},
        _succ("seen", 10, 10) | _succ("unseen", 5, 10) | {"his": 0.0},
    )
    labels = {
        "method": "infocon",
        "task": "PickCube",
        "num_slots": 4,
        "labels": {"0": [10, -1, 30, 49], "1": [5, 20, -1, 39]},
        "ground_truth": {"0": [12, 49], "1": [18, 39]},
        "lengths": {"0": 50, "1": 40},
    }
    ids["ic0"] = _log(
        tr,
        {"method": "infocon", "task": "PickCube", "seed": "0"},
        _succ("seen", 5, 10)
        | {
            "his": 10.0,  # = mean of the per-trajectory HIS of its labels.json (18 and 2)
            "his/key0/mean": 2.0,
            "his/key0/median": 1.0,
            "his/key0/max": 6.0,
            "his/key1/mean": 1.0,
            "his/key1/median": 1.0,
            "his/key1/max": 2.0,
            "his/undefined_frac": 0.25,
            "concepts/activated": 4,
            "concepts/rate/0": 0.5,
            "concepts/rate/1": 1.0,
        },
        labels=labels,
    )
    ids["ic1"] = _log(
        tr,
        {"method": "infocon", "task": "PickCube", "seed": "1"},
        {"his": 5.0, "concepts/activated": 6, "concepts/rate/0": 0.0, "concepts/rate/1": 1.0},
    )
    ids["ic_failed"] = _log(
        tr,
        {"method": "infocon", "task": "StackCube", "seed": "0"},
        _succ("seen", 9, 10),
        status="FAILED",
    )
    ids["llm"] = _log(
        tr,
        {
            "method": "llm_clip",
            "task": "StackCube",
            "seed": "0",
            "stub": "scorer",
            "git_dirty": "true",
        },
        _succ("seen", 2, 4) | {"his": 50.0},
    )
    ids["nopre"] = _log(
        tr,
        {"method": "infocon_no_pretrain", "task": "PickCube", "seed": "0", "kind": "label"},
        {"his": 10.0, "concepts/activated": 2},
    )
    eps = pd.DataFrame(
        {
            "split": ["seen"] * 4 + ["unseen"] * 2,
            "seed": range(6),
            "success_once": [1, 1, 1, 0, 1, 0],
            "success_at_end": [1, 0, 1, 0, 0, 0],
            "steps": [150] * 6,
        }
    )
    ids["awe"] = _log(
        tr, {"method": "awe", "task": "PickCube", "seed": "0"}, {"his": 1.0}, episodes=eps
    )
    ids["smoke"] = _log(
        tr,
        {"method": "last_state", "task": "PickCube", "seed": "0", "profile": "smoke"},
        _succ("seen", 1, 2) | _succ("unseen", 0, 2) | {"his": 20.0},
    )
    ids["killed"] = _log(
        tr,
        {"method": "infocon", "task": "PickCube", "seed": "3", "profile": ""},
        {},
        status="KILLED",
    )
    ids["sweep"] = _log(
        tr, {"method": "infocon", "task": "PickCube", "seed": "0", "kind": "sweep"}, {}
    )
    with RunSource(uri) as source:
        runs = fill_episode_counts(source.load(), source)
        yield {"uri": uri, "ids": ids, "runs": runs, "source": source, "dir": d}


@pytest.fixture(scope="module")
def ref():
    return load_reference()


def _quick(store, kinds=("run",)):
    r = store["runs"]
    return select(r[r["profile"] == "quick"], kinds)[0]


def test_normalise_and_select(store):
    runs, ids = store["runs"], store["ids"]
    assert set(runs["run_id"]) == set(ids.values())
    assert (
        runs.loc[runs["run_id"] == ids["gt1"], "task"] == "PickCube"
    ).all()  # ManiSkill id mapped
    sel, dropped = select(runs[runs["profile"] == "quick"], ("run",))
    assert ids["old_gt0"] not in set(sel["run_id"]) and dropped == 1  # newest per seed wins
    assert ids["ic_failed"] not in set(sel["run_id"])  # FAILED runs are left out
    assert ids["nopre"] not in set(sel["run_id"])  # label runs are not success runs
    assert ids["nopre"] in set(select(runs, ("run", "label"))[0]["run_id"])
    llm = runs[runs["run_id"] == ids["llm"]].iloc[0]
    assert llm["dirty"] and llm["stub"] == "scorer"
    assert normalise(pd.DataFrame()).empty


def test_episode_counts_filled_from_episodes_csv(store):
    awe = store["runs"][store["runs"]["run_id"] == store["ids"]["awe"]].iloc[0]
    assert awe["episodes/seen"] == 4 and awe["success_once/seen"] == 0.75
    assert awe["episodes/unseen"] == 2 and awe["success_once/unseen"] == 0.5


def test_reached_table_gives_each_sub_goal_the_success_statistics(store, ref):
    """Runs that record `reached/<predicate>/<split>` get a sub-goal table: columns in the
    task's key-state order, the same bootstrap/Wilson cells as success; none without them."""
    runs = _quick(store)
    assert tables.reached_table(runs, ref, "t") is None  # no run records them
    runs = runs.copy()
    pick = (runs["task"] == "PickCube") & runs["episodes/seen"].notna()
    runs.loc[pick, "reached/is_grasped/seen"] = 1.0
    runs.loc[pick, "reached/is_obj_placed/seen"] = 0.5
    t = tables.reached_table(runs, ref, "t")
    heads = [c for c in t.frame.columns if c != "method"]
    assert heads[:2] == ["PickCube · is_grasped · seen", "PickCube · is_obj_placed · seen"]
    cells = tables.success_cells(runs[pick], metric="reached/is_grasped")
    assert set(cells["split"]) == {"seen"} and (cells["mean"] == 100.0).all()
    gt = t.frame[t.frame["method"] == "`ground_truth`"].iloc[0]
    assert gt["PickCube · is_obj_placed · seen"].startswith("50.0")


def test_success_cells_hand_computed(store):
    cells = tables.success_cells(_quick(store)).set_index(["method", "task", "split"])
    gt = cells.loc[("ground_truth", "PickCube", "seen")]
    assert (gt["mean"], gt["lo"], gt["hi"], gt["n"]) == (50.0, 0.0, 100.0, 2)
    gtu = cells.loc[("ground_truth", "PickCube", "unseen")]
    # two runs of 5/10: run stage fixed, the episode stage gives binomial spread around 50
    assert gtu["mean"] == 50.0 and 20 < gtu["lo"] < 35 and 65 < gtu["hi"] < 80
    ic = cells.loc[("infocon", "PickCube", "seen")]
    assert ic["n"] == 1 and (ic["lo"], ic["hi"]) == pytest.approx((23.659, 76.341), abs=1e-3)
    awe = cells.loc[("awe", "PickCube", "seen")]
    assert awe["mean"] == 75.0 and (awe["lo"], awe["hi"]) == pytest.approx(
        tuple(100 * x for x in stats.wilson(3, 4))
    )
    assert cells.loc[("llm_clip", "StackCube", "seen")]["marks"] == "†‡"


def test_success_table_layout_paper_and_missing(store, ref):
    t, _ = tables.success_table(_quick(store), ref, "T1", exclude=tables.ablations())
    f = t.frame.set_index("method")
    assert "PickCube · seen" in f.columns and "TurnFaucet · unseen_faucet" in f.columns
    assert f.loc["`ground_truth`", "PickCube · seen"] == "50.0 [0.0, 100.0] n=2"
    assert f.loc["`infocon`", "PickCube · seen"] == "50.0 [23.7, 76.3] n=1"
    assert f.loc["`ground_truth`", "StackCube · seen"] == tables.DASH  # no run: missing cell
    assert f.loc["`decision_transformer`", "PickCube · seen"] == tables.DASH  # paper-only method
    # the paper row and the difference sit right under our row
    rows = list(t.frame["method"])
    i = rows.index("`ground_truth`")
    assert rows[i + 1] == f"↳ {PAPER_LABEL}" and rows[i + 2] == tables.DIFF_ROW
    assert t.frame.iloc[i + 1]["PickCube · seen"] == "75.2"
    assert t.frame.iloc[i + 2]["PickCube · seen"] == "−25.2"  # 50.0 − 75.2
    assert t.frame.iloc[i + 2]["StackCube · seen"] == tables.DASH
    assert "`infocon_generative_only`" not in rows  # ablations live in Table 3
    md = t.markdown()
    assert PAPER_LABEL in md and "Profile `quick`" in t.caption and "seeds 0, 1" in t.caption
    assert "seen 4 or 10" in t.caption and "`abc1234d` (dirty)" in t.caption
    assert store["ids"]["gt1"] in md and store["ids"]["old_gt0"] not in md
    assert f"† stub component(s) scorer: runs {store['ids']['llm']}" in md
    assert f.loc["`llm_clip`", "StackCube · seen"].endswith("n=1†‡")


def test_reference_merge_matches_names(ref):
    """Every paper cell lands in the cell of the same method/task/split (and nowhere else)."""
    empty = normalise(pd.DataFrame())
    t, _ = tables.success_table(empty, ref, "T1")
    main = ref.success_for(("main",))
    for r in main.itertuples():
        rows = list(t.frame["method"])
        i = rows.index(f"`{r.method}`")
        assert t.frame.iloc[i + 1][f"{r.task} · {r.split}"] == f"{r.value:.1f}"
    assert (
        (t.frame[t.frame["method"].str.startswith("`")].drop(columns="method") == tables.DASH)
        .all()
        .all()
    )
    assert set(ref.his["method"]) <= {
        "llm_clip",
        "awe",
        "infocon",
        "infocon_generative_only",
        "infocon_discriminative_only",
    }
    assert set(ref.concepts["method"]) == {"infocon", "infocon_no_pretrain"}
    assert ref.task_order() == ["PickCube", "StackCube", "TurnFaucet", "PegInsertion"]


def test_his_ablation_concepts_and_keys(store, ref):
    his_runs = _quick(store, ("run", "label"))
    t2, cells = tables.his_table(his_runs, ref, "T2", exclude=tables.ablations())
    f = t2.frame.set_index("method")
    assert f.loc["`infocon`", "PickCube"] == "7.50 [5.00, 10.00] n=2"  # mean of 10 and 5
    assert f.loc["`ground_truth`", "PickCube"] == "0.00 [0.00, 0.00] n=2"
    rows = list(t2.frame["method"])
    i = rows.index("`infocon`")
    assert (
        t2.frame.iloc[i + 1]["PickCube"] == "2.60" and t2.frame.iloc[i + 2]["PickCube"] == "+4.90"
    )
    t4, _ = tables.his_table(his_runs, ref, "T4", "ablation", methods=tables.ablation_rows())
    rows4 = list(t4.frame["method"])
    assert "`infocon_no_pretrain`" in rows4 and "`ground_truth`" not in rows4
    assert t4.frame.set_index("method").loc["`infocon_no_pretrain`", "PickCube"] == "10.00 n=1"
    t5 = tables.concepts_table(his_runs, ref, "T5")
    rows5 = list(t5.frame["method"])
    j = rows5.index("`infocon`")
    assert t5.frame.iloc[j]["PickCube"] == "5.0 (4.0–6.0) n=2"
    assert (
        t5.frame.iloc[j + 1]["PickCube"] == "4.5 ± 0.5"
        and t5.frame.iloc[j + 2]["PickCube"] == "+0.5"
    )
    k = rows5.index("`infocon_no_pretrain`")
    assert t5.frame.iloc[k + 1]["PickCube"] == "1.5 ± 0.5"
    t9 = tables.concept_rates_table(his_runs, ref, "T9").frame
    row = t9[t9["method"] == "`infocon`"].iloc[0]
    assert (row["c0"], row["c1"], row["n"]) == ("25", "100", "2")
    tk = tables.his_keys_table(his_runs, ref, "keys").frame
    row = tk[tk["method"] == "`infocon`"].iloc[0]
    assert row["0: cube grasped"] == "2.0 / 1.0 / 6.0" and row["1: end"] == "1.0 / 1.0 / 2.0"
    assert row["no key at/after (%)"] == "25.0"


def test_his_captions_name_the_ground_truth_convention(store, ref):
    his_runs = _quick(store, ("run", "label"))
    assert set(his_runs["gt_convention"]) == {"cotpc"}  # untagged runs: the only convention then
    t2, _ = tables.his_table(his_runs, ref, "T2", exclude=tables.ablations())
    assert "Ground-truth key states: CoTPC's convention" in t2.caption
    tk = tables.his_keys_table(his_runs, ref, "keys")
    assert "CoTPC's convention" in tk.caption


def test_his_notes_conventions_and_missing_ground_truth():
    one = pd.DataFrame({"gt_convention": ["infocon"], "his/missing_gt_frac": [0.0]})
    assert "InfoCon his.py's convention" in tables.his_notes(one)
    assert "never fired" not in tables.his_notes(one)
    mixed = pd.DataFrame(
        {"gt_convention": ["cotpc", "infocon", "cotpc"], "his/missing_gt_frac": [0.0, 0.1, 0.25]}
    )
    note = tables.his_notes(mixed)
    assert "MIXED conventions (cotpc: 2 runs, infocon: 1 runs)" in note
    assert "2 run(s) left out trajectories whose ground-truth predicate never fired" in note
    assert "up to 25.0 %" in note
    assert tables.his_notes(mixed.iloc[0:0]) == ""


def test_his_interval_over_trajectories(store, ref):
    from reports.build import per_traj_his

    his_runs = _quick(store, ("run", "label"))
    items = per_traj_his(his_runs, store["source"])
    ic0 = store["ids"]["ic0"]
    # seed 0: keys 12 -> 30 (18), 49 -> 49 (0); seed 1: 18 -> 20 (2), 39 -> 39 (0)
    assert set(items) == {ic0} and list(items[ic0]) == [18.0, 2.0]
    one = his_runs[his_runs["run_id"] == ic0]
    t, _ = tables.his_table(one, ref, "T2", per_traj=items)
    # bootstrap over the two trajectories: means 2, 10, 18 w.p. 1/4, 1/2, 1/4
    assert t.frame.set_index("method").loc["`infocon`", "PickCube"] == "10.00 [2.00, 18.00] n=1"
    # a run without labels in the cell: the interval falls back to runs only
    t, _ = tables.his_table(his_runs, ref, "T2", per_traj=items)
    assert t.frame.set_index("method").loc["`infocon`", "PickCube"] == "7.50 [5.00, 10.00] n=2"


def test_bootstrap_nested():
    assert stats.bootstrap_nested([[0, 0], [10, 10]]) == (5.0, 0.0, 10.0)
    assert stats.bootstrap_nested([[1, 1, 1]]) == (1.0, 1.0, 1.0)
    assert stats.bootstrap_nested([[0, 10]]) == (5.0, 0.0, 10.0)
    assert all(np.isnan(stats.bootstrap_nested([])))


def test_iqm_table(store, ref):
    pick = _quick(store)
    pick = pick[pick["task"] == "PickCube"]
    t = tables.iqm_table(pick, ref, "IQM").frame.set_index("method")
    assert t.loc["`ground_truth`", "IQM seen (%)"] == "50.0 [0.0, 100.0]"  # IQM of {0, 100}
    assert t.loc["`ground_truth`", "tasks (runs) seen"] == "PickCube (2)"
    assert t.loc["`ground_truth`", f"{PAPER_LABEL} seen"] == "75.2"
    assert t.loc["`ground_truth`", "ours − paper seen"] == "−25.2"


def test_iqm_rows_are_over_the_same_tasks(store, ref):
    # llm_clip ran StackCube only, every other row PickCube only: no row covers both tasks, so
    # no row gets an IQM (each would pool a different task set), and each says what it lacks
    t = tables.iqm_table(_quick(store), ref, "IQM")
    f = t.frame.set_index("method")
    assert (f["IQM seen (%)"] == tables.DASH).all()
    assert f.loc["`ground_truth`", "tasks (runs) seen"] == "PickCube (2); not run: StackCube"
    assert f.loc["`llm_clip`", "tasks (runs) seen"].endswith("not run: PickCube")
    assert "has not run every task" in t.caption and not t.run_ids
    # no task is common to every row either: no second table over the common tasks
    assert len(tables.iqm_tables(_quick(store), ref, "IQM")) == 1


def test_iqm_over_the_tasks_every_row_ran_beside_the_iqm_over_all(store, ref):
    # ground truth also on StackCube: the table's tasks are PickCube and StackCube; only ground
    # truth ran both, and PickCube is the one task every row but llm_clip's ran
    runs = _quick(store)
    runs = runs[runs["method"] != "llm_clip"]
    extra = runs[runs["method"] == "ground_truth"].assign(task="StackCube", run_id="gt-stack")
    every, common = tables.iqm_tables(pd.concat([runs, extra]), ref, "IQM")
    f = every.frame.set_index("method")
    assert f.loc["`ground_truth`", "tasks (runs) seen"] == "PickCube (2), StackCube (2)"
    assert f.loc["`infocon`", "IQM seen (%)"] == tables.DASH
    c = common.frame.set_index("method")
    assert common.title == "IQM, over the tasks every row ran"
    assert c.loc["`ground_truth`", "IQM seen (%)"] == "50.0 [0.0, 100.0]"  # PickCube only
    assert c.loc["`infocon`", "IQM seen (%)"] == "50.0 [50.0, 50.0]"
    assert c.loc["`ground_truth`", "tasks (runs) seen"] == "PickCube (2)"
    assert "seen: PickCube" in common.caption and "gt-stack" not in common.run_ids


def test_figures_write_pngs(store, tmp_path):
    cells = tables.success_cells(_quick(store))
    p1 = figures.success_bars(cells, tmp_path / "s.png", load_reference().success)
    hc = tables.mean_cells(_quick(store, ("run", "label")), "his")
    p2 = figures.his_bars(hc, tmp_path / "h.png", load_reference().his_for("main"))
    labels = store["source"].labels(store["ids"]["ic0"])
    assert labels["labels"]["0"] == [10, -1, 30, 49]
    p3 = figures.keystate_timeline("PickCube", {"infocon": labels, "x": None}, tmp_path / "t.png")
    for p in (p1, p2, p3):
        assert p.exists() and p.stat().st_size > 2000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_build_report_end_to_end_on_store(store, tmp_path):
    path = build_report(store["uri"], tmp_path / "out", n_boot=500)
    md = path.read_text()
    assert md.index("## Profile `quick`") < md.index("## Profile `smoke`")
    for title in (
        "Table 1",
        "Table 2",
        "Table 2b — key-state precision",
        "Table 2c — HIS at matched K",
        "Table 3",
        "Table 4",
        "Table 5",
        "Table 9",
        "interquartile",
        "Appendix",
        PAPER_LABEL,
    ):
        assert title in md
    assert "1 run(s) not FINISHED are left out" in md and "superseded" in md
    assert "Profile `(none)`" not in md
    assert f"belong to no profile with finished runs are left out: {store['ids']['killed']}" in md
    pngs = sorted((tmp_path / "out" / "figures").rglob("*.png"))
    assert {p.name for p in pngs} >= {"success.png", "his.png", "timeline_PickCube.png"}
    for p in pngs:
        assert p.stat().st_size > 2000
        assert p.relative_to(tmp_path / "out").as_posix() in md
    # rebuilt with a filter: the other profile's figures are gone, not left stale
    build_report(store["uri"], tmp_path / "out", "tags.profile = 'smoke'", n_boot=200)
    assert not (tmp_path / "out" / "figures" / "quick").exists()


def test_empty_and_missing_store(tmp_path):
    missing = tmp_path / "none" / "mlflow.db"
    md = build_report(f"sqlite:///{missing}", tmp_path / "r1").read_text()
    assert "No runs found" in md and not missing.exists()  # reading creates nothing
    from bench.tracking import MlflowTracker

    uri = f"sqlite:///{tmp_path / 'empty.db'}"
    MlflowTracker(uri)  # an existing but empty store
    md = build_report(uri, tmp_path / "r2").read_text()
    assert "No runs found" in md


def test_typer_command(store, tmp_path):
    import typer
    from typer.testing import CliRunner

    from reports.cli import report

    app = typer.Typer()
    app.command("report")(report)
    app.command("noop")(lambda: None)
    res = CliRunner().invoke(
        app,
        [
            "report",
            "--tracking-uri",
            store["uri"],
            "--out",
            str(tmp_path / "o"),
            "--filter",
            "tags.profile = 'smoke'",
        ],
    )
    assert res.exit_code == 0, res.output
    md = (tmp_path / "o" / "report.md").read_text()
    assert "## Profile `smoke`" in md and "## Profile `quick`" not in md


def test_bad_filter_is_one_line_error(store, tmp_path):
    from bench.errors import BenchError

    with pytest.raises(BenchError, match="cannot read runs"):
        build_report(store["uri"], tmp_path, filter_string="tags.profile === 'x'")


@pytest.mark.sim
@pytest.mark.xdist_group("smoke_store")
def test_smoke_runs_then_report(smoke_store):
    """Smoke `bench run`s, then `bench report`: success (seen/unseen), HIS, paper numbers, a figure."""
    out = smoke_store.report
    md = (out / "report.md").read_text()
    assert "PickCube · seen" in md and "PickCube · unseen" in md and "Table 2 — HIS" in md
    # Table 2b from the runs' logged key-state metrics: ground truth matches itself exactly
    keys = md[md.index("Table 2b — key-state precision") : md.index("Table 2c")]
    gt_row = next(line for line in keys.splitlines() if line.startswith("| `ground_truth`"))
    assert "| 1.00 [1.00, 1.00] |" in gt_row and "predate" not in keys
    assert PAPER_LABEL in md and "`ground_truth`" in md and "`last_state`" in md
    row = next(line for line in md.splitlines() if line.startswith("| `ground_truth`"))
    assert "n=1" in row  # our cell, not a dash
    pngs = list(out.rglob("*.png"))
    assert pngs and all(p.stat().st_size > 2000 for p in pngs)
    # the workdir holds the demos: one strip of rendered key-state frames for the task
    assert (
        "![key-state frames PickCube]" in md
        and (out / "figures" / "smoke" / "frames_PickCube.png").exists()
    )


def test_success_bars_tolerate_an_interval_bound_past_the_mean(tmp_path):
    # e.g. a bootstrap or Wilson bound a rounding error above a 0 % mean: no negative error bar
    cells = pd.DataFrame(
        [
            {
                "method": "last_state",
                "task": "StackCube",
                "split": "seen",
                "mean": 0.0,
                "lo": 1e-15,
                "hi": 7.1,
            }
        ]
    )
    p = figures.success_bars(cells, tmp_path / "s.png")
    assert p.exists() and p.stat().st_size > 2000


def test_keyframe_strip_one_row_per_method(tmp_path):
    img = np.zeros((16, 16, 3), np.uint8)
    frames = {"ground_truth": [(3, img), (9, img + 200)], "last_state": [(9, img)], "empty": []}
    p = figures.keyframe_strip("PickCube", 0, frames, tmp_path / "f.png")
    assert p.exists() and p.stat().st_size > 2000


def test_keyframe_strip_outlines_ground_truth_frames(tmp_path):
    img = np.full((32, 32, 3), 90, np.uint8)
    frames = {"ground-truth key states": [(5, img), (9, img)], "uniform": [(3, img), (9, img)]}
    p = figures.keyframe_strip("PickCube", 0, frames, tmp_path / "f.png", ground_truth=[5, 9])
    from PIL import Image

    with Image.open(p) as im:
        assert im.mode == "P"  # palette PNG: rendered strips stay small
        rgb = np.asarray(im.convert("RGB")).reshape(-1, 3)
    green = np.array([int(figures.GT_COLOUR[i : i + 2], 16) for i in (1, 3, 5)])
    assert (np.abs(rgb.astype(int) - green).sum(1) < 30).any()  # some frame is outlined


# -- controls: every table reads "method vs controls" (issue 16) ------------------------------


def _frame(rows):
    """The tidy run frame (reports.runs.normalise) of hand-made (tags, metrics) runs."""
    recs = []
    for i, (tags, metrics) in enumerate(rows):
        t = {"kind": "run", "profile": "quick", "seed": "0", "task": "PickCube"} | tags
        recs.append(
            {"run_id": f"r{i}", "status": "FINISHED", "start_time": i}
            | {f"tags.{k}": v for k, v in t.items()}
            | {f"metrics.{k}": v for k, v in metrics.items()}
        )
    return normalise(pd.DataFrame(recs))


def test_controls_come_from_the_registry():
    from bench.labelling import registry

    reg = registry()
    assert tables.controls() == {n for n, s in reg.items() if s.control} >= {"uniform", "random"}
    assert all(not reg[m].control for m in tables.ablation_rows())
    assert tables.ablation_rows()[0] == "infocon"
    assert set(tables.ablations()) == {n for n, s in reg.items() if s.ablation_of == "infocon"}
    assert (
        tables.split_order()[:2] == ("seen", "unseen") and "unseen_faucet" in tables.split_order()
    )


def test_controls_are_tagged_and_last_in_tables_1_and_2(ref):
    m = {"his": 12.0} | _succ("seen", 5, 10) | _succ("unseen", 4, 10)
    runs = _frame(
        [({"method": "uniform"}, m), ({"method": "infocon"}, m), ({"method": "awe"}, m)]
        + [({"method": "random", "seed": str(s)}, m) for s in range(3)]
    )
    t1, _ = tables.success_table(runs, ref, "T1", exclude=tables.ablations(), n_boot=50)
    t2, _ = tables.his_table(runs, ref, "T2", exclude=tables.ablations(), n_boot=50)
    for t in (t1, t2):
        ours = [r for r in t.frame["method"] if r.startswith("`")]
        assert ours[-2:] == ["`random` (control)", "`uniform` (control)"], ours
        assert "`infocon`" in ours and "`awe`" in ours  # the methods, above the controls
        row = t.frame.set_index("method").loc["`random` (control)"]
        assert "n=3" in row.iloc[0]  # three seeds pooled into the control's cell
        assert "are controls, listed last (`random`, `uniform`)" in t.caption
        rows = list(t.frame["method"])  # the paper has no controls: no paper rows under them
        assert all(r.startswith("`") for r in rows[rows.index("`random` (control)") :])


# -- variants: runs with overrides are their own configuration (issue 18) ---------------------

TRAIN_400 = {"labeller": {}, "train": {"iters": 400}}  # `bench run ... --train iters=400`
SET_SLOTS = {
    "labeller": {"num_slots": 6},
    "train": {},
}  # `bench run --method awe ... --set num_slots=6`


def _identity(groups, policy="cotpc"):
    """The identity tags of runs logged before bench/spec.py (the stores here are of that
    scheme only: variant rows come from the overrides)."""
    from bench.variants import config_identity

    overrides, cid = config_identity("quick", groups, policy=policy)
    return {"overrides": json.dumps(overrides, sort_keys=True), "config_id": cid}


@pytest.fixture(scope="module")
def variant_store(tmp_path_factory):
    """`quick` runs and, for the same (method, task, seed), runs with overrides logged after them."""
    from bench.tracking import MlflowTracker

    d = tmp_path_factory.mktemp("variants")
    CTX["dir"] = d
    uri = f"sqlite:///{d / 'mlflow.db'}"
    tr = MlflowTracker(uri, artifact_root=d / "mlartifacts")
    gt = {"method": "ground_truth", "task": "PickCube"}
    awe = {"method": "awe", "task": "PickCube", "seed": "0"}
    ids = {
        "gt0": _log(tr, gt | {"seed": "0"} | _identity({}), _succ("seen", 2, 10) | {"his": 0.0}),
        # logged before the tags existed: counts as a run of the pure profile
        "gt1_untagged": _log(tr, gt | {"seed": "1"}, _succ("seen", 4, 10) | {"his": 0.0}),
        "gt0_400_old": _log(tr, gt | {"seed": "0"} | _identity(TRAIN_400), _succ("seen", 0, 10)),
        "gt0_400": _log(tr, gt | {"seed": "0"} | _identity(TRAIN_400), _succ("seen", 9, 10)),
        "awe0": _log(tr, awe | _identity({}), _succ("seen", 1, 10) | {"his": 5.0}),
        "awe0_slots": _log(tr, awe | _identity(SET_SLOTS), _succ("seen", 3, 10) | {"his": 3.0}),
    }
    with RunSource(uri) as source:
        yield {"uri": uri, "ids": ids, "runs": source.load()}


def test_variant_runs_get_their_own_config_id(variant_store):
    from bench.variants import pure_config_id

    runs, ids = variant_store["runs"], variant_store["ids"]
    by_id = runs.set_index("run_id")
    assert by_id.loc[ids["gt1_untagged"], "config_id"] == pure_config_id("quick")
    assert by_id.loc[ids["gt1_untagged"], "variant"] == ""
    assert by_id.loc[ids["gt0_400"], "variant"] == "train.iters=400"
    assert by_id.loc[ids["awe0_slots"], "variant"] == "labeller.num_slots=6"
    sel, dropped = select(runs)
    # newest supersedes only within a config_id: the older iters=400 run, not the profile's
    assert dropped == 1 and ids["gt0_400_old"] not in set(sel["run_id"])
    assert {ids["gt0"], ids["gt0_400"], ids["awe0"], ids["awe0_slots"]} <= set(sel["run_id"])


def test_profile_cell_holds_only_profile_runs_and_variant_rows_are_marked(variant_store, ref):
    t, cells = tables.success_table(select(variant_store["runs"])[0], ref, "T1")
    f = t.frame.set_index("method")
    # profile cell: seed 0 (2/10) and the untagged seed 1 (4/10), not the newer iters=400 run
    assert f.loc["`ground_truth`", "PickCube · seen"].startswith("30.0 [")
    assert f.loc["`ground_truth`", "PickCube · seen"].endswith("n=2")
    assert f.loc["`ground_truth` [train.iters=400]", "PickCube · seen"].startswith("90.0 [")
    assert f.loc["`awe`", "PickCube · seen"].startswith("10.0 [")
    assert f.loc["`awe` [labeller.num_slots=6]", "PickCube · seen"].startswith("30.0 [")
    # the variant sits under its method's profile, paper and difference rows, with none of its own
    rows = list(t.frame["method"])
    i = rows.index("`ground_truth`")
    assert rows[i + 1 : i + 4] == [
        tables.PAPER_ROW,
        tables.DIFF_ROW,
        "`ground_truth` [train.iters=400]",
    ]
    assert rows[i + 4] != tables.PAPER_ROW
    assert t.frame.iloc[i + 2]["PickCube · seen"] == "−45.2"  # 30.0 − 75.2: the profile's row
    cid = _identity(TRAIN_400)["config_id"]
    assert f"`ground_truth` [train.iters=400] config_id `{cid}`" in t.caption
    assert "`awe` [labeller.num_slots=6] config_id `" in t.caption
    md = t.markdown()
    assert (
        f"Runs `ground_truth` [train.iters=400] — PickCube: {variant_store['ids']['gt0_400']}" in md
    )


def test_his_variant_row(variant_store, ref):
    t, _ = tables.his_table(select(variant_store["runs"], ("run", "label"))[0], ref, "T2")
    f = t.frame.set_index("method")
    assert f.loc["`awe`", "PickCube"] == "5.00 n=1"
    assert f.loc["`awe` [labeller.num_slots=6]", "PickCube"] == "3.00 n=1"


def test_report_shows_variants_and_filter_selects_one(variant_store, store, tmp_path):
    md = build_report(variant_store["uri"], tmp_path / "v", n_boot=200).read_text()
    assert "| `ground_truth` [train.iters=400] " in md and "| `awe` [labeller.num_slots=6] " in md
    assert "2 variant row(s) with overrides of the profile" in md
    assert "No variants" not in md
    cid = _identity(TRAIN_400)["config_id"]
    only = build_report(
        variant_store["uri"], tmp_path / "f", f"tags.config_id = '{cid}'", n_boot=200
    ).read_text()
    assert "| `ground_truth` [train.iters=400] " in only
    assert variant_store["ids"]["gt0"] not in only and variant_store["ids"]["awe0"] not in only
    like = build_report(
        variant_store["uri"], tmp_path / "l", "tags.overrides LIKE '%labeller.%'", n_boot=200
    ).read_text()
    assert "| `awe` [labeller.num_slots=6] " in like and variant_store["ids"]["gt0_400"] not in like
    pure = build_report(
        variant_store["uri"], tmp_path / "e", "tags.overrides = '{}'", n_boot=200
    ).read_text()
    assert variant_store["ids"]["gt0"] in pure and "No variants" in pure
    # a store without overrides says so, and has no marked rows
    plain = build_report(store["uri"], tmp_path / "p", n_boot=200).read_text()
    assert "No variants: every row is the profile's own configuration" in plain
    first_cells = [line.split("|")[1] for line in plain.splitlines() if line.startswith("| `")]
    assert first_cells and not any("` [" in c for c in first_cells)


def test_report_help_shows_variant_filters():
    import typer
    from typer.testing import CliRunner

    from reports.cli import report

    app = typer.Typer()
    app.command("report")(report)
    app.command("noop")(lambda: None)
    res = CliRunner().invoke(app, ["report", "--help"], env={"COLUMNS": "200"})
    assert res.exit_code == 0
    assert "tags.config_id = '<id" in res.output and "LIKE '%train.iters%'" in res.output


# -- policies (issue 13): runs group by policy; Tables 7 and 8 ---------------------------------


def _policy_identity(policy):
    return _identity({}, policy) | {"policy": policy}


@pytest.fixture(scope="module")
def policy_store(tmp_path_factory):
    """cotpc and dt_keys runs of the same (method, task, seed), dt and bc runs (method none),
    an untagged (pre-registry) CoTPC run and a label-only run."""
    from bench.tracking import MlflowTracker

    d = tmp_path_factory.mktemp("policies")
    CTX["dir"] = d
    uri = f"sqlite:///{d / 'mlflow.db'}"
    tr = MlflowTracker(uri, artifact_root=d / "mlartifacts")
    gt = {"method": "ground_truth", "task": "PickCube", "seed": "0"}
    none = {"method": "none", "task": "PickCube", "seed": "0"}
    both = _succ("seen", 8, 10) | _succ("unseen", 6, 10)
    ids = {
        "cotpc": _log(tr, gt | _policy_identity("cotpc"), both | {"his": 0.0}),
        "dt_keys": _log(tr, gt | _policy_identity("dt_keys"), _succ("seen", 4, 10) | {"his": 0.0}),
        "dt": _log(
            tr, none | _policy_identity("dt"), _succ("seen", 3, 10) | _succ("unseen", 1, 10)
        ),
        "bc": _log(tr, none | _policy_identity("bc"), _succ("seen", 1, 10)),
        "legacy": _log(tr, gt | {"seed": "1"}, _succ("seen", 6, 10) | {"his": 0.0}),
        "label": _log(tr, gt | {"seed": "2", "kind": "label"}, {"his": 1.0}),
    }
    with RunSource(uri) as source:
        yield {"uri": uri, "ids": ids, "runs": source.load()}


def test_runs_of_two_policies_for_one_method_task_seed_are_both_kept(policy_store):
    runs, ids = policy_store["runs"], policy_store["ids"]
    by_id = runs.set_index("run_id")
    assert by_id.loc[ids["legacy"], "policy"] == "cotpc" and by_id.loc[ids["label"], "policy"] == ""
    assert by_id.loc[ids["dt_keys"], "config_id"] != by_id.loc[ids["cotpc"], "config_id"]
    assert by_id.loc[ids["cotpc"], "config_id"] == by_id.loc[ids["legacy"], "config_id"]
    assert by_id.loc[ids["dt"], "variant"] == ""  # a policy is not an override
    sel, dropped = select(runs)
    assert dropped == 0 and {ids["cotpc"], ids["dt_keys"], ids["dt"], ids["bc"]} <= set(
        sel["run_id"]
    )
    # the same configuration and seed under one policy still supersedes (the newest wins)
    newer = runs[runs["run_id"] == ids["dt"]].assign(
        run_id="newer", start_time=runs["start_time"].max() + pd.Timedelta(seconds=1)
    )
    twice = pd.concat([runs, newer], ignore_index=True)
    sel2, dropped2 = select(twice)
    assert dropped2 == 1 and "newer" in set(sel2["run_id"]) and ids["dt"] not in set(sel2["run_id"])


def test_policy_tables_7_and_8_and_table_1_stays_cotpc(policy_store, ref, tmp_path):
    runs, ids = policy_store["runs"], policy_store["ids"]
    sel = select(runs)[0]
    t7 = tables.baselines_table(sel, ref, "T7", n_boot=200)
    f7 = t7.frame.set_index("method")
    assert list(f7.columns) == [
        "PickCube · seen",
        "StackCube · seen",
        "TurnFaucet · seen",
        "PegInsertion · seen",
    ]
    assert f7.loc["`bc`", "PickCube · seen"].startswith("10.0 [") and "`dt`" in f7.index
    assert f7.loc["`cotpc · ground_truth`", "PickCube · seen"].endswith("n=2")  # seeds 0, 1
    rows = list(t7.frame["method"])
    assert t7.frame.iloc[rows.index("`bc`") + 1]["PickCube · seen"] == "3.8"  # paper vanilla BC
    assert t7.frame.iloc[rows.index("`dt`") + 1]["PickCube · seen"] == "65.4"  # paper DT
    assert t7.frame.iloc[rows.index("`cotpc · ground_truth`") + 1]["PickCube · seen"] == "75.2"
    assert "`behavior_transformer`" in rows and "`dt_keys · ground_truth`" not in rows
    t8 = tables.dt_table(sel, ref, "T8", n_boot=200)
    f8 = t8.frame.set_index("method")
    assert f8.loc["`dt_keys · ground_truth`", "PickCube · seen"].startswith("40.0 [")
    assert f8.loc["`dt`", "PickCube · unseen"].startswith("10.0 [")
    assert "TurnFaucet · unseen_faucet" in f8.columns and "`cotpc · ground_truth`" not in f8.index
    assert "not in reports/reference/paper_success_rates.csv" in t8.caption
    md = build_report(policy_store["uri"], tmp_path / "r", n_boot=200).read_text()
    t1 = md[md.index("**Table 1") : md.index("**Across tasks")]
    assert ids["cotpc"] in t1 and ids["dt_keys"] not in t1 and "decision_transformer" not in t1
    t2 = md[md.index("**Table 2") : md.index("**Table 3")]
    assert ids["dt_keys"] not in t2 and ids["label"] in t2  # labels: CoTPC and label-only runs
    for key in ("cotpc", "dt_keys", "dt", "bc"):
        assert ids[key] in md
    assert "**Table 7" in md and "**Table 8" in md


def test_policy_tables_of_a_store_without_policy_runs(ref):
    """No runs (or label-only runs): Tables 7 and 8 hold the paper's rows and no cells of ours."""
    empty = normalise(pd.DataFrame())
    t7 = tables.baselines_table(empty, ref, "T7", n_boot=50)
    t8 = tables.dt_table(empty, ref, "T8", n_boot=50)
    assert "`bc`" in list(t7.frame["method"]) and "`dt`" in list(t8.frame["method"])
    assert "No runs of ours yet" in t7.caption and "No runs of ours yet" in t8.caption


# -- key-state precision beside HIS (issue 26): Tables 2b, 2c ---------------------------------


def test_keys_tables_from_the_store_recompute_labels_json(store, ref):
    """The store's infocon seed-0 run logged only HIS: Tables 2b/2c recompute its key-state
    metrics from its labels.json (keys 10, 30 | 49 vs gt 12 | 49; 5, 20 | 39 vs 18 | 39)."""
    from reports.build import per_traj_keys

    his_runs = _quick(store, ("run", "label"))
    items = per_traj_keys(his_runs, store["source"])
    ic0 = store["ids"]["ic0"]
    assert set(items) == {ic0}
    assert items[ic0]["keys/precision_5"].tolist() == [0.5, 0.5]
    assert items[ic0]["his"].tolist() == [18.0, 2.0]
    t2b, t2c = tables.keys_tables(
        his_runs, ref, "2", exclude=tables.ablations(), n_boot=200, per_traj=items
    )
    assert (
        t2b.title == "Table 2b — key-state precision" and t2c.title == "Table 2c — HIS at matched K"
    )
    assert "1 run(s) predate these metrics" in t2b.caption
    assert (
        t2b.footnotes[0].startswith("Definitions")
        and "end state counts on neither" in t2b.footnotes[0]
    )
    b = t2b.frame.set_index("method")
    assert list(b.index) == ["`infocon`"]  # the only run with labels.json
    row = b.loc["`infocon`"]
    assert (row["K"], row["P@5"], row["R@5"]) == (
        "2.0 [2.0, 2.0]",
        "0.50 [0.50, 0.50]",
        "1.00 [1.00, 1.00]",
    )
    # mirror: (2 + 18) / 2 = 10 and (13 + 2) / 2 = 7.5; bootstrap over the two trajectories
    assert row["mirror"] == "8.8 [7.5, 10.0]" and row["n"] == "1"
    c = t2c.frame.set_index("method").loc["`infocon`"]
    assert c["HIS"] == "10.00 [2.00, 18.00]"
    # uniform@K (K = 2 + the end): [16, 33, 49] -> 12 is 4 steps early; [13, 26, 39] -> 18: 8
    assert c["HIS uniform@K"] == "6.00 [4.00, 8.00]"
    assert c["HIS − uniform@K"] == "~ +4.00 [−6.00, +14.00]"  # paired: 18 − 4 and 2 − 8
    assert c["F1@5 − uniform@K"].startswith("~ ")


def test_keys_tables_paired_marks_and_empty_input(ref):
    per = {"r0": {"his": np.array([1.0, 2.0]), "keys/uniform_k/his": np.array([5.0, 9.0])}}
    assert tables.paired_difference(["r0"], "his", "keys/uniform_k/his", -1, per).startswith(
        "✓ −5.50"
    )
    assert tables.paired_difference(["r0"], "keys/uniform_k/his", "his", 1, per).startswith(
        "✓ +5.50"
    )
    assert tables.paired_difference(["r0"], "keys/uniform_k/his", "his", -1, per).startswith("✗ ")
    assert (
        tables.paired_difference(["r0", "r1"], "his", "keys/uniform_k/his", -1, per) == tables.DASH
    )
    empty = _frame([({"method": "awe"}, {"his": 3.0})])
    t2b, t2c = tables.keys_tables(empty, ref, "2", n_boot=50)
    assert (
        t2b.frame.empty and "No runs of ours yet" in t2b.caption and "_No rows._" in t2c.markdown()
    )
