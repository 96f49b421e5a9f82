"""Experiment tracking: the only module that imports mlflow.

`Tracker` is what every stage talks to; `MlflowTracker` writes a real MLflow store (sqlite under
the workdir by default, or a tracking server), `NullTracker` keeps everything in memory for tests.
All runs are addressed by explicit run ids (MlflowClient), never mlflow's thread-local active run,
so sweeps can create child runs with an explicit parent from any process.

Names that reports read (keep in one place):
  tags     method ("none" for a policy without key states), task, profile, seed, kind
           (run|label|sweep|trial|reproduce), policy (bench/policies/; on runs that train one),
           git_commit, git_dirty, data_hash (learners' view of the demos), stub (comma list of
           stub components, "" if none), error; the demo set's identity (bench.demos.SetIdentity): demo_set
           ("<Task>-n<N>"), demo_set_hash, demo_seeds ("0-7,9-57"), demo_format_version,
           demo_file, demo_manifest, demo_manifest_match ("exact/pinned"), demo_missing_seeds,
           demo_gen.{mani_skill,sapien,mplib,sim_backend} (the generating machine's),
           sim.{mani_skill,sapien,mplib,sim_backend} (this run's);
           overrides (canonical JSON of the run's `group.field` overrides, "{}" if none:
           bench/variants.py), config_id and label_id (hashes of the resolved run, never the
           seed) and spec (their scheme's version): bench/spec.py; config_id_v1 (the id a
           migrated run had before: bench/migrate.py);
           cell, trial, study, worker on the runs of `bench reproduce` grid cells (sweeps/grid.py)
  metrics  his, his/key<i>/{mean,median,max}, success_once/<split>[_ci_low|_ci_high],
           success_at_end/<split>, episodes/<split>, concepts/activated, concepts/rate/<k>,
           train/*, time/<stage>_s, demos/{count,reused,manifest_exact,manifest_pinned}
  artifacts labels.json, config.json, spec.json (bench.spec.RunSpec.to_json), episodes.csv,
           demos.json (identity tags + per-trajectory hashes)
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import re
import signal
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from bench import interrupts

RUN_FINISHED, RUN_FAILED, RUN_KILLED, RUN_RUNNING = "FINISHED", "FAILED", "KILLED", "RUNNING"
_CRED = re.compile(r"(?P<scheme>[a-zA-Z][a-zA-Z0-9+.-]*://)(?P<user>[^:/@]+)(:[^@/]*)?@")


def redact(url: str) -> str:
    """Drop the password from a URL: postgresql://u:secret@h/db -> postgresql://u:***@h/db."""
    return _CRED.sub(lambda m: f"{m['scheme']}{m['user']}:***@", url) if url else url


class Tracker(Protocol):
    def start_run(
        self, name: str, tags: Mapping[str, str] | None = None, parent_run_id: str | None = None
    ) -> str: ...
    def log_params(self, run_id: str, params: Mapping[str, Any]) -> None: ...
    def log_metrics(
        self, run_id: str, metrics: Mapping[str, float], step: int | None = None
    ) -> None: ...
    def set_tags(self, run_id: str, tags: Mapping[str, Any]) -> None: ...
    def log_artifact(self, run_id: str, path: str | Path, subdir: str | None = None) -> None: ...
    def log_dict(self, run_id: str, obj: Any, name: str) -> None: ...
    def end_run(self, run_id: str, status: str = RUN_FINISHED) -> None: ...
    def run_exists(self, run_id: str) -> bool: ...
    def finished_runs(self, where: Mapping[str, str] | None = None) -> list[RunRecord]: ...
    def find_runs(
        self, where: Mapping[str, str] | None = None, status: str = RUN_FINISHED
    ) -> list[RunRecord]: ...


@dataclass(frozen=True)
class RunRecord:
    """A FINISHED run as `finished_runs` returns it: its tags, how long it took (s; None
    where the store has no times, e.g. the null tracker) and its metrics' latest values."""

    run_id: str
    tags: dict[str, str]
    seconds: float | None = None
    metrics: dict[str, float] = field(default_factory=dict)


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


