"""What every policy trainer shares: the optimisation budget (`FitConfig`) and config checks.

Plain dataclasses, no torch: configs are built, validated, hashed and printed long before (or
without) any training. Each policy's own train config subclasses `FitConfig` with the fields
only it reads (CoTPC's key-state loss weight, the sequence models' action-history noise), so
`--train` accepts exactly the fields the chosen policy uses.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar

from bench.types import Trajectory
from bench.validate import SEED_MAX, check_range

# (low, high, low excluded): the range of a numeric config field, None for no bound
Bounds = dict[str, tuple[float | None, float | None, bool]]


@dataclass(frozen=True)
class FitConfig:
    """Optimisation budget of a policy trainer (bench/policies/training.py). Defaults are the
    paper's CoTPC budget (reports/reference/paper.md §2); profiles shrink it per policy."""

    iters: int = 1_800_000
    batch_size: int = 256  # windows (sequence policies) or single steps (bc) per iteration
    lr: float = 5e-4
    weight_decay: float = 0.0  # on Linear weights only
    warmup_iters: int = 1000  # linear warm-up from 0.1 x lr
    min_lr_ratio: float = 0.1  # cosine decays to this fraction of lr
    log_every: int = 100
    ckpt_every: int = 1000
    seed: int = 0
    grad_clip: float = 1.0  # max global grad norm (0 = off; the public CoTPC code does not clip)
    normalize_states: bool = True  # z-score states (and key-state targets) with training-set
    # statistics saved in the policy; False = raw states, as the public CoTPC code
    # A remedy against compounding error (training inputs only; 0 = off, as the paper):
    state_noise: float = 0.0  # std of Gaussian noise added to the (normalised) input states

    # Valid ranges, checked on construction (a `--train` value outside one is one line, exit
    # 2, before any work); a subclass adds its own fields' ranges with `extra_bounds`.
    bounds: ClassVar[Bounds] = {
        "iters": (1, None, False),
        "batch_size": (1, None, False),
        "lr": (0, None, True),
        "weight_decay": (0, None, False),
        "warmup_iters": (0, None, False),
        "min_lr_ratio": (0, 1, False),
        "log_every": (1, None, False),
        "ckpt_every": (1, None, False),
        "seed": (0, SEED_MAX, False),
        "grad_clip": (0, None, False),
        "state_noise": (0, None, False),
    }
    extra_bounds: ClassVar[Bounds] = {}

    def __post_init__(self) -> None:
        check_bounds(self, self.bounds | self.extra_bounds, "train")


def check_bounds(config: Any, bounds: Bounds, what: str) -> None:
    """Every field of `config` named in `bounds` within its range (a BenchError otherwise)."""
    names = {f.name for f in fields(config)}
    for name, (low, high, open_low) in bounds.items():
        if name in names:
            check_range(getattr(config, name), f"{what}: {name}", low, high, open_low)


def max_timestep_for(model: Any, trajs: Sequence[Trajectory]) -> int:
    """A sequence model's global position table size (CoTPC's, the DT's `max_timestep`) that
    covers the longest demo plus one window (rollouts may run past the demos' lengths: the
    evaluation horizon is the task's)."""
    return max(model.max_timestep, max(t.num_obs for t in trajs) + model.context)
