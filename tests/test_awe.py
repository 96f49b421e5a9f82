"""AWE labellers: exact DP optima against brute force, corner recovery, slot mapping."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from bench.errors import BenchError
from bench.labelling import get_spec, to_slots
from bench.tasks import get_task
from bench.types import Trajectory
from methods.awe import (
    fewest_waypoints,
    gripper_changes,
    minmax_waypoints,
    segment_errors,
)

TASK = get_task("PickCube")


def _traj(obs: np.ndarray, actions: np.ndarray | None = None) -> Trajectory:
    obs = np.asarray(obs, dtype=np.float32)
    if actions is None:
        actions = np.zeros((len(obs) - 1, 2), dtype=np.float32)
    return Trajectory(obs=obs, actions=actions, seed=0, task=TASK.name)


def _naive_error(x: np.ndarray, i: int, j: int, distance: str = "segment") -> float:
    """Independent implementation: project each intermediate point onto the chord, loop by loop
    (the projection clipped to the chord's ends for "segment", as the original AWE does)."""
    a, b = x[i].astype(np.float64), x[j].astype(np.float64)
    u = b - a
    best = 0.0
    for k in range(i + 1, j):
        v = x[k] - a
        if u @ u > 0:
            t = (v @ u) / (u @ u)
            v = v - (min(max(t, 0.0), 1.0) if distance == "segment" else t) * u
        best = max(best, float(np.sqrt(v @ v)))
    return best


def _max_error(x: np.ndarray, ends: list[int], distance: str = "segment") -> float:
    starts = [0, *ends[:-1]]
    return max(_naive_error(x, i, j, distance) for i, j in zip(starts, ends, strict=True))


def _piecewise_linear(corners: list[int], dim: int, rng: np.random.Generator) -> np.ndarray:
    """A path through random vertices at the given observation indices (last = T)."""
    knots = [0, *corners]
    verts = rng.normal(size=(len(knots), dim)) * 3
    t = np.arange(knots[-1] + 1)
    return np.stack([np.interp(t, knots, verts[:, d]) for d in range(dim)], axis=1)  # (T+1, D)


@pytest.mark.parametrize("distance", ["segment", "line"])
def test_segment_errors_match_naive(distance):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(12, 4))
    x[5] = x[2]  # a repeated state: chord of zero length
    err = segment_errors(x, distance)
    for i in range(12):
        for j in range(12):
            want = _naive_error(x, i, j, distance) if j > i else 0.0
            assert err[i, j] == pytest.approx(want, abs=1e-9), (i, j)


def test_segment_error_counts_overshoot_along_the_chord():
    """0 -> 2 -> 1: the middle state lies on the line through 0 and 1 but 1 past the segment."""
    x = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, 0.0]])
    assert segment_errors(x)[0, 2] == pytest.approx(1.0)  # default: the original AWE's segment
    assert segment_errors(x, "line")[0, 2] == pytest.approx(0.0)
    with pytest.raises(BenchError, match="distance"):
        segment_errors(x, "chord")


def test_awe_places_a_waypoint_at_the_turning_point_of_an_overshoot():
    # 1-D out and back: 0 1 2 3 4 3 2; the turn at obs 4 is the only corner
    x = np.stack([np.array([0, 1, 2, 3, 4, 3, 2.0]), np.zeros(7)], axis=1)
    seg = get_spec("awe").build(TASK, overrides={"num_slots": 2})
    line = get_spec("awe").build(TASK, overrides={"num_slots": 2, "distance": "line"})
    assert seg.label(_traj(x)).tolist() == [4, 6]
    assert line.label(_traj(x)).tolist() == [1, 6]  # every split has line error 0: earliest wins
    thr = get_spec("awe_threshold").build(TASK, overrides={"threshold": 1e-6})
    assert thr.waypoints(_traj(x)).tolist() == [4, 6]


@pytest.mark.parametrize("seed", range(4))
def test_awe_recovers_corners_of_piecewise_linear_path(seed):
    rng = np.random.default_rng(seed)
    k = 5
    corners = sorted(rng.choice(np.arange(5, 115), size=k - 1, replace=False).tolist()) + [130]
    x = _piecewise_linear(corners, dim=6, rng=rng)
    ends, opt = minmax_waypoints(segment_errors(x), k)
    assert ends.tolist() == corners
    assert opt == pytest.approx(0.0, abs=1e-6)  # Gram-form cancellation: ~1e-7 of the path scale
    labeller = get_spec("awe").build(TASK, overrides={"num_slots": k})
    assert labeller.label(_traj(x)).tolist() == corners


def test_awe_recovers_corners_under_small_noise():
    rng = np.random.default_rng(7)
    corners = [20, 45, 90, 120, 160, 200]
    x = _piecewise_linear(corners, dim=8, rng=rng) + rng.normal(scale=1e-3, size=(201, 8))
    ends, _ = minmax_waypoints(segment_errors(x), len(corners))
    assert np.abs(ends - np.asarray(corners)).max() <= 1


