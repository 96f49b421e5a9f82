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
from bench.labelling import Labeller, register, to_slots
from bench.metrics import uniform_points  # one definition: the matched-K control scores it too
from bench.types import Trajectory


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

    def label(self, traj: Trajectory) -> np.ndarray:
        return to_slots(uniform_points(traj.num_steps, self.num_slots), self.num_slots)
