"""Bad input and interruptions at every stage (issue 30): one line, exit 2 (or 130/143), no
traceback, nothing left behind.

Every case drives the real entry point, `bench.cli.main` (in this process, which is what the
console script calls; a few in a subprocess where the process boundary matters), and fails
before anything is simulated, so the file runs in seconds. The one interrupt of a real simulator
run is marked `sim`.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench import interrupts
from bench.errors import BenchError

ROOT = Path(__file__).resolve().parent.parent
RUN = ["run", "--method", "awe", "--task", "PickCube", "--profile", "smoke"]
LABEL = ["label", "--method", "awe", "--task", "PickCube", "--profile", "smoke"]
SWEEP = ["sweep", "--method", "awe", "--task", "PickCube", "--profile", "smoke"]
DEMOS = ["demos", "--task", "PickCube", "--num", "2"]
UNWRITABLE = "/proc/bench-cannot-create"  # mkdir fails here, even for root


def _one_line_error(code: int, err: str, *needles: str) -> None:
    lines = err.splitlines()
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert "Traceback" not in err
    for n in needles:
        assert n in err, err


@pytest.fixture
def text_file(tmp_path) -> Path:
    p = tmp_path / "notes.txt"
    p.write_text("my notes\n")
    return p


# ---- validate before working: numbers -------------------------------------------------------

NUMBERS = [
    (RUN + ["--seed", "-1"], "valid seeds are integers 0 to 4294967295"),
    (RUN + ["--seed", str(2**32)], "valid seeds are integers 0 to 4294967295"),
    (RUN + ["--seed", "abc"], "--seed"),
    (LABEL + ["--seed", "-7"], "valid seeds are integers 0 to 4294967295"),
    (SWEEP + ["--seed", "-1"], "valid seeds are integers 0 to 4294967295"),
    (SWEEP + ["--sampler-seed", "-1"], "--sampler-seed"),
    (RUN + ["--train", "iters=-5"], "train: iters=-5 is out of range: valid values are >= 1"),
    (RUN + ["--train", "lr=0"], "train: lr=0.0 is out of range: valid values are > 0"),
    (RUN + ["--train", "lr=NaN"], "non-finite"),
    (RUN + ["--train", "lr=1e999"], "non-finite"),
    (RUN + ["--train", "batch_size=0"], "batch_size=0"),
    (RUN + ["--train", "seed=-2"], "train: seed=-2"),
    (RUN + ["--train", "min_lr_ratio=2"], "<= 1"),
    (RUN + ["--train", "iters=abc"], "expected int"),
    (RUN + ["--set", "num_slots=" + "9" * 5000], "too large"),
    (RUN + ["--num-demos", "0"], "--num-demos must be >= 1"),
    (DEMOS + ["--num", "0"], "--num"),
    (DEMOS + ["--num", "-3"], "--num"),
    (DEMOS + ["--workers", "0"], "--workers"),
    (DEMOS + ["--demo-noise", "-0.1"], "--demo-noise"),
    (SWEEP + ["--trials", "-3"], "--trials"),
    (SWEEP + ["--trials", "0"], "--trials"),
    (SWEEP + ["--workers", "0"], "--workers"),
    (SWEEP + ["--best", "--rerun-seeds", "-1"], "--rerun-seeds"),
    (SWEEP + ["--heartbeat", "0"], "--heartbeat"),
    (["reproduce", "--table", "2", "--workers", "0", "--dry-run"], "--workers"),
    (["reproduce", "--table", "2", "--seeds", "0", "--dry-run"], "--seeds"),
    (["report", "--table", "2", "--seeds", "0"], "--seeds"),
    (["perf", "policies", "--iters", "0"], "--iters"),
    (["perf", "eval", "--episodes", "0"], "--episodes"),
]


@pytest.mark.parametrize("args,needle", NUMBERS, ids=[" ".join(a)[-40:] for a, _ in NUMBERS])
def test_bad_numbers_are_one_line_before_any_work(bench, tmp_path, args, needle):
    code, _, err = bench(*args)
    _one_line_error(code, err, needle)
    assert not (tmp_path / "wd").exists()  # no workdir, demo, lock, study or run


# ---- validate before working: names and usage ----------------------------------------------

USAGE = [
    (["run", "--method", "nope", "--task", "PickCube"], "valid methods"),
    (["run", "--method", "awe", "--task", "Nope"], "valid tasks"),
    (RUN + ["--policy", "nope"], "valid policies"),
    (["run", "--method", "awe", "--task", "PickCube", "--profile", "nope"], "valid profiles"),
    (SWEEP + ["--objective", "nope"], "valid objectives"),
    (RUN + ["--bogus"], "No such option: --bogus"),
    (["run", "--method", "awe"], "Missing option '--task'"),
    (["nosuchcommand"], "No such command"),
    (["tasks", "extra"], "unexpected extra argument"),
    (RUN + ["--gt-convention", "nope"], "nope"),
    (["perf", "infocon", "--set", "bogus=1"], "unknown config field(s) bogus; valid: "),
    (["perf", "infocon", "--set", "matmul_dtype=float16"], "'float32', 'bfloat16'"),
]


@pytest.mark.parametrize("args,needle", USAGE, ids=[" ".join(a)[-40:] for a, _ in USAGE])
def test_bad_names_and_usage_are_one_line(bench, tmp_path, args, needle):
    code, _, err = bench(*args)
    _one_line_error(code, err, needle)
    assert not (tmp_path / "wd").exists()


def test_names_match_case_insensitively_and_canonically():
    """One rule for every registry: case-insensitive, the registry's spelling is what runs."""
    from bench.labelling import get_spec
    from bench.policies import get_policy
    from bench.profiles import get_profile
    from bench.spec import canonical_method, resolve
    from bench.tasks import get_task
    from sweeps.objectives import get_objective

    assert get_spec("AWE").name == "awe" and get_spec("Ground_Truth").name == "ground_truth"
    assert get_policy("CoTPC").name == "cotpc" and get_profile("Smoke").name == "smoke"
    assert get_task("pickcube").name == "PickCube" and get_objective("HIS").name == "his"
    assert canonical_method("None") == "none" and canonical_method("AwE") == "awe"
    args = resolve("AWE", "pickcube", "SMOKE", policy="COTPC")
    assert (args.method, args.task.name, args.profile.name, args.policy.name) == (
        "awe",
        "PickCube",
        "smoke",
        "cotpc",
    )
    with pytest.raises(BenchError, match="valid methods: .*awe"):
        get_spec("awee")


