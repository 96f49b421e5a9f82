"""CoTPC model and training configuration (REFERENCE.md §2)."""

from __future__ import annotations

from dataclasses import dataclass

from bench.policies.config import FitConfig


@dataclass(frozen=True)
class CoTPCConfig:
    """Model shape. The paper's model is the default; `baby()` is the smoke-test preset."""

    state_dim: int = 0  # S, filled from the data
    action_dim: int = 0  # A, filled from the data
    num_slots: int = 10  # K key-state query tokens (from the labeller)
    context: int = 60  # steps per window (120 state/action tokens)
    n_layer: int = 4
    n_head: int = 8
    n_embd: int = 128
    key_layer: int = 0  # block whose query-token output feeds the key-state head
    max_timestep: int = 1024  # global position table size (>= longest episode)

    @classmethod
    def baby(cls, **kw: int) -> CoTPCConfig:
        return cls(**{"n_layer": 2, "n_head": 2, "n_embd": 32, **kw})


@dataclass(frozen=True)
class TrainConfig(FitConfig):
    """Optimisation budget of the CoTPC trainer: the shared fields plus CoTPC's own."""

    key_loss_weight: float = 0.1  # action MSE + this x key-state MSE
    action_noise: float = 0.0  # std of Gaussian noise added to the action-history input tokens
