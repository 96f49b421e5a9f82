"""Running trials: the objective, the trial's MLflow child run, worker processes.

A worker loads the study, claims WAITING trials one at a time (sweeps.study.pop_waiting) and
runs each through its objective's pipeline (`Objective.run`: `run_label` for `his`, `run` for
success) with `kind="trial"` and an explicit `parent_run_id` (the study's parent run). `TrialTracker` wraps the
worker's tracker for one trial: it tags the child run the pipeline starts (trial number, study),
remembers its id, and forwards logged intermediate values to `trial.report` / `should_prune`.
After the trial the child run gets the trial's params (`optuna.<name>`), its final value
(`trial/value`) and state (tag `state` = COMPLETE / PRUNED / FAIL, plus `error`; MLflow status
FINISHED / KILLED / FAILED). A trial that fails before the pipeline opens a run (an invalid
config) still gets a FAILED child run. Optuna is told first: it is the source of truth.
"""

from __future__ import annotations

import math
import os
import socket
import sys
import threading
import time
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from bench import interrupts
from bench.errors import BenchError
from bench.tracking import (
    RUN_FAILED,
    RUN_FINISHED,
    RUN_KILLED,
    RUN_RUNNING,
    Tracker,
    make_tracker,
    redact,
)
from sweeps.objectives import get_objective
from sweeps.spaces import labeller_overrides, train_overrides
from sweeps.study import (
    StorageRef,
    SweepSettings,
    load,
    make_sampler,
    pop_waiting,
    worker_sampler_seed,
)

MLFLOW_STATUS = {
    TrialState.COMPLETE: RUN_FINISHED,
    TrialState.PRUNED: RUN_KILLED,
    TrialState.FAIL: RUN_FAILED,
}


class TrialTracker:
    """A tracker for one trial: delegates everything, tags and remembers the trial's run."""

    def __init__(
        self,
        inner: Tracker,
        parent_run_id: str | None,
        tags: Mapping[str, str],
        on_metric: Callable[[str, float, int | None], None] | None = None,
    ):
        self.inner, self.parent_run_id, self.tags, self.on_metric = (
            inner,
            parent_run_id,
            dict(tags),
            on_metric,
        )
        self.run_id: str | None = None

    def start_run(self, name, tags=None, parent_run_id=None) -> str:
        with interrupts.deferred():  # a signal between creating and naming it: an orphan run
            rid = self.inner.start_run(name, {**(tags or {}), **self.tags}, parent_run_id)
            if self.run_id is None:
                self.run_id = rid
        return rid

    def log_metrics(self, run_id, metrics, step=None) -> None:
        self.inner.log_metrics(run_id, metrics, step)
        if self.on_metric is not None and run_id == self.run_id:
            for k, v in metrics.items():
                self.on_metric(k, float(v), step)

    def __getattr__(self, name: str) -> Any:  # log_params, set_tags, log_artifact, end_run, ...
        return getattr(self.inner, name)


@dataclass
class TrialResult:
    number: int
    state: TrialState
    value: float | None
    seconds: float
    error: str = ""
    params: dict[str, Any] = field(default_factory=dict)
    interrupted: bool = False  # ended by SIGINT/SIGTERM: FAIL in Optuna, KILLED in MLflow
    run_id: str | None = None  # its tracked run (None: none was opened, e.g. a skipped cell)