@dataclass
class NullRun:
    name: str
    tags: dict[str, str] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, list[tuple[int | None, float]]] = field(default_factory=dict)
    artifacts: dict[str, Any] = field(default_factory=dict)
    parent_run_id: str | None = None
    status: str = RUN_RUNNING


class NullTracker:
    """In-memory tracker for unit tests (and `--tracking none`)."""

    def __init__(self) -> None:
        self.runs: dict[str, NullRun] = {}

    def start_run(self, name, tags=None, parent_run_id=None) -> str:
        run_id = f"null-{len(self.runs)}"
        self.runs[run_id] = NullRun(
            name, {k: str(v) for k, v in (tags or {}).items()}, parent_run_id=parent_run_id
        )
        return run_id

    def log_params(self, run_id, params) -> None:
        self.runs[run_id].params.update(flatten(params))

    def log_metrics(self, run_id, metrics, step=None) -> None:
        for k, v in metrics.items():
            self.runs[run_id].metrics.setdefault(k, []).append((step, float(v)))

    def set_tags(self, run_id, tags) -> None:
        self.runs[run_id].tags.update({k: str(v) for k, v in tags.items()})

    def log_artifact(self, run_id, path, subdir=None) -> None:
        p = Path(path)
        self.runs[run_id].artifacts[f"{subdir + '/' if subdir else ''}{p.name}"] = str(p)

    def log_dict(self, run_id, obj, name) -> None:
        self.runs[run_id].artifacts[name] = obj

    def end_run(self, run_id, status=RUN_FINISHED) -> None:
        self.runs[run_id].status = status

    def run_exists(self, run_id: str) -> bool:
        return run_id in self.runs

    def finished_runs(self, where: Mapping[str, str] | None = None) -> list[RunRecord]:
        """FINISHED runs whose tags equal every `where` item (all finished runs if empty)."""
        return self.find_runs(where)

    def find_runs(self, where=None, status=RUN_FINISHED) -> list[RunRecord]:
        """Runs in `status` (FINISHED, RUNNING, ...) whose tags equal every `where` item."""
        want = dict(where or {})
        return [
            RunRecord(rid, dict(r.tags), metrics={k: h[-1][1] for k, h in r.metrics.items() if h})
            for rid, r in self.runs.items()
            if r.status == status and all(r.tags.get(k) == v for k, v in want.items())
        ]


def _signal_safe(method: Any) -> Any:
    """A store call that a SIGINT/SIGTERM does not cut in half: the signal's KeyboardInterrupt
    is raised once the call returns (bench.interrupts.deferred). A call cut inside SQLAlchemy
    can leave its sqlite transaction open, so that the later writes of every process fail with
    "database is locked": seen in a 2-worker `bench reproduce` stopped by `kill`, where both
    workers then failed to mark their runs KILLED."""

    @functools.wraps(method)
    def call(*args: Any, **kwargs: Any) -> Any:
        with interrupts.deferred():
            return method(*args, **kwargs)

    return call


def default_tracking_uri(workdir: Path) -> str:
    return f"sqlite:///{Path(workdir).resolve() / 'mlflow.db'}"


