"""Checks of the user's numbers, names, paths and URLs, run before any work starts.

Every command checks its input here (or through Click's ranges on its options, bench/options.py)
before a demo is simulated, a study or an MLflow run is created, or a file is written: a bad value
is one line and exit code 2 (`BenchError`), and nothing is left behind.

    check_seed(seed)                    an integer in [0, 2**32)
    check_range(value, opt, low, high)  a number within bounds (either may be None)
    lookup(registry, name, what)        a registry entry by name, case-insensitively
    workdir(path)                       a writable folder, created if absent (the one write here)
    output_file(path, opt)              a file that can be written: not a folder, its folder
                                        writable (or creatable); nothing is created
    output_dir(path, opt)               the same for a folder that the command will create
    tracking_uri(uri)                   a known scheme; sqlite: its folder exists; http(s): the
                                        server answers a TCP connection within a few seconds
    sqlite_file(uri, what)              an sqlite URL's folder exists and is writable (tracking
                                        URIs and `--storage sqlite:///…`)
    journal_file(path)                  absent, empty or already an Optuna journal: never a file
                                        of the user's that an append would damage

Names (tasks, labellers, policies, profiles, objectives) are matched case-insensitively
everywhere, and the registry's own spelling is what runs, tags and messages carry (`lookup`).
"""

from __future__ import annotations

import json
import math
import os
import socket
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import TypeVar
from urllib.parse import urlsplit

from bench.errors import BenchError

SEED_MAX = 2**32 - 1  # seeds are numpy/torch seeds: [0, 2**32)
CONNECT_TIMEOUT_S = 3.0
NAME_MAX = 255  # bytes in one file name (Linux, macOS)
TRACKING_SCHEMES = ("sqlite", "http", "https", "postgresql", "mysql", "mssql", "databricks")

T = TypeVar("T")


