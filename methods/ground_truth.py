"""Ground-truth key states from the task's simulator predicates (the CoTPC setup)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.labelling import Labeller, register
from bench.types import Trajectory


@dataclass(frozen=True)
class GroundTruthConfig:
    """No options: the key states are defined by the task registry (bench/tasks.py)."""


@register(
    "ground_truth",
    description="Human-defined key states from simulator predicates (task registry), plus the end",
)
class GroundTruth(Labeller):
    Config = GroundTruthConfig

    @property
    def num_slots(self) -> int:
        """The task's key states (bench/tasks.py), the end included."""
        return self.task.num_key_states

    def label(self, traj: Trajectory) -> np.ndarray:
        if not traj.flags:
            raise ValueError(f"trajectory {traj.seed} has no ground-truth flags")
        return self.task.ground_truth_keys(traj.flags)
