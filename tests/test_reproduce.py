"""bench reproduce: table descriptions -> cells, run identity, skip-if-finished, the grid study's
queue, estimates, the table report and the CLI's exit-2 cases (no simulator)."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import optuna
import pandas as pd
import pytest
from optuna.trial import TrialState

from bench import reproduce as rp
from bench.errors import BenchError
from bench.reproduce import Cell
from bench.tracking import NullTracker, RunRecord

optuna.logging.set_verbosity(optuna.logging.WARNING)

TASKS = ("PickCube", "StackCube", "TurnFaucet", "PegInsertion")


def _cells(kind, method_seeds, tasks=TASKS, sizes=(None,), policy="cotpc", profile="quick"):
    """The hand-written grid: {method: seeds} x tasks x sizes, in the expansion's order (cells
    are equal by their names: `profile` only resolves their specs)."""
    return [
        Cell.at(profile, policy=policy, method=m, task=t, seed=s, num_demos=n, kind=kind)
        for m, seeds in method_seeds.items()
        for t in tasks
        for n in sizes
        for s in seeds
    ]


S2 = (0, 1)
# infocon, then its ablation presets (register(ablation_of="infocon")), as the registry sorts them
ABL = ("infocon", "infocon_discriminative_only", "infocon_generative_only", "infocon_no_pretrain")

EXPECTED = {
    # every registered labeller but the ablation presets, controls and heuristics included
    1: _cells(
        "run",
        dict.fromkeys(
            (
                "awe",
                "awe_threshold",
                "ground_truth",
                "infocon",
                "keyframe",
                "last_state",
                "llm_clip",
                "random",
                "seqnmf",
                "uniform",
            ),
            S2,
        ),
    ),  # fmt: skip
    2: _cells(
        "label",
        {
            "awe": (0,),  # AWE's fit (a standard deviation) draws no random numbers
            "awe_threshold": (0,),
            "ground_truth": (0,),
            "infocon": S2,
            "keyframe": (0,),
            "last_state": (0,),
            "llm_clip": (0,),
            "random": S2,
            "seqnmf": S2,  # its fit draws the initial factors from the run seed
            "uniform": (0,),
        },
    ),
    3: _cells("run", dict.fromkeys(ABL, S2)),
    4: _cells("label", dict.fromkeys(ABL, S2)),
    5: _cells("label", dict.fromkeys(("infocon", "infocon_no_pretrain"), S2)),
    6: _cells("run", {"infocon": S2}, sizes=(40, None, 160)),  # quick: 100 demos = the paper's 500
    9: _cells("label", {"infocon": S2}),
}


@pytest.mark.parametrize("number", sorted(EXPECTED))
def test_each_table_expands_to_its_hand_written_cells(number):
    assert rp.expand(rp.get_table(number), "quick", seeds=2) == EXPECTED[number]


def test_table6_sizes_are_the_papers_at_paper_and_scaled_elsewhere():
    t6 = rp.get_table(6)
    assert t6.sizes("paper") == (200, None, 800)  # None: the profile's own 500
    assert t6.sizes("quick") == t6.sizes("cpu") == (40, None, 160)
    assert t6.sizes("smoke") == (2, None, 6)
    assert "the paper's" in t6.sizes_text("paper") and "scaled" in t6.sizes_text("quick")
    cells = rp.expand(t6, "paper", seeds=1, tasks=["PickCube"])
    assert [c.num_demos for c in cells] == [200, None, 800]
    assert rp.demo_sets(cells, "paper") == [("PickCube", 800), ("PickCube", 500), ("PickCube", 200)]


def test_tables_7_and_8_expand_over_the_policy_registry(monkeypatch):
    """Tables 7/8 name bc, dt and dt_keys, which the registry serves; a policy it lacks is
    refused in one line naming what is registered."""
    cells7 = rp.expand(rp.get_table(7), "quick", seeds=1, tasks=["PickCube"])
    assert {c.policy for c in cells7} >= {"bc", "dt", "cotpc"}
    assert {(c.policy, c.method) for c in cells7 if c.policy != "cotpc"} >= {("bc", "none")}
    cells8 = rp.expand(rp.get_table(8), "quick", seeds=1, tasks=["PickCube"])
    assert {c.policy for c in cells8} == {"dt", "dt_keys"}
    monkeypatch.setattr(rp, "registered_policies", lambda: ("cotpc",))
    with pytest.raises(BenchError, match="policies dt, dt_keys") as e:
        rp.expand(rp.get_table(8), "quick")
    assert "registered: cotpc" in str(e.value) and "\n" not in str(e.value)


def test_subsets_and_bad_names():
    cells = rp.expand(rp.get_table(1), "smoke", 1, tasks=["pickcube"], methods=["infocon", "awe"])
    assert [(c.method, c.task) for c in cells] == [("awe", "PickCube"), ("infocon", "PickCube")]
    with pytest.raises(BenchError, match="valid: .*awe.*uniform"):
        rp.expand(rp.get_table(1), "smoke", 1, methods=["nonesuch"])
    with pytest.raises(BenchError, match="valid: infocon, infocon_discriminative_only"):
        rp.expand(rp.get_table(3), "smoke", 1, methods=["uniform"])
    with pytest.raises(BenchError, match="valid tables: 1, 2, 3, 4, 5, 6, 7, 8, 9"):
        rp.get_table(99)
    with pytest.raises(BenchError, match="--seeds"):
        rp.expand(rp.get_table(1), "smoke", 0)
    assert rp.split_names(["PickCube,StackCube", " TurnFaucet "]) == [
        "PickCube",
        "StackCube",
        "TurnFaucet",
    ]


def test_cell_keys_are_unique_and_round_trip():
    cells = [c for n in EXPECTED for c in rp.expand(rp.get_table(n), "quick", 2)]
    assert Cell.at("quick", method="awe", task="PickCube", seed=0, kind="label").key == (
        "label/cotpc/awe/PickCube/s0"
    )
    for c in cells:
        back = Cell.from_dict(c.to_dict(), "quick")
        assert back == c and back.spec == c.spec
    per_table = [rp.expand(rp.get_table(n), "quick", 2) for n in EXPECTED]
    assert all(len({c.key for c in t}) == len(t) for t in per_table)


# ---- identity and skip-if-finished ---------------------------------------------------------------


def test_cell_spec_is_what_the_command_resolves():
    """A cell is the RunSpec `bench run` / `bench label` resolves with its arguments; its key
    holds the spec's config_id (run) or label_id (label), and --num-demos of the profile's
    own count is the profile's configuration, another count another one."""
    from bench.spec import resolve

    run = Cell.at("quick", method="awe", task="PickCube", seed=1)
    assert run.spec == resolve("awe", "PickCube", "quick", policy="cotpc", seed=1)
    assert rp.cell_key(run) == (
        "run",
        "cotpc",
        "awe",
        "PickCube",
        "quick",
        "1",
        run.spec.config_id,
    )
    label = Cell.at("quick", method="awe", task="PickCube", seed=1, kind="label")
    assert rp.cell_key(label)[-1] == run.spec.label_id and label.spec.policy is None
    same = Cell.at("quick", method="infocon", task="PickCube", seed=0, num_demos=100).spec
    other = Cell.at("quick", method="infocon", task="PickCube", seed=0, num_demos=40).spec
    pure = Cell.at("quick", method="infocon", task="PickCube", seed=0).spec
    assert same.config_id == pure.config_id and same.overrides == ()
    assert other.overrides_map == {"run.num_demos": 40} and other.config_id != pure.config_id
    with pytest.raises(BenchError, match="--num-demos must be >= 1"):
        Cell.at("quick", method="infocon", task="PickCube", seed=0, num_demos=0)


