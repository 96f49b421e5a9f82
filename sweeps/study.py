"""Studies: storage, sampler and pruner, the trial budget, and the study's MLflow parent run.

Storage. Default `JournalStorage(JournalFileBackend(<workdir>/optuna.journal))`: safe for several
processes on one machine, no server. An URL (`postgresql://…`, `mysql://…`, `sqlite:///…`) uses
`RDBStorage` with `pool_pre_ping` (dropped connections are replaced) and a heartbeat: a worker
that dies leaves a RUNNING trial whose heartbeat stops; the next worker to look fails it and
`RetryHeartbeatStaleTrialCallback` (optuna >= 4.9; `RetryFailedTrialCallback` before) enqueues a
retry with the same parameters (at most twice). `postgresql://` opens with whichever of psycopg 3
and psycopg2 is installed (`rdb_url`); a missing driver and a server that cannot be reached are
two different one-line errors (`storage_error`).

Budget. `--trials N` is the study's *total*: the parent enqueues WAITING trials until the study
holds N (retried copies of heartbeat-failed trials do not count twice), and workers only ever
pop WAITING trials (an atomic WAITING -> RUNNING transition in both storages), never create
new ones. So W workers finish exactly N trials, and re-running with a larger N adds the
difference.

Everything a worker needs to know about the study (method, policy, task, objective, profile,
seed, fixed overrides, the MLflow parent run) lives in the study's user attributes, so
`bench sweep --worker --study NAME --storage URL` needs nothing else.
"""

from __future__ import annotations

import contextlib
import importlib.util
import warnings
from collections.abc import Callable, Iterator, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

import optuna
from optuna.trial import TrialState

from bench.errors import BenchError
from bench.policies.registry import DEFAULT_POLICY
from bench.tracking import RUN_KILLED, Tracker, redact
from sweeps.objectives import get_objective

FINISHED = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.FAIL)
SAMPLERS = ("tpe", "random")
DEFAULT_HEARTBEAT_S = 60


@dataclass(frozen=True)
class SweepSettings:
    """What a study tunes; stored in the study's user attributes (no credentials in here)."""

    method: str
    task: str
    objective: str = "his"
    profile: str = "quick"
    seed: int = 0  # labeller + trainer seed of every trial (--best --rerun-seeds uses others)
    sampler: str = "tpe"
    sampler_seed: int = 0
    fixed: dict[str, Any] = field(default_factory=dict)  # --set: labeller overrides of every trial
    fixed_train: dict[str, Any] = field(default_factory=dict)  # --train: trainer overrides
    demos: str | None = None  # --demos: a shared demo file every trial uses (absolute path)
    policy: str = DEFAULT_POLICY  # --policy: trained in every success trial (studies made
    # before the registry have no such attribute: they tuned CoTPC)

    def default_study_name(self) -> str:
        """<method>-<task>-<objective>-<profile>, prefixed with the policy unless it is cotpc."""
        prefix = "" if self.policy == DEFAULT_POLICY else f"{self.policy}-"
        return f"{prefix}{self.method}-{self.task}-{self.objective}-{self.profile}"

    # -- the study plan (`Plan`): how the one engine creates, loads and tags this study

    ATTR: ClassVar[str] = "settings"  # the user attribute that holds these settings
    COMMAND: ClassVar[str] = "bench sweep"

    def to_attrs(self) -> dict[str, Any]:
        return {"settings": asdict(self)}

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> SweepSettings:
        if "settings" not in attrs:
            raise BenchError("this study was not created by `bench sweep` (no settings attribute)")
        return cls(**attrs["settings"])

    def study_options(self, sampler_seed: int | None = None) -> dict[str, Any]:
        """optuna.create_study's direction, sampler and pruner for this study."""
        seed = self.sampler_seed if sampler_seed is None else sampler_seed
        return {
            "direction": get_objective(self.objective).direction,
            "sampler": make_sampler(self.sampler, seed),
            "pruner": make_pruner(),
        }

    def mismatch(self, stored: SweepSettings) -> str:
        """Why a stored study with `stored` settings is not this one ("" if it is)."""
        diff = {
            k: (v, getattr(self, k)) for k, v in asdict(stored).items() if getattr(self, k) != v
        }
        return ", ".join(f"{k}: {a!r} (stored) vs {b!r}" for k, (a, b) in diff.items())

    def parent(self) -> tuple[str, dict[str, str], dict[str, Any]]:
        """The parent run's kind, tags and params."""
        obj = get_objective(self.objective)
        tags = {
            "sampler": self.sampler,
            "pruner": "median",
            "objective": obj.name,
            "direction": obj.direction,
            "method": self.method,
            "policy": self.policy,
            "task": self.task,
            "profile": self.profile,
            "seed": str(self.seed),
        }
        fixed = self.fixed or self.fixed_train
        params = (
            {"fixed": self.fixed, "fixed_train": self.fixed_train} if fixed else {"fixed": "none"}
        )
        return "sweep", tags, params


