"""`bench reproduce`'s engine: a paper table's cells as an Optuna grid study on the sweeps' storage.

The study. `GridSampler({"cell": [cell keys]})` over the table's cells (bench/reproduce.py), on
the storage `bench sweep` uses (a journal file on one machine, PostgreSQL across machines). The
parent enqueues every cell that is not finished yet once, as a WAITING trial with its cell
fixed; workers (sweeps.worker.work, the loop `bench sweep` runs) claim trials with the atomic
WAITING → RUNNING pop, so any number of workers on any number of machines run each cell once.
(GridSampler alone would hand a point another worker is running to a second one as soon as no
unvisited point is left; the queue is what keeps two machines off one cell.) The study names
its trial runner (sweeps.worker.RUNNER_ATTR = "sweeps.grid:cell_runner") and holds its cells, so
`bench reproduce --worker --study S --storage URL` on another machine needs nothing else.

A trial is a cell: `pipeline.run` (kind run) or `pipeline.run_label` (kind label) with the
cell's method, task, seed and demo count, tracked as an ordinary `run`/`label` MLflow run (the
report reads it like any other), a child of the study's parent run (kind `reproduce`), through
sweeps.worker.run_claimed as every sweep trial is. A trial's value is the cell's wall time in
seconds: a grid has nothing to optimise.

Skip-if-finished. The tracking store records what is done: the parent enqueues only cells
without a FINISHED run of the same identity (bench.reproduce.finished_cells: config_id, never
the commit), and a worker checks again when it claims one (another machine may have finished
it, or be running it, meanwhile); such a trial completes without a run (user attr `skipped`).

Resume. Rerun the same command: finished cells are skipped, and a trial left RUNNING by a dead
worker is failed (its MLflow run marked KILLED) and its cell queued again. Dead is a heartbeat
that stopped (RDB storage: Optuna fails the trial), or, on the journal (one machine), a worker
process that no longer exists (trial user attr `worker` = host:pid). SIGINT/SIGTERM requeue
their trial themselves (sweeps.worker.run_claimed). A run cell with a KILLED or FAILED run of
its own identity in the store continues that attempt's policy training from its last
checkpoint (`bench run --resume`: the same final weights as a run never stopped, the trainer's
contract; a training that had finished is only evaluated again) instead of training anew
over its checkpoint; a first attempt trains from scratch.

Shared work. The demo sets of the cells (every (task, size), largest first, so that the smaller
ones are cut from them, nested) and the evaluation seeds of run cells are made before any
worker starts, by the parent and by every joining machine (`prepare`); labels several cells
share are made once, under a file lock (bench.pipeline.label_stage).
"""

from __future__ import annotations

import datetime
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import optuna
from optuna.trial import TrialState

from bench import interrupts
from bench.errors import BenchError
from bench.reproduce import (
    Cell,
    Estimate,
    demo_sets,
    estimate,
    expand,
    finished_cells,
    get_table,
    queue_order,
    registered_policies,
    seed_matters,
    unmigrated,
)
from bench.tracking import RUN_FAILED, RUN_FINISHED, RUN_KILLED, RunRecord, Tracker, make_tracker
from sweeps.study import StorageRef, create_or_load, load, parent_guard, parent_run, summary
from sweeps.worker import (
    RUNNER_ATTR,
    RunOne,
    TrialResult,
    TrialTracker,
    alive,
    launch,
    run_claimed,
    worker_id,
)

PARAM = "cell"  # the grid's one parameter: a cell's key
RUNNER = "sweeps.grid:cell_runner"