@pytest.mark.parametrize("distance", ["segment", "line"])
@pytest.mark.parametrize("seed", range(30))
def test_minmax_dp_equals_brute_force(seed, distance):
    rng = np.random.default_rng(100 + seed)
    t = int(rng.integers(3, 10))
    k = int(rng.integers(1, min(t, 5) + 1))
    x = np.cumsum(rng.normal(size=(t + 1, 3)), axis=0)
    if seed % 3 == 0:  # a path that doubles back along one axis: segment and line errors differ
        x[:, 1:] *= 1e-2
    ends, opt = minmax_waypoints(segment_errors(x, distance), k)
    brute = min(
        _max_error(x, [*c, t], distance) for c in itertools.combinations(range(1, t), k - 1)
    )
    assert len(ends) == k and ends[-1] == t and np.all(np.diff(ends) > 0)
    assert opt == pytest.approx(brute, abs=1e-9)
    assert _max_error(x, ends.tolist(), distance) == pytest.approx(opt, abs=1e-9)


def test_awe_k_larger_than_trajectory():
    awe = get_spec("awe").build(TASK, overrides={"num_slots": 10})
    rng = np.random.default_rng(0)
    assert awe.label(_traj(rng.normal(size=(4, 3)))).tolist() == [-1] * 7 + [1, 2, 3]
    assert awe.label(_traj(rng.normal(size=(11, 3)))).tolist() == list(range(1, 11))
    single = Trajectory(
        obs=np.zeros((1, 3), np.float32),
        actions=np.zeros((0, 2), np.float32),
        seed=0,
        task="PickCube",
    )
    assert awe.label(single).tolist() == [-1] * 9 + [0]


def test_awe_output_contract_on_random_walk():
    rng = np.random.default_rng(3)
    awe = get_spec("awe").build(TASK, profile="quick")
    keys = awe.label(_traj(np.cumsum(rng.normal(size=(151, 20)), axis=0)))
    assert keys.dtype == np.int64 and keys.shape == (10,)
    assert keys[-1] == 150 and np.all(np.diff(keys) > 0) and keys[0] >= 1


def test_normalised_features_ignore_per_dimension_scale():
    rng = np.random.default_rng(4)
    x = np.cumsum(rng.normal(size=(80, 5)), axis=0)
    scaled = x * np.array([1.0, 1000.0, 1e-3, 5.0, 1.0])
    raw = get_spec("awe").build(TASK, overrides={"num_slots": 6})
    norm = get_spec("awe").build(TASK, overrides={"num_slots": 6, "features": "normalised"})
    norm.fit([_traj(x)])
    a = norm.label(_traj(x))
    norm.fit([_traj(scaled)])
    assert norm.label(_traj(scaled)).tolist() == a.tolist()
    # raw features are scale-sensitive
    assert raw.label(_traj(scaled)).tolist() != raw.label(_traj(x)).tolist()


def test_awe_labels_200_step_trajectory_fast():
    """Labelling costs a few vectorised O(T^2 S) passes: compared with one such numpy pass
    timed in the same process (a ratio, not seconds: the CPU may be shared), an O(T^3)-in-
    Python regression would be ~1000x slower."""
    rng = np.random.default_rng(5)
    x = np.cumsum(rng.normal(size=(201, 42)), axis=0)
    traj = _traj(x)
    awe = get_spec("awe").build(TASK)

    def median_time(fn) -> float:
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    label = median_time(lambda: awe.label(traj))
    one_pass = median_time(lambda: ((x[:, None, :] - x[None, :, :]) ** 2).sum(-1))
    assert label < 200 * one_pass, (label, one_pass)


# ------------------------------------------------------------------------- threshold variant


def _brute_fewest(x: np.ndarray, threshold: float, forced: set[int], distance: str) -> int:
    t = len(x) - 1
    for n in range(1, t + 1):
        for c in itertools.combinations(range(1, t), n - 1):
            ends = [*c, t]
            if forced <= set(ends) | {0} and _max_error(x, ends, distance) <= threshold:
                return n
    raise AssertionError("no feasible solution")


@pytest.mark.parametrize("distance", ["segment", "line"])
@pytest.mark.parametrize("seed", range(30))
def test_fewest_waypoints_is_minimal_and_within_threshold(seed, distance):
    rng = np.random.default_rng(200 + seed)
    t = int(rng.integers(2, 10))
    x = np.cumsum(rng.normal(size=(t + 1, 3)), axis=0)
    err = segment_errors(x, distance)
    # a threshold just above one of the segment errors (no floating-point ties at the threshold)
    threshold = float(rng.choice(err[err > 0])) + 1e-9 if (err > 0).any() else 0.0
    forced = (
        set(rng.choice(np.arange(1, t), size=min(seed % 3, t - 1), replace=False).tolist())
        if t > 1
        else set()
    )
    ends = fewest_waypoints(err, threshold, sorted(forced))
    assert ends[-1] == t and np.all(np.diff(ends) > 0) and ends[0] >= 1
    assert forced <= set(ends.tolist())
    assert _max_error(x, ends.tolist(), distance) <= threshold + 1e-12
    assert len(ends) == _brute_fewest(x, threshold, forced, distance)