# ---- validate before working: places (workdir, outputs, tracking, storage) -----------------


def test_workdir_that_is_a_file_or_uncreatable(bench, text_file):
    for cmd in (RUN, LABEL, DEMOS, SWEEP):
        code, _, err = bench(*cmd, "--workdir", str(text_file))
        _one_line_error(code, err, "is a file, not a folder")
        code, _, err = bench(*cmd, "--workdir", UNWRITABLE)
        _one_line_error(code, err, "workdir", "cannot write in /proc")
    assert text_file.read_text() == "my notes\n"


def test_workdir_under_a_file(bench, text_file):
    code, _, err = bench(*DEMOS, "--workdir", str(text_file / "wd"))
    _one_line_error(code, err, "is a file, not a folder")


def test_output_paths_are_checked_first(bench, tmp_path, text_file):
    (tmp_path / "adir").mkdir()
    cases = [
        (LABEL + ["--out", f"{UNWRITABLE}/labels.json"], "cannot write"),
        (LABEL + ["--out", str(tmp_path / "adir")], "is a folder"),
        (LABEL + ["--out", str(text_file / "labels.json")], "is a file, not a folder"),
        (LABEL + ["--out", str(tmp_path / ("x" * 300 + ".json"))], "longer than"),
        (DEMOS + ["--out", f"{UNWRITABLE}/pick.h5"], "cannot write"),
        (DEMOS + ["--out", str(tmp_path / "pick.json")], "name the .h5 file"),
        (["report", "--out", f"{UNWRITABLE}/r"], "cannot write"),
        (["report", "--out", str(text_file)], "is a file, not a folder"),
    ]
    for args, needle in cases:
        code, _, err = bench(*args)
        _one_line_error(code, err, needle)
    assert not (tmp_path / "wd").exists()