@dataclass(frozen=True)
class GridSettings:
    """A table's cells at one profile: what the study runs (stored in its user attributes)."""

    table: int
    profile: str
    cells: tuple[Cell, ...]

    def keys(self) -> list[str]:
        return [c.key for c in self.cells]

    def cell(self, key: str) -> Cell:
        for c in self.cells:
            if c.key == key:
                return c
        raise BenchError(f"cell {key!r} is not in table {self.table}'s grid")

    def default_study_name(self) -> str:
        from bench.labelling import config_hash

        return f"table{self.table}-{self.profile}-{config_hash(self.keys())[:8]}"

    # -- the study plan (sweeps.study.Plan): how the one engine creates, loads and tags it

    ATTR: ClassVar[str] = "grid"
    COMMAND: ClassVar[str] = "bench reproduce"

    def to_attrs(self) -> dict[str, Any]:
        grid = {"table": self.table, "profile": self.profile}
        return {"grid": grid | {"cells": [c.to_dict() for c in self.cells]}, RUNNER_ATTR: RUNNER}

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> GridSettings:
        if "grid" not in attrs:
            raise BenchError("this study was not created by `bench reproduce` (no grid attribute)")
        g = attrs["grid"]
        cells = tuple(Cell.from_dict(c, g["profile"]) for c in g["cells"])
        return cls(g["table"], g["profile"], cells)

    def study_options(self, sampler_seed: int | None = None) -> dict[str, Any]:
        # the value is the cell's wall time: nothing is optimised; the sampler keeps the grid
        return {"direction": "minimize", "sampler": QueueGridSampler({PARAM: self.keys()}, seed=0)}

    def mismatch(self, stored: GridSettings) -> str:
        if stored == self:
            return ""
        return "other cells (another table, profile, seeds, tasks or methods)"

    def parent(self) -> tuple[str, dict[str, str], dict[str, Any]]:
        tags = {"table": str(self.table), "profile": self.profile, "cells": str(len(self.cells))}
        return "reproduce", tags, {}


def settings_for(
    table: int,
    profile: str,
    seeds: int = 3,
    tasks: list[str] | None = None,
    methods: list[str] | None = None,
) -> GridSettings:
    """The grid of paper table `table` (bench.reproduce.expand; bad names: BenchError)."""
    from bench.profiles import get_profile

    cells = expand(get_table(table), profile, seeds, tasks, methods)
    return GridSettings(table, get_profile(profile).name, tuple(cells))


# ---- the study ------------------------------------------------------------------------------


class QueueGridSampler(optuna.samplers.GridSampler):
    """GridSampler over the cells, for a grid whose points are queued rather than asked: each
    cell is enqueued once with its `grid_id` and `search_space` (GridSampler's own bookkeeping,
    so `is_exhausted` and visited points hold), and workers pop the queue. `after_trial` does not
    call `Study.stop()` as GridSampler's does once every point ran: outside `optimize()` that
    raises, and here the empty queue is what ends a worker."""

    def queued_trial(self, key: str) -> optuna.trial.FrozenTrial:
        """A WAITING trial of the cell `key` (what `enqueue_trial` makes, plus its grid id)."""
        return optuna.trial.create_trial(
            state=TrialState.WAITING,
            system_attrs={
                "fixed_params": {PARAM: key},
                "grid_id": self._all_grids.index((key,)),
                "search_space": self._search_space,
            },
        )

    def after_trial(self, study, trial, state, values) -> None:
        return None


def trial_cell(t: optuna.trial.FrozenTrial) -> str | None:
    """The cell key of a trial: its parameter, or (still WAITING) its fixed parameter."""
    return t.params.get(PARAM) or t.system_attrs.get("fixed_params", {}).get(PARAM)


def _fail_dead(study: optuna.Study, t: optuna.trial.FrozenTrial, tracker: Tracker) -> None:
    """A RUNNING trial whose worker is gone: FAIL in Optuna, its MLflow run (if any) KILLED."""
    study._storage.set_trial_user_attr(t._trial_id, "error", "worker gone (killed)")
    study._storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
    rid = t.user_attrs.get("run_id")
    if rid:
        try:
            tracker.set_tags(rid, {"error": "worker gone (killed)", "state": "FAIL"})
            tracker.end_run(rid, RUN_KILLED)
        except Exception as e:  # a run another store holds: the trial is what counts
            print(f"warning: run {rid}: {str(e)[:200]}", flush=True)


@dataclass
class TopUp:
    finished: dict[Cell, str]  # cells with a FINISHED run before this invocation
    queued: int  # cells already WAITING/RUNNING (another invocation's)
    added: int  # cells enqueued now
    revived: int  # RUNNING trials of dead workers failed and their cells queued again
    own: bool = True  # this invocation owns the grid (False: a joining --worker)


