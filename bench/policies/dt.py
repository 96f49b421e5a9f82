"""`dt` and `dt_keys`: the Decision Transformer without and with key states (paper Tables 7, 8).

`dt` is the key-state-free baseline: a causal GPT over interleaved state/action tokens
(CoTPC's public code has it as `model_type="s+a"`), run with `--method none`. `dt_keys` is the
paper's "modified Decision Transformer" (from the AWE work): the same network with an
auxiliary head that predicts the upcoming key state from each state token, trained with a
key-state loss weight; it takes any labeller's key states, so `bench run --policy dt_keys
--method infocon` is Table 8's "DT & InfoCon". The two are one implementation
(bench/policies/dt_model.py) registered twice; they differ in `uses_key_states` and in the
trainer field `key_loss_weight`, which only `dt_keys` has.

Budgets per profile are CoTPC's (the shared recipe, bench/policies/recipes.py): the same shape
(the DT is CoTPC without the key-state query tokens) and the same windows x iterations, with
the same input noise (sigma 0.2) in `quick`/`cpu`, but single actions: CoTPC's `cpu` action
chunks (`action_chunk` 4, temporal ensembling) are CoTPC's own option, not implemented for the
DT, so a `cpu` DT-vs-CoTPC comparison also compares chunking. Its throughput at that shape is `bench
perf policies`'s; that the noise helps the DT in closed loop as it helps CoTPC was not
measured.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.policies.config import FitConfig, max_timestep_for
from bench.policies.recipes import SEQUENCE_PROFILES
from bench.policies.registry import PolicyKind, register_policy
from bench.search_space import log_range, uniform_range
from bench.types import Trajectory


@dataclass(frozen=True)
class DTConfig:
    """Model shape; the paper-size model (CoTPC's shape) is the default."""

    state_dim: int = 0  # S, filled from the data
    action_dim: int = 0  # A, filled from the data
    context: int = 60  # steps per window (120 state/action tokens)
    n_layer: int = 4
    n_head: int = 8
    n_embd: int = 128
    max_timestep: int = 1024  # global position table size (>= longest episode)
    key_head: bool = False  # auxiliary upcoming-key-state head (set for dt_keys from the data)


@dataclass(frozen=True)
class DTTrainConfig(FitConfig):
    """The shared budget plus the action-history input noise (as CoTPC's trainer)."""

    action_noise: float = 0.0  # std of Gaussian noise added to the action-history input tokens

    extra_bounds = {"action_noise": (0, None, False)}


@dataclass(frozen=True)
class DTKeysTrainConfig(DTTrainConfig):
    """`dt_keys`: also the weight of the upcoming-key-state loss."""

    key_loss_weight: float = 0.1  # action MSE + this x key-state MSE (CoTPC's weight)

    extra_bounds = DTTrainConfig.extra_bounds | {"key_loss_weight": (0, None, False)}


DT_SPACE = {
    "lr": log_range(1e-4, 2e-3, "CoTPC's 5e-4 (AdamW, batch 256)"),
    "state_noise": uniform_range(0.0, 0.5, "the quick/cpu recipe's 0.2"),
}


@register_policy(
    "dt",
    description="Decision Transformer: a causal GPT over states/actions, no key states",
)
class DT(PolicyKind):
    Model = DTConfig
    Train = DTTrainConfig
    uses_key_states = False
    profile_defaults = SEQUENCE_PROFILES  # CoTPC's, without its `cpu` action chunks
    search_space = DT_SPACE

    @classmethod
    def key_loss_weight(cls, train: Any) -> float:
        return 0.0

    @classmethod
    def for_data(cls, model: Any, trajs: Sequence[Trajectory], num_slots: int) -> Any:
        return dataclasses.replace(
            model,
            state_dim=trajs[0].obs.shape[1],
            action_dim=trajs[0].actions.shape[1],
            max_timestep=max_timestep_for(model, trajs),
            key_head=cls.uses_key_states,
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
        from bench.policies.dt_model import train_dt

        return train_dt(trajs, keys, model, train, key_loss_weight=cls.key_loss_weight(train), **kw)

    @classmethod
    def load(cls, path: str | Path, device: str | None = None) -> Any:
        from bench.policies.dt_model import DTKeysPolicy, DTPolicy

        return (DTKeysPolicy if cls.uses_key_states else DTPolicy).load(path, device)


@register_policy(
    "dt_keys",
    description="Decision Transformer + a head predicting the upcoming key state (any labeller)",
)
class DTKeys(DT):
    Train = DTKeysTrainConfig
    uses_key_states = True
    search_space = DT_SPACE | {
        "key_loss_weight": log_range(1e-2, 1.0, "CoTPC's 0.1"),
    }

    @classmethod
    def key_loss_weight(cls, train: Any) -> float:
        return float(train.key_loss_weight)
