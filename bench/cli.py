"""`bench` — the command line (typer). Every option is explained by `bench <command> --help`.

Bad input (unknown task/method/profile, bad numbers, unusable files) prints one line and exits 2.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from bench import interrupts, validate
from bench.errors import BenchError
from bench.options import (
    DEFAULT_WORKDIR,
    DemosOpt,
    MethodOpt,
    PolicyOpt,
    ProfileOpt,
    RunMethodOpt,
    TaskOpt,
    TrackingOpt,
    Workdir,
    seed_option,
)
from bench.overrides import parse_overrides

if TYPE_CHECKING:
    from bench.metrics import HISResult

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="keystate-bench: key-state discovery methods → policies (CoTPC, DT, BC) → ManiSkill3 success rates.",
)


def _workers(n: int | None) -> int:
    from bench.demos import default_workers

    return default_workers() if n is None else n


@app.command()
def tasks() -> None:
    """List the registered tasks."""
    from bench.tasks import all_tasks

    for t in all_tasks():
        typer.echo(f"{t.name:<14} {t.env_id:<22} horizon {t.horizon:<4} {t.description}")
        if t.privileged_obs:
            typer.echo(
                f"{'':<14} privileged observation (dropped by default): {', '.join(t.privileged_obs)}"
            )


@app.command()
def methods() -> None:
    """List the registered key-state labellers."""
    from bench.labelling import registry

    for name, spec in registry().items():
        marks = "".join(
            f"  [{m}]" for m, on in (("stub", spec.stub), ("control", spec.control)) if on
        )
        typer.echo(f"{name:<30} {spec.description}{marks}")


@app.command()
def policies() -> None:
    """List the registered policies (`bench run --policy NAME`) and whether they use key states."""
    from bench.policies import registry

    for name, spec in registry().items():
        keys = "key states" if spec.uses_key_states else "no key states: --method none"
        typer.echo(f"{name:<10} {spec.description}  [{keys}]")


DemoCountOpt = Annotated[
    int, typer.Option("--num", min=1, help="Number of successful demonstrations to keep.")
]
DemoWorkersOpt = Annotated[
    int | None,
    typer.Option("--workers", min=1, help="Simulator processes (default: min(2, CPU cores))."),
]
DemoForceOpt = Annotated[
    bool, typer.Option("--force", help="Regenerate even if a matching set exists.")
]
DemoStrictOpt = Annotated[
    bool,
    typer.Option(
        "--strict",
        help="Exit 2 (writing nothing) if a seed the manifest pins fails here, instead of "
        "warning and keeping the set without it.",
    ),
]
DemoOutOpt = Annotated[
    Path | None,
    typer.Option("--out", help="Also write the set to this .h5 (+ .json beside it), to share it."),
]
DemoNoiseOpt = Annotated[
    float,
    typer.Option(
        "--demo-noise",
        min=0.0,
        help="DART-style noise injection: std of Gaussian noise on the executed arm action "
        "while converting (the recorded action stays the corrective one); 0 = the paper's "
        "clean demos. A noisy set is a separate file (…-dart<std>.h5), pinned by its own manifest (<Task>-n<N>-dart<std>.json) where one exists.",
    ),
]


@app.command()
def demos(
    task: TaskOpt,
    num: DemoCountOpt = 100,
    workers: DemoWorkersOpt = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    force: DemoForceOpt = False,
    strict: DemoStrictOpt = False,
    out: DemoOutOpt = None,
    demo_noise: DemoNoiseOpt = 0.0,
) -> None:
    """Generate (or reuse) motion-planned demonstrations with ground-truth key-state flags.

    Where reports/reference/demos/<Task>-n<N>.json pins (task, N), its seeds are used, and the
    command prints how many trajectories match the manifest's hashes exactly.
    """
    from bench.data import load_demos
    from bench.demos import copy_set, describe_set, ensure_demos
    from bench.tasks import get_task

    t = get_task(task).with_demo_noise(demo_noise)
    if out is not None:
        if out.suffix != ".h5":
            raise BenchError(f"--out {out}: name the .h5 file to write (its .json goes beside it)")
        validate.output_file(out)
        validate.output_file(out.with_suffix(".json"), "--out (its .json)")
    validate.workdir(workdir)  # before anything is simulated
    info = ensure_demos(t, num, workdir, workers=_workers(workers), force=force, strict=strict)
    if info.reused:
        typer.echo(f"reused {info.kept} demos: {info.path}")
    else:
        typer.echo(
            f"kept {info.kept} / attempted {info.attempted} seeds in {info.seconds:.1f} s "
            f"({info.per_minute:.1f} demos/min): {info.path}"
        )
    ident = describe_set(t, info.path, load_demos(info.path))
    typer.echo(ident.match.summary() if ident.match else f"no seed manifest pins {t.name}-n{num}")
    if out is not None:
        typer.echo(f"wrote {copy_set(info.path, out)}")


SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="Labeller config override KEY=VALUE (JSON value), repeatable; e.g. --set num_slots=8.",
    ),
]
TrainOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--train",
        help="Policy trainer override KEY=VALUE (JSON value), repeatable; e.g. --train lr=3e-4 "
        "(the fields are the policy's own: `--train bogus=1` lists them).",
    ),
]
SeedOpt = Annotated[
    int,
    typer.Option(
        "--seed",
        callback=seed_option,
        help="The one seed of the run: learned labellers (InfoCon's fit), the policy trainer "
        "(initialisation, windows, augmentation noise) and random labellers.",
    ),
]
PrivilegedOpt = Annotated[
    bool,
    typer.Option(
        "--privileged-obs",
        help="Let labellers and the policy see observation entries the paper's ManiSkill2 "
        "observation lacked and that leak ground truth (PickCube-v1's is_grasped; see "
        "`bench tasks`). Off by default; for comparison only.",
    ),
]
NumDemosOpt = Annotated[
    int | None,
    typer.Option(
        "--num-demos",
        help="Train on a demo set of this size instead of the profile's (paper Table 6: "
        "training-set size). Each size is its own cached set; a smaller one is cut from a "
        "larger one's first seeds (nested). A run option: tagged run.num_demos, its own row.",
    ),
]
GtConventionOpt = Annotated[
    str,
    typer.Option(
        "--gt-convention",
        help="Ground-truth key-state index for HIS: cotpc (the obs after the first step a "
        "predicate holds; default) or infocon (the public InfoCon his.py: one step earlier, "
        "except StackCube's 'released').",
    ),
]


def _his_text(his: HISResult) -> str:
    """'HIS 3.20' plus how many trajectories were left out for a predicate that never fired."""
    left = f" ({his.n_missing} traj. without ground truth left out)" if his.n_missing else ""
    return f"HIS {his.mean:.2f}{left}"


def _tracker(workdir: Path, uri: str | None):
    """The run's tracker, once the URI and the workdir are checked (bench.tracking.make_tracker)."""
    from bench.tracking import make_tracker

    return make_tracker(workdir, uri)