def top_up(study: optuna.Study, settings: GridSettings, ref: StorageRef, tracker: Tracker) -> TopUp:
    """Enqueue every unfinished cell that has no WAITING or live RUNNING trial."""
    if ref.heartbeat:
        optuna.storages.fail_stale_trials(study)
    records = finished_records(tracker, settings)
    check_migrated(records)
    done = finished_cells(settings.cells, records)
    busy: set[str] = set()
    revived = 0
    for t in study.get_trials(deepcopy=False, states=(TrialState.WAITING, TrialState.RUNNING)):
        key = trial_cell(t)
        if t.state == TrialState.RUNNING and not alive(t, ref):
            _fail_dead(study, t, tracker)
            revived += 1
        elif key is not None:
            busy.add(key)
    added = 0
    sampler = settings.study_options()["sampler"]
    todo = [c for c in settings.cells if c not in done and c.key not in busy]
    for c in queue_order(todo, estimate(todo, settings.profile, records).seconds):
        study.add_trial(sampler.queued_trial(c.key))
        added += 1
    return TopUp(done, len(busy), added, revived)


def finished_records(tracker: Tracker, settings: GridSettings) -> list[RunRecord]:
    return tracker.finished_runs({"profile": settings.profile})


def migrate_text(n: int) -> str:
    return (
        f"the store holds {n} run(s) with ids from before resolved run specs, which no cell "
        "matches: `bench migrate` (same --workdir / --tracking-uri) gives them theirs"
    )


def check_migrated(records: list[RunRecord]) -> None:
    """Refuse to queue cells while older runs are unmigrated: their cells would run again."""
    n = unmigrated(records)
    if n:
        raise BenchError(migrate_text(n) + " (otherwise their cells would run again)")


# ---- a cell as a trial ------------------------------------------------------------------------