def run_trial(
    trial: optuna.Trial,
    settings: SweepSettings,
    workdir: Path,
    tracker: Tracker,
    parent_run_id: str | None,
    extra_tags: Mapping[str, str] | None = None,
) -> TrialResult:
    """Run one claimed trial to a terminal state in Optuna and in the tracker; never raises
    (except KeyboardInterrupt, after recording the trial as FAIL)."""

    obj = get_objective(settings.objective)
    steps: list[tuple[int, float]] = []

    def intermediate(name: str, value: float, step: int | None) -> None:
        if not obj.is_intermediate(name) or step is None or not math.isfinite(value):
            return
        if any(s == step for s, _ in steps):
            return
        # Optuna's step is the checkpoint's ordinal: checkpoints sit at fixed fractions of the
        # budget, while raw iteration numbers shift with tuned lengths (e.g. pretrain_iters)
        steps.append((step, value))
        trial.report(value, len(steps) - 1)
        if trial.should_prune():
            raise optuna.TrialPruned(
                f"pruned at checkpoint {len(steps) - 1} (iteration {step}: {name} = {value:.4g})"
            )

    tags = {"trial": str(trial.number), "study": trial.study.study_name, **(extra_tags or {})}
    tt = TrialTracker(tracker, parent_run_id, tags, on_metric=intermediate)

    def execute(tt: TrialTracker) -> float:
        lab = labeller_overrides(trial, settings.method, settings.profile, settings.fixed)
        trial.set_user_attr("overrides", lab)
        tr: dict[str, Any] = {}
        if obj.full_pipeline:
            tr = train_overrides(trial, settings.profile, settings.fixed_train, settings.policy)
        trial.set_user_attr("train_overrides", tr)
        _, value = obj.run(
            settings,
            lab,
            tr,
            seed=settings.seed,
            report=lambda n, v, s: intermediate(n, v, s),
            workdir=workdir,
            tracker=tt,
            parent_run_id=parent_run_id,
            progress=False,
            kind="trial",
        )
        return value

    return run_claimed(trial, execute, tt, steps)


def run_claimed(
    trial: optuna.Trial,
    execute: Callable[[TrialTracker], float],
    tt: TrialTracker,
    steps: list[tuple[int, float]] | None = None,
    kind: str = "trial",
) -> TrialResult:
    """Run a claimed trial's `execute(tt) -> value` to a terminal state in Optuna (told first:
    it is the source of truth) and in the tracker (the run `execute` opened through `tt` gets
    the state, the params and tag kind=`kind`); never raises (except KeyboardInterrupt, after
    recording the trial as FAIL and queueing it again). `bench sweep` (run_trial) and `bench
    reproduce`'s grid cells (sweeps/grid.py) both run their trials through it."""
    t0 = time.perf_counter()
    state, value, error = TrialState.FAIL, None, ""
    interrupted: BaseException | None = None
    try:
        value = execute(tt)
        state = TrialState.COMPLETE
    except optuna.TrialPruned as e:
        state, error = TrialState.PRUNED, str(e)
    except KeyboardInterrupt as e:
        state, error, interrupted = TrialState.FAIL, "interrupted (SIGINT/SIGTERM)", e
    except Exception as e:
        state, error = TrialState.FAIL, redact(f"{type(e).__name__}: {e}")[:4000]
        if not isinstance(e, BenchError):
            trial.set_user_attr("traceback", redact(traceback.format_exc())[-4000:])
    if error:
        trial.set_user_attr("error", error)
    secs = time.perf_counter() - t0
    trial.set_user_attr("seconds", secs)
    if tt.run_id is None:  # failed before the pipeline opened a run
        kind = "trial"  # a run with no stage in it is the trial's record, never a result
        try:  # opened while the trial is live, as every run is: a note on it can be written
            tt.start_run(f"trial-{trial.number}", {"kind": kind}, tt.parent_run_id)
        except Exception as e:
            _tracking_failed(trial, e)
    trial.study.tell(trial, value if state == TrialState.COMPLETE else None, state=state)
    res = TrialResult(
        trial.number, state, value, secs, error, dict(trial.params), interrupted is not None
    )
    if tt.run_id is not None:
        try:
            _finish_run(tt, res, steps or [], kind)
        except Exception as e:  # tracking must not lose the Optuna result
            _tracking_failed(trial, e)
    res.run_id = tt.run_id
    if interrupted is not None:
        _requeue(trial)
        raise interrupted
    return res


def _requeue(trial: optuna.Trial) -> None:
    """Queue an interrupted trial again (same params) so that resuming redoes it; the FAILed
    original then no longer counts toward the budget (sweeps.study.counted_trials)."""
    ft = trial.study._storage.get_trial(trial._trial_id)
    history = [*ft.system_attrs.get("retry_history", []), ft.number]
    trial.study.add_trial(
        optuna.trial.create_trial(
            state=TrialState.WAITING,
            params=ft.params,
            distributions=ft.distributions,
            system_attrs={
                **ft.system_attrs,
                "failed_trial": ft.system_attrs.get("failed_trial", ft.number),
                "retry_history": history,
            },
        )
    )