# What an interrupted `bench label` / `bench run` keeps (bench.interrupts; stages with a progress
# bar say more, e.g. how many demos were kept).
LABEL_KEPT = "finished stages are kept (demos, labels); the MLflow run is marked KILLED"
RUN_KEPT = (
    "finished stages are kept (demos, labels, policy checkpoints: the same command with "
    "--resume continues training); the MLflow run is marked KILLED"
)


@app.command()
def label(
    method: MethodOpt,
    task: TaskOpt,
    profile: ProfileOpt = "quick",
    seed: SeedOpt = 0,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Export labels as JSON {method, task, num_slots, labels}."),
    ] = None,
    set_: SetOpt = None,
    privileged_obs: PrivilegedOpt = False,
    gt_convention: GtConventionOpt = "cotpc",
    demos: DemosOpt = None,
    num_demos: NumDemosOpt = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    tracking_uri: TrackingOpt = None,
) -> None:
    """Fit a labeller and label the task's demonstrations (cached); logs HIS against ground truth."""
    from bench.pipeline import run_label
    from bench.spec import resolve

    spec = resolve(  # bad input: one line, nothing is created
        method,
        task,
        profile,
        seed=seed,
        overrides=parse_overrides(set_),
        privileged_obs=privileged_obs,
        gt_convention=gt_convention,
        demos=demos,
        num_demos=num_demos,
    )
    if out is not None:
        validate.output_file(out)
    tracker = _tracker(workdir, tracking_uri)
    with interrupts.stage("bench label", LABEL_KEPT):
        res = run_label(spec, workdir=workdir, tracker=tracker, out=out)
    ls = res.labels
    comp = ", ".join(f"{k}={v}" for k, v in ls.components.items())
    typer.echo(
        f"{ls.method} on {ls.task}: {len(ls.labels)} trajectories, {ls.num_slots} slots, "
        f"{_his_text(res.his)} ({'cached' if ls.cached else f'{ls.seconds:.1f} s'})"
        + (f" [{comp}]" if comp else "")
        + (f" -> {out}" if out else "")
    )