class CellTracker(TrialTracker):
    """TrialTracker that also records the cell's run id on the trial (so that a resume can mark
    the run of a killed worker)."""

    def __init__(self, trial: optuna.Trial, *args: Any, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.trial = trial

    def start_run(self, name, tags=None, parent_run_id=None) -> str:
        with interrupts.deferred():
            first = self.run_id is None
            rid = super().start_run(name, tags, parent_run_id)
            if first:
                self.trial.set_user_attr("run_id", rid)
        return rid


def _where(cell: Cell) -> dict[str, str]:
    """The tags that narrow a store query to `cell`'s runs (finished_cells matches the rest)."""
    return dict(method=cell.method, task=cell.task, profile=cell.profile, seed=str(cell.seed))


def _skip_reason(trial: optuna.Trial, cell: Cell, tracker: Tracker, ref: StorageRef) -> str:
    """Why a claimed cell needs no run: a FINISHED run of it, or another live trial on it."""
    done = finished_cells([cell], tracker.finished_runs(_where(cell)))
    if done:
        return f"finished run {done[cell]}"
    for t in trial.study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if t.number != trial.number and trial_cell(t) == cell.key and alive(t, ref):
            return f"running in trial {t.number}"
    return ""


def _earlier_attempt(cell: Cell, tracker: Tracker) -> str | None:
    """The run id of a KILLED or FAILED run of `cell` (its identity, as a finished one's), if
    the store has one: a run cell then resumes that attempt's training (module doc, Resume)."""
    for status in (RUN_KILLED, RUN_FAILED):
        hit = finished_cells([cell], tracker.find_runs(_where(cell), status))
        if hit:
            return hit[cell]
    return None


def _execute(cell: Cell, workdir: Path, parent: str | None, resume: bool = False):
    """The cell's pipeline call through the trial's tracker (a run cell's training continued
    from its checkpoint with `resume`); returns its wall time (s)."""
    from bench import pipeline

    def execute(tt: TrialTracker) -> float:
        if cell.policy not in registered_policies():
            raise BenchError(f"policy {cell.policy!r} is not registered")
        t0 = time.perf_counter()
        kw: dict[str, Any] = dict(
            workdir=workdir, tracker=tt, parent_run_id=parent, progress=False, kind=cell.kind
        )
        if cell.kind == "label":
            pipeline.run_label(cell.spec, **kw)
        else:
            pipeline.run(cell.spec, resume=resume, **kw)
        return time.perf_counter() - t0

    return execute


def run_cell(
    trial: optuna.Trial,
    settings: GridSettings,
    ref: StorageRef,
    workdir: Path,
    tracker: Tracker,
    parent: str | None,
    extra_tags: dict[str, str] | None = None,
) -> TrialResult:
    """Run one claimed cell (or skip it: `_skip_reason`) to a terminal trial state."""
    cell = settings.cell(trial.suggest_categorical(PARAM, settings.keys()))
    trial.set_user_attr("worker", worker_id())
    why = _skip_reason(trial, cell, tracker, ref)
    if why:
        trial.set_user_attr("skipped", why)
        trial.study.tell(trial, 0.0)
        return TrialResult(trial.number, TrialState.COMPLETE, 0.0, 0.0, "", dict(trial.params))
    tags = {
        "trial": str(trial.number),
        "study": trial.study.study_name,
        "cell": cell.key,
        **(extra_tags or {}),
    }
    earlier = _earlier_attempt(cell, tracker) if cell.kind == "run" else None
    if earlier:
        trial.set_user_attr("resumes", earlier)
    tt = CellTracker(trial, tracker, parent, tags)
    return run_claimed(trial, _execute(cell, workdir, parent, bool(earlier)), tt, kind=cell.kind)


def cell_runner(name: str, ref: StorageRef) -> tuple[optuna.Study, RunOne]:
    """sweeps.worker.study_runner's hook for grid studies (named in their RUNNER_ATTR)."""
    study, settings = load(name, ref, GridSettings)

    def run_one(trial, workdir, tracker, parent, tags):
        return run_cell(trial, settings, ref, workdir, tracker, parent, dict(tags))

    return study, run_one


# ---- the parent: demos, parent run, workers, progress ------------------------------------------


def prepare(settings: GridSettings, workdir: Path, progress: bool = True) -> None:
    """What several cells share, made before any worker starts: every demo set the cells use
    (largest first: the smaller are cut from it, nested) and, for run cells, each task's
    evaluation seeds (unseen seeds are drawn like the demos, a plan per seed; cached)."""
    from bench.demos import eval_seed_list
    from bench.pipeline import demos_stage
    from bench.profiles import get_profile
    from bench.spec import DemoSetRef
    from bench.tasks import get_task

    prof = get_profile(settings.profile)
    for task_name, n in demo_sets(settings.cells, settings.profile):
        demos_stage(DemoSetRef.of(get_task(task_name), prof, n), workdir, progress=progress)
    ev = prof.eval
    for name in dict.fromkeys(c.task for c in settings.cells if c.kind == "run"):
        t = get_task(name)
        for split in (s for s in t.splits if s != "seen"):
            eval_seed_list(
                t, split, ev.episodes_unseen, ev.seed_filter, workdir, ev.num_workers, progress
            )


class Progress(threading.Thread):
    """A progress bar over the grid's cells, polling the study (its own storage handle)."""

    def __init__(self, ref: StorageRef, name: str, total: int, done: int, since: datetime.datetime):
        super().__init__(daemon=True)
        self.ref, self.name, self.total, self.done0, self.since = ref, name, total, done, since
        self.interval = 2.0
        self._halt = threading.Event()

    def counts(self, study: optuna.Study) -> tuple[int, int]:
        """(cells done, cells failed): `done` before plus the cells of trials finished since."""
        ok, bad = _finished_since(study, self.since)
        return self.done0 + len(ok), len(set(bad) - set(ok))

    def run(self) -> None:
        from bench.progress import progress_bar

        study = optuna.load_study(study_name=self.name, storage=self.ref.open())
        kept = "finished cells are tracked; the same command resumes the rest"
        with progress_bar(self.total, "cells", initial=self.done0, unit="cell", kept=kept) as bar:
            while True:
                done, failed = self.counts(study)
                bar.update(done - bar.n)
                bar.set_postfix(failed=failed, refresh=True)
                if self._halt.wait(self.interval):
                    done, failed = self.counts(study)
                    bar.update(done - bar.n)
                    return

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=10)


