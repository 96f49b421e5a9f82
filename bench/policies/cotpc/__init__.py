"""`cotpc`: Chain-of-Thought Predictive Control, the InfoCon paper's shared policy (reports/reference/paper.md §2).

The model, trainer and inference live in bench/cotpc/; this module registers them and holds
CoTPC's budgets per profile. The small recipe (`SMALL_MODEL`, `QUICK_TRAIN`, `CPU_TRAIN`) was
measured on CoTPC (reports/policy_diagnosis.md); the Decision Transformer reuses it, so both
sequence policies run under the same shape and sample budget in every profile.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.cotpc.config import CoTPCConfig, TrainConfig
from bench.policies.config import log_range
from bench.policies.registry import PolicyKind, register_policy
from bench.types import Trajectory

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
# ACT-style action chunks of 4 with temporal ensembling (CoTPCConfig.action_chunk): StackCube
# ground truth, seed 0, 100 + 100 episodes, this recipe otherwise: 27 % seen / 5 % unseen with
# single actions, 61 % / 26 % with chunks of 4 (reports/policy_diagnosis.md).
CPU_MODEL: dict[str, Any] = {**SMALL_MODEL, "action_chunk": 4}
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


def max_timestep_for(model: Any, trajs: Sequence[Trajectory]) -> int:
    """A global position table that covers the longest demo plus one window (rollouts may run
    past the demos' lengths: the evaluation horizon is the task's)."""
    return max(model.max_timestep, max(t.num_obs for t in trajs) + model.context)


@register_policy(
    "cotpc",
    description="CoTPC: key-state query tokens + a causal GPT over states/actions (the paper's policy)",
)
class CoTPCPolicy(PolicyKind):
    Model = CoTPCConfig
    Train = TrainConfig
    uses_key_states = True
    profile_defaults = {
        "smoke": {"model": BABY_MODEL, "train": SMOKE_TRAIN},
        "quick": {"model": SMALL_MODEL, "train": QUICK_TRAIN},
        "cpu": {"model": CPU_MODEL, "train": CPU_TRAIN},
        "paper": {},  # the configs' defaults: the paper's shape and 1.8M x 256
    }
    search_space = {
        "lr": log_range(1e-4, 2e-3, "CoTPC: 5e-4 (AdamW, batch 256)"),
        "key_loss_weight": log_range(1e-2, 1.0, "CoTPC: action MSE + 0.1 x key-state MSE"),
    }
    # ACT-style action chunking with temporal ensembling (CoTPCConfig; k = 4 in `cpu`, off
    # (k = 1) in the others): `--train action_chunk=4 --train ensemble_decay=0.01`.
    model_options = ("action_chunk", "ensemble_decay")

    @classmethod
    def for_data(cls, model: Any, trajs: Sequence[Trajectory], num_slots: int) -> Any:
        return dataclasses.replace(
            model,
            state_dim=trajs[0].obs.shape[1],
            action_dim=trajs[0].actions.shape[1],
            num_slots=num_slots,
            max_timestep=max_timestep_for(model, trajs),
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
        from bench.cotpc.train import train as train_cotpc

        assert keys is not None  # PolicySpec.fit checks it for policies with key states
        return train_cotpc(trajs, keys, model, train, **kw)

    @classmethod
    def load(cls, path: str | Path, device: str | None = None) -> Any:
        from bench.cotpc.policy import Policy

        return Policy.load(path, device)
