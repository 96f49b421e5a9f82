"""Command-line options shared by every `bench` command (bench/cli.py, sweeps/cli.py, reports/cli.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

DEFAULT_WORKDIR = Path(".bench")


def seed_option(value: int | None) -> int | None:
    """Click callback of every seed option: an integer in [0, 2**32) (bench.validate), else
    a one-line usage error naming the whole range."""
    from bench.errors import BenchError
    from bench.validate import check_seed

    if value is None:
        return value
    try:
        return check_seed(value, "")
    except BenchError as e:
        raise typer.BadParameter(str(e).strip()) from None


Workdir = Annotated[
    Path,
    typer.Option(
        "--workdir",
        envvar="BENCH_HOME",
        help="Working folder for demos, label caches, checkpoints, mlflow.db and the Optuna journal.",
    ),
]
TaskOpt = Annotated[
    str, typer.Option("--task", help="Task: paper name (PickCube, StackCube, ...) or ManiSkill id.")
]
MethodOpt = Annotated[str, typer.Option("--method", help="Labeller name (see `bench methods`).")]
RunMethodOpt = Annotated[
    str,
    typer.Option(
        "--method",
        help="Labeller name (see `bench methods`), or `none` for a policy without key states "
        "(bc, dt): no labeller is fitted, no HIS computed, and the run is tagged method=none.",
    ),
]
PolicyOpt = Annotated[
    str,
    typer.Option(
        "--policy",
        help="Policy trained on the demos (see `bench policies`): cotpc (default, the paper's), "
        "dt_keys (Decision Transformer + key-state head; any labeller), dt or bc (no key "
        "states: --method none). Its budgets per profile are its own.",
    ),
]
ProfileOpt = Annotated[
    str,
    typer.Option(
        "--profile",
        help="Budget profile: smoke (tests), quick (default, minutes on a CPU), cpu (success rates that rank labellers on a 2-core CPU) or paper (GPU budgets).",
    ),
]
TrackingOpt = Annotated[
    str | None,
    typer.Option(
        "--tracking-uri",
        envvar="MLFLOW_TRACKING_URI",
        help="MLflow tracking URI (default sqlite:///<workdir>/mlflow.db; 'none' disables tracking).",
    ),
]
DemosOpt = Annotated[
    Path | None,
    typer.Option(
        "--demos",
        help="Use this ManiSkill-format demo file (.h5 with its .json; ours, or one another "
        "machine made) instead of the workdir's generated set: a team shares one file to train "
        "on identical data. A file that is unreadable, truncated or for another task is refused.",
    ),
]
