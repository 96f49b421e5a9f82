"""`bc`: vanilla behaviour cloning, an MLP from the current state to the action (paper Table 7).

The key-state-free baseline without history: it sees one (normalised) state and predicts that
step's action, trained on single steps drawn as one-step windows by the shared loop (so it
gets the same state normalisation, input noise, schedule and resumable checkpoints as the
sequence policies). Run with `--method none`.

Budgets per profile: the iterations of the shared recipe (bench/policies/recipes.py), with a batch
of single steps as large as the action targets one CoTPC iteration trains on (64 windows x 20
steps = 1280), so every policy fits the same number of supervised actions per iteration; the
same input noise (sigma 0.2) in `quick`/`cpu`. Its throughput is `bench perf policies`'s;
its closed-loop success at these budgets was not measured here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.policies.config import FitConfig
from bench.policies.recipes import CPU_TRAIN, QUICK_TRAIN, SMALL_MODEL, SMOKE_TRAIN
from bench.policies.registry import PolicyKind, register_policy
from bench.search_space import log_range, uniform_range
from bench.types import Trajectory

# single steps per iteration = CoTPC's windows x context: the same action targets per iteration
STEPS_PER_BATCH = QUICK_TRAIN["batch_size"] * SMALL_MODEL["context"]


@dataclass(frozen=True)
class BCConfig:
    """MLP shape: state -> hidden layers (ReLU) -> action; CoTPC's action head is 256-256."""

    state_dim: int = 0  # S, filled from the data
    action_dim: int = 0  # A, filled from the data
    hidden: tuple[int, ...] = (256, 256)


@register_policy("bc", description="vanilla behaviour cloning: an MLP on the current state")
class BC(PolicyKind):
    Model = BCConfig
    Train = FitConfig
    uses_key_states = False
    profile_defaults = {
        "smoke": {"model": {"hidden": (32, 32)}, "train": SMOKE_TRAIN},
        "quick": {"train": QUICK_TRAIN | {"batch_size": STEPS_PER_BATCH}},
        "cpu": {"train": CPU_TRAIN | {"batch_size": STEPS_PER_BATCH}},
        "paper": {},  # CoTPC's paper budget: 1.8M x 256
    }
    search_space = {
        "lr": log_range(1e-4, 2e-3, "CoTPC's 5e-4"),
        "state_noise": uniform_range(0.0, 0.5, "the quick/cpu recipe's 0.2"),
    }

    @classmethod
    def for_data(cls, model: Any, trajs: Sequence[Trajectory], num_slots: int) -> Any:
        return dataclasses.replace(
            model, state_dim=trajs[0].obs.shape[1], action_dim=trajs[0].actions.shape[1]
        )

    @classmethod
    def fit(
        cls,
        trajs: Sequence[Trajectory],
        keys: Sequence[np.ndarray] | None,
        model: Any,
        train: Any,
        **kw: Any,
    ) -> Any:
        from bench.policies.bc_model import train_bc

        return train_bc(trajs, model, train, **kw)

    @classmethod
    def load(cls, path: str | Path, device: str | None = None) -> Any:
        from bench.policies.bc_model import BCPolicy

        return BCPolicy.load(path, device)