class MlflowTracker:
    """MLflow implementation; one experiment per task by default."""

    def __init__(
        self,
        tracking_uri: str,
        artifact_root: Path | None = None,
        experiment: str = "keystate-bench",
    ):
        os.environ.setdefault("MLFLOW_ENABLE_ASYNC_LOGGING", "false")
        # MLflow's per-download bars are carriage-return bars: never in a log (bench.progress)
        os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
        os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
        import logging  # noqa: PLC0415

        import mlflow  # noqa: PLC0415  (1-3 s import: keep it here)

        logging.getLogger("mlflow").setLevel(logging.WARNING)  # DB migrations log at INFO on stderr
        logging.getLogger("alembic").setLevel(logging.WARNING)
        # its ERROR log of a failed query prints a traceback for the error it then raises,
        # which the caller reports in one line (sweeps.worker.run_claimed)
        logging.getLogger("mlflow.store.db.utils").setLevel(logging.CRITICAL)
        from mlflow.tracking import MlflowClient  # noqa: PLC0415

        self._mlflow = mlflow
        self.tracking_uri = tracking_uri
        self.client = MlflowClient(tracking_uri=tracking_uri)
        exp = self.client.get_experiment_by_name(experiment)
        if exp is None:
            loc = Path(artifact_root).resolve().as_uri() if artifact_root else None
            try:
                self.experiment_id = self.client.create_experiment(
                    experiment, artifact_location=loc
                )
            except Exception:  # created concurrently by another process
                exp = self.client.get_experiment_by_name(experiment)
                if exp is None:
                    raise
                self.experiment_id = exp.experiment_id
        else:
            self.experiment_id = exp.experiment_id

    @_signal_safe
    def start_run(self, name, tags=None, parent_run_id=None) -> str:
        t = {k: str(v) for k, v in (tags or {}).items()}
        t["mlflow.runName"] = name
        if parent_run_id:
            t["mlflow.parentRunId"] = parent_run_id
        return self.client.create_run(self.experiment_id, tags=t, run_name=name).info.run_id

    @_signal_safe
    def log_params(self, run_id, params) -> None:
        from mlflow.entities import Param  # noqa: PLC0415

        flat = [Param(k, str(v)[:6000]) for k, v in flatten(params).items()]
        for i in range(0, len(flat), 100):
            self.client.log_batch(run_id, params=flat[i : i + 100])

    @_signal_safe
    def log_metrics(self, run_id, metrics, step=None) -> None:
        from mlflow.entities import Metric  # noqa: PLC0415

        now = int(time.time() * 1000)
        ms = [Metric(k, float(v), now, step or 0) for k, v in metrics.items()]
        for i in range(0, len(ms), 500):
            self.client.log_batch(run_id, metrics=ms[i : i + 500])

    @_signal_safe
    def set_tags(self, run_id, tags) -> None:
        from mlflow.entities import RunTag  # noqa: PLC0415

        self.client.log_batch(run_id, tags=[RunTag(k, str(v)[:5000]) for k, v in tags.items()])

    @_signal_safe
    def log_artifact(self, run_id, path, subdir=None) -> None:
        self.client.log_artifact(run_id, str(path), artifact_path=subdir)

    @_signal_safe
    def log_dict(self, run_id, obj, name) -> None:
        self.client.log_dict(run_id, obj, name)

    @_signal_safe
    def end_run(self, run_id, status=RUN_FINISHED) -> None:
        self.client.set_terminated(run_id, status=status)

    @_signal_safe
    def run_exists(self, run_id: str) -> bool:
        """Whether the store has the run (a study's parent run may have been deleted)."""
        try:
            self.client.get_run(run_id)
        except self._mlflow.exceptions.MlflowException:
            return False
        return True

    # -- reading (reports, sweeps) ------------------------------------------------------
    def finished_runs(self, where: Mapping[str, str] | None = None) -> list[RunRecord]:
        """FINISHED runs of the experiment whose tags equal every `where` item (all if empty)."""
        return self.find_runs(where)

    @_signal_safe
    def find_runs(
        self, where: Mapping[str, str] | None = None, status: str = RUN_FINISHED
    ) -> list[RunRecord]:
        """Runs of the experiment in `status` (FINISHED, RUNNING, ...) whose tags equal every
        `where` item."""
        conds = [f"tags.`{k}` = '{_quote(v)}'" for k, v in (where or {}).items()]
        flt = " and ".join([*conds, f"attributes.status = '{_quote(status)}'"])
        out, token = [], None
        while True:
            page = self.client.search_runs(
                [self.experiment_id], flt, max_results=1000, page_token=token
            )
            for r in page:
                end, start = r.info.end_time, r.info.start_time
                secs = (end - start) / 1000 if end and start else None
                out.append(RunRecord(r.info.run_id, dict(r.data.tags), secs, dict(r.data.metrics)))
            token = page.token
            if not token:
                return out

    def search_runs(self, filter_string: str = "") -> Any:
        """All runs of the experiment as a pandas DataFrame (mlflow.search_runs layout)."""
        # mlflow.search_runs reads the global tracking URI, and mlflow.set_tracking_uri also
        # exports MLFLOW_TRACKING_URI, which every child process (workers, `bench` subprocesses)
        # would inherit: set it for this call only and restore both afterwards.
        mlf, env = self._mlflow, os.environ.get("MLFLOW_TRACKING_URI")
        prev = mlf.get_tracking_uri()
        mlf.set_tracking_uri(self.tracking_uri)
        try:
            return mlf.search_runs(
                experiment_ids=[self.experiment_id],
                filter_string=filter_string,
                max_results=100_000,
            )
        finally:
            mlf.set_tracking_uri(prev)
            if env is None:
                os.environ.pop("MLFLOW_TRACKING_URI", None)
            else:
                os.environ["MLFLOW_TRACKING_URI"] = env

    # -- run archives (bench/archive.py) -------------------------------------------------
    def run_document(self, run_id: str, max_artifact_bytes: int) -> dict[str, Any]:
        """Everything the store holds of a run as plain JSON: info, tags, params, every
        metric's history as [step, timestamp, value] rows, and its artifact files up to
        `max_artifact_bytes` each (text; larger or binary ones are listed in `artifacts_left`)."""
        r = self.client.get_run(run_id)
        history = {
            k: [[m.step, m.timestamp, m.value] for m in self.client.get_metric_history(run_id, k)]
            for k in sorted(r.data.metrics)
        }
        files: dict[str, str] = {}
        left: list[str] = []
        with tempfile.TemporaryDirectory() as tmp:
            for f in self._artifact_files(run_id, None):
                if (f.file_size or 0) > max_artifact_bytes:
                    left.append(f.path)
                    continue
                local = Path(self.client.download_artifacts(run_id, f.path, tmp))
                try:
                    files[f.path] = local.read_text(encoding="utf-8")
                except UnicodeDecodeError:
                    left.append(f.path)
        return {
            "run_id": run_id,
            "name": r.info.run_name,
            "status": r.info.status,
            "start_time": r.info.start_time,
            "end_time": r.info.end_time,
            "tags": dict(sorted(r.data.tags.items())),
            "params": dict(sorted(r.data.params.items())),
            "metrics": history,
            "artifacts": files,
            "artifacts_left": sorted(left),
        }

    def _artifact_files(self, run_id: str, path: str | None) -> Iterator[Any]:
        for f in self.client.list_artifacts(run_id, path):
            if f.is_dir:
                yield from self._artifact_files(run_id, f.path)
            else:
                yield f

    def import_document(self, doc: Mapping[str, Any], tags: Mapping[str, str]) -> str:
        """A new run holding `doc` (a `run_document`) with its times, status and data, plus
        `tags`; a run left half-written by an error or an interrupt is deleted again."""
        from mlflow.entities import Metric, Param, RunTag  # noqa: PLC0415

        run_tags = {k: v for k, v in doc["tags"].items() if k != "mlflow.parentRunId"}
        run_tags.update(tags)
        run = self.client.create_run(
            self.experiment_id, start_time=doc["start_time"], tags=run_tags, run_name=doc["name"]
        )
        rid = run.info.run_id
        try:
            params = [Param(k, v) for k, v in doc["params"].items()]
            for i in range(0, len(params), 100):
                self.client.log_batch(rid, params=params[i : i + 100])
            ms = [
                Metric(k, float(v), int(ts), int(step))
                for k, rows in doc["metrics"].items()
                for step, ts, v in rows
            ]
            for i in range(0, len(ms), 500):
                self.client.log_batch(rid, metrics=ms[i : i + 500])
            extra = [RunTag(k, v) for k, v in run_tags.items() if k.startswith("mlflow.")]
            if extra:  # create_run may set some mlflow.* tags itself: keep the recorded ones
                self.client.log_batch(rid, tags=extra)
            if doc["artifacts"]:
                with tempfile.TemporaryDirectory() as tmp:
                    for rel, text in doc["artifacts"].items():
                        p = Path(tmp, rel)
                        p.parent.mkdir(parents=True, exist_ok=True)
                        p.write_text(text, encoding="utf-8")
                    self.client.log_artifacts(rid, tmp)
            self.client.set_terminated(rid, status=doc["status"], end_time=doc["end_time"])
        except BaseException:
            with contextlib.suppress(Exception):
                self.client.delete_run(rid)
            raise
        return rid

    def delete_run(self, run_id: str) -> None:
        self.client.delete_run(run_id)

    def runs_with_tag(self, key: str) -> dict[str, tuple[str, str]]:
        """{tag value: (run id, status)} of the experiment's runs that have tag `key`."""
        out: dict[str, tuple[str, str]] = {}
        token = None
        while True:
            page = self.client.search_runs(
                [self.experiment_id], f"tags.`{key}` != ''", max_results=1000, page_token=token
            )
            for r in page:
                out[r.data.tags[key]] = (r.info.run_id, r.info.status)
            token = page.token
            if not token:
                return out

    def download_artifact(self, run_id: str, path: str, dst: str | Path) -> Path | None:
        """The run's artifact `path` copied under `dst`; None when the run has none (an older
        or label-only run) or the store cannot serve it (a server offline)."""
        try:
            return Path(self.client.download_artifacts(run_id, path, str(dst)))
        except (self._mlflow.exceptions.MlflowException, OSError):
            return None


