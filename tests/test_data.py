import json
import os
import signal
import subprocess
import sys

import h5py
import numpy as np
import pytest

from bench.data import data_hash, load_demos
from bench.demos import Episode, write_demos
from bench.errors import BenchError
from bench.io import atomic_path
from bench.tasks import get_task


def _episodes(seeds=(7, 3, 11)):
    eps = []
    for i, s in enumerate(seeds):
        T = 5 + i
        eps.append(
            Episode(
                seed=s,
                obs=np.random.default_rng(s).normal(size=(T + 1, 4)).astype(np.float32),
                actions=np.ones((T, 2), np.float32) * s,
                flags={"is_grasped": np.arange(T + 1) >= 2},
                env_states={"actors": {"cube": np.zeros((T + 1, 13), np.float32)}},
                success=np.ones(T, bool),
                plan_steps=T,
            )
        )
    return eps


@pytest.fixture
def demo_file(tmp_path):
    p = tmp_path / "d.h5"
    write_demos(p, get_task("PickCube"), _episodes(), {"task": "PickCube"})
    return p


def test_round_trip_ordered_by_seed(demo_file):
    trajs = load_demos(demo_file)
    assert [t.seed for t in trajs] == [3, 7, 11]  # by seed, not file index
    t3 = trajs[0]
    ep = _episodes()[1]
    np.testing.assert_array_equal(t3.obs, ep.obs)
    np.testing.assert_array_equal(t3.actions, ep.actions)
    assert t3.flags["is_grasped"].tolist() == ep.flags["is_grasped"].tolist()
    assert t3.task == "PickCube"
    assert load_demos(demo_file, env_states=True)[0].env_states["actors"]["cube"].shape == (7, 13)


def test_data_hash_changes_with_content(demo_file):
    trajs = load_demos(demo_file)
    h = data_hash(trajs)
    trajs[0].obs[0, 0] += 1
    assert data_hash(trajs) != h


def test_truncated_h5_is_a_clear_error(demo_file):
    data = demo_file.read_bytes()
    demo_file.write_bytes(data[: len(data) // 2])
    with pytest.raises(BenchError, match="unreadable or truncated"):
        load_demos(demo_file)


def test_json_not_matching_h5(demo_file):
    j = demo_file.with_suffix(".json")
    doc = json.loads(j.read_text())
    doc["episodes"].append(dict(doc["episodes"][0], episode_id=99))
    j.write_text(json.dumps(doc))
    with pytest.raises(BenchError, match="does not match"):
        load_demos(demo_file)


def test_json_wrong_length(demo_file):
    j = demo_file.with_suffix(".json")
    doc = json.loads(j.read_text())
    doc["episodes"][0]["elapsed_steps"] += 1
    j.write_text(json.dumps(doc))
    with pytest.raises(BenchError, match="does not match"):
        load_demos(demo_file)


def test_missing_json(demo_file):
    demo_file.with_suffix(".json").unlink()
    with pytest.raises(BenchError, match="missing"):
        load_demos(demo_file)


def test_atomic_path_leaves_nothing_on_error(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert list(tmp_path.iterdir()) == [target]


def test_atomic_path_gives_the_mode_open_gives(tmp_path):
    """mkstemp's temporary files are 0o600; the written file gets the umask's mode instead."""
    import os

    with atomic_path(tmp_path / "a.txt") as tmp:
        tmp.write_text("x")
    (tmp_path / "b.txt").write_text("x")
    mode = lambda p: os.stat(p).st_mode & 0o777  # noqa: E731
    assert mode(tmp_path / "a.txt") == mode(tmp_path / "b.txt")


def test_atomic_write_survives_kill(tmp_path):
    """A process killed mid-write leaves the old file intact and no file under the target name."""
    target = tmp_path / "demo.h5"
    code = f"""
import time
from bench.io import atomic_path
with atomic_path({str(target)!r}) as tmp:
    tmp.write_bytes(b"x" * 1000)
    print("writing", flush=True)
    time.sleep(30)
"""
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "writing"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert not target.exists()


def test_trajectory_shape_validation():
    from bench.types import Trajectory

    with pytest.raises(ValueError, match="T\\+1"):
        Trajectory(np.zeros((5, 3)), np.zeros((5, 2)), 0, "x")


def test_h5_is_maniskill_layout(demo_file):
    with h5py.File(demo_file) as f:
        g = f["traj_0"]
        assert {
            "obs",
            "actions",
            "terminated",
            "truncated",
            "success",
            "env_states",
            "flags",
        } <= set(g)
    doc = json.loads(demo_file.with_suffix(".json").read_text())
    assert doc["env_info"]["env_id"] == "PickCube-v1"
    assert [e["episode_seed"] for e in doc["episodes"]] == [7, 3, 11]


def test_smaller_set_is_the_prefix_of_a_larger_one(tmp_path, monkeypatch):
    """ensure_demos(n) cuts an existing larger set (same task, solver, control mode) instead
    of simulating: the first n episodes, in seed order, bit for bit (no manifest pins them)."""
    import bench.demos as demos
    import bench.manifest

    monkeypatch.setattr(bench.manifest, "MANIFEST_DIR", tmp_path / "no-manifests")
    task = get_task("PickCube")
    big = demos.demo_path(task, 3, tmp_path)
    write_demos(big, task, _episodes((3, 7, 11)), demos.demo_meta(task, 3))
    monkeypatch.setattr(demos, "generate", None)  # simulating would crash
    info = demos.ensure_demos(task, 2, tmp_path)
    assert info.reused and info.path == demos.demo_path(task, 2, tmp_path)
    small, full = load_demos(info.path), load_demos(big)
    assert [t.seed for t in small] == [3, 7]
    for a, b in zip(small, full, strict=False):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
    assert demos.read_meta(info.path) == demos.demo_meta(task, 2)
    assert demos.ensure_demos(task, 2, tmp_path).reused  # and is reused as such
