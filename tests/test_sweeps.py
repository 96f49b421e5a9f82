"""bench sweep: search spaces, objectives, budgets, redaction, failures; multi-process sweeps (sim)."""

from __future__ import annotations

import dataclasses
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
import typer
from optuna.trial import TrialState
from typer.testing import CliRunner

from bench.errors import BenchError
from bench.labelling import get_spec, registry
from bench.policies import registry as policy_registry
from bench.tracking import NullTracker
from sweeps import objectives, spaces
from sweeps.driver import best_command, rerun_seeds
from sweeps.study import (
    StorageRef,
    SweepSettings,
    counted_trials,
    create_or_load,
    parent_run,
    pop_waiting,
    resolve_storage,
    top_up,
)
from sweeps.worker import TrialTracker, run_trial

optuna.logging.set_verbosity(optuna.logging.WARNING)


def _tunable() -> list[str]:
    out = []
    for name in registry():
        try:
            spaces.space_for(name)
            out.append(name)
        except BenchError:
            pass
    return out


def _random_trials(n: int, seed: int = 0):
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=seed))
    for _ in range(n):
        yield study.ask()


# ---- search spaces ------------------------------------------------------------------------


def test_every_spaced_method_is_registered_and_infocon_presets_are_tunable():
    tunable = _tunable()
    assert {"infocon", "awe", "awe_threshold"} <= set(tunable)
    assert {"infocon_no_pretrain", "infocon_generative_only"} <= set(tunable)
    with pytest.raises(BenchError, match="no search space"):
        spaces.space_for("last_state")


@pytest.mark.parametrize("method", _tunable())
@pytest.mark.parametrize("profile", ["smoke", "quick", "paper"])
def test_space_returns_valid_config(method, profile):
    spec = get_spec(method)
    fields = {f.name for f in dataclasses.fields(spec.cls.Config)}
    for trial in _random_trials(15):
        ov = spaces.labeller_overrides(trial, method, profile)
        assert ov and set(ov) <= fields
        cfg = spec.make_config(profile, ov)
        for k, v in ov.items():
            assert getattr(cfg, k) == v
        for k, v in spec.preset.items():  # a preset's fields are never tuned away
            assert getattr(cfg, k) == v and k not in trial.params


def test_fixed_overrides_win_and_are_not_suggested():
    trial = next(_random_trials(1))
    ov = spaces.labeller_overrides(trial, "awe", "smoke", {"features": "ee"})
    assert ov["features"] == "ee" and "features" not in trial.params and "num_slots" in trial.params
    with pytest.raises(BenchError):
        spaces.labeller_overrides(next(_random_trials(1)), "awe", "smoke", {"no_such_field": 1})


def test_infocon_ranges_contain_the_papers_values():
    from methods.infocon.config import InfoConConfig

    paper = InfoConConfig()
    trial = next(_random_trials(1))
    spaces.suggest_labeller(trial, "infocon", paper)
    d = trial.distributions
    for name in ("lam", "lam_rec", "tau", "num_concepts", "time_amp", "ema", "lr"):
        assert d[name].low <= getattr(paper, name) <= d[name].high, name
    assert d["pretrain_scale"].low <= 1.0 <= d["pretrain_scale"].high
    assert "pretrain_iters" not in trial.params  # scaled from the profile's length instead


def test_infocon_pretraining_length_scales_with_the_profile():
    spec = get_spec("infocon")
    trial = optuna.trial.FixedTrial(
        {
            "lam": 1e-3,
            "lam_rec": 0.1,
            "tau": 0.1,
            "num_concepts": 10,
            "time_amp": 0.2,
            "ema": 0.9,
            "lr": 1e-4,
            "pretrain_scale": 2.0,
        }
    )
    for profile in ("smoke", "paper"):
        ov = spaces.labeller_overrides(trial, "infocon", profile)
        assert ov["pretrain_iters"] == 2 * spec.make_config(profile).pretrain_iters


@pytest.mark.parametrize("policy", list(policy_registry()))
def test_policy_space_is_valid_for_every_profile(policy):
    """The registry carries each policy's space; every draw is a valid Train config."""
    from bench.profiles import PROFILES

    spec = policy_registry()[policy]
    assert spec.search_space, f"{policy} has nothing to tune"
    for name in PROFILES:
        for trial in _random_trials(10):
            ov = spaces.train_overrides(trial, name, policy=policy)
            assert set(ov) == set(spec.search_space)
            assert set(trial.params) == {f"train.{k}" for k in spec.search_space}
            _, train = spec.make_configs(name, ov)
            assert all(getattr(train, k) == v for k, v in ov.items())