def _tracking_failed(trial: optuna.Trial, e: Exception) -> None:
    print(f"warning: trial {trial.number}: tracking failed: {redact(str(e))[:300]}", flush=True)


def _finish_run(
    tt: TrialTracker, res: TrialResult, steps: list[tuple[int, float]], kind: str
) -> None:
    """The trial's result on its run (`tt.run_id`): state, params, intermediate values."""
    rid = tt.run_id
    assert rid is not None
    tt.set_tags(
        rid,
        {
            "kind": kind,
            "state": res.state.name,
            "error": res.error if res.state == TrialState.FAIL else "",
            **({"pruned": res.error} if res.state == TrialState.PRUNED else {}),
        },
    )
    if res.params:
        tt.log_params(rid, {f"optuna.{k}": v for k, v in res.params.items()})
    for step, v in steps:
        tt.inner.log_metrics(rid, {"trial/intermediate": v}, step=step)
    m = {"trial/seconds": res.seconds, "trial/number": float(res.number)}
    if res.value is not None:
        m["trial/value"] = res.value
    tt.inner.log_metrics(rid, m)
    tt.end_run(rid, RUN_KILLED if res.interrupted else MLFLOW_STATUS[res.state])


def kill_orphan_runs(study: optuna.Study, ref: StorageRef, tracker: Tracker) -> list[str]:
    """After an interrupted invocation's workers are gone: mark KILLED every run of the study's
    trials still RUNNING in the tracker that no live worker holds (the ids). A worker marks its
    own run KILLED as it stops; this is for a run it could not: one stopped in a tracker call
    that then failed, or a worker killed after its grace period. A joined worker's trial
    (`bench reproduce --worker`, still alive) keeps its run."""
    live = {
        str(t.number)
        for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
        if alive(t, ref)
    }
    killed = []
    for r in tracker.find_runs({"study": study.study_name}, status=RUN_RUNNING):
        if "trial" in r.tags and r.tags["trial"] not in live:
            tracker.set_tags(r.run_id, {"error": "interrupted (SIGINT/SIGTERM)"})
            tracker.end_run(r.run_id, RUN_KILLED)
            killed.append(r.run_id)
    return killed


def worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def alive(t: optuna.trial.FrozenTrial, ref: StorageRef) -> bool:
    """Is the worker of a RUNNING trial still there? RDB storage: its heartbeat decides (stale
    trials are failed by Optuna), so yes; journal: its process on this host still exists."""
    who = t.user_attrs.get("worker", "")
    if ref.heartbeat or ":" not in who:
        return True
    host, pid = who.rsplit(":", 1)
    if host != socket.gethostname():
        return True
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, ValueError):
        return True
    return True


# ---- the worker loop ----------------------------------------------------------------------


class _Heartbeat:
    """Records the trial's heartbeat (RDB storage) every `interval` s until stopped."""

    def __init__(self, storage: Any, trial_id: int, interval: float):
        self.storage, self.trial_id, self.interval = storage, trial_id, interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        while True:
            try:
                self.storage.record_heartbeat(self.trial_id)
            except Exception:  # a blip: the next beat retries; a long outage fails the trial
                pass
            if self._stop.wait(self.interval):
                return

    def __enter__(self) -> _Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@dataclass(frozen=True)
class WorkerArgs:
    """Everything a (spawned) worker needs; `storage_url` and `tracking_uri` may hold secrets
    and are never printed."""

    study: str
    storage_url: str
    heartbeat_s: int
    workdir: str
    tracking_uri: str | None
    index: int = 0
    threads: int = 0  # torch threads (0: leave)
    max_trials: int | None = (
        None  # stop after this many (tests, benchmarks); None: until the queue is empty
    )
    started: float = 0.0  # time.time() when the parent started this worker (for the "ready" line)
    archive: str | None = None  # `bench reproduce --archive`: each FINISHED cell run goes there


