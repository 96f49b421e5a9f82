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
           overrides (canonical JSON of the run's `group.field` overrides, "{}" if none) and
           config_id (hash of profile + overrides, never the seed): bench/variants.py;
           cell, trial, study, worker on the runs of `bench reproduce` grid cells (sweeps/grid.py)
  metrics  his, his/key<i>/{mean,median,max}, success_once/<split>[_ci_low|_ci_high],
           success_at_end/<split>, episodes/<split>, concepts/activated, concepts/rate/<k>,
           train/*, time/<stage>_s, demos/{count,reused,manifest_exact,manifest_pinned}
  artifacts labels.json, config.json, episodes.csv, demos.json (identity tags + per-trajectory
           hashes)
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import tempfile
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

RUN_FINISHED, RUN_FAILED, RUN_KILLED = "FINISHED", "FAILED", "KILLED"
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


@dataclass(frozen=True)
class RunRecord:
    """A FINISHED run as `finished_runs` returns it: its tags and how long it took (s; None
    where the store has no times, e.g. the null tracker)."""

    run_id: str
    tags: dict[str, str]
    seconds: float | None = None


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
    status: str = "RUNNING"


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
        want = dict(where or {})
        return [
            RunRecord(rid, dict(r.tags))
            for rid, r in self.runs.items()
            if r.status == RUN_FINISHED and all(r.tags.get(k) == v for k, v in want.items())
        ]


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
        os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")
        import logging  # noqa: PLC0415

        import mlflow  # noqa: PLC0415  (1-3 s import: keep it here)

        logging.getLogger("mlflow").setLevel(logging.WARNING)  # DB migrations log at INFO on stderr
        logging.getLogger("alembic").setLevel(logging.WARNING)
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

    def start_run(self, name, tags=None, parent_run_id=None) -> str:
        t = {k: str(v) for k, v in (tags or {}).items()}
        t["mlflow.runName"] = name
        if parent_run_id:
            t["mlflow.parentRunId"] = parent_run_id
        return self.client.create_run(self.experiment_id, tags=t, run_name=name).info.run_id

    def log_params(self, run_id, params) -> None:
        from mlflow.entities import Param  # noqa: PLC0415

        flat = [Param(k, str(v)[:6000]) for k, v in flatten(params).items()]
        for i in range(0, len(flat), 100):
            self.client.log_batch(run_id, params=flat[i : i + 100])

    def log_metrics(self, run_id, metrics, step=None) -> None:
        from mlflow.entities import Metric  # noqa: PLC0415

        now = int(time.time() * 1000)
        ms = [Metric(k, float(v), now, step or 0) for k, v in metrics.items()]
        for i in range(0, len(ms), 500):
            self.client.log_batch(run_id, metrics=ms[i : i + 500])

    def set_tags(self, run_id, tags) -> None:
        from mlflow.entities import RunTag  # noqa: PLC0415

        self.client.log_batch(run_id, tags=[RunTag(k, str(v)[:5000]) for k, v in tags.items()])

    def log_artifact(self, run_id, path, subdir=None) -> None:
        self.client.log_artifact(run_id, str(path), artifact_path=subdir)

    def log_dict(self, run_id, obj, name) -> None:
        self.client.log_dict(run_id, obj, name)

    def end_run(self, run_id, status=RUN_FINISHED) -> None:
        self.client.set_terminated(run_id, status=status)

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
        conds = [f"tags.`{k}` = '{_quote(v)}'" for k, v in (where or {}).items()]
        flt = " and ".join([*conds, f"attributes.status = '{RUN_FINISHED}'"])
        out, token = [], None
        while True:
            page = self.client.search_runs(
                [self.experiment_id], flt, max_results=1000, page_token=token
            )
            for r in page:
                end, start = r.info.end_time, r.info.start_time
                secs = (end - start) / 1000 if end and start else None
                out.append(RunRecord(r.info.run_id, dict(r.data.tags), secs))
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
    """The tracker for a workdir: 'none' -> NullTracker, else MLflow (sqlite under the workdir)."""
    if tracking_uri == "none":
        return NullTracker()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    uri = tracking_uri or default_tracking_uri(workdir)
    return MlflowTracker(uri, artifact_root=workdir / "mlartifacts")


@contextlib.contextmanager
def tracked_run(
    tracker: Tracker,
    name: str,
    tags: Mapping[str, Any] | None = None,
    parent_run_id: str | None = None,
) -> Iterator[str]:
    """Start a run; end it FINISHED, FAILED (error tag) on an exception, KILLED on SIGINT/SIGTERM."""
    run_id = tracker.start_run(name, {k: str(v) for k, v in (tags or {}).items()}, parent_run_id)
    old = signal.getsignal(signal.SIGTERM)

    def _term(signum, frame):  # turn SIGTERM into KeyboardInterrupt so cleanup runs
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, _term)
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