@dataclass
class GridReport:
    study: str
    storage: str  # redacted
    cells: int
    finished_before: int
    added: int
    revived: int
    seconds: float
    ran: list[str] = field(default_factory=list)  # cell keys run now
    skipped: list[str] = field(default_factory=list)  # claimed, but finished or running elsewhere
    failed: dict[str, str] = field(default_factory=dict)  # cell key -> error
    exit_codes: list[int] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)

    def summary(self) -> str:
        fail = f", {len(self.failed)} FAILED" if self.failed else ""
        return (
            f"study {self.study}: {self.cells} cells; {self.finished_before} finished before "
            f"(skipped), {len(self.ran)} run now, {len(self.skipped)} skipped when claimed{fail} "
            f"in {self.seconds:.0f} s"
            + (f"; {self.revived} trial(s) of dead workers queued again" if self.revived else "")
        )


def _finished_since(
    study: optuna.Study, since: datetime.datetime
) -> tuple[dict[str, optuna.trial.FrozenTrial], dict[str, str]]:
    """Trials finished since `since` (by any worker): COMPLETE ones by cell, FAILed cells' errors."""
    ok: dict[str, optuna.trial.FrozenTrial] = {}
    bad: dict[str, str] = {}
    for t in study.get_trials(deepcopy=False):
        if not t.state.is_finished() or t.datetime_complete is None or t.datetime_complete < since:
            continue
        key = trial_cell(t) or f"trial {t.number}"
        if t.state == TrialState.COMPLETE:
            ok[key] = t
        else:
            bad[key] = str(t.user_attrs.get("error", t.state.name))[:300]
    return ok, bad


def _outcome(study: optuna.Study, since: datetime.datetime, rep: GridReport) -> GridReport:
    ok, bad = _finished_since(study, since)
    for key, t in ok.items():
        (rep.skipped if t.user_attrs.get("skipped") else rep.ran).append(key)
    rep.failed = {k: e for k, e in bad.items() if k not in ok}  # retried, then finished: not failed
    rep.counts = summary(study)
    return rep


def _drive(
    study: optuna.Study,
    settings: GridSettings,
    ref: StorageRef,
    workers: int,
    workdir: Path,
    tracking_uri: str | None,
    tracker: Tracker,
    top: TopUp,
    progress: bool,
    archive: Path | None = None,
) -> GridReport:
    prepare(settings, workdir, progress)  # once, before any worker starts
    since = datetime.datetime.now()  # optuna's datetime_complete: naive local time
    queued = study.get_trials(deepcopy=False, states=(TrialState.WAITING, TrialState.RUNNING))
    total, done = (len(settings.cells), len(top.finished)) if top.own else (len(queued), 0)
    bar = Progress(ref, study.study_name, total, done, since) if progress else None
    if bar is not None:
        bar.start()
    waiting = any(t.state == TrialState.WAITING for t in queued)
    try:
        codes, secs = (
            launch(study, ref, workers, workdir, tracking_uri, tracker, archive=archive)
            if waiting
            else ([], 0.0)
        )
    finally:
        if bar is not None:
            bar.stop()
    rep = GridReport(
        study.study_name,
        ref.shown,
        len(settings.cells),
        len(top.finished),
        top.added,
        top.revived,
        secs,
        exit_codes=codes,
    )
    return _outcome(study, since, rep)


def run_grid(
    settings: GridSettings,
    ref: StorageRef,
    *,
    workers: int = 1,
    study_name: str | None = None,
    workdir: Path,
    tracking_uri: str | None = None,
    tracker: Tracker | None = None,
    progress: bool = True,
    archive: Path | None = None,
) -> GridReport:
    """Create or resume the table's grid study, queue its unfinished cells, run the workers
    (`archive`: each finished cell's run is exported there as it finishes)."""
    if workers < 1:
        raise BenchError(f"--workers must be >= 1, got {workers}")
    workdir = Path(workdir)
    tracker = tracker if tracker is not None else make_tracker(workdir, tracking_uri)
    study = create_or_load(settings, ref, study_name)
    parent = parent_run(study, settings, ref, tracker)
    with parent_guard(tracker, parent):
        top = top_up(study, settings, ref, tracker)
        rep = _drive(
            study, settings, ref, workers, workdir, tracking_uri, tracker, top, progress, archive
        )
    tracker.log_metrics(
        parent,
        {
            "reproduce/cells": rep.cells,
            "reproduce/finished_before": rep.finished_before,
            "reproduce/ran": len(rep.ran),
            "reproduce/failed": len(rep.failed),
            "reproduce/seconds": rep.seconds,
        },
    )
    tracker.end_run(parent, RUN_FINISHED)
    return rep