def work(args: WorkerArgs, tracker: Tracker | None = None) -> list[TrialResult]:
    """Claim and run WAITING trials until none is left."""
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    ref = StorageRef(args.storage_url, args.heartbeat_s)
    study, run_one = study_runner(args.study, ref, args.index)
    parent = study.user_attrs.get("mlflow_parent_run_id")
    tracker = (
        tracker if tracker is not None else make_tracker(Path(args.workdir), args.tracking_uri)
    )
    host = f"{socket.gethostname()}:{os.getpid()}"
    if args.started:
        print(
            f"[worker {args.index}] ready after {time.time() - args.started:.1f} s (pid {os.getpid()})",
            flush=True,
        )
    results: list[TrialResult] = []
    while args.max_trials is None or len(results) < args.max_trials:
        if ref.heartbeat:
            optuna.storages.fail_stale_trials(study)
        tid = pop_waiting(study)
        if tid is None:
            break
        trial = optuna.Trial(study, tid)
        if ref.heartbeat:
            with _Heartbeat(study._storage, tid, args.heartbeat_s):
                res = run_one(trial, Path(args.workdir), tracker, parent, {"worker": host})
        else:
            res = run_one(trial, Path(args.workdir), tracker, parent, {"worker": host})
        results.append(res)
        if args.archive and res.state == TrialState.COMPLETE and res.run_id:
            _archive(tracker, res, Path(args.archive))
        val = f" value {res.value:.4g}" if res.value is not None else ""
        err = f"  {res.error[:200]}" if res.error else ""
        print(
            f"[worker {args.index}] trial {res.number} {res.state.name}{val} ({res.seconds:.1f} s) {res.params}{err}",
            flush=True,
        )
    if args.started:
        print(
            f"[worker {args.index}] done: {len(results)} trials, {time.time() - args.started:.1f} s after start",
            flush=True,
        )
    return results


def _archive(tracker: Tracker, res: TrialResult, out: Path) -> None:
    """A finished cell's run into the run archive at once (a machine lost mid-table keeps it;
    the parent exports the whole store again as it ends). A failure is a warning: the run is
    in the store, and the parent's export retries it."""
    from bench.archive import export_run

    try:
        name = export_run(tracker, str(res.run_id), out)  # one atomic write
    except Exception as e:
        print(f"warning: trial {res.number}: not archived: {redact(str(e))[:300]}", flush=True)
        return
    print(f"trial {res.number}: run archived in {out / name}", flush=True)


# How a worker runs one claimed trial: (trial, workdir, tracker, parent run id, extra tags).
RunOne = Callable[[optuna.Trial, Path, Tracker, str | None, Mapping[str, str]], TrialResult]
# A study's user attribute naming the "module:function" that makes its RunOne from the study
# (`bench reproduce`'s grid: sweeps.grid:cell_runner); studies without it are `bench sweep`'s.
RUNNER_ATTR = "trial_runner"


def study_runner(name: str, ref: StorageRef, index: int = 0) -> tuple[optuna.Study, RunOne]:
    """The study and how this worker runs its trials: `run_trial` with the study's sweep
    settings and sampler, or the runner the study names in its RUNNER_ATTR attribute."""
    import importlib

    try:
        runner = optuna.load_study(study_name=name, storage=ref.open()).user_attrs.get(RUNNER_ATTR)
    except KeyError:
        runner = None  # no such study: load() below says so, naming the studies there
    if runner:
        module, fn = runner.split(":", 1)
        return getattr(importlib.import_module(module), fn)(name, ref)
    study, settings = load(name, ref)
    seed = worker_sampler_seed(settings, index, len(study.get_trials(deepcopy=False)))
    study.sampler = make_sampler(settings.sampler, seed)

    def run_one(trial, workdir, tracker, parent, tags):
        return run_trial(trial, settings, workdir, tracker, parent, tags)

    return study, run_one


