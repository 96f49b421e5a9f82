"""The `bench report` command: a typer-compatible function (bench/cli.py registers it)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from bench.options import DEFAULT_WORKDIR, Workdir

DEFAULT_OUT = Path("reports/latest")


def run_report(
    workdir: Path = DEFAULT_WORKDIR,
    tracking_uri: str | None = None,
    out: Path = DEFAULT_OUT,
    filter_string: str = "",
) -> Path:
    """Plain entry point: build the report from `tracking_uri` (default sqlite under `workdir`)."""
    from reports.build import build_report  # noqa: PLC0415

    uri = check_store(workdir, tracking_uri, out)
    return build_report(uri, Path(out), filter_string, workdir=Path(workdir))


def check_store(workdir: Path, tracking_uri: str | None, out: Path) -> str:
    """The tracking URI a report reads, checked with `out` before anything is written: a
    store that exists (an sqlite file is never created by reading it: a wrong --workdir is an
    error, not a "0 runs" report) and an output folder that can be written."""
    from bench import validate  # noqa: PLC0415
    from bench.errors import BenchError  # noqa: PLC0415
    from bench.tracking import default_tracking_uri  # noqa: PLC0415

    if tracking_uri == "none":
        raise BenchError("bench report reads MLflow runs: --tracking-uri none has nothing to read")
    validate.tracking_uri(tracking_uri)
    validate.output_dir(out)
    uri = tracking_uri or default_tracking_uri(Path(workdir))
    db = validate.sqlite_path(uri) if uri.startswith("sqlite:") else None
    if db is not None and not db.is_file():
        where = "--tracking-uri" if tracking_uri else f"--workdir {workdir}"
        raise BenchError(
            f"no MLflow store at {db} ({where}): pass the --workdir (or --tracking-uri) "
            "of your runs"
        )
    return uri


OutOpt = Annotated[Path, typer.Option("--out", help="Folder for report.md and figures/ (created).")]
TrackingUriOpt = Annotated[
    str | None,
    typer.Option(
        "--tracking-uri",
        envvar="MLFLOW_TRACKING_URI",
        help="MLflow tracking URI (default sqlite:///<workdir>/mlflow.db).",
    ),
]
FilterOpt = Annotated[
    str,
    typer.Option(
        "--filter",
        help="MLflow search filter over run tags, e.g. \"tags.profile = 'quick'\"; "
        "\"tags.config_id = '<id>'\" for one variant (ids are in the captions); "
        "\"tags.overrides LIKE '%train.iters%'\" for every run that overrides train.iters; "
        "\"tags.overrides = '{}'\" for tagged runs without overrides.",
    ),
]
TableOpt = Annotated[
    int | None,
    typer.Option(
        "--table",
        help="Only paper table N, for the cells `bench reproduce --table N` with the same "
        "--profile/--seeds/--tasks/--methods runs: writes <out>/table<N>.md, the paper beside "
        "ours, cells not run yet as — and counted in the caption.",
    ),
]
ProfileOpt = Annotated[str, typer.Option("--profile", help="With --table: the cells' profile.")]
SeedsOpt = Annotated[int, typer.Option("--seeds", min=1, help="With --table: seeds 0..N-1.")]
TasksOpt = Annotated[
    list[str] | None,
    typer.Option("--tasks", help="With --table: only these tasks (comma-separated)."),
]
MethodsOpt = Annotated[
    list[str] | None,
    typer.Option("--methods", help="With --table: only these labellers (comma-separated)."),
]


def report(
    out: OutOpt = DEFAULT_OUT,
    workdir: Workdir = DEFAULT_WORKDIR,
    tracking_uri: TrackingUriOpt = None,
    filter: FilterOpt = "",
    table: TableOpt = None,
    profile: ProfileOpt = "quick",
    seeds: SeedsOpt = 3,
    tasks: TasksOpt = None,
    methods: MethodsOpt = None,
) -> None:
    """Regenerate every table and figure from the tracked MLflow runs (no training, no evaluation).

    Runs with overrides (--set, --train) are variants: their own rows, the method followed by
    its overrides in brackets, never pooled with the profile's own runs; each caption lists
    their overrides and config_id. Examples:

    bench report --filter "tags.profile = 'quick'"

    bench report --filter "tags.profile = 'quick' and tags.config_id = '<id from a caption>'"

    bench report --filter "tags.overrides LIKE '%train.iters%'"

    bench report --table 2 --profile quick --seeds 3
    """
    if table is not None:
        from bench.reproduce import split_names  # noqa: PLC0415
        from reports.reproduce import write_table_report  # noqa: PLC0415

        check_store(workdir, tracking_uri, out)

        path = write_table_report(
            table,
            profile,
            seeds,
            split_names(tasks),
            split_names(methods),
            workdir,
            tracking_uri,
            out,
        )
        typer.echo(f"table {table}: {path}")
        return
    path = run_report(workdir, tracking_uri, out, filter)
    typer.echo(f"report: {path}")
