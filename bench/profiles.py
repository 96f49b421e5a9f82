"""Run profiles: typed budgets for every stage, printed into every run.

smoke  — tests: seconds to a minute per run on this CPU.
quick  — default: one method x task end to end in <= 15 minutes on a 2-core CPU.
cpu    — success rates that rank labellers on a 2-core CPU (<= 45 minutes a run, demos cached).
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
    # which unseen/val seeds count (bench.demos.SEED_FILTERS): "solvable" draws them like the
    # demos (the scripted solver succeeds); "not_at_reset" only drops seeds solved at reset
    seed_filter: str = "solvable"


@dataclass(frozen=True)
class Profile:
    name: str
    num_demos: int
    # DART-style noise injected while making the demos (Task.demo_noise, bench.demos.run_seed);
    # 0 = the paper's clean demonstrations. A noisy recipe is its own cached set.
    demo_noise: float = 0.0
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
        eval=EvalConfig(
            episodes_seen=2, episodes_unseen=2, num_workers=1, seed_filter="not_at_reset"
        ),
    ),
    "quick": Profile(
        name="quick",
        num_demos=100,
        # The cpu recipe at half its samples (3000 x 64; run C of the diagnosis reached it after
        # 551 s of training on one thread beside another run):
        # PickCube ground truth reached 70 % seen success at this point of the cpu learning
        # curve (reports/policy_diagnosis.md, run C at 192k samples), where the paper-shape
        # CoTPC at the old quick budget (1200 x 64, 470 s of training in the run) gave 0-8 %. Whether it separates
        # ground_truth from last_state was not measured at this budget; the cpu profile does.
        model=CoTPCConfig(n_layer=2, n_head=4, n_embd=64, context=20),
        train=TrainConfig(
            iters=3000,
            batch_size=64,
            warmup_iters=300,
            log_every=50,
            ckpt_every=500,
            state_noise=0.2,
        ),
        eval=EvalConfig(episodes_seen=50, episodes_unseen=50, num_workers=2),
    ),
    # cpu: success rates that rank labellers on a 2-core CPU (issue 11; the measurements behind
    # every choice here are in reports/policy_diagnosis.md). A small CoTPC (2 layers x 64,
    # context 20) trained with Gaussian noise (sigma 0.2) on its normalised input states:
    # without it the policy memorises the demos' windows and leaves them within a few steps
    # in closed loop (PickCube ground truth, 100 demos, 6000 x 64: 16 % seen without noise,
    # 90 % with). 100 demos: at this budget 300 demos gave 32 % seen (the samples per demo
    # fall threefold). 100 + 100 evaluation episodes so that Wilson intervals can separate
    # labellers.
    # StackCube (one seed, 50 seen episodes, scripts/policy_curve.py): 10 % seen at 6000 x 64
    # on clean demos, 24 % with DART-style demos (demo_noise 0.1; 0.2 gave 14 %), 26 % at
    # 12000 x 64 on clean demos; hence both.
    "cpu": Profile(
        name="cpu",
        num_demos=100,
        demo_noise=0.1,
        model=CoTPCConfig(n_layer=2, n_head=4, n_embd=64, context=20),
        train=TrainConfig(
            iters=12000,
            batch_size=64,
            warmup_iters=500,
            log_every=100,
            ckpt_every=2000,
            state_noise=0.2,
        ),
        eval=EvalConfig(episodes_seen=100, episodes_unseen=100, num_workers=2),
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