def _tags(cell: Cell, profile: str, kind: str, **extra) -> dict[str, str]:
    """The identity tags bench.pipeline gives a run of `cell` as `kind` (no policy tag: runs
    from before the policy registry carry none, and count as CoTPC's)."""
    spec = Cell.from_dict(cell.to_dict() | {"kind": kind}, profile).spec
    t = {"method": cell.method, "task": cell.task, "profile": profile, "seed": str(cell.seed)}
    return t | spec.tags() | {"kind": kind} | extra


def _store(tmp_path: Path):
    from bench.tracking import MlflowTracker

    return MlflowTracker(f"sqlite:///{tmp_path / 'mlflow.db'}", tmp_path / "art")


def test_skip_if_finished_on_a_temp_store(tmp_path):
    tr = _store(tmp_path)
    a = Cell.at("smoke", method="awe", task="PickCube", seed=0, kind="label")
    b = Cell.at("smoke", method="awe", task="PickCube", seed=1, kind="label")
    r = Cell.at("smoke", method="ground_truth", task="PickCube", seed=0, kind="run")
    r40 = Cell.at("smoke", method="ground_truth", task="PickCube", seed=0, num_demos=2)

    def log(tags, status="FINISHED"):
        rid = tr.start_run("x", tags)
        tr.end_run(rid, status)
        return rid

    done_a = log(_tags(a, "smoke", "label", git_commit="other-commit"))  # any commit counts
    log(_tags(b, "smoke", "label"), status="KILLED")  # not finished
    log(_tags(b, "quick", "label"))  # another profile
    log(_tags(r, "smoke", "label"))  # a label run does not finish a run cell
    done_r = log(_tags(r, "smoke", "run"))  # ...a full run does, and finishes a label cell too
    records = tr.finished_runs({"profile": "smoke"})
    assert {x.run_id for x in records} >= {done_a, done_r}
    got = rp.finished_cells([a, b, r, r40], records)
    assert got == {a: done_a, r: done_r}  # r40: another config_id (run.num_demos)
    old = log(_tags(b, "smoke", "label", spec="1"))  # ids of the scheme before bench/spec.py
    assert b not in rp.finished_cells([b], tr.finished_runs())
    assert rp.unmigrated([x for x in tr.finished_runs() if x.run_id == old]) == 1
    label_r = Cell.at("smoke", method="ground_truth", task="PickCube", seed=0, kind="label")
    assert rp.finished_cells([label_r], records) == {label_r: done_r}
    # the null tracker answers the same question
    null = NullTracker()
    rid = null.start_run("y", _tags(a, "smoke", "label"))
    null.end_run(rid)
    assert rp.finished_cells([a, b], null.finished_runs()) == {a: rid}


