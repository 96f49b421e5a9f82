"""`bench runs export` / `bench runs import` (bench/archive.py) on real MLflow sqlite stores: a
store's finished runs survive as files, come back with everything the reports read, and a
second import or a re-export changes nothing."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from bench.archive import SOURCE_TAG, export_runs, import_runs, read_archive
from bench.errors import BenchError
from bench.tracking import MlflowTracker, tracked_run, write_json_artifact
from reports.runs import RunSource

EPISODES = "split,seed,success_once,success_at_end,steps\nseen,0,1,1,90\nunseen,7,0,0,200\n"


def _tracker(path) -> MlflowTracker:
    return MlflowTracker(f"sqlite:///{path / 'mlflow.db'}", artifact_root=path / "art")


@pytest.fixture
def source(tmp_path):
    """A store with two finished full runs, a label run, a failed run and a sweep parent."""
    t = _tracker(tmp_path / "a")
    ids = {}
    parent = t.start_run("reproduce", {"kind": "reproduce"})  # a table's parent: not archived
    for seed in (0, 1):
        tags = {"kind": "run", "method": "awe", "task": "PickCube", "profile": "cpu"}
        with tracked_run(t, f"awe-{seed}", tags | {"seed": seed}, parent) as rid:
            t.log_params(rid, {"train": {"iters": 10}, "seed": seed})
            for step, loss in enumerate((1.0, 0.5, 0.25)):
                t.log_metrics(rid, {"train/loss": loss}, step=step)
            t.log_metrics(rid, {"success_once/seen": 0.5 + seed / 4, "his": float("nan")})
            write_json_artifact(t, rid, {"labels": [[3, -1]], "num_slots": 2}, "labels.json")
            (tmp_path / "episodes.csv").write_text(EPISODES)
            t.log_artifact(rid, tmp_path / "episodes.csv")
            t.log_artifact(rid, tmp_path / "episodes.csv", subdir="nested/dir")
            (tmp_path / "policy.pt").write_bytes(b"\x80\x02\xff weights")  # binary: left out
            t.log_artifact(rid, tmp_path / "policy.pt")
        ids[f"run{seed}"] = rid
    with tracked_run(t, "label", {"kind": "label", "method": "infocon", "seed": 0}) as rid:
        t.log_metrics(rid, {"his": 6.5})
    ids["label"] = rid
    with pytest.raises(ValueError), tracked_run(t, "bad", {"kind": "run"}) as rid:
        raise ValueError("boom")
    ids["failed"] = rid
    with tracked_run(t, "sweep", {"kind": "sweep"}) as rid:
        pass
    ids["sweep"] = rid
    return t, ids


def _frame(uri: str) -> pd.DataFrame:
    with RunSource(uri) as s:
        runs = s.load()
    return runs.sort_values(["kind", "seed"]).reset_index(drop=True)


def test_export_import_round_trip_keeps_what_reports_read(source, tmp_path):
    t, ids = source
    rep = export_runs(t, tmp_path / "arch")
    assert (rep.written, rep.unchanged) == (3, 0)
    assert rep.left == {ids["run0"]: ["policy.pt"], ids["run1"]: ["policy.pt"]}
    names = {p.stem for p in (tmp_path / "arch").glob("*.json")}
    assert names == {ids["run0"], ids["run1"], ids["label"]}  # not the failed run, not the sweep

    doc = json.loads((tmp_path / "arch" / f"{ids['run0']}.json").read_text())
    assert doc["status"] == "FINISHED" and doc["tags"]["method"] == "awe"
    assert [row[::2] for row in doc["metrics"]["train/loss"]] == [[0, 1.0], [1, 0.5], [2, 0.25]]
    assert set(doc["artifacts"]) == {"labels.json", "episodes.csv", "nested/dir/episodes.csv"}
    assert doc["artifacts_left"] == ["policy.pt"]
    assert (
        doc["tags"]["mlflow.parentRunId"]
        == t.client.get_run(ids["run0"]).data.tags["mlflow.parentRunId"]
    )

    new = _tracker(tmp_path / "b")
    rep = import_runs(new, read_archive(tmp_path / "arch"))
    assert (rep.written, rep.unchanged) == (3, 0)
    a, b = _frame(t.tracking_uri), _frame(new.tracking_uri)
    a = a[a["status"] == "FINISHED"]
    a = a[a["kind"] != "sweep"].reset_index(drop=True)
    pd.testing.assert_frame_equal(a, b)  # run ids (the archived ones), tags, metrics, times

    got = {r.tags[SOURCE_TAG]: r for r in new.finished_runs({"kind": "run"})}
    old = {r.run_id: r for r in t.finished_runs({"kind": "run"})}
    assert got.keys() == old.keys()
    for rid, r in got.items():
        assert r.seconds == old[rid].seconds  # start and end times kept
        hist = new.client.get_metric_history(r.run_id, "train/loss")
        assert [(m.step, m.value) for m in hist] == [(0, 1.0), (1, 0.5), (2, 0.25)]
        with RunSource(new.tracking_uri) as s:
            s.load()
            # the report names an imported run by its archived id, and finds its artifacts
            assert s.labels(rid) == {"labels": [[3, -1]], "num_slots": 2}
            assert s.episodes(rid).to_csv(index=False) == EPISODES
        assert new.client.get_run(r.run_id).data.params == {
            "train.iters": "10",
            "seed": r.tags["seed"],
        }

    # a second import adds nothing; exporting the imported store (which lacks policy.pt) writes
    # the same files, policy.pt still listed as left out
    assert import_runs(new, read_archive(tmp_path / "arch")).written == 0
    before = {p.name: p.read_text() for p in (tmp_path / "arch").glob("*.json")}
    rep = export_runs(new, tmp_path / "arch")
    assert (rep.written, rep.unchanged) == (0, 3)
    assert {p.name: p.read_text() for p in (tmp_path / "arch").glob("*.json")} == before
    # importing into the store it came from adds nothing either
    assert import_runs(t, read_archive(tmp_path / "arch")).written == 0


def test_an_interrupted_import_leaves_no_half_run_and_the_next_one_finishes(source, tmp_path):
    t, _ = source
    export_runs(t, tmp_path / "arch")
    docs = read_archive(tmp_path / "arch")
    new = _tracker(tmp_path / "b")
    real = new.client.log_artifacts
    calls = []

    def stop_on_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    new.client.log_artifacts = stop_on_second
    with pytest.raises(KeyboardInterrupt):
        import_runs(new, docs)
    assert len(new.finished_runs()) == 1
    assert not [
        r for r in new.client.search_runs([new.experiment_id]) if r.info.status != "FINISHED"
    ]
    new.client.log_artifacts = real
    rep = import_runs(new, docs)
    assert (rep.written, rep.unchanged) == (2, 1)
    assert len(new.finished_runs()) == 3


def test_a_run_left_running_by_a_killed_import_is_redone(source, tmp_path):
    """Killed past its cleanup (SIGKILL): the run is there, not terminated; import replaces it."""
    t, ids = source
    export_runs(t, tmp_path / "arch")
    docs = read_archive(tmp_path / "arch")
    new = _tracker(tmp_path / "b")
    half = new.start_run("half", {SOURCE_TAG: ids["run0"], "kind": "run"})
    rep = import_runs(new, docs)
    assert rep.written == 3
    assert {r.tags[SOURCE_TAG] for r in new.finished_runs()} == {
        ids["run0"],
        ids["run1"],
        ids["label"],
    }
    assert new.client.get_run(half).info.lifecycle_stage == "deleted"


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        (None, "no <run_id>.json files"),
        ("{not json", "not a run document (JSONDecodeError"),
        ('{"archive_format": 9}', "archive_format 9, this version reads 1"),
        ('{"archive_format": 1, "run_id": "x"}', "missing name, status"),
    ],
)
def test_bad_archives_are_one_line_errors(tmp_path, content, needle):
    d = tmp_path / "arch"
    d.mkdir()
    if content is not None:
        (d / "x.json").write_text(content)
    with pytest.raises(BenchError, match=needle.replace("(", r"\(")):
        read_archive(d)
    with pytest.raises(BenchError, match="no such folder"):
        read_archive(tmp_path / "absent")


def test_cli_export_then_import_into_a_fresh_workdir(source, tmp_path, bench):
    t, _ = source
    code, out, err = bench("runs", "export", "--out", "arch", "--workdir", str(tmp_path / "a"))
    assert code == 0, err
    assert "3 run(s) written to arch, 0 already there" in out
    code, out, err = bench("runs", "import", "arch", "--workdir", "fresh")
    assert code == 0, err
    assert "3 run(s) imported into sqlite:///" in out
    assert len(_tracker(tmp_path / "fresh").finished_runs()) == 3
    code, out, _ = bench("runs", "import", "arch", "--workdir", "fresh")
    assert code == 0 and "0 run(s) imported" in out and "3 already there" in out


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["runs", "export", "--out", "o", "--workdir", "nowhere"], "no tracking store in nowhere"),
        (["runs", "export", "--out", "o", "--tracking-uri", "none"], "holds no runs"),
        (["runs", "export", "--out", "o", "--kind", "trials"], "--kind 'trials': valid: run"),
        (["runs", "import", "absent"], "absent: no such folder"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(bench, tmp_path, args, needle):
    code, out, err = bench(*args)
    assert code == 2, (out, err)
    assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "wd").exists()  # nothing created (the fixture's BENCH_HOME)