def join_grid(
    name: str,
    ref: StorageRef,
    *,
    workers: int = 1,
    workdir: Path,
    tracking_uri: str | None = None,
    tracker: Tracker | None = None,
    progress: bool = True,
    archive: Path | None = None,
) -> GridReport:
    """`bench reproduce --worker`: run workers on an existing grid's queued cells (adds none;
    `archive`: each cell they finish is exported there as it finishes, as the parent's are)."""
    study, settings = load(name, ref, GridSettings)
    workdir = Path(workdir)
    tracker = tracker if tracker is not None else make_tracker(workdir, tracking_uri)
    none = TopUp({}, 0, 0, 0, own=False)
    return _drive(
        study, settings, ref, workers, workdir, tracking_uri, tracker, none, progress, archive
    )


# ---- --dry-run ----------------------------------------------------------------------------------


def read_records(workdir: Path, tracking_uri: str | None, profile: str) -> list[RunRecord]:
    """FINISHED runs at `profile` in the store, creating nothing (no store: none)."""
    from bench.tracking import default_tracking_uri

    uri = tracking_uri or default_tracking_uri(Path(workdir))
    if uri == "none" or (uri.startswith("sqlite:///") and not Path(uri[10:]).exists()):
        return []
    return make_tracker(Path(workdir), uri).finished_runs({"profile": profile})


def missing_demo_sets(settings: GridSettings, workdir: Path) -> list[tuple[str, int]]:
    """The cells' demo sets that neither exist nor can be cut from a larger existing set."""
    from bench.demos import existing_demo_sets
    from bench.profiles import get_profile
    from bench.tasks import get_task

    profile = get_profile(settings.profile)
    out = []
    made: dict[str, int] = {}
    for task, n in demo_sets(settings.cells, settings.profile):
        t = get_task(task).for_profile(profile)
        have = [int(f.name[1:].split("-", 1)[0]) for f in existing_demo_sets(t, workdir)]
        if not any(h >= n for h in have) and made.get(task, 0) < n:
            out.append((task, n))
            made[task] = max(made.get(task, 0), n)  # the largest made first; the rest is cut
    return [(t, n) for t, n in out if n == made[t]]


