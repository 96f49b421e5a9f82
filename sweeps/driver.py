"""The sweep's parent process: study + MLflow parent run + demos once, then the workers; `--best`.

run_sweep(settings, ref, ...)   create/load the study, parent run, demos; enqueue the budget;
                                run W workers; log the study's summary to the parent run
join_sweep(name, ref, ...)      `--worker`: join an existing study (another machine)
best_command(study, settings)   the best trial as a `bench run` command line
rerun_best(...)                 the best config on seeds that tuning never saw
"""

from __future__ import annotations

import json
import shlex
import statistics
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from bench.errors import BenchError
from bench.policies.registry import DEFAULT_POLICY
from bench.tracking import RUN_FINISHED, Tracker, make_tracker
from sweeps.objectives import get_objective
from sweeps.spaces import space_for
from sweeps.study import (
    SAMPLERS,
    StorageRef,
    SweepSettings,
    counted_trials,
    create_or_load,
    load,
    parent_guard,
    parent_run,
    summary,
    top_up,
)
from sweeps.worker import TrialTracker, launch


@dataclass
class SweepReport:
    study: str
    storage: str  # redacted
    added: int
    counts: dict[str, int]
    seconds: float
    finished_now: int  # trials finished by this invocation
    parent_run_id: str | None
    exit_codes: list[int] = field(default_factory=list)
    best: dict[str, Any] | None = None

    @property
    def trials_per_min(self) -> float:
        return 60.0 * self.finished_now / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> str:
        """What `bench sweep` prints: trials added and finished, the state counts, the best."""
        c = self.counts
        line = (
            f"study {self.study}: +{self.added} trials queued, {self.finished_now} finished now "
            f"in {self.seconds:.1f} s ({self.trials_per_min:.1f} trials/min); totals COMPLETE "
            f"{c['COMPLETE']} PRUNED {c['PRUNED']} FAIL {c['FAIL']}"
            + (f" RUNNING {c['RUNNING']}" if c["RUNNING"] else "")
            + (f" WAITING {c['WAITING']}" if c["WAITING"] else "")
        )
        if self.best is not None:
            b = self.best
            line += f"\nbest: trial {b['number']} value {b['value']:.4g} {b['params']}"
        return line


def validate(settings: SweepSettings) -> None:
    """Every name and fixed override of a sweep, checked before a study or a run is created.

    `his` tunes a labeller (it needs a search space and involves no policy); success objectives
    tune the policy's own space and the labeller's where it has one.
    """
    from bench.spec import resolve

    obj = get_objective(settings.objective)
    if not obj.full_pipeline:
        if settings.policy != DEFAULT_POLICY:
            raise BenchError(
                f"objective {obj.name} trains no policy: --policy is for success objectives"
            )
        space_for(settings.method)  # his tunes the labeller: it needs a space
    if settings.sampler not in SAMPLERS:
        raise BenchError(f"unknown sampler {settings.sampler!r}; valid: {', '.join(SAMPLERS)}")
    resolve(  # names, --set and --train fields and types, a shared --demos file
        settings.method,
        settings.task,
        settings.profile,
        policy=settings.policy,  # `his`: the default policy, whose --train fields are checked
        overrides=settings.fixed,
        train_overrides=settings.fixed_train,
        demos=Path(settings.demos) if settings.demos else None,
    )


def _finished(study: optuna.Study) -> int:
    return sum(t.state.is_finished() for t in study.get_trials(deepcopy=False))


def _prepare_demos(settings: SweepSettings, workdir: Path) -> None:
    from bench.pipeline import demos_stage
    from bench.profiles import get_profile
    from bench.spec import DemoSetRef
    from bench.tasks import get_task

    demos = Path(settings.demos) if settings.demos else None
    ref = DemoSetRef.of(get_task(settings.task), get_profile(settings.profile), file=demos)
    demos_stage(ref, workdir, progress=True)


def _drive(
    study: optuna.Study,
    settings: SweepSettings,
    ref: StorageRef,
    workdir: Path,
    tracking_uri: str | None,
    tracker: Tracker,
    parent: str | None,
    workers: int,
    added: int,
    max_trials: int | None = None,
) -> SweepReport:
    _prepare_demos(settings, workdir)  # once, before any worker starts
    before = _finished(study)
    codes, secs = launch(study, ref, workers, workdir, tracking_uri, tracker, max_trials)
    rep = SweepReport(
        study.study_name,
        ref.shown,
        added,
        summary(study),
        secs,
        _finished(study) - before,
        parent,
        codes,
    )
    rep.best = best_summary(study)
    return rep


def run_sweep(
    settings: SweepSettings,
    ref: StorageRef,
    *,
    trials: int,
    workers: int = 1,
    study_name: str | None = None,
    workdir: Path,
    tracking_uri: str | None = None,
    tracker: Tracker | None = None,
) -> SweepReport:
    """Create or resume a study, top its budget up to `trials` in total, and run the workers."""
    validate(settings)
    if workers < 1:
        raise BenchError(f"--workers must be >= 1, got {workers}")
    workdir = Path(workdir)
    tracker = (
        tracker if tracker is not None else make_tracker(workdir, tracking_uri)
    )  # MLflow db first
    study = create_or_load(settings, ref, study_name)
    parent = parent_run(study, settings, ref, tracker)
    added = top_up(study, trials)
    tracker.set_tags(parent, {"budget": str(trials)})
    with parent_guard(tracker, parent):
        rep = _drive(study, settings, ref, workdir, tracking_uri, tracker, parent, workers, added)
    _log_parent(tracker, parent, study, rep, trials)
    return rep