def test_cotpc_space_is_unchanged_and_holds_cotpcs_values():
    """The names and ranges studies made before the registry used: train.lr, train.key_loss_weight."""
    trial = next(_random_trials(1))
    spaces.suggest_policy(trial, "cotpc")
    d = trial.distributions
    assert set(d) == {"train.lr", "train.key_loss_weight"}
    assert (d["train.lr"].low, d["train.lr"].high, d["train.lr"].log) == (1e-4, 2e-3, True)
    assert d["train.lr"].low <= 5e-4 <= d["train.lr"].high  # CoTPC's lr
    kw = d["train.key_loss_weight"]
    assert (kw.low, kw.high, kw.log) == (1e-2, 1.0, True) and kw.low <= 0.1 <= kw.high
    dt = next(_random_trials(1))
    spaces.suggest_policy(dt, "dt")
    assert "train.key_loss_weight" not in dt.params  # dt has no key-state loss
    assert (
        spaces.train_overrides(next(_random_trials(1)), "quick", {"lr": 1e-3}, "bc")["lr"] == 1e-3
    )


def test_success_sweeps_pair_policy_and_labeller():
    """--method none with a key-state-free policy (policy space only); a labeller without a
    space is fixed in success sweeps; his sweeps need a labeller space and no --policy."""
    from sweeps.driver import validate

    ok = SweepSettings("none", "PickCube", "success_val", "smoke", policy="bc")
    validate(ok)
    assert ok.default_study_name() == "bc-none-PickCube-success_val-smoke"
    assert SweepSettings("awe", "PickCube").default_study_name() == "awe-PickCube-his-quick"
    validate(SweepSettings("ground_truth", "PickCube", "success_val", "smoke", policy="dt_keys"))
    assert spaces.labeller_overrides(next(_random_trials(1)), "ground_truth", "smoke") == {}
    assert spaces.labeller_overrides(next(_random_trials(1)), "none", "smoke") == {}
    for bad, needle in [
        (SweepSettings("awe", "PickCube", "success_val", "smoke", policy="bc"), "--method none"),
        (SweepSettings("none", "PickCube", "success_val", "smoke"), "learns from key states"),
        (SweepSettings("awe", "PickCube", "his", "smoke", policy="dt"), "trains no policy"),
        (SweepSettings("ground_truth", "PickCube", "his", "smoke"), "no search space"),
        (SweepSettings("none", "PickCube", "success_val", policy="nope"), "valid policies"),
        (
            SweepSettings(
                "none",
                "PickCube",
                "success_val",
                "smoke",
                fixed_train={"key_loss_weight": 1.0},
                policy="dt",
            ),
            "unknown config field",
        ),
    ]:
        with pytest.raises(BenchError, match=needle):
            validate(bad)


# ---- objectives ---------------------------------------------------------------------------


def test_objective_direction_table():
    assert objectives.direction("his") == "minimize"
    assert objectives.direction("success_val") == "maximize"
    assert objectives.get_objective("success_val").metric == "success_once/val"
    assert (
        not objectives.get_objective("his").full_pipeline
        and objectives.get_objective("success_val").full_pipeline
    )
    with pytest.raises(BenchError, match="valid objectives"):
        objectives.get_objective("accuracy")


def test_success_is_tuned_on_val_seeds_only():
    """No objective evaluates a split that reports show (issue 12.3; failed before: the
    success objectives scored the reported unseen/seen seeds)."""
    for name in ("success_unseen", "success_seen"):
        with pytest.raises(BenchError, match="removed"):
            objectives.get_objective(name)
    for obj in objectives.OBJECTIVES.values():
        if obj.full_pipeline:
            assert obj.eval_splits == ("val",) and obj.metric.endswith("/val")


