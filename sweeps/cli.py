"""`bench sweep` and `bench reproduce`: the command lines of the one study engine.

`bench sweep`: Optuna studies over a labeller's (and the policy's) config, tracked in MLflow.
`bench reproduce --table N`: a whole paper table in one resumable command (the table
descriptions are bench/reproduce.py, the grid study sweeps/grid.py, the table's report
reports/reproduce.py). bench/cli.py registers both commands.
"""

from __future__ import annotations

import os
import statistics
from pathlib import Path
from typing import Annotated

import typer

from bench import interrupts
from bench.errors import BenchError
from bench.options import DEFAULT_WORKDIR, DemosOpt, TrackingOpt, Workdir, seed_option
from bench.overrides import parse_overrides

MethodArg = Annotated[
    str | None,
    typer.Option(
        "--method",
        help="Labeller to tune (see `bench methods`; tunable: infocon and its presets, awe, "
        "awe_threshold, keyframe). With success_val any labeller, or `none` for a policy "
        "without key states: a labeller without a search space is then fixed and only the "
        "policy is tuned.",
    ),
]
PolicyArg = Annotated[
    str,
    typer.Option(
        "--policy",
        help="Policy of every success trial (see `bench policies`; default cotpc); its own "
        "search space (`train.*` parameters) is tuned.",
    ),
]
TaskArg = Annotated[
    str | None,
    typer.Option("--task", help="Task: paper name (PickCube, StackCube, ...) or ManiSkill id."),
]
ObjectiveOpt = Annotated[
    str,
    typer.Option(
        "--objective",
        help="his (label quality only, minimised; scored on the training demos, the only data "
        "with ground-truth key states), a key-state metric (label quality only: f1_5, "
        "precision_5, recall_5 and _2, _10 maximised; mirror, two_sided minimised) or "
        "success_val (full pipeline, maximised; evaluated on the task's val seeds only, never "
        "on the unseen seeds that reports show).",
    ),
]
TrialsOpt = Annotated[
    int,
    typer.Option(
        "--trials",
        min=1,
        help="The study's TOTAL trial budget across all workers and re-runs (re-running with a larger number adds the difference).",
    ),
]
WorkersOpt = Annotated[
    int,
    typer.Option(
        "--workers",
        min=1,
        help="Worker processes on this machine (spawned; 1 = run in this process).",
    ),
]
StorageOpt = Annotated[
    str | None,
    typer.Option(
        "--storage",
        envvar="BENCH_SWEEP_STORAGE",
        help="Optuna storage of the study (a sweep's or a table's grid): default "
        "<workdir>/optuna.journal (one machine); a journal file path; or "
        "postgresql://user:pass@host/db for workers on several machines.",
    ),
]
StudyOpt = Annotated[
    str | None,
    typer.Option(
        "--study",
        help="Study name (default <method>-<task>-<objective>-<profile>, prefixed "
        "<policy>- for a policy other than cotpc).",
    ),
]
ProfileArg = Annotated[
    str,
    typer.Option("--profile", help="Budget profile of every trial: smoke, quick, cpu or paper."),
]
SeedArg = Annotated[
    int,
    typer.Option(
        "--seed",
        callback=seed_option,
        help="Seed of every trial (labeller + trainer); --rerun-seeds uses seeds after it.",
    ),
]
SamplerOpt = Annotated[
    str, typer.Option("--sampler", help="tpe (constant liar, for parallel workers) or random.")
]
SamplerSeedOpt = Annotated[
    int,
    typer.Option(
        "--sampler-seed",
        callback=seed_option,
        help="Seed of the sampler (each worker derives its own from it).",
    ),
]
FixedSetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="Fix a labeller config field in every trial, KEY=VALUE (JSON value), repeatable; it is not tuned.",
    ),
]
FixedTrainOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--train",
        help="Fix a policy trainer field in every trial, KEY=VALUE, repeatable (success objectives).",
    ),
]
WorkerFlag = Annotated[
    bool,
    typer.Option(
        "--worker",
        help="Join an existing study (--study, --storage) as worker(s); adds no trials.",
    ),
]
BestFlag = Annotated[
    bool,
    typer.Option("--best", help="Print the best trial's config as a `bench run` command line."),
]
RerunSeedsOpt = Annotated[
    int,
    typer.Option(
        "--rerun-seeds",
        min=0,
        help="With --best: re-run the best config on this many fresh seeds (never the tuning seed).",
    ),
]
HeartbeatOpt = Annotated[
    int,
    typer.Option(
        "--heartbeat",
        min=1,
        help="RDB storage: seconds between trial heartbeats; a trial (or grid cell) silent for "
        "2x this is failed and retried (a cell queued again).",
    ),
]


