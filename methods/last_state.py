"""Last state: one key state, the final observation (CoTPC's weakest hint)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.labelling import Labeller, register
from bench.types import Trajectory


@dataclass(frozen=True)
class LastStateConfig:
    """No options."""


@register("last_state", description="One key state: the final observation")
class LastState(Labeller):
    Config = LastStateConfig
    num_slots = 1

    def label(self, traj: Trajectory) -> np.ndarray:
        return np.array([traj.num_obs - 1], dtype=np.int64)