def _quote(value: str) -> str:
    """A tag value inside an MLflow filter string's single quotes."""
    return str(value).replace("\\", "\\\\").replace("'", "\\'")


def make_tracker(workdir: Path, tracking_uri: str | None = None) -> Tracker:
    """The tracker for a workdir: 'none' -> NullTracker, else MLflow (sqlite under the workdir).

    The URI and the workdir (a writable folder, created if absent) are checked first (bench.validate: one line, exit 2). A new sqlite
    database is built whole in a temporary file and renamed into place (`ensure_sqlite_db`), so
    an interrupted first run never leaves a half-built one; a store that will not open is one
    line, not MLflow's traceback."""
    from bench import interrupts, validate  # noqa: PLC0415

    validate.tracking_uri(tracking_uri)
    workdir = validate.workdir(workdir)
    if tracking_uri == "none":
        return NullTracker()
    uri = tracking_uri or default_tracking_uri(workdir)
    artifacts = workdir / "mlartifacts"
    with interrupts.stage("MLflow setup", "the tracking store was left as it was"):
        db = validate.sqlite_path(uri) if uri.startswith("sqlite:") else None
        if db is not None:
            ensure_sqlite_db(Path(os.path.abspath(db)), artifacts)
        try:
            return MlflowTracker(uri, artifact_root=artifacts)
        except Exception as e:  # an unreachable server, a damaged or newer database, ...
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise _store_error(uri, first) from None


