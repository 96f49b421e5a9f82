"""Random control: K distinct key states drawn uniformly per trajectory, the end included.

A control like `uniform`: key states that know nothing about the task. Per trajectory of T steps
the end T is always a key state and the other K - 1 are drawn without replacement from 1..T-1
(obs 0, the reset, is never one, as for AWE), sorted and right-aligned like `awe`; with T < K the
trajectory gets all of 1..T after K - T slots of -1.

Seeding. The generator of a trajectory is `numpy.random.default_rng([seed, trajectory seed])`
(bench.metrics.random_rng):
`seed` is the run's `--seed` (bench.pipeline.label_stage fills the Config's `seed` field), so
the same run seed gives the same labels, different run seeds differ, and a trajectory's labels do
not depend on which other trajectories are labelled or in what order. The seed is part of the
config, so each run seed has its own label cache entry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.errors import BenchError
from bench.labelling import Labeller, register, to_slots
from bench.metrics import random_points, random_rng  # shared with the matched-K control
from bench.types import Trajectory


@dataclass(frozen=True)
class RandomConfig:
    num_slots: int = 10
    """K: key states per trajectory, as `awe` and `infocon` use (10) so the comparison is even."""
    seed: int = 0
    """Run seed (set from `--seed` by the pipeline); combined with each trajectory's own seed."""

    def __post_init__(self) -> None:
        if self.num_slots < 1:
            raise BenchError(f"random: num_slots must be >= 1, got {self.num_slots}")
        if self.seed < 0:
            raise BenchError(f"random: seed must be >= 0, got {self.seed}")


@register(
    "random",
    description="K distinct key states uniformly at random per trajectory (run seed), end included",
    control=True,
)
class RandomStates(Labeller):
    Config = RandomConfig

    def label(self, traj: Trajectory) -> np.ndarray:
        rng = random_rng(self.config.seed, traj.seed)
        return to_slots(random_points(traj.num_steps, self.num_slots, rng), self.num_slots)
