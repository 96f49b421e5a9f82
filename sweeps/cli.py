"""`bench sweep`: Optuna studies over a labeller's (and the policy's) config, tracked in MLflow.

bench/cli.py registers `sweep` as a command.
"""

from __future__ import annotations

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
        help="Optuna storage: default <workdir>/optuna.journal (one machine); a journal file path; or postgresql://user:pass@host/db for workers on several machines.",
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
        help="RDB storage: seconds between trial heartbeats; a trial silent for 2x this is failed and retried.",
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