def test_a_run_cell_resumes_the_training_of_its_killed_or_failed_attempt(tmp_path):
    from sweeps.grid import _earlier_attempt

    tr = _store(tmp_path)
    r0 = Cell.at("smoke", method="ground_truth", task="PickCube", seed=0, kind="run")
    r1 = Cell.at("smoke", method="ground_truth", task="PickCube", seed=1, kind="run")
    r2 = Cell.at("smoke", method="ground_truth", task="PickCube", seed=2, kind="run")

    def log(tags, status):
        rid = tr.start_run("x", tags)
        tr.end_run(rid, status)
        return rid

    assert _earlier_attempt(r0, tr) is None  # a first attempt trains from scratch
    killed = log(_tags(r0, "smoke", "run"), "KILLED")
    failed = log(_tags(r1, "smoke", "run"), "FAILED")
    log(_tags(r2, "smoke", "label"), "KILLED")  # a label run's attempt is no training's
    log(_tags(r2, "quick", "run"), "KILLED")  # nor is another profile's
    assert (_earlier_attempt(r0, tr), _earlier_attempt(r1, tr)) == (killed, failed)
    assert _earlier_attempt(r2, tr) is None


def _grid(tmp_path: Path, cells):
    from sweeps.grid import GridSettings, create_or_load
    from sweeps.study import resolve_storage

    settings = GridSettings(2, "smoke", tuple(cells))
    ref = resolve_storage(None, tmp_path)
    return settings, ref, create_or_load(settings, ref)