def worker_main(args: WorkerArgs) -> None:
    """Entry point of a spawned worker process."""
    os.environ.setdefault("PYTHONWARNINGS", "ignore")
    import warnings

    warnings.filterwarnings("ignore")

    interrupts.install_worker()  # the parent's SIGTERM and a terminal's SIGINT: one cleanup
    try:
        work(args)
        _exit_now(0)
    except KeyboardInterrupt:
        _exit_now(130)
    except BenchError as e:
        print(f"[worker {args.index}] error: {redact(str(e))}", flush=True)
        _exit_now(2)
    except Exception:
        # after a signal, an error from the library call it interrupted (sqlite's "interrupted"
        # through SQLAlchemy) is the interrupt, not a traceback: the parent requeues the cell
        if interrupts.caught() is None:
            raise
        _exit_now(130)


def _exit_now(code: int) -> None:
    """End a worker without interpreter teardown. Every result is written by then (Optuna
    storage and MLflow writes are synchronous; an interrupted cell's run is KILLED and its trial
    queued again by run_claimed, and its simulator workers are joined as the exception
    unwinds), and the teardown takes ~10 s here (library atexit hooks, threads) and, after a
    signal, can print finalisers' tracebacks (h5py: "Can't decrement id ref count")."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def run_workers(args: WorkerArgs, workers: int, tracker: Tracker | None = None) -> list[int]:
    """Run `workers` workers: in this process for 1, else spawned processes; exit codes."""
    if workers <= 1:
        work(args, tracker)
        return [0]
    import dataclasses
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    threads = args.threads or max(1, (os.cpu_count() or 1) // workers)
    procs = [
        ctx.Process(
            target=worker_main,
            args=(dataclasses.replace(args, index=i, threads=threads, started=time.time()),),
            name=f"sweep-worker-{i}",
        )
        for i in range(workers)
    ]
    for p in procs:
        p.start()
    try:
        for p in procs:
            p.join()
    except KeyboardInterrupt:
        stop_workers(procs)
        raise
    return [p.exitcode if p.exitcode is not None else -1 for p in procs]


def stop_workers(procs: list[Any], grace_s: float = 60.0, resend_s: float = 20.0) -> None:
    """After the parent is interrupted: SIGTERM every live worker (a `kill <pid>` reaches the
    parent only; a worker that got a terminal's Ctrl-C too ignores the second signal,
    bench.interrupts.install_worker), again after `resend_s` to those still running (Python
    can swallow the first KeyboardInterrupt in a finaliser), give them `grace_s` in all to mark
    their runs KILLED and requeue their cells, then SIGKILL what is left (its cell is requeued
    as a dead worker's by the next call), so no worker outlives the command. Further signals to
    the parent are ignored meanwhile: a second Ctrl-C would otherwise leave the workers running."""
    import signal

    try:
        old = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:  # not the main thread
        old = {}
    try:
        t0 = time.monotonic()
        for until in (t0 + min(resend_s, grace_s), t0 + grace_s):
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(max(0.0, until - time.monotonic()))
        for p in procs:
            if p.is_alive():
                p.kill()
                p.join()
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def launch(
    study: optuna.Study,
    ref: StorageRef,
    workers: int,
    workdir: Path,
    tracking_uri: str | None,
    tracker: Tracker | None = None,
    max_trials: int | None = None,
    archive: Path | None = None,
) -> tuple[list[int], float]:
    """Run `workers` workers on the study's queued trials: (exit codes, wall seconds). The one
    way `bench sweep` and `bench reproduce` (and their `--worker`s) start workers; `archive`:
    where each finished trial's run is exported as it finishes (bench.archive.export_run)."""
    args = WorkerArgs(
        study.study_name,
        ref.url,
        ref.heartbeat_s,
        str(Path(workdir).resolve()),
        tracking_uri,
        max_trials=max_trials,
        archive=str(Path(archive).resolve()) if archive is not None else None,
    )
    t0 = time.perf_counter()
    try:
        codes = run_workers(args, workers, tracker)
    except KeyboardInterrupt:  # the workers are stopped: no run of theirs stays RUNNING
        with interrupts.deferred():
            try:
                kill_orphan_runs(study, ref, tracker or make_tracker(Path(workdir), tracking_uri))
            except Exception as e:  # the interrupt is what the command reports
                print(f"warning: runs left RUNNING: {redact(str(e))[:300]}", flush=True)
        raise
    return codes, time.perf_counter() - t0