def join_sweep(
    study_name: str,
    ref: StorageRef,
    *,
    workers: int = 1,
    workdir: Path,
    tracking_uri: str | None = None,
    tracker: Tracker | None = None,
) -> SweepReport:
    """`--worker`: run workers on an existing study's remaining trials (never adds trials)."""
    study, settings = load(study_name, ref)
    validate(settings)
    tracker = tracker if tracker is not None else make_tracker(Path(workdir), tracking_uri)
    parent = study.user_attrs.get("mlflow_parent_run_id")
    return _drive(study, settings, ref, Path(workdir), tracking_uri, tracker, parent, workers, 0)


def _log_parent(
    tracker: Tracker, parent: str, study: optuna.Study, rep: SweepReport, budget: int
) -> None:
    c = rep.counts
    m = {
        "sweep/budget": budget,
        "sweep/complete": c["COMPLETE"],
        "sweep/pruned": c["PRUNED"],
        "sweep/fail": c["FAIL"],
        "sweep/trials_per_min": rep.trials_per_min,
        "sweep/seconds": rep.seconds,
    }
    tags: dict[str, str] = {}
    if rep.best is not None:
        m["sweep/best_value"] = rep.best["value"]
        tags["best_trial"] = str(rep.best["number"])
    tracker.log_metrics(parent, m, step=len(counted_trials(study)))
    if tags:
        tracker.set_tags(parent, tags)
    tracker.end_run(parent, RUN_FINISHED)


# ---- best trial -----------------------------------------------------------------------------


def best_summary(study: optuna.Study) -> dict[str, Any] | None:
    done = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))]
    if not done:
        return None
    t = study.best_trial
    return {
        "number": t.number,
        "value": t.value,
        "params": t.params,
        "overrides": t.user_attrs.get("overrides", {}),
        "train_overrides": t.user_attrs.get("train_overrides", {}),
    }


def _cli_value(v: Any) -> str:
    """A value as `--set`'s parser (bench.overrides.parse_overrides: JSON, else a bare string) reads it back."""
    if isinstance(v, str):
        try:
            json.loads(v)
        except json.JSONDecodeError:
            return v  # bare string round-trips
    return json.dumps(v)


def best_command(
    study: optuna.Study,
    settings: SweepSettings,
    workdir: Path | None = None,
    seed: int | None = None,
) -> str:
    """The best COMPLETE trial as a `bench run` command line."""
    best = best_summary(study)
    if best is None:
        raise BenchError(f"study {study.study_name!r} has no completed trial yet")
    parts = ["bench", "run"]
    if settings.policy != DEFAULT_POLICY:
        parts += ["--policy", settings.policy]
    parts += [
        "--method",
        settings.method,
        "--task",
        settings.task,
        "--profile",
        settings.profile,
        "--seed",
        str(settings.seed if seed is None else seed),
    ]
    if workdir is not None:
        parts += ["--workdir", str(workdir)]
    if settings.demos:
        parts += ["--demos", settings.demos]
    for k, v in sorted(best["overrides"].items()):
        parts += ["--set", f"{k}={_cli_value(v)}"]
    for k, v in sorted(best["train_overrides"].items()):
        parts += ["--train", f"{k}={_cli_value(v)}"]
    return shlex.join(parts)


def rerun_seeds(settings: SweepSettings, n: int) -> list[int]:
    """`n` seeds that tuning never used (tuning runs every trial at `settings.seed`)."""
    return [settings.seed + i for i in range(1, n + 1)]


@dataclass
class RerunResult:
    seed: int
    value: float
    run_id: str | None


def rerun_best(
    study: optuna.Study,
    settings: SweepSettings,
    *,
    n_seeds: int,
    workdir: Path,
    tracker: Tracker,
    progress: bool = False,
) -> list[RerunResult]:
    """Re-run the best config on fresh seeds through the objective's pipeline (kind="rerun")."""
    best = best_summary(study)
    if best is None:
        raise BenchError(f"study {study.study_name!r} has no completed trial yet")
    obj = get_objective(settings.objective)
    parent = study.user_attrs.get("mlflow_parent_run_id")
    parent = parent if parent and tracker.run_exists(parent) else None
    tt = TrialTracker(
        tracker, parent, {"study": study.study_name, "best_trial": str(best["number"])}
    )
    out = []
    for seed in rerun_seeds(settings, n_seeds):
        tt.run_id = None
        _, value = obj.run(
            settings,
            best["overrides"],
            best["train_overrides"],
            seed=seed,
            workdir=workdir,
            tracker=tt,
            parent_run_id=parent,
            progress=progress,
            kind="rerun",
        )
        out.append(RerunResult(seed, value, tt.run_id))
    if parent is not None and out:
        vals = [r.value for r in out]
        tracker.log_metrics(
            parent,
            {
                "best/rerun_mean": statistics.fmean(vals),
                "best/rerun_n": len(vals),
                "best/rerun_std": statistics.stdev(vals) if len(vals) > 1 else 0.0,
            },
        )
    return out