def sweep(
    method: MethodArg = None,
    policy: PolicyArg = "cotpc",
    task: TaskArg = None,
    objective: ObjectiveOpt = "his",
    trials: TrialsOpt = 20,
    workers: WorkersOpt = 1,
    storage: StorageOpt = None,
    study: StudyOpt = None,
    profile: ProfileArg = "quick",
    seed: SeedArg = 0,
    sampler: SamplerOpt = "tpe",
    sampler_seed: SamplerSeedOpt = 0,
    set_: FixedSetOpt = None,
    train: FixedTrainOpt = None,
    worker: WorkerFlag = False,
    best: BestFlag = False,
    rerun_seeds: RerunSeedsOpt = 0,
    heartbeat: HeartbeatOpt = 60,
    demos: DemosOpt = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    tracking_uri: TrackingOpt = None,
) -> None:
    """Tune a labeller (and the policy's trainer) with Optuna: one MLflow parent run per study, one child run per trial."""
    from sweeps import driver
    from sweeps.study import SweepSettings, resolve_storage

    method, task, objective, profile, policy = canonical_names(
        method, task, objective, profile, policy
    )
    ref = resolve_storage(storage, workdir, heartbeat)  # a journal file is checked, not opened
    if best or worker:
        check_places(workdir, tracking_uri)
        name = study or _derived_name(method, task, objective, profile, policy)
        if best:
            _best(name, ref, workdir, tracking_uri, rerun_seeds)
            return
        typer.echo(f"joining study {name} in {ref.shown} with {workers} worker(s)")
        with interrupts.stage(f"sweep {name}", SWEEP_KEPT):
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
        check_places(workdir, tracking_uri)
        shown = study or settings.default_study_name()
        typer.echo(f"study {shown} in {ref.shown}: {trials} trials in total, {workers} worker(s)")
        with interrupts.stage(f"sweep {shown}", SWEEP_KEPT):
            rep = driver.run_sweep(
                settings,
                ref,
                trials=trials,
                workers=workers,
                study_name=study,
                workdir=workdir,
                tracking_uri=tracking_uri,
            )
    typer.echo(rep.summary())
    if any(rep.exit_codes):
        raise BenchError(f"worker exit codes {rep.exit_codes}")


SWEEP_KEPT = (
    "finished trials are kept in the study (the same command resumes it); the study's MLflow "
    "run is marked KILLED"
)


def canonical_names(
    method: str | None, task: str | None, objective: str, profile: str, policy: str
) -> tuple[str | None, str | None, str, str, str]:
    """The registries' spelling of each name (matched case-insensitively), so that a study's
    name, settings and tags never depend on how the user typed them."""
    from bench.policies import get_policy
    from bench.profiles import get_profile
    from bench.spec import canonical_method
    from bench.tasks import get_task
    from sweeps.objectives import get_objective

    return (
        canonical_method(method) if method else method,
        get_task(task).name if task else task,
        get_objective(objective).name,
        get_profile(profile).name,
        get_policy(policy).name,
    )


def check_places(workdir: Path, tracking_uri: str | None, create: bool = True) -> None:
    """The tracking URI and the workdir (created if absent, with `create`), before a study or
    run exists."""
    from bench import validate

    validate.tracking_uri(tracking_uri)
    validate.workdir(workdir, create=create)


def _derived_name(
    method: str | None, task: str | None, objective: str, profile: str, policy: str
) -> str:
    """The default study name of `--best`/`--worker` without `--study`."""
    from sweeps.objectives import get_objective
    from sweeps.study import SweepSettings

    if not (method and task):
        raise BenchError("--best/--worker need --study NAME (or --method and --task to derive it)")
    get_objective(objective)  # the derived name must name a real objective
    return SweepSettings(method, task, objective, profile, policy=policy).default_study_name()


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


# ---- bench reproduce --------------------------------------------------------------------------

DEFAULT_OUT = Path("reports/latest")


