"""Core data types shared by every stage."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Trajectory:
    """One demonstration in `pd_joint_delta_pos` with state observations.

    obs:     (T+1, S) float32 — obs[0] is the reset observation
    actions: (T, A)   float32 — actions[t] leads from obs[t] to obs[t+1]
    flags:   name -> (T+1,) bool — ground-truth predicates evaluated at every observation
    env_states: optional flat (T+1, E) simulator states (ManiSkill `env_states`), for rendering
    """

    obs: np.ndarray
    actions: np.ndarray
    seed: int
    task: str
    flags: dict[str, np.ndarray] = field(default_factory=dict)
    env_states: dict | None = None

    def __post_init__(self) -> None:
        if self.obs.ndim != 2 or self.actions.ndim != 2:
            raise ValueError("obs and actions must be 2-d arrays")
        if len(self.obs) != len(self.actions) + 1:
            raise ValueError(
                f"trajectory {self.seed}: {len(self.obs)} observations for {len(self.actions)} actions "
                "(expected T+1 observations for T actions)"
            )
        for k, v in self.flags.items():
            if len(v) != len(self.obs):
                raise ValueError(
                    f"trajectory {self.seed}: flag {k!r} has {len(v)} entries, expected {len(self.obs)}"
                )

    @property
    def num_steps(self) -> int:
        """T, the number of actions."""
        return len(self.actions)

    @property
    def num_obs(self) -> int:
        return len(self.obs)
