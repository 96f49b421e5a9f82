"""AWE (Automatic Waypoint Extraction, Shi et al. 2023) as key-state labellers.

Two registered labellers share one segment-error matrix:

- `awe` — InfoCon's variant (the CoTPC default): exactly K waypoints (the last one is the final
  state) chosen to minimise the *maximum* segment error, solved exactly by dynamic programming.
- `awe_threshold` — AWE as published: the *fewest* waypoints such that every segment's error stays
  within `threshold` (dynamic programming over end points; gripper-change frames optionally
  forced), mapped onto the trainer's fixed slots by `bench.labelling.to_slots`.

Segments and error. Waypoints e_1 < ... < e_n = T are observation indices; the trajectory start
(obs 0) is the first segment's start but never a waypoint. Segment [i, j] has error
E[i, j] = max over i < k < j of the distance of x_k to the segment from x_i to x_j (the original
AWE's: the projection is clipped to the segment, so overshooting along the chord counts;
`distance="line"` keeps the infinite line through x_i and x_j; distance to x_i where
x_i == x_j; 0 for j = i + 1). Features x are the raw state
observations by default (as InfoCon's variant), optionally standardised per dimension, or the
end-effector position + gripper opening (`features="ee"`, layout read from the simulator).

Slots. Key states are time-ordered and right-aligned: the final state is always the last slot;
with fewer waypoints than slots the leading slots are -1 (so the whole array is non-decreasing).
A trajectory with T steps has at most T distinct waypoints (1..T), so `awe` with K > T returns
1..T after K - T slots of -1; a single-observation trajectory returns [-1, ..., -1, 0].
"""

from __future__ import annotations

import functools
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import BenchError
from bench.io import atomic_write_text
from bench.labelling import Labeller, register, to_slots
from bench.search_space import choice, int_range, log_range
from bench.types import Trajectory

FEATURES = ("full", "normalised", "ee")
DISTANCES = ("segment", "line")


# ---------------------------------------------------------------------------------------------
# Geometry and dynamic programmes (pure functions on arrays)


def segment_errors(x: np.ndarray, distance: str = "segment") -> np.ndarray:
    """(N, N) float64 matrix E[i, j] = max distance of x_k, i < k < j, to the chord x_i -> x_j.

    `distance="segment"` (default, the original AWE's): distance to the *segment* [x_i, x_j], i.e.
    the projection clipped to the chord's ends, so a path that overshoots along the chord
    (0 -> 2 -> 1) has error 1. `distance="line"`: distance to the infinite line through x_i and
    x_j (this project's first version; the overshoot above then has error 0). Both give the
    distance to x_i where x_i == x_j, and 0 for j <= i + 1 (no intermediate state). Distances come
    from dot products (|y_k - t y_j|^2 with t = y_k . y_j / |y_j|^2, clipped to [0, 1] for the
    segment), exact to about 1e-7 of the path's scale. O(N^2) memory, O(N^3 D / 3) time in N
    matrix products.
    """
    _check_distance("segment_errors", distance)
    x = np.asarray(x, dtype=np.float64)  # (N, D)
    n = len(x)
    err2 = np.zeros((n, n))  # squared errors
    below = np.tril(np.ones((n, n)), k=-1)  # below[j, k] = 1 where k < j
    for i in range(n - 2):
        y = x[i:] - x[i]  # (M, D) offsets from the segment start x_i
        sq = np.einsum("md,md->m", y, y)  # (M,) |y_k|^2
        d2 = _chord_distances2(y, sq, clip=distance == "segment")  # (M_j, M_k)
        d2 *= below[: len(y), : len(y)]  # only i < k < j counts (k = 0 is x_i itself)
        err2[i, i:] = d2.max(axis=1)
    return np.sqrt(np.maximum(err2, 0.0))


