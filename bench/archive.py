"""`bench runs export` / `bench runs import`: a tracking store's runs as files that git can hold.

A workdir (its mlflow.db, demos, caches) lives on one machine and is lost with it; the runs of
a table that spans sessions or machines must outlive it. `export_runs` writes one JSON document
per finished run (bench.tracking.MlflowTracker.run_document: tags, params, metric histories,
status and times, and the run's small text artifacts — labels.json, episodes.csv, spec.json,
config.json, demos.json — which is all `bench report` and `bench reproduce` read). On another
machine, or a fresh clone, `import_runs` recreates them in a store; `bench report` then
regenerates the same tables and `bench reproduce` skips the cells they finish.

    bench runs export --out reports/example/runs      # after a session's runs
    bench runs import reports/example/runs           # into ./.bench/mlflow.db (or --workdir)

A document is named by its run's original id (`<run_id>.json`); an imported run carries that id
in the tag `archive.run_id` (its parent's, a sweep's or table's run that is not archived, in
`archive.parent_run_id`, and the artifacts its document left out in `archive.artifacts_left`),
so a second import adds nothing and an export of an imported store writes the same files again.
Writes are atomic (one file at a time); an import stopped half-way deletes the run it was
writing and the next one redoes it.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.errors import BenchError
from bench.io import atomic_write_text

FORMAT = 1
SOURCE_TAG = "archive.run_id"  # on an imported run: the id it had where it was exported
# ... and its parent's there (a sweep's or a table's parent run, not archived: an imported
# run is top-level, and a re-export gives it back its mlflow.parentRunId)
PARENT_TAG = "archive.parent_run_id"
# ... and the artifacts its document left out (policy.pt), which the imported run lacks: a
# re-export lists them again, so the file it writes is the one it was imported from
LEFT_TAG = "archive.artifacts_left"
KINDS = ("run", "label")  # what tables read (sweep trials and parent runs are not exported)
MAX_ARTIFACT_BYTES = 2_000_000
_KEYS = ("run_id", "name", "status", "start_time", "end_time", "tags", "params", "metrics")


@dataclass
class ArchiveReport:
    written: int = 0  # new or changed files (export) / runs created (import)
    unchanged: int = 0  # files already equal (export) / runs already in the store (import)
    left: dict[str, list[str]] = field(default_factory=dict)  # run id -> artifacts not kept

    def summary(self, verb: str, where: str) -> str:
        line = f"{self.written} run(s) {verb} {where}, {self.unchanged} already there"
        if self.left:
            n = sum(len(v) for v in self.left.values())
            line += f"; {n} artifact(s) too large or binary left out of {len(self.left)} run(s)"
        return line


def export_runs(tracker: Any, out: Path, kinds: Sequence[str] = KINDS) -> ArchiveReport:
    """Write every FINISHED run of `kinds` in `tracker`'s store to `out/<run_id>.json`."""
    out.mkdir(parents=True, exist_ok=True)
    rep = ArchiveReport()
    for kind in kinds:
        for rec in tracker.finished_runs({"kind": kind}):
            export_run(tracker, rec.run_id, out, rep)
    return rep


def export_run(tracker: Any, run_id: str, out: Path, rep: ArchiveReport | None = None) -> str:
    """Write one run's document to `out/<its archived id>.json` (atomically; an unchanged file
    is left alone); the file's name. `bench reproduce --archive` calls it in the worker as each
    cell's run finishes, so a machine lost mid-table keeps the cells it finished."""
    rep = rep if rep is not None else ArchiveReport()
    doc = tracker.run_document(run_id, MAX_ARTIFACT_BYTES)
    source = doc["tags"].pop(SOURCE_TAG, None)
    doc["run_id"] = source or doc["run_id"]  # an imported run keeps its first id
    parent = doc["tags"].pop(PARENT_TAG, None)
    if parent:
        doc["tags"] = dict(sorted((doc["tags"] | {"mlflow.parentRunId": parent}).items()))
    left_before = doc["tags"].pop(LEFT_TAG, None)
    if left_before:
        doc["artifacts_left"] = sorted({*doc["artifacts_left"], *json.loads(left_before)})
    if doc["artifacts_left"]:
        rep.left[doc["run_id"]] = doc["artifacts_left"]
    text = json.dumps({"archive_format": FORMAT, **doc}, indent=1, sort_keys=True) + "\n"
    path = out / f"{doc['run_id']}.json"
    if path.is_file() and path.read_text() == text:
        rep.unchanged += 1
    else:
        atomic_write_text(path, text)
        rep.written += 1
    return path.name


def read_archive(src: Path) -> list[dict[str, Any]]:
    """The documents of an archive folder, oldest run first; a file that is not one is a
    one-line error naming it."""
    if not src.is_dir():
        raise BenchError(f"{src}: no such folder (an archive is a folder of <run_id>.json files)")
    files = sorted(src.glob("*.json"))
    if not files:
        raise BenchError(f"{src}: no <run_id>.json files (make one with `bench runs export`)")
    docs = []
    for f in files:
        try:
            doc = json.loads(f.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise BenchError(f"{f}: not a run document ({type(e).__name__}: {e})") from None
        if not isinstance(doc, dict) or doc.get("archive_format") != FORMAT:
            got = doc.get("archive_format") if isinstance(doc, dict) else None
            raise BenchError(f"{f}: archive_format {got!r}, this version reads {FORMAT}")
        missing = [k for k in _KEYS if k not in doc]
        if missing:
            raise BenchError(f"{f}: not a run document (missing {', '.join(missing)})")
        if f.stem != doc["run_id"]:
            raise BenchError(f"{f}: holds run {doc['run_id']}, not the run its name says")
        doc.setdefault("artifacts", {})
        docs.append(doc)
    return sorted(docs, key=lambda d: (d["start_time"] or 0, d["run_id"]))


def import_runs(tracker: Any, docs: Sequence[dict[str, Any]]) -> ArchiveReport:
    """Create in `tracker`'s store each run of `docs` (read_archive) it does not hold yet."""
    held = tracker.runs_with_tag(SOURCE_TAG)
    rep = ArchiveReport()
    for doc in docs:
        rid = doc["run_id"]
        if rid in held and held[rid][1] == doc["status"]:
            rep.unchanged += 1
            continue
        if rid in held:  # a half-written import (killed past its cleanup): redo it
            tracker.delete_run(held[rid][0])
        elif tracker.run_exists(rid):  # the store it was exported from
            rep.unchanged += 1
            continue
        tags = {SOURCE_TAG: rid}
        if parent := doc["tags"].get("mlflow.parentRunId"):
            tags[PARENT_TAG] = parent
        if doc.get("artifacts_left"):
            tags[LEFT_TAG] = json.dumps(doc["artifacts_left"])
        tracker.import_document(doc, tags)
        rep.written += 1
    return rep