def test_grid_queue_enqueues_unfinished_cells_once_and_revives_dead_workers(tmp_path):
    from sweeps.grid import PARAM, create_or_load, top_up, trial_cell
    from sweeps.study import pop_waiting

    cells = rp.expand(rp.get_table(2), "smoke", 2, ["PickCube"], ["infocon", "last_state"])
    assert [c.key for c in cells] == [
        "label/cotpc/infocon/PickCube/s0",
        "label/cotpc/infocon/PickCube/s1",
        "label/cotpc/last_state/PickCube/s0",
    ]
    settings, ref, study = _grid(tmp_path, cells)
    tracker = NullTracker()
    rid = tracker.start_run("done", _tags(cells[0], "smoke", "label"))
    tracker.end_run(rid)
    top = top_up(study, settings, ref, tracker)
    assert (len(top.finished), top.added) == (1, 2)
    assert sorted(trial_cell(t) for t in study.trials) == [cells[1].key, cells[2].key]
    assert top_up(study, settings, ref, tracker).added == 0  # queued already: never twice
    # a worker claims one cell and dies (SIGKILL: no handler runs)
    trial = optuna.Trial(study, pop_waiting(study))
    trial.suggest_categorical(PARAM, settings.keys())
    trial.set_user_attr("worker", f"{__import__('socket').gethostname()}:{_dead_pid()}")
    again = top_up(study, settings, ref, tracker)
    assert (again.revived, again.added) == (1, 1)
    states = sorted((trial_cell(t), t.state.name) for t in study.trials)
    assert states.count((trial_cell(study.trials[trial.number]), "FAIL")) == 1
    assert sum(s == "WAITING" for _, s in states) == 2
    with pytest.raises(BenchError, match="other cells"):
        create_or_load(type(settings)(2, "smoke", tuple(cells[:1])), ref, study.study_name)


def _dead_pid() -> int:
    import subprocess

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_a_claimed_cell_with_a_finished_run_is_skipped_without_a_run(tmp_path):
    from sweeps.grid import run_cell, top_up
    from sweeps.study import pop_waiting

    cells = rp.expand(rp.get_table(2), "smoke", 1, ["PickCube"], ["last_state"])
    settings, ref, study = _grid(tmp_path, cells)
    tracker = NullTracker()
    top_up(study, settings, ref, tracker)
    rid = tracker.start_run("elsewhere", _tags(cells[0], "smoke", "label"))  # another machine
    tracker.end_run(rid)
    trial = optuna.Trial(study, pop_waiting(study))
    res = run_cell(trial, settings, ref, tmp_path, tracker, None)
    t = study.trials[0]
    assert res.state == TrialState.COMPLETE and t.user_attrs["skipped"] == f"finished run {rid}"
    assert len(tracker.runs) == 1  # no new run


def test_worker_hook_picks_the_studys_runner(tmp_path):
    from sweeps.study import SweepSettings, resolve_storage
    from sweeps.study import create_or_load as sweep_study
    from sweeps.worker import RUNNER_ATTR, study_runner

    cells = rp.expand(rp.get_table(2), "smoke", 1, ["PickCube"], ["last_state"])
    settings, ref, study = _grid(tmp_path, cells)
    assert study.user_attrs[RUNNER_ATTR] == "sweeps.grid:cell_runner"
    loaded, run_one = study_runner(study.study_name, ref)
    assert loaded.study_name == study.study_name and "run_cell" in run_one.__code__.co_names
    sweep_study(SweepSettings("awe", "PickCube", "his", "smoke"), resolve_storage(None, tmp_path))
    _, run_one = study_runner("awe-PickCube-his-smoke", ref)
    assert "run_trial" in run_one.__code__.co_names


# ---- estimates, dry run ---------------------------------------------------------------------------