def _chord_distances2(y: np.ndarray, sq: np.ndarray, clip: bool) -> np.ndarray:
    """(M_j, M_k) squared distance of y_k to the chord 0 -> y_j (a segment if `clip`, else a line).

    `y` (M, D) are offsets from the chord's start and `sq` (M,) their squared norms. Line:
    |y_k|^2 - (y_k . y_j)^2 / |y_j|^2. Segment: the line distance plus the squared overshoot along
    the chord, max(0, -y_k . y_j, y_k . y_j - |y_j|^2)^2 / |y_j|^2 (Pythagoras: the perpendicular
    and the along-chord excess are orthogonal), with max(-a, a - 2h) computed as |a - h| - h. Where y_j = 0 both are |y_k|^2 (distance to x_i).
    """
    m = len(y)
    inv = np.divide(1.0, sq, out=np.zeros(m), where=sq > 1e-24)[:, None]  # (M_j, 1) 0 if y_j == 0
    dot = y @ y.T  # (M_j, M_k) y_j . y_k
    d2 = dot * dot
    d2 *= inv  # squared length of y_k's projection on y_j
    np.subtract(sq[None, :], d2, out=d2)  # squared distance of y_k to the line through 0 and y_j
    if clip:
        half = 0.5 * sq[:, None]  # (M_j, 1)
        dot -= half  # max(-a, a - 2h) = |a - h| - h: the overshoot where > 0, in place
        np.abs(dot, out=dot)
        dot -= half
        np.maximum(dot, 0.0, out=dot)
        dot *= dot
        dot *= inv
        d2 += dot
    return d2


def minmax_waypoints(err: np.ndarray, k: int) -> tuple[np.ndarray, float]:
    """Exactly min(k, N-1) waypoints ending at N-1 minimising the maximum segment error.

    `err` is `segment_errors(x)` for N observations. Returns (time-ordered indices, optimum).
    DP: best[m, j] = min over i < j of max(best[m-1, i], err[i, j]), best[0, 0] = 0.
    Ties go to the earliest split point.
    """
    n = len(err)
    if n <= 1:
        return np.array([n - 1], dtype=np.int64), 0.0
    m_max = min(k, n - 1)
    cost = np.where(np.triu(np.ones((n, n), dtype=bool), k=1), err, np.inf)  # i < j only
    best = np.full(n, np.inf)
    best[0] = 0.0
    back = np.zeros((m_max, n), dtype=np.int64)
    for m in range(m_max):
        cand = np.maximum(best[:, None], cost)  # (N_i, N_j)
        back[m] = cand.argmin(axis=0)
        best = cand.min(axis=0)
    ends = [n - 1]
    for m in range(m_max - 1, 0, -1):
        ends.append(int(back[m, ends[-1]]))
    return np.asarray(ends[::-1], dtype=np.int64), float(best[n - 1])


def fewest_waypoints(
    err: np.ndarray, threshold: float, forced: Sequence[int] | np.ndarray = ()
) -> np.ndarray:
    """Fewest time-ordered waypoints ending at N-1 whose segments all have error <= threshold.

    `forced` indices (e.g. gripper changes; index 0 is ignored) must be waypoints: no segment
    may pass over one. Always feasible (consecutive indices have error 0). DP over end points:
    count[j] = 1 + min over feasible i < j of count[i], count[0] = 0; ties go to the earliest i.
    """
    n = len(err)
    if n <= 1:
        return np.array([n - 1], dtype=np.int64)
    ok = np.triu(err <= threshold, k=1)  # (N, N) feasible segments i < j
    for f in sorted({int(f) for f in forced if 0 < int(f) < n - 1}):
        ok[:f, f + 1 :] = False  # a segment strictly spanning f is not allowed
    count = np.full(n, np.inf)
    count[0] = 0.0
    prev = np.zeros(n, dtype=np.int64)
    for j in range(1, n):
        c = np.where(ok[:j, j], count[:j], np.inf)
        prev[j] = int(c.argmin())
        count[j] = c[prev[j]] + 1
    ends = [n - 1]
    while prev[ends[-1]] > 0:
        ends.append(int(prev[ends[-1]]))
    return np.asarray(ends[::-1], dtype=np.int64)