def test_intermediate_values_are_the_objectives_own_quantity():
    his, succ = objectives.get_objective("his"), objectives.get_objective("success_val")
    assert his.is_intermediate("infocon/his")
    assert (
        not his.is_intermediate("his")
        and not his.is_intermediate("his/key0/mean")
        and not his.is_intermediate("infocon/loss")
    )
    assert succ.is_intermediate("eval/success_once/val")
    assert not succ.is_intermediate("his") and not succ.is_intermediate("eval/success_once/seen")
    assert not succ.is_intermediate("eval/success_once/unseen")


def test_key_state_objectives_one_per_metric():
    """`--objective f1_5` etc.: one label-only objective per key-state metric (issue 26)."""
    from bench.metrics import key_metric_directions

    for name, way in key_metric_directions().items():
        obj = objectives.get_objective(name)
        assert obj.direction == way and obj.metric == f"keys/{name}" and not obj.full_pipeline
        assert not obj.is_intermediate("infocon/his") and not obj.is_intermediate(obj.metric)
    assert (
        objectives.direction("f1_5") == "maximize" and objectives.direction("mirror") == "minimize"
    )


def test_a_sweep_optimises_f1_5_on_synthetic_demos(monkeypatch, tmp_path):
    """A real (journal) study with the f1_5 objective: each trial's value is the F1@5 its
    labelling run logged (demos are synthetic: no simulator)."""
    from bench import pipeline
    from bench.demos import SetIdentity
    from sweeps.driver import run_sweep
    from tests.conftest import synthetic_traj

    trajs = [synthetic_traj(seed=s, T=70 + 3 * s, flag_at=(30 + s,)) for s in range(4)]
    ident = SetIdentity("synthetic", tmp_path / "none.h5", {t.seed: "x" for t in trajs}, {}, None)
    monkeypatch.setattr(
        pipeline, "demos_stage", lambda *a, **k: pipeline.DemoStage(trajs, {}, ident)
    )
    settings = SweepSettings(  # K is tuned; raw states (the synthetic obs have no task layout)
        "awe", "PickCube", "f1_5", "smoke", sampler="random", fixed={"features": "full"}
    )
    tracker = NullTracker()
    rep = run_sweep(
        settings, resolve_storage(None, tmp_path), trials=3, workdir=tmp_path, tracker=tracker
    )
    study = create_or_load(settings, resolve_storage(None, tmp_path))
    done = [t for t in study.trials if t.state == TrialState.COMPLETE]
    assert len(done) == 3 and rep.best is not None
    for t in done:
        run = next(r for r in tracker.runs.values() if r.tags.get("trial") == str(t.number))
        assert t.value == run.metrics["keys/f1_5"][-1][1] and 0.0 <= t.value <= 1.0
    assert study.direction == optuna.study.StudyDirection.MAXIMIZE


def test_trial_tracker_forwards_only_its_runs_metrics():
    seen = []
    inner = NullTracker()
    tt = TrialTracker(inner, "p", {"trial": "3"}, on_metric=lambda k, v, s: seen.append((k, v, s)))
    rid = tt.start_run("x", {"kind": "trial"}, "p")
    tt.log_metrics(rid, {"infocon/his": 2.0}, step=10)
    other = inner.start_run("other")
    tt.log_metrics(other, {"infocon/his": 9.0}, step=10)
    assert seen == [("infocon/his", 2.0, 10)]
    assert inner.runs[rid].tags["trial"] == "3" and inner.runs[rid].parent_run_id == "p"


# ---- storage, budget, redaction -------------------------------------------------------------


def test_storage_resolution_and_redaction(tmp_path):
    ref = resolve_storage(None, tmp_path)
    assert (
        ref.kind == "journal"
        and ref.url == f"journal:{(tmp_path / 'optuna.journal').resolve()}"
        and not ref.heartbeat
    )
    pg = resolve_storage("postgresql+psycopg2://bench:s3cr3t@db.example:5432/sweeps", tmp_path)
    assert pg.kind == "postgresql" and pg.heartbeat
    assert "s3cr3t" not in pg.shown and "bench:***@db.example" in pg.shown
    assert resolve_storage(str(tmp_path / "x.journal"), tmp_path).kind == "journal"


