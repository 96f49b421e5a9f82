"""`bench` — the command line (typer). Every option is explained by `bench <command> --help`.

Bad input (unknown task/method/profile, bad numbers, unusable files) prints one line and exits 2.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from bench.errors import BenchError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="keystate-bench: key-state discovery methods → CoTPC policies → ManiSkill3 success rates.",
)

Workdir = Annotated[
    Path,
    typer.Option(
        "--workdir",
        envvar="BENCH_HOME",
        help="Working folder for demos, label caches, checkpoints, mlflow.db and the Optuna journal.",
    ),
]
TaskOpt = Annotated[str, typer.Option("--task", help="Task: paper name (PickCube, StackCube, ...) or ManiSkill id.")]
MethodOpt = Annotated[str, typer.Option("--method", help="Labeller name (see `bench methods`).")]
ProfileOpt = Annotated[str, typer.Option("--profile", help="Budget profile: smoke, quick or paper.")]
TrackingOpt = Annotated[
    str | None,
    typer.Option(
        "--tracking-uri",
        envvar="MLFLOW_TRACKING_URI",
        help="MLflow tracking URI (default sqlite:///<workdir>/mlflow.db; 'none' disables tracking).",
    ),
]
DEFAULT_WORKDIR = Path(".bench")


def _workers(n: int | None) -> int:
    from bench.demos import _default_workers

    return _default_workers() if n is None else n


@app.command()
def tasks() -> None:
    """List the registered tasks."""
    from bench.tasks import all_tasks

    for t in all_tasks():
        typer.echo(f"{t.name:<14} {t.env_id:<22} horizon {t.horizon:<4} {t.description}")


@app.command()
def methods() -> None:
    """List the registered key-state labellers."""
    from bench.labelling import registry

    for name, spec in registry().items():
        typer.echo(f"{name:<30} {spec.description}{'  [stub]' if spec.stub else ''}")


@app.command()
def demos(
    task: TaskOpt,
    num: Annotated[int, typer.Option("--num", help="Number of successful demonstrations to keep.")] = 100,
    workers: Annotated[
        int | None, typer.Option("--workers", help="Simulator processes (default: min(2, CPU cores)).")
    ] = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    force: Annotated[bool, typer.Option("--force", help="Regenerate even if a matching set exists.")] = False,
) -> None:
    """Generate (or reuse) motion-planned demonstrations with ground-truth key-state flags."""
    from bench.demos import ensure_demos
    from bench.tasks import get_task

    t = get_task(task)
    info = ensure_demos(t, num, workdir, workers=_workers(workers), force=force)
    if info.reused:
        typer.echo(f"reused {info.kept} demos: {info.path}")
    else:
        typer.echo(
            f"kept {info.kept} / attempted {info.attempted} seeds in {info.seconds:.1f} s "
            f"({info.per_minute:.1f} demos/min): {info.path}"
        )


def main() -> None:
    """Console entry point: BenchError -> one line on stderr, exit code 2."""
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    try:
        app()
    except BenchError as e:
        typer.echo(f"error: {e}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