@app.command()
def run(
    method: RunMethodOpt,
    task: TaskOpt,
    profile: ProfileOpt = "quick",
    policy: PolicyOpt = "cotpc",
    seed: SeedOpt = 0,
    set_: SetOpt = None,
    train: TrainOpt = None,
    resume: Annotated[
        bool, typer.Option("--resume", help="Continue a killed run from its last checkpoint.")
    ] = False,
    privileged_obs: PrivilegedOpt = False,
    gt_convention: GtConventionOpt = "cotpc",
    demos: DemosOpt = None,
    num_demos: NumDemosOpt = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    tracking_uri: TrackingOpt = None,
) -> None:
    """Demos → labels → policy (CoTPC by default) → ManiSkill evaluation (seen/unseen), as one MLflow run."""
    from bench.pipeline import run as run_pipeline
    from bench.spec import resolve

    spec = resolve(  # a bad option: one line, nothing is created or run
        method,
        task,
        profile,
        policy=policy,
        seed=seed,
        overrides=parse_overrides(set_),
        train_overrides=parse_overrides(train),
        privileged_obs=privileged_obs,
        gt_convention=gt_convention,
        demos=demos,
        num_demos=num_demos,
    )
    tracker = _tracker(workdir, tracking_uri)
    with interrupts.stage("bench run", RUN_KEPT):
        res = run_pipeline(spec, workdir=workdir, tracker=tracker, resume=resume)
    from tabulate import tabulate

    flags = list(dict.fromkeys(k for r in res.eval.splits.values() for k in r.reached))
    rows = [
        [s, f"{100 * r.rate:.1f}", f"[{100 * r.ci[0]:.1f}, {100 * r.ci[1]:.1f}]", r.n]
        + [f"{100 * r.reached[k].mean():.1f}" if k in r.reached and r.n else "" for k in flags]
        for s, r in res.eval.splits.items()
    ]
    heads = ["split", "success %", "95% CI (Wilson)", "episodes"] + [f"{k} %" for k in flags]
    typer.echo(tabulate(rows, headers=heads))  # a predicate's %: episodes where it ever held
    typer.echo(
        _labels_text(res)
        + "  "
        + "  ".join(f"{k.split('/')[1]} {v:.0f} s" for k, v in res.seconds.items())
        + f"  run {res.run_id}"
    )


@app.command()
def migrate(
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Count the runs it would retag; change nothing.")
    ] = False,
    workdir: Workdir = DEFAULT_WORKDIR,
    tracking_uri: TrackingOpt = None,
) -> None:
    """Give the store's runs from before resolved run specs their `config_id` / `label_id`.

    Those runs' ids hash the profile's name, so a changed recipe pooled with the old one;
    this recomputes them from what each run recorded (bench/migrate.py), keeps the old id
    as `config_id_v1`, and is safe to rerun. `bench reproduce` and `bench report` ask for it
    when a store holds such runs."""
    from bench.migrate import migrate as run_migrate
    from bench.tracking import default_tracking_uri

    validate.tracking_uri(tracking_uri)
    if tracking_uri == "none":
        raise BenchError("--tracking-uri none has no runs to migrate")
    if tracking_uri is None:
        db = validate.workdir(workdir, create=False) / "mlflow.db"
        if not db.is_file():
            raise BenchError(f"no tracking store in {workdir} (no mlflow.db): nothing to migrate")
    uri = tracking_uri or default_tracking_uri(workdir)
    kept = "runs already retagged keep their new ids; rerun to finish"
    with interrupts.stage("bench migrate", kept):
        rep = run_migrate(uri, dry_run=dry_run)
    typer.echo(("would retag: " if dry_run else "") + rep.summary())