def test_tracking_uris_are_checked_first(bench, tmp_path, text_file):
    cases = [
        ("foo://bar", "unknown scheme 'foo'"),
        ("mlruns", "unknown scheme"),
        ("http://127.0.0.1:9", "cannot reach the tracking server"),
        (f"sqlite:///{text_file}/mlflow.db", "is a file"),
        (f"sqlite:///{tmp_path}/elsewhere/deeper/mlflow.db", "does not exist"),
        (f"sqlite:///{tmp_path}", "is a folder"),
    ]
    for uri, needle in cases:
        for cmd in (RUN, LABEL, SWEEP):
            t0 = time.perf_counter()
            code, _, err = bench(*cmd, "--tracking-uri", uri)
            _one_line_error(code, err, needle)
            assert time.perf_counter() - t0 < 10  # no minutes of retries
    code, _, err = bench("report", "--tracking-uri", "foo://x")
    _one_line_error(code, err, "unknown scheme")
    assert not (tmp_path / "wd").exists() and not (tmp_path / "elsewhere").exists()


def test_report_on_a_workdir_without_runs_is_refused(bench, tmp_path):
    (tmp_path / "empty").mkdir()
    code, _, err = bench("report", "--workdir", str(tmp_path / "empty"), "--out", "r")
    _one_line_error(code, err, "no MLflow store")
    assert list((tmp_path / "empty").iterdir()) == [] and not (tmp_path / "r").exists()


def test_storage_that_is_not_a_journal_is_never_written(bench, tmp_path, text_file):
    before = text_file.read_bytes()
    for args in (
        SWEEP + ["--storage", str(text_file)],
        SWEEP + ["--storage", f"journal:{text_file}"],
        ["reproduce", "--table", "2", "--dry-run", "--storage", str(text_file)],
        SWEEP + ["--worker", "--study", "s", "--storage", str(text_file)],
    ):
        code, _, err = bench(*args)
        _one_line_error(code, err, "is not an Optuna journal")
    assert text_file.read_bytes() == before  # not one byte appended
    code, _, err = bench(*SWEEP, "--storage", str(tmp_path))
    _one_line_error(code, err, "is a folder")
    assert not (tmp_path / "wd").exists()