def test_estimate_schedules_longest_first_and_prefers_the_stores_measurement():
    a, b, c = (
        Cell.at("quick", method=m, task="PickCube", seed=0, kind="label")
        for m in ("infocon", "awe", "uniform")
    )
    rec = RunRecord("r", _tags(b, "quick", "label"), 30.0)
    # another configuration of the same cell (a changed recipe: other label_id) is no measure
    other = RunRecord("o", _tags(c, "quick", "label", label_id="0123456789abcdef"), 999.0)
    est = rp.estimate([a, b, c], "quick", [rec, other])
    assert est.seconds == {a: 255, b: 30.0, c: 5}
    assert "this store" in est.source[b] and "infocon" in est.source[a]
    assert est.wall(1) == 290
    assert est.wall(2) == 255 + rp.WORKER_START.seconds  # infocon alone; awe + uniform beside it
    gpu = Cell.at("paper", method="infocon", task="PickCube", seed=0, kind="label")
    assert rp.estimate([gpu], "paper").seconds == {gpu: None}  # no cost known at paper (GPUs)
    assert rp.estimate([a], "quick", missing_demos=[("PickCube", 134)]).demo_seconds == 60.0


def test_estimate_composes_a_cost_from_runs_of_the_same_task_and_of_the_same_labeller():
    """A configuration the store has no run of costs its policy's part on that task (a run's
    seconds less labelling and demo generation) plus its labeller's fit, both medians of the
    store's runs at the profile; runs with overrides and cache hits are no measurement, and a
    task with no run at all falls back to the committed cost."""
    at = lambda m, t, k="run", s=0: Cell.at("quick", method=m, task=t, seed=s, kind=k)  # noqa: E731
    demos = lambda t: {"demo_set": f"{t}-n100"}  # noqa: E731
    gt, fit = at("ground_truth", "StackCube"), at("infocon", "PickCube", "label")
    recs = [
        RunRecord("g", _tags(gt, "quick", "run", **demos("StackCube")), 1000.0,
                  {"time/label_s": 1.0, "time/demos_s": 9.0, "labels/cached": 0.0}),
        RunRecord("f", _tags(fit, "quick", "label", **demos("PickCube")), 300.0,
                  {"time/label_s": 250.0, "labels/cached": 0.0}),
        RunRecord("hit", _tags(at("infocon", "PickCube", "label", 1), "quick", "label",
                  **demos("PickCube")), 1.0, {"time/label_s": 0.01, "labels/cached": 1.0}),
        RunRecord("o", _tags(gt, "quick", "run", **demos("StackCube"), overrides='{"x": 1}'),
                  9999.0, {"time/label_s": 1.0}),
    ]  # fmt: skip
    infocon, awe, pick = at("infocon", "StackCube"), at("awe", "StackCube"), at("awe", "PickCube")
    est = rp.estimate([infocon, awe, pick], "quick", recs)
    assert est.seconds[infocon] == 990 + 250 and est.source[infocon].startswith("composed")
    assert "infocon's fit (median of 1)" in est.source[infocon]
    assert est.seconds[awe] == 990 + 5 and "as committed" in est.source[awe]  # awe: no fit run
    assert est.seconds[pick] == 950 + 5 and not est.source[pick].startswith("composed")


def _bench(args, monkeypatch, capsys, cwd: Path) -> tuple[int, str, str]:
    from bench.cli import main

    monkeypatch.chdir(cwd)
    monkeypatch.setenv("BENCH_HOME", str(cwd / "wd"))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setattr(sys, "argv", ["bench", *args])
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main()
    out = capsys.readouterr()
    return int(e.value.code or 0), out.out, out.err