def test_fewest_waypoints_on_piecewise_linear_path_finds_the_corners():
    rng = np.random.default_rng(9)
    corners = [30, 70, 95, 150]
    x = _piecewise_linear(corners, dim=4, rng=rng)
    assert fewest_waypoints(segment_errors(x), 1e-6).tolist() == corners


def test_to_slots_keeps_last_and_pads_front():
    assert to_slots([3, 7, 9], 5).tolist() == [-1, -1, 3, 7, 9]
    assert to_slots([1, 2, 3, 4, 5, 6], 4).tolist() == [3, 4, 5, 6]
    assert to_slots([4, 8], 2).tolist() == [4, 8]
    assert to_slots(np.array([5]), 1).tolist() == [5]
    assert to_slots([2, 9], 3).dtype == np.int64


def test_gripper_changes():
    g = np.array([1, 1, 1, -1, -1, 1, 1.0])
    assert gripper_changes(g, 0.5).tolist() == [3, 5]
    assert gripper_changes(np.ones(5), 0.5).tolist() == []


def test_awe_threshold_labeller_forces_gripper_changes():
    rng = np.random.default_rng(11)
    x = _piecewise_linear([40, 100], dim=3, rng=rng)  # straight between 0-40-100
    actions = np.ones((100, 2), dtype=np.float32)
    actions[25:, -1] = -1.0  # gripper closes at action 25 (taken from obs 25)
    spec = get_spec("awe_threshold")
    forced = spec.build(TASK, overrides={"threshold": 1e-6, "num_slots": 5})
    free = spec.build(TASK, overrides={"threshold": 1e-6, "num_slots": 5, "force_gripper": False})
    traj = _traj(x, actions)
    assert forced.waypoints(traj).tolist() == [25, 40, 100]
    assert forced.label(traj).tolist() == [-1, -1, 25, 40, 100]
    assert free.label(traj).tolist() == [-1, -1, -1, 40, 100]


def test_awe_threshold_many_waypoints_keep_last_slots():
    rng = np.random.default_rng(12)
    x = np.cumsum(rng.normal(size=(60, 4)), axis=0)
    lab = get_spec("awe_threshold").build(TASK, overrides={"threshold": 0.0, "num_slots": 4})
    traj = _traj(x)
    wp = lab.waypoints(traj)
    assert len(wp) > 4
    assert lab.label(traj).tolist() == wp[-4:].tolist()


# ------------------------------------------------------------------------- simulator features


@pytest.mark.sim
def test_ee_features_layout_matches_flat_state_obs():
    from bench.sim import make_env
    from methods.awe import ee_columns, obs_layout

    lay = obs_layout(TASK.name)
    env = make_env(TASK)
    try:
        obs, _ = env.reset(seed=0)
        tcp_before = env.unwrapped.agent.tcp.pose.p[0].numpy()
        for _ in range(3):
            obs, *_ = env.step(env.action_space.sample())
        tcp = env.unwrapped.agent.tcp.pose.p[0].numpy()
        qpos = env.unwrapped.agent.robot.get_qpos()[0].numpy()
    finally:
        env.close()
    flat = np.asarray(obs[0], dtype=np.float64)
    assert max(stop for _, stop in lay.values()) == flat.shape[0]
    cols = ee_columns(TASK.name)
    np.testing.assert_allclose(flat[cols[:3]], tcp, atol=1e-5)
    np.testing.assert_allclose(flat[cols[3:]], qpos[-2:], atol=1e-5)
    assert not np.allclose(tcp, tcp_before)  # the probe really moved the arm


@pytest.mark.sim
def test_bench_label_awe_cli_export(sim_workdir, demo_sets, tmp_path):
    import json
    import subprocess
    import sys

    demo_sets("PickCube", 4)  # the smoke profile's demo count (shared with other tests)
    out = tmp_path / "labels.json"
    cmd = [sys.executable, "-m", "bench.cli", "label", "--method", "awe", "--task", "PickCube"]
    cmd += ["--profile", "smoke", "--out", str(out), "--workdir", str(sim_workdir)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["method"] == "awe" and doc["num_slots"] == 10 and len(doc["labels"]) == 4
    for keys in doc["labels"].values():
        assert len(keys) == 10 and keys == sorted(keys) and len(set(keys)) == 10
