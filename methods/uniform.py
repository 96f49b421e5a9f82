"""Uniform control: K key states evenly spaced in time, the last one at the end.

A control, not a discovery method: it answers "do a labeller's key states help CoTPC because they
are good, or because any K states help?". Key states split the trajectory's T steps into K equal
segments and are their end points, round(k T / K) for k = 1..K (so the last is T and obs 0, the
reset, is never one, as for AWE). Time-ordered and right-aligned like `awe`: a trajectory with
fewer than K steps gets its T distinct indices 1..T after K - T slots of -1 (a single-observation
trajectory: [-1, ..., -1, 0]).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.errors import BenchError
from bench.labelling import Labeller, register
from bench.tasks import Task
from bench.types import Trajectory
from methods.awe import to_slots


def uniform_points(num_steps: int, k: int) -> np.ndarray:
    """round(j T / K) for j = 1..K, distinct and time-ordered; 1..T when T < K, [0] when T = 0.

    Integer arithmetic rounds halves up (no float drift): with T >= K consecutive points are at
    least one step apart, so they never collide.
    """
    if num_steps <= 0:
        return np.zeros(1, dtype=np.int64)
    if num_steps < k:
        return np.arange(1, num_steps + 1, dtype=np.int64)
    j = np.arange(1, k + 1, dtype=np.int64)
    return (2 * j * num_steps + k) // (2 * k)


@dataclass(frozen=True)
class UniformConfig:
    num_slots: int = 10
    """K: key states per trajectory, as `awe` and `infocon` use (10) so the comparison is even."""

    def __post_init__(self) -> None:
        if self.num_slots < 1:
            raise BenchError(f"uniform: num_slots must be >= 1, got {self.num_slots}")


@register(
    "uniform",
    description="K key states evenly spaced in time, the last at the end",
    control=True,
)
class Uniform(Labeller):
    Config = UniformConfig

    def __init__(self, config: UniformConfig, task: Task) -> None:
        super().__init__(config, task)
        self.num_slots = config.num_slots

    def label(self, traj: Trajectory) -> np.ndarray:
        return to_slots(uniform_points(traj.num_steps, self.num_slots), self.num_slots)