def check_seed(seed: int, opt: str = "--seed") -> int:
    """`seed` if it is an integer in [0, 2**32), else a BenchError naming the range."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise BenchError(
            f"{opt} {seed!r} is not a seed: valid seeds are integers 0 to {SEED_MAX}".lstrip()
        )
    return seed


def check_range(
    value: float, opt: str, low: float | None = None, high: float | None = None, open_low=False
) -> float:
    """`value` if `low <= value <= high` (`low < value` with `open_low`), else a BenchError."""
    if isinstance(value, float) and not math.isfinite(value):
        raise BenchError(f"{opt}={value!r} is not a finite number")
    below = low is not None and (value <= low if open_low else value < low)
    if below or (high is not None and value > high):
        lo = "" if low is None else f"{'>' if open_low else '>='} {low}"
        hi = "" if high is None else f"<= {high}"
        raise BenchError(
            f"{opt}={value!r} is out of range: valid values are {lo}{' and ' if lo and hi else ''}{hi}"
        )
    return value


def lookup(registry: Mapping[str, T], name: str, what: str, plural: str = "") -> tuple[str, T]:
    """(canonical name, entry) of `name` in `registry`, matched case-insensitively."""
    if name in registry:
        return name, registry[name]
    folded = {k.casefold(): k for k in registry}
    key = folded.get(str(name).casefold())
    if key is None:
        raise BenchError(
            f"unknown {what} {name!r}; valid {plural or what + 's'}: {', '.join(registry)}"
        )
    return key, registry[key]


def _strerror(e: OSError) -> str:
    return e.strerror or type(e).__name__


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _probe_write(folder: Path, what: str) -> None:
    """A temporary file created (and removed) in `folder`, or a BenchError: the real test of
    writability (permissions, a read-only filesystem, root's exemptions)."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise BenchError(f"{what}: cannot write in {folder} ({_strerror(e)})") from None


def _check_names(path: Path, what: str) -> None:
    """No part of `path` is longer than a file name may be (checked before any stat, which
    would raise on it)."""
    for part in path.parts:
        if len(os.fsencode(part)) > NAME_MAX:
            raise BenchError(f"{what}: the name {part[:40]}… is longer than {NAME_MAX} bytes")


def _check_creatable(path: Path, what: str) -> None:
    """`path`'s folder exists and is writable, or its nearest existing ancestor is a writable
    folder (the missing folders can be created)."""
    anc = _nearest_existing(path.parent)
    if not anc.is_dir():
        raise BenchError(f"{what}: {anc} is a file, not a folder")
    _probe_write(anc, what)


def workdir(path: Path | str, opt: str = "--workdir", create: bool = True) -> Path:
    """`path` as a writable folder: created (with its parents) if absent, unless not `create`
    (a dry run: only checked that it could be)."""
    p = Path(path)
    what = f"{opt} {p}"
    _check_names(p, what)
    if p.exists() and not p.is_dir():
        raise BenchError(f"{what} is a file, not a folder")
    if not p.exists():
        _check_creatable(p, what)
        if not create:
            return p
        try:
            p.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise BenchError(f"{what}: cannot create the folder ({_strerror(e)})") from None
    _probe_write(p, what)
    return p


def output_file(path: Path | str, opt: str = "--out") -> Path:
    """`path` can be written as a file (its missing folders created on writing); writes nothing."""
    p = Path(path)
    what = f"{opt} {p}"
    _check_names(p, what)
    if p.is_dir():
        raise BenchError(f"{what} is a folder: name the file to write")
    _check_creatable(p, what)
    return p


def output_dir(path: Path | str, opt: str = "--out") -> Path:
    """`path` can be made (or is) a writable folder; creates nothing."""
    p = Path(path)
    what = f"{opt} {p}"
    _check_names(p, what)
    if p.exists():
        if not p.is_dir():
            raise BenchError(f"{what} is a file, not a folder")
        _probe_write(p, what)
    else:
        _check_creatable(p, what)
    return p


def sqlite_path(uri: str) -> Path | None:
    """The file of an `sqlite:///PATH` URI (None for an in-memory database)."""
    rest = uri.split(":", 1)[1].removeprefix("//")
    path = rest.split("?", 1)[0]
    if not path:
        return None
    return Path(path[1:] if path.startswith("/") else path)  # sqlite:////abs, sqlite:///rel


def tracking_uri(uri: str | None, opt: str = "--tracking-uri") -> None:
    """A usable MLflow tracking URI (None: the workdir's default; 'none': no tracking)."""
    if uri is None or uri == "none":
        return
    from bench.tracking import redact

    shown = f"{opt} {redact(uri)}"
    scheme = urlsplit(uri).scheme.split("+", 1)[0].lower() if "://" in uri else ""
    if scheme not in TRACKING_SCHEMES:
        raise BenchError(
            f"{shown}: unknown scheme {scheme or '(none)'!r}; valid: "
            + ", ".join(f"{s}://" for s in TRACKING_SCHEMES)
            + " or none"
        )
    if scheme == "sqlite":
        sqlite_file(uri, shown)
    elif scheme in ("http", "https"):
        _check_reachable(uri, shown)


def sqlite_file(uri: str, shown: str) -> None:
    """The file of an `sqlite:///PATH` URI can be opened: its folder exists (never created
    here, e.g. outside the workdir) and is writable; the path is not a folder."""
    path = sqlite_path(uri)
    if path is None:
        return
    path = Path(os.path.abspath(path))
    if path.exists() and not path.is_file():
        raise BenchError(f"{shown}: {path} is a folder, not a database file")
    if not path.parent.is_dir():
        anc = _nearest_existing(path.parent)
        kind = "is a file" if anc.exists() and not anc.is_dir() else "does not exist"
        where = anc if kind == "is a file" else path.parent
        raise BenchError(f"{shown}: {where} {kind}; the database's folder must exist")
    _probe_write(path.parent, shown)


def _check_reachable(uri: str, shown: str) -> None:
    parts = urlsplit(uri)
    port = parts.port or (443 if parts.scheme.lower() == "https" else 80)
    if not parts.hostname:
        raise BenchError(f"{shown}: no host in the URL")
    try:
        socket.create_connection((parts.hostname, port), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        why = "no answer" if isinstance(e, TimeoutError) else _strerror(e)
        raise BenchError(
            f"{shown}: cannot reach the tracking server within {CONNECT_TIMEOUT_S:g} s ({why})"
        ) from None


def journal_file(path: Path | str, opt: str = "--storage") -> Path:
    """`path` as an Optuna journal to open: absent (it will be created), empty, or a file whose
    first line is a journal record. A file of anything else is refused before Optuna opens it
    (opening appends a record)."""
    p = Path(path)
    what = f"{opt} {p}"
    _check_names(p, what)
    if p.is_dir():
        raise BenchError(f"{what} is a folder: name the journal file")
    if not p.exists():
        _check_creatable(p, what)
        return p
    try:
        with open(p, "rb") as f:
            first = f.readline(1 << 20)
    except OSError as e:
        raise BenchError(f"{what}: cannot read it ({_strerror(e)})") from None
    if first.strip() and not _is_journal_record(first):
        raise BenchError(
            f"{what} is not an Optuna journal (its first line is not a journal record): name "
            "a new file or an existing journal; it was left untouched"
        )
    try:
        with open(p, "ab"):
            pass
    except OSError as e:
        raise BenchError(f"{what}: cannot write it ({_strerror(e)})") from None
    return p


def _is_journal_record(line: bytes) -> bool:
    try:
        rec = json.loads(line)
    except (ValueError, UnicodeDecodeError):
        return False
    return isinstance(rec, dict) and "op_code" in rec