def test_parent_run_tags_carry_no_password(tmp_path):
    settings = SweepSettings("awe", "PickCube", "his", "smoke")
    study = create_or_load(settings, resolve_storage(None, tmp_path))
    tracker = NullTracker()
    ref = StorageRef("postgresql://bench:s3cr3t@db.example:5432/sweeps")
    rid = parent_run(study, settings, ref, tracker)
    run = tracker.runs[rid]
    blob = repr(run.tags) + repr(run.params) + repr(study.user_attrs)
    assert "s3cr3t" not in blob
    assert run.tags["storage"] == "postgresql://bench:***@db.example:5432/sweeps"
    assert run.tags["kind"] == "sweep" and run.tags["storage_kind"] == "postgresql"
    assert {"study", "sampler", "objective", "method", "task"} <= set(run.tags)
    assert parent_run(study, settings, ref, tracker) == rid  # re-running finds it
    assert study.user_attrs["mlflow_parent_run_id"] == rid


def test_budget_is_total_and_exact(tmp_path):
    settings = SweepSettings("awe", "PickCube", "his", "smoke")
    ref = resolve_storage(None, tmp_path)
    study = create_or_load(settings, ref)
    assert top_up(study, 3) == 3 and top_up(study, 3) == 0
    ids = [pop_waiting(study) for _ in range(3)]
    assert None not in ids and len(set(ids)) == 3
    assert pop_waiting(study) is None  # never creates a trial
    assert len(study.trials) == 3
    assert top_up(study, 5) == 2 and len(study.trials) == 5
    # a retried copy of a heartbeat-failed trial does not count twice
    study.add_trial(
        optuna.trial.create_trial(
            state=TrialState.WAITING, system_attrs={"failed_trial": 0, "retry_history": [0]}
        )
    )
    assert len(counted_trials(study)) == 5 and top_up(study, 5) == 0
    with pytest.raises(BenchError, match="other settings"):
        create_or_load(
            dataclasses.replace(settings, objective="success_val"), ref, study.study_name
        )


def test_best_command_round_trips_through_bench_cli_parsing(tmp_path):
    from bench.overrides import parse_overrides

    settings = SweepSettings("awe_threshold", "PickCube", "success_val", "smoke", seed=4)
    study = create_or_load(settings, resolve_storage(None, tmp_path))
    ov = {
        "features": "ee",
        "threshold": 0.0123,
        "force_gripper": False,
        "odd": "1",
        "spaced": "a b",
    }
    tr = {"lr": 0.00031, "key_loss_weight": 0.2}
    study.add_trial(
        optuna.trial.create_trial(
            value=0.5,
            params={"threshold": 0.0123},
            distributions={"threshold": optuna.distributions.FloatDistribution(1e-3, 1)},
            user_attrs={"overrides": ov, "train_overrides": tr},
        )
    )
    cmd = best_command(study, settings, Path("/w d"), seed=rerun_seeds(settings, 1)[0])
    argv = shlex.split(cmd)
    assert (
        argv[:2] == ["bench", "run"]
        and argv[argv.index("--seed") + 1] == "5"
        and argv[argv.index("--workdir") + 1] == "/w d"
    )
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    trains = [argv[i + 1] for i, a in enumerate(argv) if a == "--train"]
    assert parse_overrides(sets) == ov and parse_overrides(trains) == tr
    assert rerun_seeds(settings, 3) == [5, 6, 7]


def test_best_command_names_a_non_default_policy(tmp_path):
    settings = SweepSettings("none", "PickCube", "success_val", "smoke", policy="bc")
    study = create_or_load(settings, resolve_storage(None, tmp_path))
    study.add_trial(
        optuna.trial.create_trial(
            value=0.5,
            params={},
            distributions={},
            user_attrs={"overrides": {}, "train_overrides": {"lr": 0.001}},
        )
    )
    argv = shlex.split(best_command(study, settings))
    assert argv[:6] == ["bench", "run", "--policy", "bc", "--method", "none"]
    assert argv[argv.index("--train") + 1] == "lr=0.001"


def test_invalid_trial_is_failed_in_optuna_and_tracker(tmp_path):
    """A trial whose config is invalid (enqueued out of range) fails before any sim work."""
    settings = SweepSettings("awe", "PickCube", "his", "smoke")
    study = create_or_load(settings, resolve_storage(None, tmp_path))
    tracker = NullTracker()
    parent = parent_run(study, settings, resolve_storage(None, tmp_path), tracker)
    study.enqueue_trial({"num_slots": 0, "features": "full"})
    trial = optuna.Trial(study, pop_waiting(study))
    res = run_trial(trial, settings, tmp_path, tracker, parent)
    assert res.state == TrialState.FAIL and "num_slots" in res.error
    ft = study.trials[0]
    assert ft.state == TrialState.FAIL and "num_slots" in ft.user_attrs["error"]
    child = [r for r in tracker.runs.values() if r.parent_run_id == parent]
    assert len(child) == 1 and child[0].status == "FAILED"
    assert (
        child[0].tags["state"] == "FAIL"
        and child[0].tags["trial"] == "0"
        and "num_slots" in child[0].tags["error"]
    )
    assert child[0].params["optuna.num_slots"] == 0


