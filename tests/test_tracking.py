import os

import pytest

from bench.tracking import RUN_FAILED, RUN_FINISHED, MlflowTracker, NullTracker, redact, tracked_run


@pytest.fixture(scope="module")
def mlflow_tracker(tmp_path_factory):
    d = tmp_path_factory.mktemp("mlf")
    return MlflowTracker(f"sqlite:///{d / 'mlflow.db'}", artifact_root=d / "art")


def test_mlflow_tracker_writes_params_metrics_artifacts(mlflow_tracker, tmp_path):
    t = mlflow_tracker
    with tracked_run(t, "r1", {"method": "ground_truth"}) as rid:
        t.log_params(rid, {"labeller": {"k": 3}, "profile": "smoke"})
        t.log_metrics(rid, {"train/loss": 1.0}, step=0)
        t.log_metrics(rid, {"train/loss": 0.5}, step=1)
        p = tmp_path / "x.csv"
        p.write_text("a,b\n1,2\n")
        t.log_artifact(rid, p)
    run = t.client.get_run(rid)
    assert run.info.status == RUN_FINISHED
    assert run.data.params == {"labeller.k": "3", "profile": "smoke"}
    assert run.data.tags["method"] == "ground_truth"
    hist = t.client.get_metric_history(rid, "train/loss")
    assert [(m.step, m.value) for m in hist] == [(0, 1.0), (1, 0.5)]
    assert [a.path for a in t.client.list_artifacts(rid)] == ["x.csv"]


def test_raising_run_is_failed_with_error_tag(mlflow_tracker):
    t = mlflow_tracker
    rid = None
    with pytest.raises(ValueError):
        with tracked_run(t, "r2") as rid:
            raise ValueError("bad thing")
    run = t.client.get_run(rid)
    assert run.info.status == RUN_FAILED
    assert "bad thing" in run.data.tags["error"]


def test_child_run_has_explicit_parent(mlflow_tracker):
    t = mlflow_tracker
    parent = t.start_run("parent")
    child = t.start_run("child", parent_run_id=parent)
    assert t.client.get_run(child).data.tags["mlflow.parentRunId"] == parent


def test_run_exists_and_absent_artifacts(mlflow_tracker, tmp_path):
    """Both trackers answer run_exists; a missing artifact is None, not an exception."""
    t = mlflow_tracker
    rid = t.start_run("r3")
    assert t.run_exists(rid) and not t.run_exists("0" * 32)
    assert t.download_artifact(rid, "labels.json", tmp_path) is None
    null = NullTracker()
    assert null.run_exists(null.start_run("x")) and not null.run_exists("null-9")


def test_null_tracker_records():
    t = NullTracker()
    with pytest.raises(KeyError):
        with tracked_run(t, "x") as rid:
            t.log_metrics(rid, {"a": 1})
            raise KeyError("k")
    assert t.runs[rid].status == RUN_FAILED and t.runs[rid].metrics["a"] == [(None, 1.0)]


def test_redact():
    assert (
        redact("postgresql://bob:s3cret@db.local:5432/optuna")
        == "postgresql://bob:***@db.local:5432/optuna"
    )
    assert redact("sqlite:///x/mlflow.db") == "sqlite:///x/mlflow.db"
    assert "s3cret" not in redact("http://u:s3cret@host/")


def test_search_runs_leaves_no_tracking_uri_for_child_processes(mlflow_tracker, monkeypatch):
    # mlflow.set_tracking_uri exports MLFLOW_TRACKING_URI; `bench` subprocesses started later
    # (tests, sweep workers) would silently write to this store instead of their --workdir.
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    with tracked_run(mlflow_tracker, "r", tags={"kind": "run"}):
        pass
    assert len(mlflow_tracker.search_runs()) >= 1
    assert "MLFLOW_TRACKING_URI" not in os.environ
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:///elsewhere.db")
    mlflow_tracker.search_runs()
    assert os.environ["MLFLOW_TRACKING_URI"] == "sqlite:///elsewhere.db"
