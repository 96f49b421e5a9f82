"""`bench reproduce --table N`: a whole paper table in one resumable command.

bench/cli.py registers `reproduce` as a command. The table descriptions are bench/reproduce.py,
the grid study sweeps/grid.py, the table's report reports/reproduce.py.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from bench.errors import BenchError
from bench.options import DEFAULT_WORKDIR, TrackingOpt, Workdir
from bench.reproduce import split_names
from sweeps.cli import check_places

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
ProfileArg = Annotated[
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


StorageOpt = Annotated[
    str | None,
    typer.Option(
        "--storage",
        envvar="BENCH_SWEEP_STORAGE",
        help="Optuna storage of the grid study, as for `bench sweep`: default "
        "<workdir>/optuna.journal (one machine); a journal file path; or "
        "postgresql://user:pass@host/db for workers on several machines.",
    ),
]
StudyOpt = Annotated[
    str | None,
    typer.Option(
        "--study",
        help="Grid study name (default table<N>-<profile>-<hash of its cells>, printed); "
        "with --worker, the study to join.",
    ),
]
WorkerOpt = Annotated[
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
HeartbeatOpt = Annotated[
    int,
    typer.Option(
        "--heartbeat",
        min=1,
        help="RDB storage: seconds between trial heartbeats; a cell silent for 2x this is "
        "failed and queued again.",
    ),
]


# Table cells train in worker processes of one torch thread each, one per core, by default: on
# the 2-core machine two 1-thread processes trained 1.45-1.7x the windows/s of one 2-thread
# process (issue 24), and grouping models of one task into one batched model gained nothing on
# top (0.71-0.95x of two 1-thread processes; `bench perf group`, bench/cotpc/group.py).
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
    profile: ProfileArg = "quick",
    seeds: SeedsOpt = 3,
    tasks: TasksOpt = None,
    methods: MethodsOpt = None,
    workers: ReproduceWorkersOpt = None,
    storage: StorageOpt = None,
    study: StudyOpt = None,
    worker: WorkerOpt = False,
    dry_run: DryRunOpt = False,
    out: OutOpt = DEFAULT_OUT,
    heartbeat: HeartbeatOpt = 60,
    workdir: Workdir = DEFAULT_WORKDIR,
    tracking_uri: TrackingOpt = None,
) -> None:
    """Run a paper table's cells (policy, labeller, task, seed[, demos]) as an Optuna grid
    study, skipping cells whose FINISHED run is already tracked, then regenerate the table.

    Resumable: rerun the same command after a kill and only unfinished cells run. Across
    machines: `bench reproduce --table N --storage postgresql://…` on one, `bench reproduce
    --worker --study S --storage postgresql://…` on the others. Examples:

    bench reproduce --table 2 --profile quick --seeds 3 --dry-run

    bench reproduce --table 2 --profile quick --seeds 3 --tasks PickCube,StackCube --workers 2
    """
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
        rep = grid.join_grid(
            study, ref, workers=workers, workdir=workdir, tracking_uri=tracking_uri
        )
        typer.echo(rep.summary())
        _exit_on_failures(rep)
        return
    if table is None:
        raise BenchError("--table N is required (or --worker --study S)")
    settings = grid.settings_for(table, profile, seeds, split_names(tasks), split_names(methods))
    check_places(workdir, tracking_uri, create=not dry_run)
    if dry_run:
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
    name = study or settings.default_study_name()
    typer.echo(f"study {name} in {ref.shown}: {len(settings.cells)} cells, {workers} worker(s)")
    rep = grid.run_grid(
        settings, ref, workers=workers, study_name=name, workdir=workdir, tracking_uri=tracking_uri
    )
    typer.echo(rep.summary())
    from reports.reproduce import write_table_report

    path = write_table_report(
        table, profile, seeds, split_names(tasks), split_names(methods), workdir, tracking_uri, out
    )
    typer.echo(f"table {table}: {path}")
    _exit_on_failures(rep)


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
