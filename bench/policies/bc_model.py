"""Vanilla behaviour cloning: the MLP, its trainer and inference (config: bench/policies/bc.py)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from bench.nn import action_mse, mlp
from bench.policies.bc import BCConfig
from bench.policies.config import FitConfig
from bench.policies.inference import StatePolicy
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


class BCNet(nn.Module):
    def __init__(self, cfg: BCConfig):
        super().__init__()
        assert cfg.state_dim > 0 and cfg.action_dim > 0, "state_dim/action_dim must be set"
        self.config = cfg
        self.net = mlp([cfg.state_dim, *cfg.hidden, cfg.action_dim])

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """(..., S) normalised states -> (..., A) actions (unclipped)."""
        return self.net(states)


class BCPolicy(StatePolicy):
    """Batched BC inference: no history, one forward pass per step."""

    kind = "bc"
    model_cls = BCNet
    config_cls = BCConfig

    @torch.inference_mode()
    def act(self, obs: np.ndarray | torch.Tensor) -> np.ndarray:
        """(B, S) current observations -> (B, A) actions clipped to [-1, 1]."""
        return self.model(self._states(obs)).clamp_(-1.0, 1.0).float().cpu().numpy()


def train_bc(
    trajs: Sequence[Trajectory],
    model_cfg: BCConfig,
    train_cfg: FitConfig,
    *,
    tracker: Any = None,
    run_id: str | None = None,
    ckpt_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    device: str | None = None,
    obs_index: np.ndarray | None = None,
    on_checkpoint: OnCheckpoint | None = None,
) -> BCPolicy:
    """Fit the MLP on single steps (one-step windows; the final observation has no action and
    is masked). Arguments as bench.policies.cotpc.train.train's."""
    key_arr = check_data(trajs, None, None)  # (N, 0)
    mcfg = dataclasses.replace(
        model_cfg, state_dim=trajs[0].obs.shape[1], action_dim=trajs[0].actions.shape[1]
    )
    dev = pick_device(device)
    mean, std = state_stats(trajs, train_cfg.normalize_states)
    batcher = Batcher(WindowDataset(trajs, 1, list(key_arr)), mean, std, dev, train_cfg.state_noise)
    torch.manual_seed(train_cfg.seed)
    model = BCNet(mcfg).to(dev)

    def loss(b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        a = action_mse(model(b["states"]), b["actions"], b["action_mask"])  # (B, 1, A) windows
        return a, a

    spec = LoopSpec(
        name="bc",
        label="BC",
        configs={
            "model_config": dataclasses.asdict(mcfg),
            "train_config": dataclasses.asdict(train_cfg),
            "data": fingerprint(trajs, key_arr),
        },
        loss_names=("loss", "action_loss"),
        make_policy=lambda: BCPolicy(model, mean, std, obs_index=obs_index),
    )
    return fit_loop(
        model,
        loss,
        batcher,
        train_cfg,
        spec,
        tracker=tracker,
        run_id=run_id,
        ckpt_dir=ckpt_dir,
        resume=resume,
        progress=progress,
        on_checkpoint=on_checkpoint,
    )
