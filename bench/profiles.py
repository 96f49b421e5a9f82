"""Run profiles: the shared budgets of every stage (demos, evaluation), printed into every run.

smoke  — tests: seconds to a minute per run on this CPU.
quick  — default: one method x task end to end in <= 15 minutes on a 2-core CPU. It ranks
         labellers by HIS and key-state precision (label-only; 100 demos), not by success: at
         50 + 50 episodes a Wilson interval is ~±13 points, so two labellers separate only when
         ~25 points apart (CoTPC's quick recipe: StackCube ground truth 40 % [27.6, 53.8] seen,
         bench/policies/cotpc/). Use cpu for success tables.
cpu    — success rates that rank labellers on a 2-core CPU (<= 45 minutes a run, demos cached).
paper  — the paper's budgets (reports/reference/paper.md): 500 demos, CoTPC 1.8M iterations, batch 256; for a GPU.

A profile holds only what every run shares: the demo count and the evaluation. Learner budgets
live with the learner, keyed by the profile name, so the knowledge stays with the method: each
labeller's `profile_defaults` (e.g. InfoCon iterations) and each policy's (bench/policies/:
the network shape and the trainer budget, e.g. CoTPC's small `quick`/`cpu` recipe). An entry
that has per-profile budgets names every profile (`check_profile_keys`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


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
    # 0 = the paper's clean demonstrations. A noisy recipe is its own cached set. A task may set
    # its own level under this profile (Task.profile_demo_noise, applied by Task.for_profile).
    demo_noise: float = 0.0
    eval: EvalConfig = field(default_factory=EvalConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PROFILES: dict[str, Profile] = {
    "smoke": Profile(
        name="smoke",
        num_demos=4,
        eval=EvalConfig(
            episodes_seen=2, episodes_unseen=2, num_workers=1, seed_filter="not_at_reset"
        ),
    ),
    "quick": Profile(
        name="quick",
        num_demos=100,
        eval=EvalConfig(episodes_seen=50, episodes_unseen=50, num_workers=2),
    ),
    # cpu: success rates that rank labellers on a 2-core CPU (issue 11; the measurements behind
    # the policy recipe are in reports/policy_diagnosis.md and beside the policies' budgets in
    # bench/policies/recipes.py). 100 demos: at this budget 300 demos gave 32 % seen (the samples
    # per demo fall threefold). 100 seen episodes (one per training demo: more would replay the
    # same seeds with a deterministic policy) + 200 unseen: at 100 + 100 a paired comparison of
    # two labellers over 3 seeds could not detect less than 10-14 points (issue 24; the detectable
    # difference is printed under every comparison table; the 10-14 is the bootstrap's on
    # simulated 50 % methods, tests/test_stats_compare.py); that is 1.5x the episodes of the
    # evaluation, which is a small part of a run next to training. DART-style demos: StackCube
    # (one seed, 50 seen episodes,
    # scripts/policy_curve.py) gave 10 % seen at 6000 x 64 on clean demos, 24 % with
    # demo_noise 0.1 (0.2 gave 14 %), 26 % at 12000 x 64 on clean demos; hence both (the
    # samples: CoTPC's `cpu` budget; its action chunks of 4 took StackCube ground truth from
    # 27 % to 61 % seen: bench/policies/cotpc/).
    "cpu": Profile(
        name="cpu",
        num_demos=100,
        demo_noise=0.1,
        eval=EvalConfig(episodes_seen=100, episodes_unseen=200, num_workers=2),
    ),
    "paper": Profile(
        name="paper",
        num_demos=500,
        eval=EvalConfig(episodes_seen=500, episodes_unseen=100, num_workers=8),
    ),
}


def get_profile(name: str) -> Profile:
    """The profile `name`, matched case-insensitively (bench.validate.lookup)."""
    from bench.validate import lookup

    return lookup(PROFILES, name, "profile")[1]


def check_profile_keys(owner: str, defaults: Mapping[str, Any]) -> None:
    """Per-profile budgets name every profile but `paper` (the config defaults are the paper's):
    a missing one would silently run the paper's budget (e.g. 1.6M InfoCon iterations).
    `owner` names the entry in the message ("labeller 'infocon'", "policy 'dt'")."""
    missing = sorted(set(PROFILES) - {"paper"} - set(defaults)) if defaults else []
    unknown = sorted(set(defaults) - set(PROFILES))
    if missing or unknown:
        raise ValueError(f"{owner}: profile_defaults lacks {missing} / has unknown {unknown}")
