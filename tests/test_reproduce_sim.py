"""bench reproduce on the simulator (smoke profile): a grid with two workers runs every cell
exactly once; a worker killed mid-grid is resumed by rerunning the command, with no cell run
twice. Uses the session's smoke demos (tests/sweeps_testlib.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
import typer
from optuna.trial import TrialState
from typer.testing import CliRunner

pytestmark = pytest.mark.sim
optuna.logging.set_verbosity(optuna.logging.WARNING)
REPO = Path(__file__).resolve().parent.parent


def _cli(args: list[str], code: int = 0) -> str:
    from sweeps.cli import reproduce

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(reproduce)
    res = CliRunner().invoke(app, args, catch_exceptions=False)
    assert res.exit_code == code, res.output
    return res.output


def _study(wd: Path) -> optuna.Study:
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    storage = JournalStorage(JournalFileBackend(str(wd / "optuna.journal")))
    (summary,) = optuna.get_all_study_summaries(storage)
    return optuna.load_study(study_name=summary.study_name, storage=storage)


def _cell_runs(wd: Path):
    from sweeps_testlib import mlflow_runs

    df = mlflow_runs(wd)
    return df[df["tags.cell"].notna()] if "tags.cell" in df else df.iloc[0:0]


def _reproduce_in_subprocess(
    tmp_path: Path, workers: int, extra: tuple[str, ...] = (), **popen
) -> tuple[Path, list[str], subprocess.Popen]:
    """`bench reproduce ARGS --workers N` of two smoke ground-truth cells, started in a
    subprocess: (workdir, ARGS, the process)."""
    from sweeps_testlib import workdir_with_demos

    wd = workdir_with_demos(tmp_path / "w")
    args = ["--table", "1", "--profile", "smoke", "--seeds", "2", "--tasks", "PickCube"]
    args += ["--methods", "ground_truth", "--workdir", str(wd), "--out", str(tmp_path)]
    env = os.environ | {"PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    env.pop("MLFLOW_TRACKING_URI", None)
    cmd = [sys.executable, "-m", "bench.cli", "reproduce", *args, "--workers", str(workers)]
    popen = {"stdout": subprocess.PIPE, "stderr": subprocess.STDOUT, "text": True} | popen
    return wd, args, subprocess.Popen([*cmd, *extra], env=env, cwd=REPO, **popen)


def _grid_mid_cell(tmp_path: Path, **popen) -> tuple[Path, list[str], subprocess.Popen, list]:
    """`_reproduce_in_subprocess` with two workers, returned once a cell is running (its trial
    has a run): (workdir, ARGS, parent, running trials)."""
    wd, args, parent = _reproduce_in_subprocess(tmp_path, 2, **popen)
    running: list = []
    deadline = time.time() + 420
    while not running and time.time() < deadline and parent.poll() is None:
        time.sleep(0.5)
        if not (wd / "optuna.journal").exists():
            continue
        try:
            trials = _study(wd).get_trials(states=(TrialState.RUNNING,))
        except ValueError:  # the study is being created
            continue
        running = [t for t in trials if "run_id" in t.user_attrs]  # mid-cell
    assert running, parent.communicate()[0]
    return wd, args, parent, running


def test_two_workers_run_every_cell_of_a_grid_exactly_once(tmp_path):
    from sweeps_testlib import workdir_with_demos

    wd = workdir_with_demos(tmp_path / "w")
    args = ["--table", "2", "--profile", "smoke", "--seeds", "2", "--tasks", "PickCube"]
    args += ["--methods", "random,last_state,uniform", "--workdir", str(wd), "--out", str(tmp_path)]
    _cli(args + ["--workers", "2"])
    study = _study(wd)
    keys = {
        "label/cotpc/random/PickCube/s0",
        "label/cotpc/random/PickCube/s1",
        "label/cotpc/last_state/PickCube/s0",
        "label/cotpc/uniform/PickCube/s0",
    }
    assert {t.params["cell"] for t in study.trials} == keys and len(study.trials) == 4
    assert all(
        t.state == TrialState.COMPLETE and "skipped" not in t.user_attrs for t in study.trials
    )
    # spawned workers ran them (which one takes how many depends on start-up times)
    assert f":{os.getpid()}" not in " ".join(t.user_attrs["worker"] for t in study.trials)
    runs = _cell_runs(wd)
    assert sorted(runs["tags.cell"]) == sorted(keys)  # one run per cell
    assert set(runs["status"]) == {"FINISHED"} and set(runs["tags.kind"]) == {"label"}
    assert runs["metrics.his"].notna().all()
    out = _cli(args + ["--workers", "1"])  # again: every cell is finished, nothing runs
    assert "4 finished before (skipped), 0 run now" in out
    assert len(_cell_runs(wd)) == 4 and len(_study(wd).trials) == 4
    assert "All 4 cells of this command have a FINISHED run" in (tmp_path / "table2.md").read_text()


def test_resume_after_killing_a_worker_mid_grid_runs_no_cell_twice(tmp_path):
    wd, args, parent, running = _grid_mid_cell(tmp_path)
    victim = running[0]
    os.kill(int(victim.user_attrs["worker"].rsplit(":", 1)[1]), signal.SIGKILL)
    out, _ = parent.communicate(timeout=600)
    assert parent.returncode == 1 and "rerun the same command" in out, out
    assert _study(wd).trials[victim.number].state == TrialState.RUNNING  # left by the dead worker

    out = _cli(args + ["--workers", "1"])  # resume
    assert "1 finished before (skipped), 1 run now" in out
    assert "1 trial(s) of dead workers queued again" in out
    runs = _cell_runs(wd)
    finished = runs[runs["status"] == "FINISHED"]
    assert sorted(finished["tags.cell"]) == [
        "run/cotpc/ground_truth/PickCube/s0",
        "run/cotpc/ground_truth/PickCube/s1",
    ]  # every cell once, none twice
    killed = runs[runs["run_id"] == victim.user_attrs["run_id"]].iloc[0]
    assert killed["status"] == "KILLED" and killed["tags.cell"] == victim.params["cell"]
    (again,) = [t for t in _study(wd).trials if t.user_attrs.get("resumes")]
    assert again.params["cell"] == victim.params["cell"]  # the killed attempt's training goes on
    assert again.user_attrs["resumes"] == victim.user_attrs["run_id"]
    states = sorted(t.state.name for t in _study(wd).trials)
    assert states == ["COMPLETE", "COMPLETE", "FAIL"]
    assert "All 2 cells" in (tmp_path / "table1.md").read_text()


def test_sigterm_to_the_parent_alone_stops_the_workers_and_kills_their_cells(tmp_path):
    """`kill <pid>` of `bench reproduce` (SIGTERM to the parent only, as a scheduler or a
    session's end sends it) while its two spawned workers run cells: one line, exit 143, no
    traceback, no worker left running, and the cells' runs KILLED, not RUNNING. Before, the
    parent waited for workers that never heard of the signal."""
    # its own session: the signal below reaches the parent alone
    wd, _, parent, running = _grid_mid_cell(tmp_path, start_new_session=True)
    os.kill(parent.pid, signal.SIGTERM)
    out, _ = parent.communicate(timeout=120)
    assert parent.returncode == 143, out
    assert "Traceback" not in out and "warning:" not in out, out
    assert out.strip().splitlines()[-1].startswith("interrupted during"), out
    pids = {int(t.user_attrs["worker"].rsplit(":", 1)[1]) for t in running}
    for pid in pids:  # the workers are gone (os.kill(pid, 0) raises once a pid is free)
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    runs = _cell_runs(wd)
    assert "RUNNING" not in set(runs["status"]), runs[["tags.cell", "status"]]
    for t in running:
        assert runs.set_index("run_id").loc[t.user_attrs["run_id"], "status"] == "KILLED"


def test_a_killed_reproduce_keeps_the_cells_it_finished_in_its_archive(tmp_path):
    """`--archive`: a cell's run is in the archive as soon as the cell finishes, so a machine
    lost mid-table (here: SIGKILL of the command while its second cell runs, so nothing runs
    at its end) keeps the first cell. A session's finished cells were lost with its machine
    because the archive was written only as the command ended."""
    from bench.archive import read_archive

    arch = tmp_path / "runs"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    wd, _, parent = _reproduce_in_subprocess(tmp_path, 1, ("--archive", str(arch)), **quiet)
    deadline = time.time() + 420
    while not list(arch.glob("*.json")) and time.time() < deadline and parent.poll() is None:
        time.sleep(0.2)
    still_running = parent.poll() is None
    parent.kill()
    parent.wait(timeout=60)
    assert still_running, "the command ended before a cell was archived"
    docs = read_archive(arch)
    assert len(docs) == 1 and docs[0]["status"] == "FINISHED"
    finished = [t for t in _study(wd).trials if t.state == TrialState.COMPLETE]
    assert [t.user_attrs["run_id"] for t in finished] == [docs[0]["run_id"]]


def test_archive_carries_a_table_to_a_fresh_workdir(tmp_path):
    """`--archive`: the first machine's cells are exported as each finishes (and the store once
    more as the command ends: nothing new then); on a fresh workdir (another machine, a new
    session) they are imported and skipped, and the table is the same."""
    from sweeps_testlib import workdir_with_demos

    arch = tmp_path / "runs"
    args = ["--table", "2", "--profile", "smoke", "--seeds", "1", "--tasks", "PickCube"]
    args += ["--methods", "last_state,uniform", "--workers", "1", "--archive", str(arch)]
    first = workdir_with_demos(tmp_path / "a")
    out = _cli(args + ["--workdir", str(first), "--out", str(tmp_path / "ra")])
    assert "no runs yet" in out and out.count("run archived in") == 2
    assert "0 run(s) written to" in out and "2 already there" in out
    assert len(list(arch.glob("*.json"))) == 2

    fresh = workdir_with_demos(tmp_path / "b")
    out = _cli(args + ["--workdir", str(fresh), "--out", str(tmp_path / "rb")])
    assert "2 run(s) imported from" in out and "2 finished before (skipped), 0 run now" in out
    assert "0 run(s) written to" in out and "2 already there" in out
    table = [(tmp_path / r / "table2.md").read_text() for r in ("ra", "rb")]
    assert "All 2 cells of this command have a FINISHED run" in table[1]
    # the same table, naming the same runs (an imported run goes by its archived id), but
    # for the line that says when and from which store it was generated
    strip = [[ln for ln in t.splitlines() if not ln.startswith("Generated ")] for t in table]
    assert strip[0] == strip[1]
    assert all(p.stem in table[1] for p in arch.glob("*.json"))


def test_a_worker_with_an_archive_exports_the_cells_it_finishes(tmp_path):
    """`bench reproduce --worker --archive`: a joining worker's cells reach the archive as they
    finish, whether or not the parent that queued them still runs (here: none runs)."""
    from sweeps_testlib import workdir_with_demos

    from bench import reproduce as rp
    from bench.archive import read_archive
    from bench.tracking import make_tracker
    from sweeps.grid import GridSettings, create_or_load, top_up
    from sweeps.study import resolve_storage

    wd = workdir_with_demos(tmp_path / "w")
    cells = rp.expand(rp.get_table(2), "smoke", 1, ["PickCube"], ["last_state"])
    settings = GridSettings(2, "smoke", tuple(cells))
    ref = resolve_storage(None, wd)
    study = create_or_load(settings, ref)
    assert top_up(study, settings, ref, make_tracker(wd, None)).added == 1
    arch = tmp_path / "runs"
    args = ["--worker", "--study", study.study_name, "--workdir", str(wd), "--workers", "1"]
    _cli(args + ["--archive", str(arch)])
    (doc,) = read_archive(arch)
    (t,) = _study(wd).trials
    assert t.state == TrialState.COMPLETE and doc["run_id"] == t.user_attrs["run_id"]