@dataclass
class Plan:
    """What `--dry-run` prints: the cells by group, what is finished, the estimated wall time."""

    settings: GridSettings
    finished: dict[Cell, str]
    estimate: Estimate
    missing_demos: list[tuple[str, int]]
    study: str
    storage: str
    workers: int
    unmigrated: int = 0

    def lines(self) -> list[str]:
        from tabulate import tabulate

        from bench.profiles import get_profile

        s, spec = self.settings, get_table(self.settings.table)
        todo = [c for c in s.cells if c not in self.finished]
        kind = "full runs" if spec.kind == "run" else "label-only runs"
        seeds = sorted({c.seed for c in s.cells})
        head = [
            f"Table {spec.number} — {spec.title}; profile {s.profile}; seeds "
            f"{_ranges(seeds)}" + (f"; {spec.note}" if spec.note else ""),
            f"{len(s.cells)} cells ({kind}): {len(self.finished)} finished in the tracking store "
            f"(skipped), {len(todo)} to run; study {self.study} in {self.storage}",
        ]
        if spec.demo_sizes:
            head.append(f"training-set sizes: {spec.sizes_text(s.profile)}")
        n0 = get_profile(s.profile).num_demos
        rows = []
        for (kd, pol, _, task, n), cells in _groups(s.cells).items():
            left = next((c for c in cells if c not in self.finished), None)
            sec = self.estimate.seconds.get(left) if left else None
            cost = "-" if left is None else ("?" if sec is None else f"{sec:.0f}")
            src = self.estimate.source.get(left, "") if left else "finished: skipped"
            rows.append(
                [
                    kd,
                    pol,
                    _method_text(cells[0]),
                    task,
                    n or n0,
                    _ranges([c.seed for c in cells]),
                    f"{sum(c in self.finished for c in cells)}/{len(cells)}",
                    cost,
                    src,
                ]
            )
        hdr = ["kind", "policy", "method", "task", "demos", "seeds", "done", "s/cell", "cost from"]
        body = tabulate(rows, headers=hdr).splitlines()
        one = sorted({c.method for c in s.cells if spec.kind == "label"} - _seeded(s))
        tail = []
        if one:
            tail.append(
                "one label cell (first seed) for labellers whose labels do not depend on the "
                f"seed: {', '.join(one)}"
            )
        demos = ", ".join(f"{t} n{n}" for t, n in self.missing_demos) or "none (all present)"
        tail.append(f"demo sets to generate: {demos}")
        if self.unmigrated:
            tail.append(f"note: {migrate_text(self.unmigrated)}")
        tail.append(self._wall_text(todo))
        return head + body + tail

    def _wall_text(self, todo: list[Cell]) -> str:
        est = self.estimate
        unknown = [c for c in todo if est.seconds.get(c) is None]
        if todo and len(unknown) == len(todo):
            return (
                f"estimated wall time: unknown (no measured cost of these cells at "
                f"{self.settings.profile}; a run of one cell there gives one)"
            )
        ws = sorted({1, 2, self.workers})  # the one- and two-worker times, and the asked one
        walls = ", ".join(f"{w} worker{'s' if w > 1 else ''} {_minutes(est.wall(w))}" for w in ws)
        extra = (
            [f"demos {_minutes(est.demo_seconds)} ({est.demo_note})"] if est.demo_seconds else []
        )
        extra.append("cells queued seed by seed, the longest first; a worker per core assumed")
        text = f"estimated wall time: {walls} ({'; '.join(extra)})"
        if unknown:
            text += (
                f"; {len(unknown)} cell(s) with no known cost at {self.settings.profile} left out"
            )
        return text


def _method_text(cell: Cell) -> str:
    """'uniform (control)', 'llm_clip (stub)': the listing marks what the reports mark."""
    lab = cell.spec.labeller
    marks = [w for w, on in (("control", lab.control), ("stub", lab.stub)) if on] if lab else []
    return f"{cell.method} ({', '.join(marks)})" if marks else cell.method


def _seeded(settings: GridSettings) -> set[str]:
    labellers = {c.method: c.spec.labeller for c in settings.cells}
    return {m for m, lab in labellers.items() if seed_matters(lab)}


def _groups(cells: tuple[Cell, ...]) -> dict[tuple, list[Cell]]:
    out: dict[tuple, list[Cell]] = {}
    for c in cells:
        out.setdefault((c.kind, c.policy, c.method, c.task, c.num_demos), []).append(c)
    return out


def _ranges(xs: list[int]) -> str:
    xs = sorted(set(xs))
    if len(xs) > 2 and xs == list(range(xs[0], xs[-1] + 1)):
        return f"{xs[0]}-{xs[-1]}"
    return ",".join(map(str, xs))


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.0f} s"


def plan(
    settings: GridSettings,
    ref: StorageRef,
    *,
    workers: int,
    workdir: Path,
    tracking_uri: str | None = None,
    study_name: str | None = None,
) -> Plan:
    """`--dry-run`: the cells, which are finished, and the estimate; creates nothing."""
    records = read_records(workdir, tracking_uri, settings.profile)
    old = unmigrated(records)
    done = finished_cells(settings.cells, records)
    todo = [c for c in settings.cells if c not in done]
    missing = missing_demo_sets(settings, workdir)
    est = estimate(todo or list(settings.cells), settings.profile, records, missing)
    return Plan(
        settings,
        done,
        est,
        missing,
        study_name or settings.default_study_name(),
        ref.shown,
        workers,
        old,
    )