class Plan(Protocol):
    """What the one study engine (`create_or_load`, `load`, `parent_run`; the driver's
    `drive`) needs of a study's settings: `SweepSettings` (`bench sweep`: a search over
    configurations) and sweeps.grid.GridSettings (`bench reproduce`: a table's cells)."""

    ATTR: ClassVar[str]
    COMMAND: ClassVar[str]

    def to_attrs(self) -> dict[str, Any]: ...
    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> Any: ...
    def default_study_name(self) -> str: ...
    def study_options(self, sampler_seed: int | None = None) -> dict[str, Any]: ...
    def mismatch(self, stored: Any) -> str: ...
    def parent(self) -> tuple[str, dict[str, str], dict[str, Any]]: ...


# ---- storage ------------------------------------------------------------------------------


@dataclass(frozen=True)
class StorageRef:
    """Where a study lives: `url` is passed to workers (may hold a password; never logged)."""

    url: str  # "journal:<absolute path>" or an SQLAlchemy URL
    heartbeat_s: int = DEFAULT_HEARTBEAT_S

    @property
    def kind(self) -> str:
        return (
            "journal"
            if self.url.startswith("journal:")
            else self.url.split(":", 1)[0].split("+")[0]
        )

    @property
    def shown(self) -> str:
        """The URL without its password (for logs, tags and messages)."""
        return redact(self.url)

    def open(self) -> optuna.storages.BaseStorage:
        if self.kind == "journal":
            from optuna.storages.journal import JournalFileBackend, JournalStorage

            path = Path(self.url[len("journal:") :])
            path.parent.mkdir(parents=True, exist_ok=True)
            return JournalStorage(JournalFileBackend(str(path)))
        retry_cls = getattr(
            optuna.storages, "RetryHeartbeatStaleTrialCallback", None
        )  # optuna >= 4.9
        if retry_cls is not None:
            retry = {"heartbeat_stale_trial_callback": retry_cls(max_retry=2)}
        else:
            retry = {"failed_trial_callback": optuna.storages.RetryFailedTrialCallback(max_retry=2)}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                return optuna.storages.RDBStorage(
                    rdb_url(self.url),
                    engine_kwargs={"pool_pre_ping": True},
                    heartbeat_interval=self.heartbeat_s,
                    grace_period=2 * self.heartbeat_s,
                    **retry,
                )
        except Exception as e:  # one line, no password
            raise BenchError(storage_error(self.shown, e)) from None

    @property
    def heartbeat(self) -> bool:
        return self.kind != "journal"


