"""`cotpc`: Chain-of-Thought Predictive Control, the InfoCon paper's shared policy (reports/reference/paper.md §2).

One package: this module registers the policy and holds its budgets per profile; `config`
(model and train configs), `model` (the network and its loss), `train` (the trainer),
`inference` (batched rollouts with the temporal ensemble of action chunks) and `group`
(grouped lockstep training). CoTPC's budgets are the shared sequence-policy recipe
(bench/policies/recipes.py, measured on CoTPC) with ACT-style action chunks in `quick` and
`cpu` (and twice the shared recipe's samples in `quick`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench.policies.config import max_timestep_for
from bench.policies.cotpc.config import CoTPCConfig, TrainConfig
from bench.policies.recipes import CPU_TRAIN, QUICK_TRAIN, SEQUENCE_PROFILES, SMALL_MODEL
from bench.policies.registry import PolicyKind, register_policy
from bench.search_space import log_range
from bench.types import Trajectory

# ACT-style action chunks of 4 with temporal ensembling (CoTPCConfig.action_chunk): StackCube
# ground truth, seed 0, 100 + 100 episodes, the cpu recipe otherwise: 27 % seen / 5 % unseen
# with single actions, 61 % / 26 % with chunks of 4 (reports/policy_diagnosis.md).
CHUNKED_MODEL: dict[str, Any] = {**SMALL_MODEL, "action_chunk": 4}
# quick (issue 25: `make demo`'s first result said nothing, InfoCon 2 % [0.4, 10.5] seen with
# single actions at 3000 x 64): the same chunks at half cpu's samples. StackCube ground truth,
# seed 0, 50 + 50 episodes, `bench run --method ground_truth --task StackCube --profile quick
# --train iters=6000 --train action_chunk=4` (709 s of training at one thread beside two other
# runs): 40 % [27.6, 53.8] seen / 6 % [2.1, 16.2] unseen on quick's clean demos, 44 % / 8 % on
# cpu's DART-style set (`--demos`).
QUICK_CHUNKED_TRAIN: dict[str, Any] = {**QUICK_TRAIN, "iters": 6000}


@register_policy(
    "cotpc",
    description="CoTPC: key-state query tokens + a causal GPT over states/actions (the paper's policy)",
)
class CoTPCPolicy(PolicyKind):
    Model = CoTPCConfig
    Train = TrainConfig
    uses_key_states = True
    profile_defaults = {
        **SEQUENCE_PROFILES,  # smoke, paper: the shared recipe
        "quick": {"model": CHUNKED_MODEL, "train": QUICK_CHUNKED_TRAIN},  # with action chunks
        "cpu": {"model": CHUNKED_MODEL, "train": CPU_TRAIN},
    }
    search_space = {
        "lr": log_range(1e-4, 2e-3, "CoTPC: 5e-4 (AdamW, batch 256)"),
        "key_loss_weight": log_range(1e-2, 1.0, "CoTPC: action MSE + 0.1 x key-state MSE"),
    }
    # ACT-style action chunking with temporal ensembling (CoTPCConfig; k = 4 in `quick` and
    # `cpu`, off (k = 1) in the others): `--train action_chunk=4 --train ensemble_decay=0.01`.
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
        from bench.policies.cotpc.train import train as train_cotpc

        assert keys is not None  # PolicySpec.fit checks it for policies with key states
        return train_cotpc(trajs, keys, model, train, **kw)

    @classmethod
    def load(cls, path: str | Path, device: str | None = None) -> Any:
        from bench.policies.cotpc.inference import Policy

        return Policy.load(path, device)