# ---- multi-process sweeps in the simulator ------------------------------------------------


def _cli(args: list[str]):
    from sweeps.cli import sweep

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(sweep)
    res = CliRunner().invoke(app, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    return res.output


def _journal_study(wd: Path, name: str) -> optuna.Study:
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    return optuna.load_study(
        study_name=name, storage=JournalStorage(JournalFileBackend(str(wd / "optuna.journal")))
    )


def _check_mlflow(wd: Path, study: optuna.Study) -> None:
    from sweeps_testlib import mlflow_runs

    df = mlflow_runs(wd)
    parents = df[df["tags.kind"] == "sweep"]
    assert len(parents) == 1 and parents["tags.study"].iloc[0] == study.study_name
    pid = parents["run_id"].iloc[0]
    kids = df[df["tags.kind"] == "trial"]
    assert (kids["tags.mlflow.parentRunId"] == pid).all()
    assert sorted(kids["tags.trial"].astype(int)) == [t.number for t in study.trials]
    for t in study.trials:
        row = kids[kids["tags.trial"] == str(t.number)].iloc[0]
        assert row["tags.state"] == t.state.name
        if t.state == TrialState.COMPLETE:
            assert row["status"] == "FINISHED" and row["metrics.trial/value"] == pytest.approx(
                t.value
            )
            assert row["params.optuna.num_slots"] == str(t.params["num_slots"])


@pytest.mark.sim
def test_two_workers_finish_the_budget_then_resume_adds_the_difference(tmp_path):
    from sweeps_testlib import workdir_with_demos

    wd = workdir_with_demos(tmp_path / "w")
    base = [
        "--method",
        "awe",
        "--task",
        "PickCube",
        "--objective",
        "his",
        "--profile",
        "smoke",
        "--workdir",
        str(wd),
    ]
    out = _cli(base + ["--trials", "4", "--workers", "2"])
    assert "COMPLETE 4" in out
    study = _journal_study(wd, "awe-PickCube-his-smoke")
    assert len(study.trials) == 4 and all(t.state == TrialState.COMPLETE for t in study.trials)
    _check_mlflow(wd, study)
    _cli(base + ["--trials", "6", "--workers", "1"])  # resume (in this process: saves a spawn)
    study = _journal_study(wd, "awe-PickCube-his-smoke")
    assert len(study.trials) == 6 and [t.number for t in study.trials] == list(range(6))
    assert all(t.state == TrialState.COMPLETE for t in study.trials)
    _check_mlflow(wd, study)
    out = _cli(["--best", "--study", "awe-PickCube-his-smoke", "--workdir", str(wd)])
    assert "bench run --method awe --task PickCube --profile smoke --seed 1" in out


@pytest.mark.sim
def test_a_failing_trial_is_recorded_and_the_sweep_continues(tmp_path):
    from sweeps_testlib import workdir_with_demos

    wd = workdir_with_demos(tmp_path / "w")
    settings = SweepSettings("awe", "PickCube", "his", "smoke")
    study = create_or_load(settings, resolve_storage(None, wd))
    study.enqueue_trial({"num_slots": 0, "features": "full"})  # invalid: AWEConfig rejects K = 0
    _cli(
        [
            "--method",
            "awe",
            "--task",
            "PickCube",
            "--trials",
            "3",
            "--profile",
            "smoke",
            "--workdir",
            str(wd),
        ]
    )
    study = _journal_study(wd, "awe-PickCube-his-smoke")
    assert [t.state for t in study.trials] == [
        TrialState.FAIL,
        TrialState.COMPLETE,
        TrialState.COMPLETE,
    ]
    _check_mlflow(wd, study)
    from sweeps_testlib import mlflow_runs

    df = mlflow_runs(wd)
    bad = df[(df["tags.kind"] == "trial") & (df["tags.trial"] == "0")].iloc[0]
    assert bad["status"] == "FAILED" and "num_slots" in bad["tags.error"]


def test_a_silent_trial_is_failed_by_heartbeat_and_retried_within_the_budget(tmp_path):
    """RDB storage (sqlite here, PostgreSQL across machines): a worker that dies mid-trial."""
    import time

    settings = SweepSettings("awe", "PickCube", "his", "smoke")
    ref = StorageRef(f"sqlite:///{tmp_path / 'optuna.db'}", heartbeat_s=1)
    study = create_or_load(settings, ref)
    assert top_up(study, 2) == 2
    trial = optuna.Trial(study, pop_waiting(study))
    spaces.labeller_overrides(trial, "awe", "smoke")
    study._storage.record_heartbeat(trial._trial_id)  # ...and then the worker is killed
    time.sleep(3.5)  # > grace period (2 x heartbeat; sqlite timestamps have 1 s resolution)
    optuna.storages.fail_stale_trials(study)  # what every worker does before claiming a trial
    trials = study.get_trials()
    assert trials[0].state == TrialState.FAIL
    retry = [
        t
        for t in trials
        if t.state == TrialState.WAITING and t.system_attrs.get("failed_trial") == 0
    ]
    assert len(retry) == 1 and retry[0].params == trials[0].params
    assert len(counted_trials(study)) == 2 and top_up(study, 2) == 0  # the retry replaces, not adds


def test_an_interrupted_trial_is_requeued_so_resuming_redoes_it(tmp_path, monkeypatch):
    from sweeps import worker

    settings = SweepSettings("awe", "PickCube", "his", "smoke")
    study = create_or_load(settings, resolve_storage(None, tmp_path))
    top_up(study, 1)
    trial = optuna.Trial(study, pop_waiting(study))

    def interrupted(*a, **k):  # the user presses Ctrl-C during the pipeline
        raise KeyboardInterrupt

    monkeypatch.setattr("bench.pipeline.run_label", interrupted)
    tracker = NullTracker()
    with pytest.raises(KeyboardInterrupt):
        worker.run_trial(trial, settings, tmp_path, tracker, None)
    t0, t1 = study.get_trials()
    assert t0.state == TrialState.FAIL and "interrupted" in t0.user_attrs["error"]
    assert (
        t1.state == TrialState.WAITING
        and t1.params == t0.params
        and t1.system_attrs["retry_history"] == [0]
    )
    assert top_up(study, 1) == 0 and [r.tags["state"] for r in tracker.runs.values()] == ["FAIL"]
    assert [r.status for r in tracker.runs.values()] == ["KILLED"]  # FAIL in Optuna, KILLED here


def test_a_cell_interrupted_before_its_run_opened_gets_a_killed_record(tmp_path, capsys):
    """A signal that reaches a grid cell before its pipeline opened a run: the trial is told
    FAIL and queued again, and its record run is KILLED, not left RUNNING, its id on the trial.
    Seen once in CI: the record run was opened after Optuna had been told, so CellTracker's
    note on the trial failed ("tracking failed: Trial#1 has already finished") and the run
    stayed RUNNING."""
    from sweeps.grid import CellTracker
    from sweeps.worker import run_claimed

    settings = SweepSettings("awe", "PickCube", "his", "smoke")
    study = create_or_load(settings, resolve_storage(None, tmp_path))
    top_up(study, 1)
    trial = optuna.Trial(study, pop_waiting(study))
    tracker = NullTracker()
    tt = CellTracker(trial, tracker, None, {"trial": str(trial.number)})

    def interrupted(tt):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_claimed(trial, interrupted, tt, kind="run")
    assert "warning" not in capsys.readouterr().out
    ((rid, run),) = tracker.runs.items()
    assert run.status == "KILLED" and run.tags["kind"] == "trial" and run.tags["state"] == "FAIL"
    assert [t.state for t in study.get_trials()] == [TrialState.FAIL, TrialState.WAITING]
    assert study.get_trials()[0].user_attrs["run_id"] == rid  # noted while the trial was live


def test_runs_that_no_live_worker_holds_are_killed_after_an_interrupt(tmp_path):
    """sweeps.worker.kill_orphan_runs, run by the parent once an interrupt stopped its workers:
    a RUNNING run of a trial that is over (its worker told Optuna, then could not end the run)
    or whose worker is gone becomes KILLED; the run of a live worker's trial and the study's
    parent run stay RUNNING. Seen once in CI: a cell's run left RUNNING by `kill <pid>`."""
    from sweeps.worker import kill_orphan_runs

    settings = SweepSettings("awe", "PickCube", "his", "smoke")
    ref = resolve_storage(None, tmp_path)
    study = create_or_load(settings, ref)
    top_up(study, 3)
    over, gone, live = (optuna.Trial(study, pop_waiting(study)) for _ in range(3))
    study.tell(over, state=TrialState.FAIL)
    gone.set_user_attr("worker", f"{socket.gethostname()}:{_dead_pid()}")
    live.set_user_attr("worker", f"{socket.gethostname()}:{os.getpid()}")
    tracker = NullTracker()
    name = study.study_name
    parent = tracker.start_run("parent", {"study": name})
    rid = {
        t.number: tracker.start_run(f"t{t.number}", {"study": name, "trial": str(t.number)})
        for t in (over, gone, live)
    }
    other = tracker.start_run("other", {"study": "another", "trial": str(over.number)})
    killed = kill_orphan_runs(study, ref, tracker)
    assert sorted(killed) == sorted([rid[over.number], rid[gone.number]])
    status = {r: tracker.runs[r].status for r in [parent, other, *rid.values()]}
    assert status[rid[over.number]] == status[rid[gone.number]] == "KILLED"
    assert status[rid[live.number]] == status[parent] == status[other] == "RUNNING"


def _dead_pid() -> int:
    """The pid of a process that has ended."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


@pytest.mark.slow
def test_infocon_checkpoint_his_reaches_the_pruner(tmp_path):
    """InfoCon logs HIS at fit checkpoints; they become the trial's intermediate values (~40 s)."""
    from sweeps_testlib import mlflow_runs, workdir_with_demos

    wd = workdir_with_demos(tmp_path / "w")
    _cli(
        [
            "--method",
            "infocon",
            "--task",
            "PickCube",
            "--trials",
            "2",
            "--profile",
            "smoke",
            "--workdir",
            str(wd),
        ]
    )
    study = _journal_study(wd, "infocon-PickCube-his-smoke")
    assert all(t.state == TrialState.COMPLETE for t in study.trials)
    assert all(list(t.intermediate_values) == [0] for t in study.trials)  # smoke: one checkpoint
    df = mlflow_runs(wd)
    assert df[df["tags.kind"] == "trial"]["metrics.trial/intermediate"].notna().all()


def test_stopping_the_parent_stops_every_worker_once_and_kills_a_stuck_one(tmp_path):
    """`kill <parent pid>` reaches the parent only: run_workers' stop_workers must SIGTERM the
    workers (before, the parent waited on them and they ran on). A worker that also got the
    terminal's SIGINT cleans up once; one whose first interrupt was swallowed stops at the
    second SIGTERM; one that ignores signals is killed after the grace."""
    import multiprocessing as mp

    from sweeps_testlib import interruptible_worker

    from sweeps.worker import stop_workers

    ctx = mp.get_context("spawn")
    modes = ["normal", "normal", "swallow", "stuck"]
    marks = [tmp_path / f"w{i}" for i in range(len(modes))]
    procs = [
        ctx.Process(target=interruptible_worker, args=(str(m), mode, 1.0))
        for m, mode in zip(marks, modes, strict=True)
    ]
    for p in procs:
        p.start()
    deadline = time.monotonic() + 60
    while not all(m.is_file() and "ready" in m.read_text() for m in marks):
        assert time.monotonic() < deadline, "workers did not start"
        time.sleep(0.1)
    os.kill(procs[0].pid, signal.SIGINT)  # Ctrl-C in a terminal reaches this one as well
    t0 = time.monotonic()
    stop_workers(procs, grace_s=10, resend_s=3)
    assert not any(p.is_alive() for p in procs)
    for m in marks[:3]:
        assert m.read_text() == "ready\ninterrupted\nclean\n"  # one cleanup, not cut short
    assert [p.exitcode for p in procs[:3]] == [0, 0, 0]
    assert procs[3].exitcode == -signal.SIGKILL and marks[3].read_text() == "ready\n"
    assert time.monotonic() - t0 < 30