runs_app = typer.Typer(
    help="Move a tracking store's finished runs to files git can hold, and back "
    "(bench/archive.py): a table that spans machines or sessions keeps its runs.",
    no_args_is_help=True,
)
app.add_typer(runs_app, name="runs")


def _store(workdir: Path, tracking_uri: str | None, create: bool):
    """The MLflow tracker of a workdir or URI (export: the store must exist already)."""
    from bench.tracking import make_tracker

    validate.tracking_uri(tracking_uri)
    if tracking_uri == "none":
        raise BenchError("--tracking-uri none holds no runs: name a store, or leave it out")
    if tracking_uri is None and not create:
        db = validate.workdir(workdir, create=False) / "mlflow.db"
        if not db.is_file():
            raise BenchError(f"no tracking store in {workdir} (no mlflow.db): nothing to export")
    return make_tracker(workdir, tracking_uri)


@runs_app.command("export")
def runs_export(
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="Folder of <run_id>.json documents (created); files of runs already there "
            "are rewritten only where they changed. The committed example report's runs are "
            "reports/example/runs.",
        ),
    ],
    kinds: Annotated[
        list[str] | None,
        typer.Option(
            "--kind",
            help="Run kinds to export (repeatable): run (trained and evaluated policies) and "
            "label (label-only runs) by default; tables read nothing else.",
        ),
    ] = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    tracking_uri: TrackingOpt = None,
) -> None:
    """Write every FINISHED run of the store (its tags, params, metric histories, times and
    text artifacts) as one JSON file per run."""
    from bench.archive import KINDS, export_runs

    chosen = tuple(kinds or KINDS)
    bad = sorted(set(chosen) - {"run", "label", "trial", "sweep", "reproduce"})
    if bad:
        raise BenchError(f"--kind {bad[0]!r}: valid: run, label, trial, sweep, reproduce")
    out = validate.workdir(out, "--out")
    tracker = _store(workdir, tracking_uri, create=False)
    with interrupts.stage("bench runs export", "files written so far are complete"):
        rep = export_runs(tracker, out, chosen)
    typer.echo(rep.summary("written to", str(out)))


@runs_app.command("import")
def runs_import(
    src: Annotated[
        Path, typer.Argument(help="Folder of <run_id>.json documents (`bench runs export`).")
    ],
    workdir: Workdir = DEFAULT_WORKDIR,
    tracking_uri: TrackingOpt = None,
) -> None:
    """Recreate an archive's runs in a store (created if absent); runs it holds already are
    skipped, so importing twice adds nothing. `bench report` and `bench reproduce` then see
    them as their own."""
    from bench.archive import import_runs, read_archive

    docs = read_archive(src)  # a bad archive fails before a store is created
    tracker = _store(workdir, tracking_uri, create=True)
    kept = "runs imported so far are complete; rerun to finish"
    with interrupts.stage("bench runs import", kept):
        rep = import_runs(tracker, docs)
    typer.echo(rep.summary("imported into", getattr(tracker, "tracking_uri", "")))


def _labels_text(res) -> str:
    """'policy cotpc, HIS 3.20 [scorer=stub]', or 'policy bc, no key states'."""
    if res.labels is None:
        return f"policy {res.policy}, no key states"
    comp = ", ".join(f"{k}={v}" for k, v in res.labels.components.items())
    return f"policy {res.policy}, {_his_text(res.his)}" + (f" [{comp}]" if comp else "")


# Commands owned by other packages, registered here (the CLI is the composition root).
from reports.cli import report  # noqa: E402
from sweeps.cli import reproduce, sweep  # noqa: E402

app.command()(sweep)
app.command()(report)
app.command()(reproduce)

perf_app = typer.Typer(
    help="Benchmarks that print ratios (not part of the tests).", no_args_is_help=True
)
app.add_typer(perf_app, name="perf")


