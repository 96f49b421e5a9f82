"""Shared fixtures: a session workdir with real (motion-planned) demos, generated once."""

from __future__ import annotations

import contextlib
import io
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

os.environ.setdefault("PYTHONWARNINGS", "ignore")


@pytest.fixture
def bench(tmp_path, monkeypatch, capsys):
    """`bench ARGS` through the real entry point (bench.cli.main, what the console script calls)
    in this process, from tmp_path with the workdir at tmp/wd: (exit code, stdout, stderr)."""
    from bench import interrupts
    from bench.cli import main

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("BENCH_HOME", str(tmp_path / "wd"))
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("BENCH_SWEEP_STORAGE", raising=False)
    handlers = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def call(*args: str) -> tuple[int, str, str]:
        interrupts.reset()
        capsys.readouterr()
        try:
            with pytest.raises(SystemExit) as e:
                main(list(args))
        finally:
            for s, h in handlers.items():
                signal.signal(s, h)
        out = capsys.readouterr()
        return int(e.value.code or 0), out.out, out.err

    return call


@pytest.fixture
def script(monkeypatch):
    """Import a module of scripts/ by name (scripts/ on sys.path for the test: they import
    their siblings by name)."""
    import importlib

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    return importlib.import_module


@pytest.fixture(autouse=True)
def _process_hooks_restored():
    """A test that calls the CLI in-process (bench.cli.main -> bench.interrupts.install) leaves
    the interpreter's unraisable-exception hook as it found it (pytest's own)."""
    hook = sys.unraisablehook
    yield
    sys.unraisablehook = hook


@pytest.fixture
def one_thread():
    """torch on one CPU thread inside the test (bit-reproducible fits), restored after."""
    import torch  # noqa: PLC0415

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def sim_workdir(tmp_path_factory) -> Path:
    """One workdir for every simulator test of the session (demos are reused across tests)."""
    return tmp_path_factory.mktemp("bench-home")


@pytest.fixture(scope="session")
def demo_sets(sim_workdir):
    """Two real demos per task (PickCube, StackCube, PegInsertion), generated once per session."""
    from bench.demos import ensure_demos
    from bench.tasks import get_task

    out = {}

    def get(task_name: str, num: int = 2):
        key = (task_name, num)
        if key not in out:
            out[key] = ensure_demos(
                get_task(task_name), num, sim_workdir, workers=1, progress=False
            )
        return out[key]

    return get


# (policy, method) of the store's PickCube `smoke` runs, all seed 0; the first is run twice
SMOKE_CELLS = (
    ("cotpc", "ground_truth"),
    ("cotpc", "last_state"),
    ("dt_keys", "ground_truth"),
    ("bc", "none"),
)


@pytest.fixture(scope="session")
def smoke_store(tmp_path_factory, sim_workdir, demo_sets):
    """One store of PickCube `smoke` runs and its `bench report`, made once per session for the
    tests that read runs and reports (they only read it; mark them
    `pytest.mark.xdist_group("smoke_store")` so one xdist worker makes it).

    In order: README's `bench run --method ground_truth --task PickCube --profile smoke` through
    the console script; `last_state`, `dt_keys` on ground truth and BC without key states
    in-process (same entry point, no second interpreter start); the first command again, which
    must reuse the demos and labels; then `bench report --out <workdir>/report`.
    Returns .workdir, .report (the folder), .stdout {(policy, method): [stdout of each run]}.
    """
    from bench.cli import main

    demo_sets("PickCube", 4)  # the smoke profile's demo count, shared with the other sim tests
    wd = tmp_path_factory.mktemp("smoke-store")
    shutil.copytree(sim_workdir / "demos", wd / "demos")
    script = Path(sys.executable).with_name("bench")  # the console script README's commands use
    cli = [str(script)] if script.exists() else [sys.executable, "-m", "bench.cli"]
    base = ["--task", "PickCube", "--profile", "smoke", "--workdir", str(wd)]
    readme = ["run", "--method", "ground_truth", *base]
    env = {k: v for k, v in os.environ.items() if k != "MLFLOW_TRACKING_URI"}  # the workdir's store
    r = subprocess.run([*cli, *readme], capture_output=True, text=True, env=env, timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    stdout = {SMOKE_CELLS[0]: [r.stdout]}

    def here(args: list[str]) -> str:
        buf = io.StringIO()
        with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(buf):
            mp.delenv("MLFLOW_TRACKING_URI", raising=False)
            try:
                main(args)
            except SystemExit as e:
                assert not e.code, f"bench {' '.join(args)}: exit {e.code}\n{buf.getvalue()}"
        return buf.getvalue()

    for policy, method in SMOKE_CELLS[1:]:
        out = here(["run", "--policy", policy, "--method", method, "--seed", "0", *base])
        stdout[(policy, method)] = [out]
    stdout[SMOKE_CELLS[0]].append(here(readme))
    r = subprocess.run(
        [*cli, "report", "--workdir", str(wd), "--out", str(wd / "report")],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    return SimpleNamespace(workdir=wd, report=wd / "report", stdout=stdout)


def synthetic_traj(
    seed: int = 0,
    T: int = 80,
    S: int = 9,
    A: int = 4,
    flag_at: tuple[int, ...] = (30,),
    task: str = "PickCube",
):
    """A piecewise-linear trajectory with flags switching on at `flag_at` (one flag per entry)."""
    from bench.types import Trajectory

    rng = np.random.default_rng(seed)
    corners = np.sort(rng.choice(np.arange(5, T - 5), size=3, replace=False))
    pts = np.concatenate([[0], corners, [T]])
    anchors = rng.normal(size=(len(pts), S))
    obs = np.stack([np.interp(np.arange(T + 1), pts, anchors[:, d]) for d in range(S)], 1).astype(
        np.float32
    )
    actions = np.diff(obs[:, :A], axis=0).astype(np.float32)
    names = ["is_grasped", "is_cubeA_on_cubeB_released", "flag2"]
    flags = {names[i]: np.arange(T + 1) >= f for i, f in enumerate(flag_at)}
    return Trajectory(obs=obs, actions=actions, seed=seed, task=task, flags=flags)