def gripper_changes(signal: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """Observation indices t >= 1 where the gripper command changes: |g_t - g_{t-1}| > tol."""
    g = np.asarray(signal, dtype=np.float64)
    return np.flatnonzero(np.abs(np.diff(g)) > tol) + 1


# ---------------------------------------------------------------------------------------------
# Features


@functools.cache
def obs_layout(task_name: str) -> dict[str, tuple[int, int]]:
    """Where each leaf of the task's state-dict observation sits in the flat `state` obs.

    Reads the simulator once per process (a few seconds): ManiSkill flattens the state dict in
    insertion order, one column per scalar. Returns {"agent/qpos": (start, stop), ...}.
    """
    from bench.sim import make_env
    from bench.tasks import get_task

    env = make_env(get_task(task_name), obs_mode="state_dict")
    try:
        obs, _ = env.reset(seed=0)
    finally:
        env.close()
    layout: dict[str, tuple[int, int]] = {}

    def walk(d: dict, prefix: str, start: int) -> int:
        for key, v in d.items():
            if isinstance(v, dict):
                start = walk(v, f"{prefix}{key}/", start)
            else:
                width = int(np.prod(v.shape[1:])) if v.ndim > 1 else 1
                layout[prefix + key] = (start, start + width)
                start += width
        return start

    walk(obs, "", 0)
    return layout


def ee_columns(task_name: str) -> np.ndarray:
    """Flat-obs columns of the end-effector (TCP) position and the gripper (last qpos joints)."""
    lay = obs_layout(task_name)
    tcp = next((v for k, v in lay.items() if k.endswith("tcp_pose")), None)
    if tcp is None or "agent/qpos" not in lay:
        raise BenchError(
            f"awe features='ee': {task_name} observations have no extra/tcp_pose; use 'full'"
        )
    q0, q1 = lay["agent/qpos"]
    return np.r_[tcp[0] : tcp[0] + 3, q1 - 2 : q1]


# ---------------------------------------------------------------------------------------------
# Labellers


@dataclass(frozen=True)
class AWEConfig:
    num_slots: int = 10
    """K: waypoints returned (the last is the final state); InfoCon's runs use 10."""
    features: str = "full"
    """'full' raw state obs (InfoCon's variant), 'normalised' (per-dim z-score with the training
    set's std, or the trajectory's own when fit saw nothing), 'ee' (TCP position + gripper)."""
    distance: str = "segment"
    """Segment error: 'segment' (distance to the clipped chord, the original AWE's) or 'line'
    (distance to the infinite line through the waypoints; blind to overshoot along the chord)."""

    def __post_init__(self) -> None:
        if self.num_slots < 1:
            raise BenchError(f"awe: num_slots must be >= 1, got {self.num_slots}")
        if self.features not in FEATURES:
            raise BenchError(
                f"awe: features must be one of {', '.join(FEATURES)}, got {self.features!r}"
            )
        _check_distance("awe", self.distance)


def _check_distance(name: str, distance: str) -> None:
    if distance not in DISTANCES:
        raise BenchError(
            f"{name}: distance must be one of {', '.join(DISTANCES)}, got {distance!r}"
        )


FEATURES_SPACE = choice(*FEATURES, note="InfoCon's variant: raw states (full); published AWE: ee")


class _Features(Labeller):
    """Feature extraction shared by both labellers (fit learns the normalisation scale)."""

    seeded_fit = False  # the scale is a standard deviation: no random numbers
    _scale: np.ndarray | None = None

    def fit(
        self, train: Sequence[Trajectory], tracker: Any = None, run_id: str | None = None
    ) -> None:
        if self.config.features == "normalised" and len(train):
            obs = np.concatenate([t.obs for t in train]).astype(np.float64)
            self._scale = _safe_std(obs)

    def save(self, path: Path) -> None:
        """The normalisation scale (JSON; null when fit learned none), exact as float64."""
        scale = None if self._scale is None else self._scale.tolist()
        atomic_write_text(path, json.dumps({"scale": scale}))

    def load(self, path: Path) -> None:
        scale = json.loads(Path(path).read_text())["scale"]
        self._scale = None if scale is None else np.asarray(scale, dtype=np.float64)

    def features(self, traj: Trajectory) -> np.ndarray:
        x = traj.obs.astype(np.float64)  # (T+1, S)
        if self.config.features == "normalised":
            scale = self._scale if self._scale is not None else _safe_std(x)
            return (x - x.mean(axis=0)) / scale
        if self.config.features == "ee":
            return x[:, ee_columns(self.task.name)]
        return x


def _safe_std(x: np.ndarray) -> np.ndarray:
    s = x.std(axis=0)
    return np.where(s > 1e-8, s, 1.0)


@register(
    "awe",
    description="AWE, InfoCon's variant: K waypoints minimising the max segment error (exact DP)",
)
class AWE(_Features):
    Config = AWEConfig
    # HIS only rewards a predicted key at or soon after each ground-truth key, so on the `his`
    # objective more slots never hurt; K is a real trade-off for the success objectives and for
    # the key-state ones (`f1_5`, `mirror`, ...: sweeps/objectives.py), which charge unmatched
    # keys.
    search_space = {
        "num_slots": int_range(2, 16, "K: InfoCon's runs use 10 (the CoTPC default)"),
        "features": FEATURES_SPACE,
    }

    def label(self, traj: Trajectory) -> np.ndarray:
        err = segment_errors(self.features(traj), self.config.distance)
        ends, _ = minmax_waypoints(err, self.num_slots)
        return to_slots(ends, self.num_slots)


@dataclass(frozen=True)
class AWEThresholdConfig:
    threshold: float = 0.05
    """Largest allowed segment error, in the units of `features` (raw obs by default)."""
    num_slots: int = 10
    """Trainer slots; when AWE finds more waypoints the last `num_slots` are kept (see to_slots)."""
    features: str = "full"
    """As for `awe`: 'full', 'normalised' or 'ee'."""
    force_gripper: bool = True
    """Make every gripper-command change (last action dim) a waypoint, as published AWE does."""
    gripper_tol: float = 0.5
    """A gripper change is a jump of more than this in the last action dim (commands are ±1)."""
    distance: str = "segment"
    """As for `awe`: 'segment' (the original AWE's) or 'line'."""

    def __post_init__(self) -> None:
        if self.threshold < 0:
            raise BenchError(f"awe_threshold: threshold must be >= 0, got {self.threshold}")
        if self.num_slots < 1:
            raise BenchError(f"awe_threshold: num_slots must be >= 1, got {self.num_slots}")
        if self.features not in FEATURES:
            raise BenchError(f"awe_threshold: features must be one of {', '.join(FEATURES)}")
        _check_distance("awe_threshold", self.distance)


@register(
    "awe_threshold", description="AWE as published: fewest waypoints within an error threshold (DP)"
)
class AWEThreshold(_Features):
    Config = AWEThresholdConfig
    search_space = {  # the error threshold, the features, forced gripper waypoints (K fixed)
        "threshold": log_range(
            1e-3, 1.0, "published AWE: 0.005-0.01 in ee space; raw states need larger values"
        ),
        "features": FEATURES_SPACE,
        "force_gripper": choice(True, False, note="published AWE forces gripper changes"),
    }

    def waypoints(self, traj: Trajectory) -> np.ndarray:
        """All waypoints AWE chooses (variable count), time-ordered, ending at T."""
        forced: Sequence[int] | np.ndarray = ()
        if self.config.force_gripper and traj.num_steps > 0:
            # actions[t] leads to obs[t+1]: a change at action t makes obs t a waypoint
            forced = gripper_changes(traj.actions[:, -1], self.config.gripper_tol)
        err = segment_errors(self.features(traj), self.config.distance)
        return fewest_waypoints(err, self.config.threshold, forced)

    def label(self, traj: Trajectory) -> np.ndarray:
        return to_slots(self.waypoints(traj), self.num_slots)


__all__ = [
    "AWE",
    "AWEThreshold",
    "fewest_waypoints",
    "gripper_changes",
    "minmax_waypoints",
    "segment_errors",
]
