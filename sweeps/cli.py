"""`bench sweep`: Optuna studies over a labeller's (and the policy's) config, tracked in MLflow.

bench/cli.py registers `sweep` as a command.
"""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Annotated

import typer

from bench.errors import BenchError
from bench.options import DEFAULT_WORKDIR, DemosOpt, TrackingOpt, Workdir
from bench.overrides import parse_overrides


def sweep(
    method: Annotated[
        str | None,
        typer.Option(
            "--method",
            help="Labeller to tune (see `bench methods`; tunable: infocon and its presets, awe, "
            "awe_threshold, keyframe). With success_val any labeller, or `none` for a policy "
            "without key states: a labeller without a search space is then fixed and only the "
            "policy is tuned.",
        ),
    ] = None,
    policy: Annotated[
        str,
        typer.Option(
            "--policy",
            help="Policy of every success trial (see `bench policies`; default cotpc); its own "
            "search space (`train.*` parameters) is tuned.",
        ),
    ] = "cotpc",
    task: Annotated[
        str | None,
        typer.Option("--task", help="Task: paper name (PickCube, StackCube, ...) or ManiSkill id."),
    ] = None,
    objective: Annotated[
        str,
        typer.Option(
            "--objective",
            help="his (label quality only, minimised; scored on the training demos, the only data "
            "with ground-truth key states) or success_val (full pipeline, maximised; evaluated "
            "on the task's val seeds only, never on the unseen seeds that reports show).",
        ),
    ] = "his",
    trials: Annotated[
        int,
        typer.Option(
            "--trials",
            help="The study's TOTAL trial budget across all workers and re-runs (re-running with a larger number adds the difference).",
        ),
    ] = 20,
    workers: Annotated[
        int,
        typer.Option(
            "--workers", help="Worker processes on this machine (spawned; 1 = run in this process)."
        ),
    ] = 1,
    storage: Annotated[
        str | None,
        typer.Option(
            "--storage",
            envvar="BENCH_SWEEP_STORAGE",
            help="Optuna storage: default <workdir>/optuna.journal (one machine); a journal file path; or postgresql://user:pass@host/db for workers on several machines.",
        ),
    ] = None,
    study: Annotated[
        str | None,
        typer.Option(
            "--study",
            help="Study name (default <method>-<task>-<objective>-<profile>, prefixed "
            "<policy>- for a policy other than cotpc).",
        ),
    ] = None,
    profile: Annotated[
        str,
        typer.Option(
            "--profile", help="Budget profile of every trial: smoke, quick, cpu or paper."
        ),
    ] = "quick",
    seed: Annotated[
        int,
        typer.Option(
            "--seed",
            help="Seed of every trial (labeller + trainer); --rerun-seeds uses seeds after it.",
        ),
    ] = 0,
    sampler: Annotated[
        str, typer.Option("--sampler", help="tpe (constant liar, for parallel workers) or random.")
    ] = "tpe",
    sampler_seed: Annotated[
        int,
        typer.Option(
            "--sampler-seed", help="Seed of the sampler (each worker derives its own from it)."
        ),
    ] = 0,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Fix a labeller config field in every trial, KEY=VALUE (JSON value), repeatable; it is not tuned.",
        ),
    ] = None,
    train: Annotated[
        list[str] | None,
        typer.Option(
            "--train",
            help="Fix a policy trainer field in every trial, KEY=VALUE, repeatable (success objectives).",
        ),
    ] = None,
    worker: Annotated[
        bool,
        typer.Option(
            "--worker",
            help="Join an existing study (--study, --storage) as worker(s); adds no trials.",
        ),
    ] = False,
    best: Annotated[
        bool,
        typer.Option("--best", help="Print the best trial's config as a `bench run` command line."),
    ] = False,
    rerun_seeds: Annotated[
        int,
        typer.Option(
            "--rerun-seeds",
            help="With --best: re-run the best config on this many fresh seeds (never the tuning seed).",
        ),
    ] = 0,
    heartbeat: Annotated[
        int,
        typer.Option(
            "--heartbeat",
            help="RDB storage: seconds between trial heartbeats; a trial silent for 2x this is failed and retried.",
        ),
    ] = 60,
    demos: DemosOpt = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    tracking_uri: TrackingOpt = None,
) -> None:
    """Tune a labeller (and the policy's trainer) with Optuna: one MLflow parent run per study, one child run per trial."""
    from sweeps import driver
    from sweeps.objectives import get_objective
    from sweeps.study import SweepSettings, resolve_storage

    ref = resolve_storage(storage, workdir, heartbeat)
    if best or worker:
        name = study
        if name is None:
            if not (method and task):
                raise BenchError(
                    "--best/--worker need --study NAME (or --method and --task to derive it)"
                )
            get_objective(objective)  # the derived name must name a real objective
            name = SweepSettings(
                method, task, objective, profile, policy=policy
            ).default_study_name()
        if best:
            _best(name, ref, workdir, tracking_uri, rerun_seeds)
            return
        typer.echo(f"joining study {name} in {ref.shown} with {workers} worker(s)")
        rep = driver.join_sweep(
            name, ref, workers=workers, workdir=workdir, tracking_uri=tracking_uri
        )
    else:
        if not (method and task):
            raise BenchError("--method and --task are required (or --worker / --best with --study)")
        settings = SweepSettings(
            method,
            task,
            objective,
            profile,
            seed,
            sampler,
            sampler_seed,
            parse_overrides(set_),
            parse_overrides(train),
            str(demos.resolve()) if demos else None,
            policy=policy,
        )
        driver.validate(settings)  # before the study, the MLflow run or any message
        typer.echo(
            f"study {study or settings.default_study_name()} in {ref.shown}: {trials} trials in total, {workers} worker(s)"
        )
        rep = driver.run_sweep(
            settings,
            ref,
            trials=trials,
            workers=workers,
            study_name=study,
            workdir=workdir,
            tracking_uri=tracking_uri,
        )
    c = rep.counts
    typer.echo(
        f"study {rep.study}: +{rep.added} trials queued, {rep.finished_now} finished now in {rep.seconds:.1f} s "
        f"({rep.trials_per_min:.1f} trials/min); totals COMPLETE {c['COMPLETE']} PRUNED {c['PRUNED']} FAIL {c['FAIL']}"
        + (f" RUNNING {c['RUNNING']}" if c["RUNNING"] else "")
        + (f" WAITING {c['WAITING']}" if c["WAITING"] else "")
    )
    if rep.best is not None:
        typer.echo(
            f"best: trial {rep.best['number']} value {rep.best['value']:.4g} {rep.best['params']}"
        )
    if any(rep.exit_codes):
        raise BenchError(f"worker exit codes {rep.exit_codes}")


