"""Shared fixtures: a session workdir with real (motion-planned) demos, generated once."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYTHONWARNINGS", "ignore")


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