TableOpt = Annotated[
    int | None,
    typer.Option(
        "--table",
        help="The InfoCon paper's table: 1 success, 2 HIS, 3 ablation success, 4 ablation HIS, "
        "5 activated concepts, 6 training-set size, 7 key-state-free baselines, 8 Decision "
        "Transformer with key states (bc, dt, dt_keys from the policy registry), 9 per-concept rates.",
    ),
]
GridProfileOpt = Annotated[
    str,
    typer.Option(
        "--profile",
        help="Budget profile of every cell: smoke, quick (default), cpu or paper; Table 6 uses "
        "the paper's 200/500/800 demos at paper and scales them at the others.",
    ),
]
SeedsOpt = Annotated[
    int,
    typer.Option(
        "--seeds",
        min=1,
        help="Seeds 0..N-1 per cell (>= 2 gives across-seed intervals). Label-only cells of "
        "labellers whose labels do not depend on the seed get the first seed only.",
    ),
]
TasksOpt = Annotated[
    list[str] | None,
    typer.Option("--tasks", help="Only these of the table's tasks (comma-separated or repeated)."),
]
MethodsOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--methods",
        help="Only these of the table's labellers (rows; comma-separated or repeated).",
    ),
]


GridStudyOpt = Annotated[
    str | None,
    typer.Option(
        "--study",
        help="Grid study name (default table<N>-<profile>-<hash of its cells>, printed); "
        "with --worker, the study to join.",
    ),
]
GridWorkerOpt = Annotated[
    bool,
    typer.Option(
        "--worker",
        help="Join an existing grid (--study, --storage) from this machine: make its demo "
        "sets here, then run queued cells; adds no cells and writes no report.",
    ),
]
DryRunOpt = Annotated[
    bool,
    typer.Option(
        "--dry-run",
        help="Print the cells (which are finished already) and an estimated wall time from "
        "the profile's measured costs; create, run or write nothing.",
    ),
]
OutOpt = Annotated[
    Path,
    typer.Option("--out", help="Folder for the table's report, table<N>.md (created)."),
]
ArchiveOpt = Annotated[
    Path | None,
    typer.Option(
        "--archive",
        help="A run archive (bench runs export/import: one JSON file per run, e.g. "
        "reports/example/runs) that carries the table across machines and sessions: its runs "
        "are imported into the store first (so the cells they finish are skipped), each cell's "
        "run is exported into it as the cell finishes, and the store's finished runs once more "
        "when the command ends, interrupted or not. Created if absent. With --worker: each "
        "cell this worker finishes is exported into it as it finishes (nothing imported).",
    ),
]


# Table cells train in worker processes of one torch thread each, one per core, by default: on
# the 2-core machine two 1-thread processes trained 1.45-1.7x the windows/s of one 2-thread
# process (issue 24), and grouping models of one task into one batched model gained nothing on
# top (0.71-0.95x of two 1-thread processes; `bench perf group`, bench/policies/cotpc/group.py).
ReproduceWorkersOpt = Annotated[
    int | None,
    typer.Option(
        "--workers",
        min=1,
        show_default=False,
        help="Worker processes on this machine, one torch thread each (spawned; 1 = run in "
        "this process). Default: one per CPU core, the fastest arrangement measured here "
        "(two 1-thread processes beat one 2-thread process 1.45-1.7x on 2 cores).",
    ),
]


def default_workers() -> int:
    """One worker per core (os.cpu_count), at least 1."""
    return max(1, os.cpu_count() or 1)


