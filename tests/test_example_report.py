"""The committed example tables regenerate from the committed run archive: each
reports/example/comparisons/table<N>.md is, line for line but for its "Generated" line (when,
and from which store), what `bench report --table N` writes for the cells its own header names
after `bench runs import reports/example/runs` into an empty store. A change to the report code
that moves a committed number fails here until the example is regenerated."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from bench.archive import import_runs, read_archive
from bench.tracking import MlflowTracker
from reports.reproduce import write_table_report

ROOT = Path(__file__).resolve().parent.parent
ARCHIVE = ROOT / "reports/example/runs"
TABLES = sorted((ROOT / "reports/example/comparisons").glob("table*.md"))
_CELLS = re.compile(r"for the cells of `bench reproduce (?P<args>[^`]+)`")


def _cells(text: str) -> dict[str, str]:
    """The options of the `bench reproduce` command a table's header names."""
    m = _CELLS.search(text)
    assert m, "the table's header names no `bench reproduce` command"
    words = shlex.split(m["args"])
    return dict(zip(words[::2], words[1::2], strict=True))


def _body(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if not ln.startswith("Generated ")]


def test_the_example_has_tables_and_an_archive():
    assert TABLES and len(read_archive(ARCHIVE)) >= 1


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    d = tmp_path_factory.mktemp("example")
    tracker = MlflowTracker(f"sqlite:///{d / 'mlflow.db'}", artifact_root=d / "art")
    import_runs(tracker, read_archive(ARCHIVE))
    return d, tracker.tracking_uri


@pytest.mark.parametrize("committed", TABLES, ids=lambda p: p.name)
def test_a_committed_table_regenerates_from_the_archive(committed, imported, tmp_path):
    workdir, uri = imported
    want = committed.read_text()
    o = _cells(want)
    names = {k: o[k].split(",") if k in o else None for k in ("--tasks", "--methods")}
    path = write_table_report(
        int(o["--table"]),
        o["--profile"],
        int(o["--seeds"]),
        names["--tasks"],
        names["--methods"],
        workdir,
        uri,
        tmp_path,
    )
    assert path.name == committed.name
    assert _body(path.read_text()) == _body(want)
