"""The Decision Transformer over states and actions (CoTPC's `model_type="s+a"`): model, loss,
trainer and inference, nanoGPT-style (its configs and registration: bench/policies/dt.py).

Token layout for a window of L steps (N = 2L tokens), embedded as CoTPC embeds its state and
action tokens (state/action MLPs; a global position embedding looked up at the window's first
absolute step plus a local per-step one shared by s_t and a_t):

    [s_0, a_0, s_1, a_1, .., s_{L-1}, a_{L-1}]

The mask is causal: s_t sees s_<=t and a_<t, never its own action. The action head reads the
final s_t token and predicts a_t. No return-to-go tokens: the demonstrations all succeed, so
the policy is conditioned on the history only (as CoTPC's public DT baseline).

`key_head` (the `dt_keys` policy; the "modified Decision Transformer" of the AWE work that the
InfoCon paper's Table 8 uses): an MLP on the same final s_t tokens predicts the *upcoming* key
state, the observation at the first present key index after t (`upcoming_keys`), trained with
a weighted MSE beside the action loss. Nothing reads it at evaluation: the key states shape
the representation only, as CoTPC's key-state head does.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn as nn

from bench.nn import Block, action_mse, init_weights, key_mse, mlp
from bench.policies.dt import DTConfig, DTTrainConfig
from bench.policies.inference import WindowPolicy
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


def causal_mask(tokens: int, batch: int, device: torch.device) -> torch.Tensor:
    """(B, 1, N, N) bool, True = may attend: each token sees itself and earlier tokens."""
    m = torch.ones(tokens, tokens, dtype=torch.bool, device=device).tril_()  # (N, N)
    return m.expand(batch, 1, tokens, tokens)  # a view: no copy per sample


class DecisionTransformer(nn.Module):
    def __init__(self, cfg: DTConfig):
        super().__init__()
        assert cfg.state_dim > 0 and cfg.action_dim > 0, "state_dim/action_dim must be set"
        self.config = cfg
        C = cfg.n_embd
        self.state_emb = mlp([cfg.state_dim, 256, C])
        self.action_emb = mlp([cfg.action_dim, 256, C])
        self.global_pos = nn.Parameter(torch.zeros(cfg.max_timestep, C))
        self.local_pos = nn.Parameter(torch.zeros(1, cfg.context, 1, C))  # shared by s_t, a_t
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(C)
        self.action_head = mlp([C, 256, 256, cfg.action_dim])
        self.key_head = mlp([C, 256, cfg.state_dim]) if cfg.key_head else None
        self.apply(init_weights)

    def _tokens(
        self, states: torch.Tensor, actions: torch.Tensor, start: torch.Tensor
    ) -> torch.Tensor:
        """(B, L, S), (B, L, A), (B,) window start step -> (B, 2L, C) interleaved tokens."""
        B, L, _ = states.shape
        s = self.state_emb(states)  # (B, L, C)
        a = self.action_emb(actions)  # (B, L, C); a_t is only seen by tokens after s_t
        pos = self.global_pos[start][:, None, None, :] + self.local_pos[:, :L]  # (B, L, 1, C)
        return (torch.stack([s, a], dim=2) + pos).reshape(B, 2 * L, -1)  # (B, 2L, C)

    def trunk(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        start: torch.Tensor,
        last_rows: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Final features (B, 2L, C), or (B, 1, C) at token `last_rows` (B,) when given."""
        x = self._tokens(states, actions, start)  # (B, 2L, C)
        mask = causal_mask(x.shape[1], x.shape[0], x.device)  # (B, 1, 2L, 2L)
        last = len(self.blocks) - 1
        for i, block in enumerate(self.blocks):
            x = block(x, mask, last_rows if i == last else None)
        return self.ln_f(x)

    def forward(
        self, states: torch.Tensor, actions: torch.Tensor, start: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Action predictions (B, L, A) and upcoming-key-state predictions (B, L, S) or None."""
        h = self.trunk(states, actions, start)[:, 0::2]  # (B, L, C): the state tokens
        keys = self.key_head(h) if self.key_head is not None else None
        return self.action_head(h), keys

    def act(
        self, states: torch.Tensor, actions: torch.Tensor, start: torch.Tensor, r: torch.Tensor
    ) -> torch.Tensor:
        """Action at state r of each window (B, A); the evaluation path."""
        h = self.trunk(states, actions, start, last_rows=2 * r)  # (B, 1, C)
        return self.action_head(h[:, 0])  # (B, A)


def upcoming_keys(
    key_index: torch.Tensor, key_states: torch.Tensor, t: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per step, the key state to predict: the observation at the first present key index > t.

    key_index (B, K) int (-1 = absent slot), key_states (B, K, S) the observations at those
    indices, t (B, L) the absolute step of each window position. Returns targets (B, L, S) and
    valid (B, L) bool: False where no present key lies after t (past the last key state, and
    on padding past the trajectory end); absent slots are never a target. Slot order does not
    matter (InfoCon's slots are concept ids, not time order).
    """
    B, L = t.shape
    S = key_states.shape[-1]
    if key_index.shape[1] == 0:
        return key_states.new_zeros(B, L, S), torch.zeros(B, L, dtype=torch.bool, device=t.device)
    ahead = (key_index[:, None, :] >= 0) & (key_index[:, None, :] > t[:, :, None])  # (B, L, K)
    big = torch.iinfo(key_index.dtype).max
    dist = torch.where(ahead, key_index[:, None, :], big)  # (B, L, K)
    slot = dist.argmin(-1)  # (B, L) the nearest key after t
    targets = torch.gather(key_states, 1, slot[..., None].expand(B, L, S))  # (B, L, S)
    return targets, ahead.any(-1)


def dt_loss(
    act_pred: torch.Tensor,
    key_pred: torch.Tensor | None,
    b: dict[str, torch.Tensor],
    key_loss_weight: float,
) -> tuple[torch.Tensor, ...]:
    """(total, action MSE[, upcoming-key-state MSE]) of a batch from the shared Batcher.

    The action MSE covers steps with a real action; the key-state MSE the steps that have an
    upcoming present key state (`upcoming_keys`). Without a key head: (action MSE, action MSE).
    """
    act_loss = action_mse(act_pred, b["actions"], b["action_mask"])
    if key_pred is None:
        return act_loss, act_loss
    targets, valid = upcoming_keys(b["key_index"], b["key_states"], b["t"])  # (B, L, S), (B, L)
    key_loss = key_mse(key_pred, targets, valid)
    return act_loss + key_loss_weight * key_loss, act_loss, key_loss


class DTPolicy(WindowPolicy):
    """Batched Decision Transformer inference with per-environment history (policy `dt`)."""

    kind = "dt"
    model_cls = DecisionTransformer
    config_cls = DTConfig


class DTKeysPolicy(DTPolicy):
    """The same network trained with the key-state head (policy `dt_keys`)."""

    kind = "dt_keys"


def train_dt(
    trajs: Sequence[Trajectory],
    keys: Sequence[np.ndarray] | None,
    model_cfg: DTConfig,
    train_cfg: DTTrainConfig,
    *,
    key_loss_weight: float = 0.0,
    tracker: Any = None,
    run_id: str | None = None,
    ckpt_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    device: str | None = None,
    obs_index: np.ndarray | None = None,
    on_checkpoint: OnCheckpoint | None = None,
) -> DTPolicy:
    """Train the Decision Transformer on random windows (bench/policies/training.py's loop).

    With `model_cfg.key_head`, `keys` (one (K,) index array per trajectory) give the
    upcoming-key-state targets, weighted `key_loss_weight`; without it `keys` must be None.
    Arguments as bench.policies.cotpc.train.train's.
    """
    if model_cfg.key_head == (keys is None):
        raise ValueError("a key head needs key states, and key states need a key head")
    key_arr = check_data(trajs, keys, model_cfg.max_timestep)  # (N, K), K = 0 without keys
    mcfg = dataclasses.replace(
        model_cfg, state_dim=trajs[0].obs.shape[1], action_dim=trajs[0].actions.shape[1]
    )
    dev = pick_device(device)
    mean, std = state_stats(trajs, train_cfg.normalize_states)
    ds = WindowDataset(trajs, mcfg.context, list(key_arr))
    batcher = Batcher(ds, mean, std, dev, train_cfg.state_noise, train_cfg.action_noise)
    torch.manual_seed(train_cfg.seed)
    model = DecisionTransformer(mcfg).to(dev)
    policy_cls = DTKeysPolicy if mcfg.key_head else DTPolicy

    def loss(b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
        act, key = model(b["states"], b["action_inputs"], b["start"])
        return dt_loss(act, key, b, key_loss_weight)

    spec = LoopSpec(
        name=policy_cls.kind,
        label="DT+keys" if mcfg.key_head else "DT",
        configs={
            "model_config": dataclasses.asdict(mcfg),
            "train_config": dataclasses.asdict(train_cfg),
            "data": fingerprint(trajs, key_arr),
        },
        loss_names=("loss", "action_loss", "key_loss")
        if mcfg.key_head
        else ("loss", "action_loss"),
        make_policy=lambda: policy_cls(model, mean, std, obs_index=obs_index),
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
