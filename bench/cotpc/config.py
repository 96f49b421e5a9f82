"""CoTPC model and training configuration (REFERENCE.md §2)."""

from __future__ import annotations

from dataclasses import dataclass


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
class TrainConfig:
    """Optimisation budget of the CoTPC trainer."""

    iters: int = 1_800_000
    batch_size: int = 256
    lr: float = 5e-4
    weight_decay: float = 0.0
    warmup_iters: int = 1000
    min_lr_ratio: float = 0.1  # cosine decays to this fraction of lr
    key_loss_weight: float = 0.1
    log_every: int = 100
    ckpt_every: int = 1000
    seed: int = 0
    grad_clip: float = 1.0  # max global grad norm (0 = off; the public CoTPC code does not clip)
    normalize_states: bool = True  # z-score states (and key-state targets) with training-set
    # statistics saved in the policy; False = raw states, as the public CoTPC code
    # Remedies against compounding error (training inputs only; 0 = off, as the paper):
    state_noise: float = 0.0  # std of Gaussian noise added to the (normalised) input states
    action_noise: float = 0.0  # std of Gaussian noise added to the action-history input tokens
