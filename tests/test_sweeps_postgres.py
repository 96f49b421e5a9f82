"""Three workers on one PostgreSQL (RDB) study: the budget is met with no lost or duplicated trials.

Starts a throw-away PostgreSQL cluster (initdb in a temp dir, loopback port, password auth) when
the server binaries are installed (PATH or Debian's /usr/lib/postgresql/*/bin) and psycopg2 is
importable; runs it as the `postgres` user when the tests run as root; removes it afterwards.
Skips cleanly otherwise.
"""

from __future__ import annotations

import glob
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


def _cli(args: list[str]) -> str:
    import typer
    from typer.testing import CliRunner

    from sweeps.cli import sweep

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(sweep)
    res = CliRunner().invoke(app, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output[-3000:]
    return res.output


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
            pg_url,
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
            pg_url,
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