def _importable(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def rdb_url(url: str, importable: Callable[[str], bool] | None = None) -> str:
    """The SQLAlchemy URL to open for `url`, with a PostgreSQL driver that is installed.

    `postgresql://user:pass@host/db` (the documented form) names SQLAlchemy's *default*
    PostgreSQL driver: psycopg2 up to SQLAlchemy 2.0, psycopg (3) from 2.1. The `[postgres]` extra
    installs psycopg2, so where psycopg 3 is not importable but psycopg2 is, the URL is opened as
    `postgresql+psycopg2://`. A URL that names its driver (`postgresql+psycopg://`, ...) is kept.
    `importable(module)` says whether a module can be imported (tests pass their own).
    """
    have = importable or _importable
    scheme, sep, rest = url.partition("://")
    if sep and scheme == "postgresql" and not have("psycopg") and have("psycopg2"):
        return f"postgresql+psycopg2://{rest}"
    return url


def storage_error(shown: str, e: BaseException) -> str:
    """One line for a storage that would not open: a missing driver, an unknown dialect, a bad URL
    or a server that cannot be reached (down, wrong host, port or password) each read differently.
    `shown` is the redacted URL; the error text is redacted too.
    """
    import sqlalchemy.exc as sa_exc

    first = redact(str(e).splitlines()[0] if str(e) else type(e).__name__)
    if isinstance(e, ImportError):
        cause = e.__cause__ if isinstance(e.__cause__, ImportError) else e
        name = getattr(cause, "name", None) or str(cause)
        hint = (
            "pip install 'keystate-bench[postgres]'"
            if name in ("psycopg", "psycopg2")
            else "install that driver (or use postgresql:// with keystate-bench[postgres])"
        )
        return f"storage {shown}: missing driver {name!r}; {hint}"
    if isinstance(e, sa_exc.NoSuchModuleError):
        return f"storage {shown}: unknown database dialect or driver ({first})"
    if isinstance(e, sa_exc.ArgumentError):
        return f"storage {shown}: not a valid database URL ({first})"
    if isinstance(e, sa_exc.OperationalError | sa_exc.InterfaceError | OSError):
        return f"cannot connect to storage {shown}: {first}"
    return f"cannot open storage {shown}: {first}"


def resolve_storage(
    storage: str | None, workdir: Path, heartbeat_s: int = DEFAULT_HEARTBEAT_S
) -> StorageRef:
    """--storage value -> StorageRef. None: the journal file under the workdir; a path or
    `journal:PATH`: that journal file (absent, empty or a journal: bench.validate.journal_file);
    anything with `://`: an RDB URL."""
    from bench.validate import journal_file, sqlite_file

    if "://" in (storage or ""):
        if str(storage).startswith("sqlite:"):
            sqlite_file(str(storage), f"--storage {storage}")
        return StorageRef(str(storage), heartbeat_s)
    if not storage:
        path, opt = Path(workdir) / "optuna.journal", "the workdir's journal"
    else:
        path, opt = Path(storage.removeprefix("journal:")), "--storage"
    journal_file(path, opt)  # never append to a file that is not a journal
    return StorageRef(f"journal:{path.resolve()}", heartbeat_s)


# ---- sampler, pruner ----------------------------------------------------------------------


def make_sampler(name: str, seed: int | None) -> optuna.samplers.BaseSampler:
    """TPE with the constant liar (running trials count as bad, so parallel workers spread out)."""
    if name == "tpe":
        warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
        return optuna.samplers.TPESampler(seed=seed, constant_liar=True, n_startup_trials=5)
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    raise BenchError(f"unknown sampler {name!r}; valid: {', '.join(SAMPLERS)}")


def make_pruner() -> optuna.pruners.BasePruner:
    """Median rule: robust to a noisy mean, needs no instance structure (Wilcoxon would)."""
    return optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=0)


def worker_sampler_seed(settings: SweepSettings, worker: int, n_trials_seen: int) -> int:
    """Distinct per worker and per invocation, reproducible from (sampler_seed, worker, trials)."""
    return (settings.sampler_seed * 1_000_003 + worker * 7919 + n_trials_seen) % (2**31)


# ---- study --------------------------------------------------------------------------------


