"""PostgreSQL (RDB) sweeps: three workers on one study meet the budget with no lost or duplicated trials.

Also: the documented URL form `postgresql://user:pass@host/db` (no driver named) opens with the
installed driver, and "missing driver" and "cannot connect" are two different one-line errors.

Starts a throw-away PostgreSQL cluster (initdb in a temp dir, loopback port, password auth) when
the server binaries are installed (PATH or Debian's /usr/lib/postgresql/*/bin) and psycopg2 is
importable; runs it as the `postgres` user when the tests run as root; removes it afterwards.
Skips cleanly otherwise.
"""

from __future__ import annotations

import glob
import importlib.util
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import optuna
import pytest
from optuna.trial import TrialState
from sqlalchemy.engine import make_url

from bench.errors import BenchError
from sweeps.study import SweepSettings, create_or_load, rdb_url, resolve_storage, top_up

PASSWORD = "pg-s3cr3t-Zq9"


def _pg_bindir() -> Path | None:
    cands = [shutil.which("initdb")] + sorted(
        glob.glob("/usr/lib/postgresql/*/bin/initdb"), reverse=True
    )
    for c in cands:
        if c and os.access(c, os.X_OK):
            return Path(c).resolve().parent
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def pg_url():
    bindir = _pg_bindir()
    if bindir is None:
        pytest.skip("PostgreSQL server binaries (initdb, pg_ctl) not installed")
    pytest.importorskip("psycopg2", reason="psycopg2 not installed (pip install psycopg2-binary)")
    prefix: list[str] = []
    root = Path(tempfile.mkdtemp(prefix="sweeps-pg-"))
    if os.geteuid() == 0:  # initdb refuses to run as root
        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            shutil.rmtree(root)
            pytest.skip("running as root and there is no 'postgres' user to run the server")
        runuser = shutil.which("runuser")
        prefix = (
            [runuser, "-u", "postgres", "--"]
            if runuser
            else ["su", "postgres", "-s", "/bin/sh", "-c"]
        )
        os.chown(root, pw.pw_uid, pw.pw_gid)
        os.chmod(root, 0o700)

    def run(*cmd: str) -> None:
        full = [*prefix, *cmd] if prefix[:1] != ["su"] else [*prefix, " ".join(cmd)]
        subprocess.run(full, check=True, capture_output=True, text=True, timeout=120)

    data, port = root / "data", _free_port()
    pwfile = root / "pw"
    pwfile.write_text(PASSWORD + "\n")
    if os.geteuid() == 0:
        os.chown(pwfile, pw.pw_uid, pw.pw_gid)
    run(
        str(bindir / "initdb"),
        "-D",
        str(data),
        "-U",
        "postgres",
        "--auth-local=trust",
        "--auth-host=scram-sha-256",
        f"--pwfile={pwfile}",
        "-E",
        "UTF8",
        "--no-sync",
    )
    opts = f"-c listen_addresses=127.0.0.1 -p {port} -k {root} -c fsync=off -c max_connections=50"
    run(
        str(bindir / "pg_ctl"),
        "-D",
        str(data),
        "-l",
        str(root / "log"),
        "-o",
        opts,
        "-w",
        "-t",
        "60",
        "start",
    )
    try:
        psql = [
            str(bindir / "psql"),
            "-h",
            str(root),
            "-p",
            str(port),
            "-U",
            "postgres",
            "-v",
            "ON_ERROR_STOP=1",
            "-c",
        ]
        run(*psql, f"CREATE USER bench PASSWORD '{PASSWORD}'")
        run(*psql, "CREATE DATABASE sweeps OWNER bench")
        yield f"postgresql+psycopg2://bench:{PASSWORD}@127.0.0.1:{port}/sweeps"
    finally:
        subprocess.run(
            [*prefix, str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"]
            if prefix[:1] != ["su"]
            else [*prefix, f"{bindir / 'pg_ctl'} -D {data} -m immediate stop"],
            capture_output=True,
            timeout=60,
        )
        shutil.rmtree(root, ignore_errors=True)


# ---- the documented URL, drivers and connection errors --------------------------------------


def _have(modules: set[str]):
    return lambda m: m in modules


def test_documented_url_is_opened_with_an_installed_driver():
    """`postgresql://` is psycopg 3 for SQLAlchemy 2.1; the [postgres] extra installs psycopg2."""
    url = "postgresql://user:pass@host/db"  # as README and `bench sweep --help` show it
    assert rdb_url(url, _have({"psycopg2"})) == "postgresql+psycopg2://user:pass@host/db"
    assert rdb_url(url, _have({"psycopg", "psycopg2"})) == url  # SQLAlchemy's default works
    assert rdb_url(url, _have(set())) == url  # nothing to switch to: opening says which is missing
    named = "postgresql+psycopg://user:pass@host/db"
    assert rdb_url(named, _have({"psycopg2"})) == named  # an explicit driver is never changed
    assert rdb_url("sqlite:///x.db", _have(set())) == "sqlite:///x.db"


def test_missing_driver_and_cannot_connect_are_two_different_one_line_errors(tmp_path):
    pytest.importorskip("psycopg2", reason="psycopg2 not installed (pip install psycopg2-binary)")
    port = _free_port()  # nothing listens there
    with pytest.raises(BenchError) as down:
        resolve_storage(f"postgresql://bench:{PASSWORD}@127.0.0.1:{port}/sweeps", tmp_path).open()
    msg = str(down.value)
    assert msg.startswith("cannot connect to storage postgresql://bench:***@127.0.0.1"), msg
    assert "missing driver" not in msg and PASSWORD not in msg and "\n" not in msg
    if importlib.util.find_spec("pg8000") is not None:
        pytest.skip("pg8000 is installed: no driver is missing to test with")
    with pytest.raises(BenchError) as nodriver:
        resolve_storage(f"postgresql+pg8000://bench:{PASSWORD}@127.0.0.1/sweeps", tmp_path).open()
    msg = str(nodriver.value)
    assert msg.startswith("storage postgresql+pg8000://bench:***@127.0.0.1/sweeps: missing driver")
    assert "'pg8000'" in msg and "cannot connect" not in msg
    assert PASSWORD not in msg and "\n" not in msg


def test_documented_url_without_any_driver_names_the_extra(tmp_path, monkeypatch):
    import sweeps.study as study

    if importlib.util.find_spec("psycopg") is not None:
        pytest.skip("psycopg 3 is installed: SQLAlchemy's default driver is there")
    monkeypatch.setattr(study, "_importable", lambda module: False)  # as if psycopg2 were absent
    with pytest.raises(BenchError) as e:
        resolve_storage(f"postgresql://bench:{PASSWORD}@127.0.0.1/sweeps", tmp_path).open()
    msg = str(e.value)
    assert "missing driver 'psycopg'" in msg and "pip install 'keystate-bench[postgres]'" in msg
    assert "cannot connect" not in msg and PASSWORD not in msg


def test_documented_url_opens_a_study_on_the_server(pg_url, tmp_path, monkeypatch):
    """Exactly `postgresql://user:pass@host/db`: no driver, no port (libpq reads PGPORT)."""
    monkeypatch.setenv("PGPORT", str(make_url(pg_url).port))
    url = f"postgresql://bench:{PASSWORD}@127.0.0.1/sweeps"
    ref = resolve_storage(url, tmp_path)
    assert ref.url == url and ref.kind == "postgresql"
    study = create_or_load(SweepSettings("awe", "PickCube", "his", "smoke"), ref, "documented")
    assert top_up(study, 2) == 2
    # the command line with the same URL reaches the study (which has no finished trial yet)
    res = _invoke(["--best", "--study", "documented", "--storage", url, "--workdir", str(tmp_path)])
    assert isinstance(res.exception, BenchError), res.output
    assert "no completed trial" in str(res.exception)
    with pytest.raises(BenchError) as bad:  # wrong password: the server answered, no driver issue
        resolve_storage(url.replace(PASSWORD, "not-the-password"), tmp_path).open()
    assert str(bad.value).startswith("cannot connect to storage postgresql://bench:***@127.0.0.1")
    assert "not-the-password" not in str(bad.value)


def _invoke(args: list[str]):
    import typer
    from typer.testing import CliRunner

    from sweeps.cli import sweep

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(sweep)
    return CliRunner().invoke(app, [*args, "--tracking-uri", "none"])


def _cli(args: list[str]) -> str:
    import typer
    from typer.testing import CliRunner

    from sweeps.cli import sweep

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(sweep)
    res = CliRunner().invoke(app, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output[-3000:]
    return res.output


def _documented(url: str) -> str:
    """The fixture's URL in the documented form: `postgresql://` without a driver name."""
    return url.replace("postgresql+psycopg2://", "postgresql://")


@pytest.mark.sim
def test_three_workers_on_one_postgres_study(pg_url, tmp_path, capfd):
    from sweeps_testlib import mlflow_runs, workdir_with_demos

    wd = workdir_with_demos(tmp_path / "w")
    capfd.readouterr()
    out = _cli(
        [
            "--method",
            "awe",
            "--task",
            "PickCube",
            "--objective",
            "his",
            "--trials",
            "6",
            "--workers",
            "3",
            "--profile",
            "smoke",
            "--storage",
            _documented(pg_url),
            "--study",
            "pg-awe",
            "--heartbeat",
            "5",
            "--workdir",
            str(wd),
            "--tracking-uri",
            f"sqlite:///{wd / 'mlflow.db'}",
        ]
    )
    logs = out + "".join(capfd.readouterr())  # includes the spawned workers' output (same fds)
    assert PASSWORD not in logs
    assert "bench:***@127.0.0.1" in logs and "[worker 2]" in logs

    study = optuna.load_study(study_name="pg-awe", storage=pg_url)
    trials = study.get_trials()
    assert [t.number for t in trials] == list(range(6))  # none lost, none duplicated
    assert len({t._trial_id for t in trials}) == 6
    assert all(t.state == TrialState.COMPLETE for t in trials)
    assert PASSWORD not in repr(study.user_attrs) + repr([t.user_attrs for t in trials])

    df = mlflow_runs(wd)
    parents, kids = df[df["tags.kind"] == "sweep"], df[df["tags.kind"] == "trial"]
    assert len(parents) == 1 and parents["tags.storage_kind"].iloc[0] == "postgresql"
    assert sorted(kids["tags.trial"].astype(int)) == list(range(6))
    assert (kids["tags.mlflow.parentRunId"] == parents["run_id"].iloc[0]).all()
    assert kids["tags.worker"].nunique() >= 2  # the trials really were shared out
    assert not any(PASSWORD in str(v) for v in df.to_numpy().ravel().tolist())

    # `--worker` joins the study (as from another machine) and runs only what is queued
    from sweeps.study import resolve_storage, top_up

    assert (
        top_up(
            optuna.load_study(study_name="pg-awe", storage=resolve_storage(pg_url, wd).open()), 8
        )
        == 2
    )
    capfd.readouterr()
    out = _cli(
        [
            "--worker",
            "--study",
            "pg-awe",
            "--storage",
            _documented(pg_url),
            "--workdir",
            str(wd),
            "--tracking-uri",
            f"sqlite:///{wd / 'mlflow.db'}",
        ]
    )
    assert "joining study pg-awe" in out and "COMPLETE 8" in out
    assert PASSWORD not in out + "".join(capfd.readouterr())
    trials = optuna.load_study(study_name="pg-awe", storage=pg_url).get_trials()
    assert [t.number for t in trials] == list(range(8)) and all(
        t.state == TrialState.COMPLETE for t in trials
    )
