"""Run profiles: typed budgets for every stage, printed into every run.

smoke  — tests: seconds to a minute per run on this CPU.
quick  — default: one method x task end to end in <= 15 minutes on a 2-core CPU.
paper  — the paper's budgets (REFERENCE.md): 500 demos, CoTPC 1.8M iterations, batch 256; for a GPU.

Labeller budgets (e.g. InfoCon iterations) live in each labeller's `profile_defaults`, keyed by
the profile name, so the knowledge stays with the method.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from bench.cotpc.config import CoTPCConfig, TrainConfig
from bench.errors import BenchError


@dataclass(frozen=True)
class EvalConfig:
    episodes_seen: int = 500  # rollouts on the training demos' seeds (cycled if fewer demos)
    episodes_unseen: int = 100  # rollouts on unseen seeds
    num_workers: int = 2  # simulator processes
    envs_per_worker: int = 8  # environments per process: a larger batch for the policy per step
    unseen_types: int = 0  # extra split for tasks with unseen object types (TurnFaucet)


@dataclass(frozen=True)
class Profile:
    name: str
    num_demos: int
    model: CoTPCConfig = field(default_factory=CoTPCConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PROFILES: dict[str, Profile] = {
    "smoke": Profile(
        name="smoke",
        num_demos=4,
        model=CoTPCConfig.baby(),
        train=TrainConfig(iters=20, batch_size=8, warmup_iters=5, log_every=5, ckpt_every=10),
        eval=EvalConfig(episodes_seen=2, episodes_unseen=2, num_workers=1),
    ),
    "quick": Profile(
        name="quick",
        num_demos=100,
        model=CoTPCConfig(),
        # 1200 x 64 samples: ~7.5 min at the 170 samples/s `bench perf cotpc` measured here
        # (batch 64, 2 cores), so demos + training + 100 evaluation episodes fit ~15 minutes.
        train=TrainConfig(
            iters=1200, batch_size=64, warmup_iters=100, log_every=50, ckpt_every=300
        ),
        eval=EvalConfig(episodes_seen=50, episodes_unseen=50, num_workers=2),
    ),
    "paper": Profile(
        name="paper",
        num_demos=500,
        model=CoTPCConfig(),
        train=TrainConfig(),
        eval=EvalConfig(episodes_seen=500, episodes_unseen=100, num_workers=8),
    ),
}


def get_profile(name: str) -> Profile:
    try:
        return PROFILES[name]
    except KeyError:
        raise BenchError(
            f"unknown profile {name!r}; valid profiles: {', '.join(PROFILES)}"
        ) from None