def _best(name: str, ref, workdir: Path, tracking_uri: str | None, n_seeds: int) -> None:
    from bench.tracking import make_tracker
    from sweeps.driver import best_command, best_summary, rerun_best, rerun_seeds
    from sweeps.study import load

    st, settings = load(name, ref)
    b = best_summary(st)
    if b is None:
        raise BenchError(f"study {name!r} has no completed trial yet")
    typer.echo(
        f"best trial {b['number']} of {name}: {settings.objective} = {b['value']:.4g} (tuning seed {settings.seed})"
    )
    fresh = rerun_seeds(settings, max(1, n_seeds))
    typer.echo(f"# on a fresh seed (trials were tuned on seed {settings.seed}):")
    typer.echo(best_command(st, settings, workdir, seed=fresh[0]))
    if n_seeds > 0:
        res = rerun_best(
            st,
            settings,
            n_seeds=n_seeds,
            workdir=workdir,
            tracker=make_tracker(workdir, tracking_uri),
        )
        for r in res:
            typer.echo(f"  seed {r.seed}: {settings.objective} = {r.value:.4g}  run {r.run_id}")
        vals = [r.value for r in res]
        sd = statistics.stdev(vals) if len(vals) > 1 else 0.0
        typer.echo(
            f"rerun on {len(vals)} fresh seeds: {settings.objective} = {statistics.fmean(vals):.4g} ± {sd:.2g} (sd)"
        )