def _store_error(uri: str, first: str) -> Exception:
    from bench.errors import BenchError  # noqa: PLC0415

    return BenchError(f"cannot open the MLflow store {redact(uri)}: {redact(first)[:300]}")


def ensure_sqlite_db(path: Path, artifact_root: Path) -> None:
    """Make `path` an MLflow sqlite database without ever leaving a half-built one.

    Absent: the schema is built in a temporary file beside it and renamed over `path` only when
    complete (under a lock: concurrent first runs build it once). Present but incomplete (tables
    missing: a first run interrupted while an older version built it in place) and holding no
    run: moved aside to `<name>.broken-<time>` and rebuilt, with one line on stderr. An
    incomplete one that holds runs is left to MLflow (an older schema it upgrades); if it will
    not open, `make_tracker` says so in one line.
    """
    from bench.io import file_lock  # noqa: PLC0415

    if path.exists() and (_sqlite_complete(path) or _sqlite_runs(path)):
        return
    with file_lock(path):
        if path.exists():
            if _sqlite_complete(path) or _sqlite_runs(path):
                return
            aside = path.with_name(f"{path.name}.broken-{time.strftime('%Y%m%d-%H%M%S')}")
            os.replace(path, aside)
            print(
                f"warning: {path} was half-built (an interrupted first run) and held no run; "
                f"moved to {aside.name} and rebuilt",
                file=sys.stderr,
                flush=True,
            )
        _build_sqlite(path, artifact_root)
        # Safe to remove while held: whoever opens it later finds the database complete.
        Path(f"{path}.lock").unlink(missing_ok=True)


