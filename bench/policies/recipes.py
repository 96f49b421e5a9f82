"""The per-profile recipe the policies share: sequence-model shapes and trainer budgets.

Measured on CoTPC (reports/policy_diagnosis.md) and reused by every policy, so that all of
them run under the same shape and sample budget in every profile: CoTPC and the Decision
Transformer take `SEQUENCE_PROFILES` (CoTPC adds its `cpu` action chunks,
bench/policies/cotpc/), BC the same iterations with batches of single steps
(bench/policies/bc.py). A neutral home, so that no policy imports another.
"""

from __future__ import annotations

from typing import Any

# smoke: seconds (robomimic's "shrink any config to a few gradient steps" preset)
BABY_MODEL: dict[str, Any] = {"n_layer": 2, "n_head": 2, "n_embd": 32}
SMOKE_TRAIN: dict[str, Any] = {
    "iters": 20,
    "batch_size": 8,
    "warmup_iters": 5,
    "log_every": 5,
    "ckpt_every": 10,
}
# cpu (issue 11; every choice is measured in reports/policy_diagnosis.md): a small CoTPC
# (2 layers x 64, context 20) trained with Gaussian noise (sigma 0.2) on its normalised input
# states: without it the policy memorises the demos' windows and leaves them within a few steps
# in closed loop (PickCube ground truth, 100 demos, 6000 x 64: 16 % seen without noise, 90 %
# with).
SMALL_MODEL: dict[str, Any] = {"n_layer": 2, "n_head": 4, "n_embd": 64, "context": 20}
# 12000 x 64 from the StackCube curves (one seed, 50 seen episodes, scripts/policy_curve.py):
# 10 % seen at 6000 x 64 on clean demos, 26 % at 12000 x 64 (24 % with the cpu profile's
# DART-style demos at 6000 x 64, so the profile takes both).
CPU_TRAIN: dict[str, Any] = {
    "iters": 12000,
    "batch_size": 64,
    "warmup_iters": 500,
    "log_every": 100,
    "ckpt_every": 2000,
    "state_noise": 0.2,
}
# quick: the cpu recipe with single actions (no chunks) at half its samples (3000 x 64; run C
# of the diagnosis reached it after 551 s of training on one thread beside another run):
# PickCube ground truth reached 70 % seen success at this point of the cpu learning curve
# (reports/policy_diagnosis.md, run C at 192k samples), where the paper-shape CoTPC at the old
# quick budget (1200 x 64, 470 s of training in the run) gave 0-8 %.
# quick cannot rank labellers by success: on PickCube, seed 0, 50 + 50 episodes, clean demos,
# ground_truth reached 38 % seen / 14 % unseen and last_state 46 % / 22 % (Wilson intervals
# [26, 52] and [33, 60] seen: overlapping; `bench run --method M --task PickCube --profile
# quick`, 512 s and 631 s on a shared machine). At 50 episodes a split, two labellers separate only when they
# differ by ~25 points, and at this budget the policy, not the key states, limits success. Use
# `cpu` (4x the samples, 100 + 100 episodes) for success tables; quick is for HIS and wiring.
QUICK_TRAIN: dict[str, Any] = {
    "iters": 3000,
    "batch_size": 64,
    "warmup_iters": 300,
    "log_every": 50,
    "ckpt_every": 500,
    "state_noise": 0.2,
}

# The sequence policies' `profile_defaults` (bench.policies.registry.PolicyKind): the shape and
# budget of each profile, single actions; `paper` is the configs' defaults (the paper's shape
# and 1.8M x 256).
SEQUENCE_PROFILES: dict[str, dict[str, dict[str, Any]]] = {
    "smoke": {"model": BABY_MODEL, "train": SMOKE_TRAIN},
    "quick": {"model": SMALL_MODEL, "train": QUICK_TRAIN},
    "cpu": {"model": SMALL_MODEL, "train": CPU_TRAIN},
    "paper": {},
}