def test_cli_exit_2_cases(tmp_path, monkeypatch, capsys):
    code, _, err = _bench(["reproduce", "--table", "99"], monkeypatch, capsys, tmp_path)
    assert (
        code == 2
        and "valid tables: 1, 2, 3, 4, 5, 6, 7, 8, 9" in err
        and len(err.splitlines()) == 1
    )
    code, out, err = _bench(
        ["reproduce", "--table", "8", "--dry-run"], monkeypatch, capsys, tmp_path
    )
    assert code == 0 and "dt_keys" in out, err  # the registry serves Table 8's policies
    code, _, err = _bench(
        ["reproduce", "--table", "1", "--tasks", "Nope", "--dry-run"], monkeypatch, capsys, tmp_path
    )
    assert code == 2 and "valid tasks" in err
    code, _, err = _bench(
        ["run", "--method", "awe", "--task", "PickCube", "--num-demos", "0"],
        monkeypatch,
        capsys,
        tmp_path,
    )
    assert code == 2 and "--num-demos must be >= 1" in err
    assert not (tmp_path / "wd").exists()  # nothing was created


def test_dry_run_prints_cells_and_estimate_and_creates_nothing(tmp_path, monkeypatch, capsys):
    args = ["reproduce", "--table", "2", "--profile", "quick", "--seeds", "3", "--dry-run"]
    code, out, err = _bench(args + ["--workers", "2"], monkeypatch, capsys, tmp_path)
    assert code == 0, err
    assert "64 cells (label-only runs): 0 finished" in out  # 4 tasks x (7 + 3 seeded x 3 seeds)
    assert "estimated wall time: 1 worker" in out and "2 workers" in out
    assert "one label cell (first seed)" in out and "llm_clip" in out
    assert "demo sets to generate: PegInsertion n100, PickCube n100" in out
    assert not (tmp_path / "wd").exists()


# ---- the table report ---------------------------------------------------------------------------


def test_table_report_shows_missing_cells_and_seed_spread(tmp_path):
    from reports.reproduce import write_table_report

    tr = _store(tmp_path)
    cells = rp.expand(rp.get_table(2), "smoke", 2, ["PickCube", "StackCube"], ["random", "uniform"])
    his = {0: 2.0, 1: 4.0}
    for c in cells:
        if c.task == "PickCube":  # StackCube not run yet
            rid = tr.start_run("x", _tags(c, "smoke", "label", stub="", git_dirty="false"))
            keys = {"keys/count": 2.0, "keys/f1_5": 0.4 + 0.2 * c.seed, "keys/uniform_k/his": 5.0}
            tr.log_metrics(rid, {"his": his[c.seed]} | keys)
            tr.end_run(rid)
    path = write_table_report(
        2,
        "smoke",
        2,
        ["PickCube", "StackCube"],
        ["random", "uniform"],
        tmp_path,
        None,
        tmp_path / "out",
    )
    text = path.read_text()
    assert path.name == "table2.md"
    assert "Not run yet: 3 of 6 cells" in text and "`uniform` · StackCube (seed 0)" in text
    row = next(
        line for line in text.splitlines() if line.startswith("| `random` ") and "n=2" in line
    )
    assert "3.00" in row  # mean of the two seeds
    assert "| `uniform`" in text  # no paper value: still a row
    seeds = text[text.index("**Across seeds.**") :]
    rnd = next(line for line in seeds.splitlines() if "`random`" in line and "PickCube" in line)
    assert "2.00 – 4.00" in rnd and "| 2 " in rnd and "IQM over 1 task(s): PickCube" in seeds
    # Tables 2b and 2c from the same cells' logged key-state metrics (no labels.json here)
    keys = text[text.index("**Table 2b — key-state precision.**") : text.index("**Table 2c")]
    rnd = next(line for line in keys.splitlines() if line.startswith("| `random`"))
    assert "| 0.50 [0.40, 0.60] |" in rnd and rnd.rstrip().endswith("| 2   |")
    matched = text[text.index("**Table 2c — HIS at matched K.**") : text.index("**Across seeds.**")]
    uni = next(line for line in matched.splitlines() if line.startswith("| `uniform`"))
    assert [c.strip() for c in uni.split("|")[3:6]] == ["2.0", "2.00", "5.00"]  # K, HIS, @K