def test_storage_error_is_one_line_in_a_fresh_process(tmp_path, text_file):
    """Optuna's ExperimentalWarning and Click's usage box never come before the line."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    env |= {"PYTHONPATH": str(ROOT), "BENCH_HOME": str(tmp_path / "wd")}
    for args in (
        SWEEP + ["--storage", "sqlite:///" + str(text_file / "x.db")],
        RUN + ["--seed", "abc"],
    ):
        p = subprocess.run(
            [sys.executable, "-m", "bench.cli", *args],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
            timeout=120,
        )
        _one_line_error(p.returncode, p.stderr)


# ---- shared state is created whole ------------------------------------------------------------


def test_half_built_mlflow_db_without_runs_is_rebuilt(tmp_path, capsys):
    from bench.tracking import make_tracker

    wd = tmp_path / "wd"
    wd.mkdir()
    con = sqlite3.connect(wd / "mlflow.db")  # what an interrupted schema creation left
    con.execute("create table runs (run_uuid varchar(32) primary key)")
    con.execute("create table assessments (id integer)")
    con.commit()
    con.close()
    tracker = make_tracker(wd)
    rid = tracker.start_run("after-repair")
    tracker.end_run(rid)
    assert [r.run_id for r in tracker.finished_runs()] == [rid]
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "half-built" in err[0] and "moved to mlflow.db.broken-" in err[0]
    assert sorted(p.name.split("-")[0] for p in wd.iterdir()) == ["mlflow.db", "mlflow.db.broken"]


def test_interrupted_schema_creation_leaves_no_database(tmp_path, monkeypatch):
    import mlflow.store.tracking.sqlalchemy_store as sa_store

    from bench.tracking import make_tracker

    def interrupted(uri, root):
        Path(uri.removeprefix("sqlite:///")).write_bytes(b"half")  # a half-written temp file
        raise KeyboardInterrupt

    monkeypatch.setattr(sa_store, "SqlAlchemyStore", interrupted)
    with pytest.raises(KeyboardInterrupt):
        make_tracker(tmp_path / "wd")
    # no mlflow.db and no temporary file (only the empty lock file of the build)
    assert [p.name for p in (tmp_path / "wd").iterdir()] == ["mlflow.db.lock"]


def test_demo_generation_resumes_from_finished_attempts(tmp_path, monkeypatch):
    """`bench demos --num 4` stopped after 2 demos makes only the other 2 next time."""
    import numpy as np

    import bench.demos as demos
    from bench.tasks import get_task

    task, tried = get_task("PickCube"), []

    def episode(seed: int, T: int = 4) -> demos.Episode:
        obs = np.full((T + 1, task.obs_dim), seed, np.float32)
        states = {"actors": {"cube": np.zeros((T + 1, 13), np.float32)}}
        flags = {k: np.arange(T + 1) >= 2 for k in task.predicates}
        return demos.Episode(
            seed, obs, np.zeros((T, 8), np.float32), flags, states, np.ones(T, bool), T
        )

    def attempts(task, workers, batch, split="seen", reset_only=False, seeds=None):
        for s in seeds:
            if stop_after is not None and len(tried) == stop_after:
                raise KeyboardInterrupt
            tried.append(s)
            yield demos.Attempt(s, "ok", episode(s))

    monkeypatch.setattr(demos, "_attempts", attempts)
    monkeypatch.setattr(demos, "pin_for", lambda task, num: None)
    cache = demos.AttemptCache(task, tmp_path)
    stop_after: int | None = 2
    with pytest.raises(KeyboardInterrupt):
        demos.ensure_demos(task, 4, tmp_path, progress=False)
    assert len(tried) == 2 and "2 finished demos" in cache.kept()
    stop_after = None
    info = demos.ensure_demos(task, 4, tmp_path, progress=False)
    assert tried == [0, 1, 2, 3] and info.kept == 4  # seeds 0 and 1 came from the cache
    assert not cache.dir.exists()  # the set is written: the partial attempts are gone


# ---- interrupts ---------------------------------------------------------------------------------


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_interrupt_is_one_line_naming_the_stage(bench, monkeypatch, sig, code):
    import bench.demos as demos

    def stopped(*a, **k):
        with interrupts.stage("demos PickCube", "3 finished demos kept"):
            os.kill(os.getpid(), sig)
            time.sleep(5)  # the handler raises before this ends

    monkeypatch.setattr(demos, "ensure_demos", stopped)
    got, _, err = bench(*DEMOS)
    assert got == code and "Traceback" not in err
    assert err.splitlines() == ["interrupted during demos PickCube; 3 finished demos kept"]


def test_sigterm_marks_the_tracked_run_killed():
    from bench.tracking import RUN_KILLED, NullTracker, tracked_run

    tracker = NullTracker()
    interrupts.reset()
    with pytest.raises(KeyboardInterrupt), tracked_run(tracker, "r") as rid:
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    assert tracker.runs[rid].status == RUN_KILLED
    assert interrupts.caught() == signal.SIGTERM
    interrupts.reset()


@pytest.mark.sim
def test_ctrl_c_during_demo_generation_keeps_the_finished_demos(tmp_path):
    """A real `bench demos` with 2 simulator workers, Ctrl-C (SIGINT to the process group)
    after the first demo: one line, exit 130, no worker traceback; the next call reuses it."""
    env = os.environ | {"PYTHONPATH": str(ROOT), "BENCH_HOME": str(tmp_path / "wd")}
    cmd = [sys.executable, "-m", "bench.cli", "demos", "--task", "PickCube", "--num", "6"]
    p = subprocess.Popen(
        cmd + ["--workers", "2"],
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
        env=env,
        cwd=tmp_path,
        start_new_session=True,
    )
    partial = tmp_path / "wd" / "demos" / "PickCube"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and not list(partial.glob("*/.partial-*/*.pkl")):
        time.sleep(0.5)
    os.killpg(p.pid, signal.SIGINT)
    err = p.communicate(timeout=120)[1]
    assert p.returncode == 130, err
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("interrupted during demos PickCube; ") and "the next call" in last
    kept = len(list(partial.glob("*/.partial-*/*.pkl")))
    assert kept >= 1
    log = err.replace("\r", "\n")
    assert "\r" not in err and all(len(line) < 300 for line in log.splitlines())
    again = subprocess.run(
        cmd[:-1] + ["1"], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=240
    )
    assert again.returncode == 0 and "attempted" in again.stdout, again.stderr
    meta = json.loads(next((partial).glob("*/n1-*.json")).read_text())
    assert len(meta["episodes"]) == 1


# ---- readable logs ------------------------------------------------------------------------------


def test_progress_in_a_log_is_a_line_every_few_percent(capsys):
    from bench.progress import LineBar, progress_bar

    bar = progress_bar(100, "demos PickCube", unit="demo")  # stderr is captured: not a terminal
    assert isinstance(bar, LineBar) and interrupts.message().startswith(
        "interrupted during demos PickCube"
    )
    for _ in range(100):
        bar.update(1)
        bar.set_postfix(failed=0)
    bar.close()
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert "\r" not in err and len(lines) == 20
    assert lines[0].startswith("demos PickCube: 5/100 (5 %)") and "failed=0" in lines[0]
    assert lines[-1].startswith("demos PickCube: 100/100 (100 %)")
    assert "demos PickCube" not in interrupts.message()  # the closed bar left the stage stack


def test_progress_in_a_log_also_writes_on_time():
    import io

    from bench.progress import LineBar

    out = io.StringIO()
    bar = LineBar(1_000_000, "train", stream=out, every_s=0.0)
    bar.update(1)
    bar.update(1)
    bar.close()
    assert out.getvalue().splitlines()[-1].startswith("train: 2/1000000 (0 %)")
    assert len(out.getvalue().splitlines()) == 2


def test_an_interrupt_swallowed_by_a_finaliser_is_delivered_again(monkeypatch, capsys):
    """SIGTERM that lands while the garbage collector runs a finaliser raises KeyboardInterrupt
    there, where Python prints "Exception ignored in ..." with a traceback and drops it (the
    command would run on: seen once in a reproduce worker). bench.interrupts delivers it to the
    main thread again, silently."""
    monkeypatch.setattr(sys, "unraisablehook", sys.unraisablehook)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    class Finaliser:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGTERM)  # the handler runs here, inside __del__
            time.sleep(0.01)

    interrupts.reset()
    interrupts.install()
    try:
        with pytest.raises(KeyboardInterrupt):
            Finaliser()  # dropped at once: __del__ runs, its KeyboardInterrupt is unraisable
            deadline = time.monotonic() + 10  # it arrives between bytecodes, ~50 ms later
            while time.monotonic() < deadline:
                time.sleep(0.001)
        assert interrupts.caught() == signal.SIGTERM
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        interrupts.reset()
    err = capsys.readouterr().err
    assert "Exception ignored" not in err and "Traceback" not in err


def test_a_signal_inside_a_deferred_block_interrupts_as_the_block_ends():
    """interrupts.deferred: a SIGTERM that lands while a tracked run is created and named is
    held until the (outermost) block ends, then raised; without one the block runs on as usual.
    An orphan RUNNING run in `bench reproduce` came from a signal between the two."""
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    done: list[str] = []
    interrupts.reset()
    interrupts.install()
    try:
        with pytest.raises(KeyboardInterrupt):
            with interrupts.deferred():
                with interrupts.deferred():
                    os.kill(os.getpid(), signal.SIGTERM)
                    time.sleep(0.05)  # the handler has run by now
                    done.append("created")
                done.append("named")  # the inner block's end does not raise yet
            done.append("never")
        assert done == ["created", "named"] and interrupts.caught() == signal.SIGTERM
        with interrupts.deferred():
            done.append("quiet")
        assert done[-1] == "quiet"
    finally:
        for s, h in handlers.items():
            signal.signal(s, h)
        interrupts.reset()


def test_an_error_raised_by_an_interrupted_library_call_is_the_interrupt(bench, monkeypatch):
    """A signal that lands inside a library call can come out as that library's error (sqlite's
    "interrupted" through SQLAlchemy, seen once in the suite): after a signal, one line and
    exit 143, not a traceback; without one, the error is not hidden."""
    import bench.labelling as labelling

    def interrupted_call():
        interrupts._caught.append((signal.SIGTERM, ()))  # the handler ran: a signal was caught
        raise RuntimeError("(sqlite3.OperationalError) interrupted")

    monkeypatch.setattr(labelling, "registry", interrupted_call)
    code, _, err = bench("methods")
    assert code == 143 and err.strip().startswith("interrupted during") and "Traceback" not in err

    def failing_call():
        raise RuntimeError("a real bug")

    monkeypatch.setattr(labelling, "registry", failing_call)
    with pytest.raises(RuntimeError, match="a real bug"):
        bench("methods")
