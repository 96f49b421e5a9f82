"""The CoTPC trainer: demonstrations + key states -> Policy.

    policy = train(trajs, keys, CoTPCConfig(), TrainConfig(), tracker=t, run_id=rid, ckpt_dir=d)

The loop (schedule, AdamW, clipping, logging, atomic resumable checkpoints) is the one every
policy shares, bench/policies/training.py; this module builds CoTPC on it. Each window's query
tokens see the history up to a random valid state (the hybrid mask).

Choices beside the public CoTPC code (each a TrainConfig field where it could matter):
  - states and key-state targets are z-scored with training-set statistics (saved in the
    Policy; `normalize_states=False` gives the code's raw states);
  - the action loss covers steps with a real action only (not padding, not the final
    observation, whose "action" is the zero fill);
  - gradients are clipped to norm `grad_clip` (1.0; the code does not clip; 0 turns it off);
  - weight decay (default 0, as the code) applies to Linear weights only;
  - `CoTPCConfig.action_chunk` k > 1 (off by default) trains ACT-style action chunks: each
    state's k next actions of the trajectory, masked past its last action (the history
    tokens are unchanged, the key-state loss too).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from bench.policies.cotpc.config import CoTPCConfig, TrainConfig
from bench.policies.cotpc.inference import Policy
from bench.policies.cotpc.model import CoTPC, cotpc_loss
from bench.policies.training import (
    Batcher,
    LoopSpec,
    OnCheckpoint,
    check_data,
    fingerprint,
    fit_loop,
    pick_device,
    state_stats,
)
from bench.types import Trajectory
from bench.windows import WindowDataset

CKPT_NAME = "cotpc_last.pt"  # fit_loop's "<name>_last.pt" for name "cotpc"


@dataclass
class Setup:
    """One CoTPC fit before its first iteration: the seeded model, its batcher, its loop spec
    and train config (what `train` hands to fit_loop; bench/policies/cotpc/group.py stacks
    several)."""

    model: CoTPC
    batcher: Batcher
    spec: LoopSpec
    cfg: TrainConfig


def batch_loss(
    model: Callable[..., tuple[torch.Tensor, torch.Tensor]],
    b: dict[str, torch.Tensor],
    key_loss_weight: float,
) -> tuple[torch.Tensor, ...]:
    """CoTPC's (total, action, key-state) loss of one batch; `model(states, actions, start, r)`
    is the network (or a functional call of it, in grouped training)."""
    act, key = model(b["states"], b["action_inputs"], b["start"], b["r"])  # (B, L, k, A)
    return cotpc_loss(
        act,
        key,
        b["action_chunks"],
        b["chunk_mask"],
        b["key_states"],
        b["key_mask"],
        key_loss_weight,
    )


def setup(
    trajs: Sequence[Trajectory],
    keys: Sequence[np.ndarray],
    model_cfg: CoTPCConfig,
    train_cfg: TrainConfig,
    *,
    device: str | None = None,
    obs_index: np.ndarray | None = None,
) -> Setup:
    """Everything `train` builds before the loop; the model is initialised from `train_cfg.seed`."""
    key_arr = check_data(trajs, keys, model_cfg.max_timestep)  # (N, K)
    mcfg = dataclasses.replace(
        model_cfg,
        state_dim=trajs[0].obs.shape[1],
        action_dim=trajs[0].actions.shape[1],
        num_slots=key_arr.shape[1],
    )
    tcfg = train_cfg
    dev = pick_device(device)
    mean, std = state_stats(trajs, tcfg.normalize_states)
    ds = WindowDataset(trajs, mcfg.context, list(key_arr), chunk=mcfg.action_chunk)
    batcher = Batcher(ds, mean, std, dev, tcfg.state_noise, tcfg.action_noise)
    torch.manual_seed(tcfg.seed)
    model = CoTPC(mcfg).to(dev)
    spec = LoopSpec(
        name="cotpc",
        label="CoTPC",
        configs={
            "model_config": dataclasses.asdict(mcfg),
            "train_config": dataclasses.asdict(tcfg),
            "data": fingerprint(trajs, key_arr),
        },
        loss_names=("loss", "action_loss", "key_loss"),
        make_policy=lambda: Policy(model, mean, std, obs_index=obs_index),
    )
    return Setup(model, batcher, spec, tcfg)


def train(
    trajs: Sequence[Trajectory],
    keys: Sequence[np.ndarray],
    model_cfg: CoTPCConfig,
    train_cfg: TrainConfig,
    *,
    tracker: object = None,
    run_id: str | None = None,
    ckpt_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    device: str | None = None,
    obs_index: np.ndarray | None = None,
    on_checkpoint: OnCheckpoint | None = None,
) -> Policy:
    """Train CoTPC on `trajs` with one (K,) key-state index array per trajectory (-1 = absent).

    `model_cfg`'s state_dim, action_dim and num_slots are filled from the data. Losses go to
    `tracker.log_metrics(run_id, {"train/loss", "train/action_loss", "train/key_loss",
    "train/lr"}, step)` every `log_every` iterations (mean over the interval). `obs_index`:
    the environment-observation columns `trajs` hold (None = all), kept in the Policy.
    `on_checkpoint(it, policy)` is called at every checkpoint iteration (learning curves:
    e.g. closed-loop success of the weights so far); metrics it returns are logged at `it`.
    `resume=True` continues from the checkpoint in `ckpt_dir` to the same final weights.
    """
    s = setup(trajs, keys, model_cfg, train_cfg, device=device, obs_index=obs_index)
    return fit_loop(
        s.model,
        lambda b: batch_loss(s.model, b, s.cfg.key_loss_weight),
        s.batcher,
        s.cfg,
        s.spec,
        tracker=tracker,
        run_id=run_id,
        ckpt_dir=ckpt_dir,
        resume=resume,
        progress=progress,
        on_checkpoint=on_checkpoint,
    )