@perf_app.command("cotpc")
def perf_cotpc(
    batch_size: Annotated[
        list[int] | None,
        typer.Option("--batch-size", min=1, help="Batch sizes to time (repeatable)."),
    ] = None,
) -> None:
    """CoTPC training throughput at the paper's shape: samples/s and fraction of matmul peak."""
    from bench.perf import cotpc_throughput

    for bs in batch_size or [256, 64]:
        cotpc_throughput(bs)


@perf_app.command("policies")
def perf_policies(
    profile: Annotated[
        str,
        typer.Option("--profile", help="Profile whose policy shapes and batches are timed."),
    ] = "quick",
    iters: Annotated[
        int,
        typer.Option(
            "--iters", min=1, help="Timed training iterations per policy (after 3 warm-up)."
        ),
    ] = 20,
    task: TaskOpt = "PickCube",
    policy: Annotated[
        list[str] | None,
        typer.Option("--policy", help="Policies to time (repeatable; default: every one)."),
    ] = None,
) -> None:
    """Training throughput of each policy at its profile shape: samples and action targets per CPU-second."""
    from bench.perf import policy_throughput
    from bench.policies import get_policy, registry
    from bench.profiles import get_profile
    from bench.tasks import get_task

    get_profile(profile)  # validate first
    names = [get_policy(p).name for p in policy] if policy else list(registry())
    for name in names:
        policy_throughput(name, profile, get_task(task), iters)


@perf_app.command("group")
def perf_group(
    size: Annotated[
        list[int] | None,
        typer.Option(
            "--size", help="Numbers of policies M to train (repeatable; default 1 3 7 21)."
        ),
    ] = None,
    iters: Annotated[
        int, typer.Option("--iters", min=1, help="Training iterations per policy.")
    ] = 10,
    repeats: Annotated[
        int,
        typer.Option("--repeats", min=1, help="Alternated rounds; the median ratio is reported."),
    ] = 2,
    profile: Annotated[
        str, typer.Option("--profile", help="Profile whose CoTPC shape and batch are trained.")
    ] = "cpu",
    task: TaskOpt = "PickCube",
    arrangement: Annotated[
        list[str] | None,
        typer.Option(
            "--arrangement",
            help="one | split | grouped | grouped-2t (repeatable; the first is the ratios' base; "
            "default: one, split, grouped).",
        ),
    ] = None,
) -> None:
    """Policies trained per wall-second for M at once: one after another (2 threads), two 1-thread processes, grouped."""
    from bench.perf import ARRANGEMENTS, DEFAULT_ARRANGEMENTS, group_throughput
    from bench.profiles import get_profile
    from bench.tasks import get_task

    get_profile(profile)  # validate first
    for name in arrangement or []:
        if name not in ARRANGEMENTS:
            raise BenchError(f"unknown arrangement {name!r}; choose from {', '.join(ARRANGEMENTS)}")
    names = tuple(arrangement or DEFAULT_ARRANGEMENTS)
    group_throughput(size or [1, 3, 7, 21], iters, repeats, profile, get_task(task).name, names)


@perf_app.command("labeller")
def perf_labeller(
    method: MethodOpt,
    batch_size: Annotated[
        list[int] | None,
        typer.Option("--batch-size", min=1, help="Batch sizes to time (repeatable)."),
    ] = None,
    set_: SetOpt = None,
) -> None:
    """A labeller's training throughput and peak memory (its `throughput` hook; InfoCon's: all
    networks and the second-order term, at the paper's shape, beside the public step)."""
    from bench.labelling import labeller_throughput

    for row in labeller_throughput(method, batch_size or [256, 64], parse_overrides(set_)):
        typer.echo(json.dumps(row, indent=1))


@perf_app.command("infocon")
def perf_infocon(
    batch_size: Annotated[
        list[int] | None,
        typer.Option("--batch-size", min=1, help="Batch sizes to time (repeatable)."),
    ] = None,
    set_: SetOpt = None,
) -> None:
    """InfoCon training throughput and peak memory beside the public step (`bench perf
    labeller --method infocon`); e.g. --set matmul_dtype=bfloat16 times bf16 matmuls."""
    perf_labeller("infocon", batch_size, set_)