def reproduce(
    table: TableOpt = None,
    profile: GridProfileOpt = "quick",
    seeds: SeedsOpt = 3,
    tasks: TasksOpt = None,
    methods: MethodsOpt = None,
    workers: ReproduceWorkersOpt = None,
    storage: StorageOpt = None,
    study: GridStudyOpt = None,
    worker: GridWorkerOpt = False,
    dry_run: DryRunOpt = False,
    out: OutOpt = DEFAULT_OUT,
    heartbeat: HeartbeatOpt = 60,
    archive: ArchiveOpt = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    tracking_uri: TrackingOpt = None,
) -> None:
    """Run a paper table's cells (policy, labeller, task, seed[, demos]) as an Optuna grid
    study, skipping cells whose FINISHED run is already tracked, then regenerate the table.

    Resumable: rerun the same command after a kill and only unfinished cells run, a cell
    killed in training from its last checkpoint. Across
    machines: `bench reproduce --table N --storage postgresql://…` on one, `bench reproduce
    --worker --study S --storage postgresql://…` on the others. Examples:

    bench reproduce --table 2 --profile quick --seeds 3 --dry-run

    bench reproduce --table 2 --profile quick --seeds 3 --tasks PickCube,StackCube --workers 2

    bench reproduce --table 1 --profile cpu --tasks PickCube --archive reports/example/runs
    """
    from bench.reproduce import split_names
    from sweeps import grid
    from sweeps.study import resolve_storage

    workers = workers or default_workers()
    if tracking_uri == "none":
        raise BenchError(
            "bench reproduce needs a tracking store (--tracking-uri none has none): finished "
            "cells are found there and the table is built from it"
        )
    ref = resolve_storage(storage, workdir, heartbeat)  # a journal file is checked, not opened
    if worker:
        check_places(workdir, tracking_uri)
        if not study:
            raise BenchError("--worker needs --study NAME (printed by the parent's run)")
        if archive is not None:
            _archive_check(archive)
        rep = grid.join_grid(
            study, ref, workers=workers, workdir=workdir, tracking_uri=tracking_uri, archive=archive
        )
        typer.echo(rep.summary())
        _exit_on_failures(rep)
        return
    if table is None:
        raise BenchError("--table N is required (or --worker --study S)")
    settings = grid.settings_for(table, profile, seeds, split_names(tasks), split_names(methods))
    check_places(workdir, tracking_uri, create=not dry_run)
    if archive is not None:
        _archive_check(archive)
    if dry_run:
        if archive is not None:
            typer.echo(
                f"(dry run: the runs of the archive {archive} are not imported, nor counted)"
            )
        p = grid.plan(
            settings,
            ref,
            workers=workers,
            workdir=workdir,
            tracking_uri=tracking_uri,
            study_name=study,
        )
        typer.echo("\n".join(p.lines()))
        return
    if archive is not None:
        _archive_import(archive, workdir, tracking_uri)
    name = study or settings.default_study_name()
    typer.echo(f"study {name} in {ref.shown}: {len(settings.cells)} cells, {workers} worker(s)")
    try:
        rep = grid.run_grid(
            settings,
            ref,
            workers=workers,
            study_name=name,
            workdir=workdir,
            tracking_uri=tracking_uri,
            archive=archive,
        )
    finally:
        if archive is not None:
            _archive_export(archive, workdir, tracking_uri)
    typer.echo(rep.summary())
    from reports.reproduce import write_table_report

    path = write_table_report(
        table, profile, seeds, split_names(tasks), split_names(methods), workdir, tracking_uri, out
    )
    typer.echo(f"table {table}: {path}")
    _exit_on_failures(rep)


def _archive_check(archive: Path) -> None:
    """An --archive must be a folder or creatable as one; its files are read once, by the
    import (read_archive's one-line errors, before any cell is queued)."""
    from bench import validate

    validate.workdir(archive, "--archive", create=False)


def _archive_import(archive: Path, workdir: Path, tracking_uri: str | None) -> None:
    from bench.archive import import_runs, read_archive
    from bench.tracking import make_tracker

    if not (archive.is_dir() and any(archive.glob("*.json"))):
        typer.echo(f"archive {archive}: no runs yet (each cell's is written as it finishes)")
        return
    with interrupts.stage("archive import", "runs imported so far are complete"):
        rep = import_runs(make_tracker(workdir, tracking_uri), read_archive(archive))
    typer.echo("archive: " + rep.summary("imported from", str(archive)))


def _archive_export(archive: Path, workdir: Path, tracking_uri: str | None) -> None:
    """The store's finished runs into the archive; also after an interrupt (one file at a
    time, atomically: a second interrupt leaves every written file whole)."""
    from bench import validate
    from bench.archive import export_runs
    from bench.tracking import make_tracker

    with interrupts.stage("archive export", "files written so far are complete"):
        rep = export_runs(
            make_tracker(workdir, tracking_uri), validate.workdir(archive, "--archive")
        )
    typer.echo("archive: " + rep.summary("written to", str(archive)))


def _exit_on_failures(rep) -> None:
    """Exit 1 (after naming them) when cells failed or a worker died: rerunning resumes."""
    if not (rep.failed or any(rep.exit_codes)):
        return
    for key, err in sorted(rep.failed.items()):
        typer.echo(f"  FAILED {key}: {err}", err=True)
    what = f"{len(rep.failed)} cell(s) failed" if rep.failed else "a worker stopped early"
    typer.echo(
        f"{what} (worker exit codes {rep.exit_codes}); rerun the same command to resume",
        err=True,
    )
    raise typer.Exit(1)