# ---- the label cache lock -------------------------------------------------------------------------


def test_file_lock_serialises_makers_of_one_file(tmp_path):
    from bench.io import file_lock

    order = []

    def maker(name):
        with file_lock(tmp_path / "labels.json"):
            order.append(f"{name} in")
            time.sleep(0.2)
            order.append(f"{name} out")

    ts = [threading.Thread(target=maker, args=(n,)) for n in "ab"]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert order in (["a in", "a out", "b in", "b out"], ["b in", "b out", "a in", "a out"])


def test_concurrent_label_stages_fit_once(tmp_path, monkeypatch):
    from conftest import synthetic_traj

    from bench.labelling import get_spec
    from bench.pipeline import label_stage
    from bench.spec import resolve

    spec = get_spec("awe")
    fits = []
    original = spec.cls.fit

    def slow_fit(self, trajs, tracker=None, run_id=None):
        fits.append(1)
        time.sleep(0.3)
        return original(self, trajs, tracker, run_id)

    monkeypatch.setattr(spec.cls, "fit", slow_fit)
    trajs = [synthetic_traj(s) for s in range(3)]
    out = []
    args = (resolve("awe", "PickCube", "smoke"), trajs, tmp_path)
    ts = [threading.Thread(target=lambda: out.append(label_stage(*args))) for _ in range(2)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert len(fits) == 1 and sorted(ls.cached for ls in out) == [False, True]
    assert pd.Series([ls.cache_key for ls in out]).nunique() == 1


def test_policy_tables_report_their_rows_by_policy(tmp_path):
    """Table 8 from the runs of its cells: rows by policy (`dt`, `dt_keys · m`), the ones not
    run yet as — rows, counted."""
    from reports.reproduce import write_table_report

    tr = _store(tmp_path)
    cells = rp.expand(rp.get_table(8), "smoke", 1, ["PickCube"])
    dt = next(c for c in cells if c.policy == "dt")
    tags = _tags(dt, "smoke", "run", policy="dt", stub="", git_dirty="false")
    rid = tr.start_run("dt", tags)
    tr.log_metrics(rid, {f"success_once/{s}": 0.5 for s in ("seen", "unseen")})
    tr.log_metrics(rid, {f"episodes/{s}": 4 for s in ("seen", "unseen")})
    tr.end_run(rid)
    text = write_table_report(
        8, "smoke", 1, ["PickCube"], None, tmp_path, None, tmp_path
    ).read_text()
    rows = {
        line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| `")
    }
    assert "50.0" in rows["`dt`"] and "n=1" in rows["`dt`"]
    assert set(rows) >= {"`dt_keys · ground_truth`", "`dt_keys · infocon`"}
    assert "Not run yet: 2 of 3 cells" in text


def test_cells_are_queued_seed_by_seed_longest_first_and_the_estimate_schedules_that_order():
    """A table stopped part-way holds whole seeds (what its paired comparisons resample): every
    row's seed 0 is queued before any seed 1; within a seed the longest cell first."""
    cells = rp.expand(
        rp.get_table(1), "cpu", 3, tasks=["PickCube"], methods=["awe", "infocon", "uniform"]
    )
    cost = {"awe": 100.0, "infocon": 300.0, "uniform": None}
    secs = {c: cost[c.method] for c in cells}
    order = rp.queue_order(cells, secs)
    assert [(c.seed, c.method) for c in order] == [
        (s, m) for s in range(3) for m in ("infocon", "awe", "uniform")
    ]
    est = rp.Estimate(cells, secs, {}, 0.0, "")
    # 2 workers popping that queue: infocon0 | awe0, awe0's worker takes infocon1 at 100, the
    # other takes awe1 at 300, then infocon2 at 400 (ends 700) while awe2 ends 500
    assert est.wall(2) == pytest.approx(700.0 + rp.WORKER_START.seconds)
    assert est.wall(1) == pytest.approx(1200.0)