def _build_sqlite(path: Path, artifact_root: Path) -> None:
    import logging  # noqa: PLC0415

    from mlflow.store.tracking.sqlalchemy_store import SqlAlchemyStore  # noqa: PLC0415

    logging.getLogger("mlflow").setLevel(logging.WARNING)  # schema creation logs at INFO
    logging.getLogger("alembic").setLevel(logging.WARNING)

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        store = SqlAlchemyStore(f"sqlite:///{tmp}", Path(artifact_root).resolve().as_uri())
        store.engine.dispose()
        os.replace(tmp, path)
    finally:
        for extra in (tmp, Path(f"{tmp}-journal")):
            extra.unlink(missing_ok=True)


def _sqlite_tables(path: Path) -> set[str] | None:
    """The table names of an sqlite file (None: not a database sqlite can read)."""
    import sqlite3  # noqa: PLC0415

    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            rows = con.execute("select name from sqlite_master where type='table'").fetchall()
        finally:
            con.close()
    except sqlite3.Error:
        return None
    return {r[0] for r in rows}


def _sqlite_complete(path: Path) -> bool:
    """Whether the file holds every table of this MLflow's schema (and its alembic version)."""
    tables = _sqlite_tables(path)
    if tables is None or "alembic_version" not in tables:
        return False
    import mlflow.store.db.utils  # noqa: F401, PLC0415  (registers every ORM table on Base)
    from mlflow.store.db.base_sql_model import Base  # noqa: PLC0415

    return set(Base.metadata.tables) <= tables


def _sqlite_runs(path: Path) -> int:
    import sqlite3  # noqa: PLC0415

    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            return int(con.execute("select count(*) from runs").fetchone()[0])
        finally:
            con.close()
    except sqlite3.Error:
        return 0


@contextlib.contextmanager
def tracked_run(
    tracker: Tracker,
    name: str,
    tags: Mapping[str, Any] | None = None,
    parent_run_id: str | None = None,
) -> Iterator[str]:
    """Start a run; end it FINISHED, FAILED (error tag) on an exception, KILLED on SIGINT/SIGTERM."""
    from bench.interrupts import raise_interrupt  # noqa: PLC0415

    run_id = tracker.start_run(name, {k: str(v) for k, v in (tags or {}).items()}, parent_run_id)
    # SIGTERM becomes KeyboardInterrupt, so cleanup runs (bench.interrupts), unless the process
    # already routes it (the CLI's handler, a worker's once-only one: kept as they are)
    old = signal.getsignal(signal.SIGTERM)
    try:
        if old is signal.SIG_DFL:
            signal.signal(signal.SIGTERM, raise_interrupt)
        else:
            old = None
    except ValueError:  # not the main thread
        old = None
    try:
        yield run_id
    except KeyboardInterrupt:
        tracker.set_tags(run_id, {"error": "interrupted (SIGINT/SIGTERM)"})
        tracker.end_run(run_id, RUN_KILLED)
        raise
    except BaseException as e:
        tracker.set_tags(run_id, {"error": f"{type(e).__name__}: {e}"[:4000]})
        tracker.end_run(run_id, RUN_FAILED)
        raise
    else:
        tracker.end_run(run_id, RUN_FINISHED)
    finally:
        if old is not None:
            signal.signal(signal.SIGTERM, old)


def write_json_artifact(tracker: Tracker, run_id: str, obj: Any, name: str) -> None:
    """Log a JSON object as an artifact file (works for both trackers)."""
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / name
        p.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str))
        tracker.log_artifact(run_id, p)