def create_or_load(plan: Plan, ref: StorageRef, name: str | None = None) -> optuna.Study:
    """Create the study of `plan` (or load it, checking that it holds the same plan)."""
    name = name or plan.default_study_name()
    study = optuna.create_study(
        study_name=name, storage=ref.open(), load_if_exists=True, **plan.study_options()
    )
    attrs = study.user_attrs
    if plan.ATTR in attrs:
        why = plan.mismatch(type(plan).from_attrs(attrs))
        if why:
            raise BenchError(
                f"study {name!r} already exists with other settings: {why}; use another --study name"
            )
    elif attrs:
        raise BenchError(f"study {name!r} exists and was not made by `{plan.COMMAND}`")
    else:
        for k, v in plan.to_attrs().items():
            study.set_user_attr(k, v)
    return study


def load(
    name: str, ref: StorageRef, kind: type[Plan] | None = None, sampler_seed: int | None = None
) -> tuple[optuna.Study, Any]:
    """The study `name` and its plan (`kind`: SweepSettings unless given), its sampler seeded
    with `sampler_seed` (a worker's own) where given."""
    storage = ref.open()
    try:
        study = optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        names = [s.study_name for s in optuna.get_all_study_summaries(storage)]
        raise BenchError(
            f"no study {name!r} in {ref.shown}; studies there: {', '.join(names) or 'none'}"
        ) from None
    plan = (kind or SweepSettings).from_attrs(study.user_attrs)
    opts = plan.study_options(sampler_seed)
    study.sampler, study.pruner = opts["sampler"], opts.get("pruner", study.pruner)
    return study, plan


def counted_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """Trials that count toward the budget: all, minus originals that a retry replaced."""
    trials = study.get_trials(deepcopy=False)
    replaced = {n for t in trials for n in t.system_attrs.get("retry_history", [])}
    return [t for t in trials if t.number not in replaced]


def top_up(study: optuna.Study, total: int) -> int:
    """Enqueue WAITING trials until the study holds `total`; returns how many were added."""
    if total < 0:
        raise BenchError(f"--trials must be >= 0, got {total}")
    missing = total - len(counted_trials(study))
    for _ in range(max(0, missing)):
        study.enqueue_trial({}, skip_if_exists=False)
    return max(0, missing)


def pop_waiting(study: optuna.Study) -> int | None:
    """Atomically claim one WAITING trial (-> RUNNING); None when the queue is empty.

    Uses Study._pop_waiting_trial_id (optuna 4.x; the same call `study.ask()` makes) but never
    falls back to creating a trial, which is what keeps the budget exact across workers.
    """
    study._thread_local.cached_all_trials = None  # samplers read fresh trials (as ask() does)
    return study._pop_waiting_trial_id()


def summary(study: optuna.Study) -> dict[str, int]:
    counts = {s.name: 0 for s in TrialState}
    for t in study.get_trials(deepcopy=False):
        counts[t.state.name] += 1
    return counts


# ---- the study's MLflow parent run -----------------------------------------------------------


def parent_run(study: optuna.Study, plan: Plan, ref: StorageRef, tracker: Tracker) -> str:
    """Find (user attr `mlflow_parent_run_id`) or create the study's parent run; tag it."""
    rid = study.user_attrs.get("mlflow_parent_run_id")
    if rid and tracker.run_exists(rid):
        return rid
    kind, tags, params = plan.parent()
    rid = tracker.start_run(f"{kind}-{study.study_name}", {"kind": kind})
    tracker.set_tags(
        rid,
        {"kind": kind, "study": study.study_name, "storage": ref.shown, "storage_kind": ref.kind}
        | tags,
    )
    if params:
        tracker.log_params(rid, params)
    study.set_user_attr("mlflow_parent_run_id", rid)
    return rid


@contextlib.contextmanager
def parent_guard(tracker: Tracker, parent: str | None) -> Iterator[None]:
    """Mark the parent run KILLED (naming why) when driving its study ends in an exception:
    SIGINT/SIGTERM (bench.interrupts) or an error; a rerun of the command reopens it."""
    try:
        yield
    except BaseException as e:
        if parent is not None:
            why = (
                "interrupted (SIGINT/SIGTERM)"
                if isinstance(e, KeyboardInterrupt)
                else type(e).__name__
            )
            tracker.set_tags(parent, {"error": why})
            tracker.end_run(parent, RUN_KILLED)
        raise