@perf_app.command("eval")
def perf_eval(
    task: TaskOpt = "PickCube",
    episodes: Annotated[
        int, typer.Option("--episodes", min=1, help="Episodes per measurement.")
    ] = 16,
    workers: Annotated[int, typer.Option("--workers", min=1, help="Simulator processes.")] = 2,
    envs_per_worker: Annotated[
        list[int] | None,
        typer.Option(
            "--envs-per-worker",
            min=1,
            help="Environments per process (repeatable; default 1 and 8).",
        ),
    ] = None,
    profile: Annotated[
        str, typer.Option("--profile", help="Profile whose CoTPC shape is timed.")
    ] = "quick",
    repeats: Annotated[
        int,
        typer.Option(
            "--repeats",
            min=1,
            help="Random/policy measurement pairs, alternated; the median ratio is reported.",
        ),
    ] = 1,
) -> None:
    """Evaluator: policy-in-the-loop env-steps/s ÷ random-action env-steps/s (same workers)."""
    from bench.perf_sim import eval_overhead
    from bench.profiles import get_profile
    from bench.tasks import get_task

    get_profile(profile)  # validate first
    for m in envs_per_worker or [1, 8]:
        eval_overhead(get_task(task), episodes, workers, m, profile, repeats)


@perf_app.command("demos")
def perf_demos(
    task: TaskOpt = "PickCube",
    num: Annotated[int, typer.Option("--num", min=1, help="Demonstrations per pipeline.")] = 8,
    workers: Annotated[
        int, typer.Option("--workers", min=1, help="Processes for both pipelines.")
    ] = 1,
) -> None:
    """Demo generation: ours (plan + convert with flags) vs ManiSkill's run + replay_trajectory."""
    from bench.perf_sim import demo_pipeline
    from bench.tasks import get_task

    demo_pipeline(get_task(task), num, workers)


def main(argv: list[str] | None = None) -> None:
    """Console entry point. Bad input (a BenchError, or Click's own usage and type errors) is
    one line on stderr and exit code 2; SIGINT / SIGTERM one line naming the stage and what was
    kept (bench.interrupts), exit 130 / 143; never a traceback for either."""
    import warnings

    if "PYTHONWARNINGS" not in os.environ:  # library warnings are noise before a one-line error
        os.environ["PYTHONWARNINGS"] = "ignore"  # (child processes inherit it)
        warnings.simplefilter("ignore")
    interrupts.install()
    code: Any = 0
    try:
        code = app(args=argv, prog_name="bench", standalone_mode=False)
    except BenchError as e:
        _fail(f"error: {e}", 2)
    except typer.TyperException as e:  # Click's errors (typer vendors Click)
        ctx = getattr(e, "ctx", None)
        if type(e).__name__ == "NoArgsIsHelpError" and ctx is not None:
            typer.echo(ctx.get_help())
            sys.exit(2)
        _fail(f"error: {_usage_line(e, ctx)}", getattr(e, "exit_code", 2))
    except typer.Abort:  # EOF on a prompt
        _fail("error: aborted", 1)
    except KeyboardInterrupt:
        code = 130  # raised outside the command (typer turns one inside into exit code 130)
    except Exception:
        # an interrupt that landed inside a library call can surface as that library's error
        # (sqlite's "interrupted" through SQLAlchemy): after a signal it is the interrupt
        if interrupts.caught() is None:
            raise
    if interrupts.caught() is not None or code == 130:
        _fail(interrupts.message(), interrupts.exit_code(interrupts.caught()))
    sys.exit(code or 0)


def _usage_line(e: Exception, ctx: Any) -> str:
    """Click's usage or type error as one line: "bench run: Invalid value for '--seed': ..."."""
    fmt = getattr(e, "format_message", None)
    msg = " ".join((fmt() if fmt else str(e)).split())
    if ctx is None:
        return msg
    return f"{ctx.command_path}: {msg} (see `{ctx.command_path} --help`)"


def _fail(line: str, code: int) -> None:
    typer.echo(line, err=True)
    sys.exit(code)


if __name__ == "__main__":
    main()
