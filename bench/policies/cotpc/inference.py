"""A trained CoTPC model wrapped for evaluation: batched over environments, history kept inside.

    policy = Policy.load(path)
    policy.reset(num_envs)
    for t in range(horizon):
        actions = policy.act(obs)      # obs (B, S) -> actions (B, A) in [-1, 1]

The window bookkeeping is bench.policies.inference.WindowPolicy's (shared with the Decision
Transformer): the model sees exactly the window layout it was trained on (window start step
for the global position embedding, query tokens allowed up to the current state).

With `action_chunk` k > 1 (CoTPCConfig; off by default) the model predicts k actions per step
and the policy executes ACT's temporal ensemble of them (Zhao et al. 2023): each environment
keeps the chunks of its last k steps, and the action of step t averages every prediction made
for t (`temporal_ensemble`). The history window records the executed (ensembled, clipped)
action. With k = 1 the single prediction gets weight 1: exactly the model's action.
"""

from __future__ import annotations

import numpy as np
import torch

from bench.policies.cotpc.config import CoTPCConfig
from bench.policies.cotpc.model import CoTPC
from bench.policies.inference import WindowPolicy


def temporal_ensemble(chunks: torch.Tensor, made: torch.Tensor, decay: float) -> torch.Tensor:
    """ACT's temporal ensemble: the (B, A) action of the current step.

    chunks (B, k, k, A): chunks[b, d] is the chunk environment b predicted d steps ago (d = 0:
    now), so chunks[b, d, d] is its prediction for the current step; made (B,) int: how many
    of those predictions exist (1..k: fewer in an episode's first k-1 steps). The existing ones
    are averaged with weights w_i = exp(-decay * i) / sum, where i = 0 is the OLDEST prediction
    (ACT's convention: decay > 0 favours older predictions, smoothing the executed actions).
    """
    k = chunks.shape[1]
    preds = torch.diagonal(chunks, dim1=1, dim2=2)  # (B, A, k): [:, :, d] made d steps ago
    i = made[:, None] - 1 - torch.arange(k, device=chunks.device)  # (B, k) 0 = the oldest
    w = torch.exp(-decay * i.clamp(min=0).to(chunks.dtype)) * (i >= 0)  # (B, k), 0 = absent
    return (preds * w[:, None, :]).sum(-1) / w.sum(-1, keepdim=True)  # (B, A)


class Policy(WindowPolicy):
    """Batched CoTPC inference with per-environment history (and chunk buffers, k > 1).

    dtype "bfloat16" measured on this project's CPU (which has AMX): no faster — 10.8 vs 6.8 ms
    per call for 2 envs, 312 vs 315 env-steps/s in the evaluator with 16 envs (2026-12-16).
    """

    kind = "cotpc"
    model_cls = CoTPC
    config_cls = CoTPCConfig

    def reset(self, num_envs: int) -> None:
        """Forget every environment's history and predicted chunks."""
        super().reset(num_envs)
        k, a_dim = self.config.action_chunk, self.config.action_dim
        self._chunks = torch.zeros(num_envs, k, k, a_dim, device=self.device, dtype=self.dtype)
        self._made = torch.zeros(num_envs, dtype=torch.long, device=self.device)  # (B,) <= k

    def reset_envs(self, env_ids: np.ndarray | list[int]) -> None:
        """Start new episodes in some environments only: their history and chunks are cleared."""
        super().reset_envs(env_ids)
        ids = torch.as_tensor(np.asarray(env_ids, dtype=np.int64), device=self.device)
        self._chunks[ids] = 0.0
        self._made[ids] = 0

    def _decide(
        self, states: torch.Tensor, actions: torch.Tensor, start: torch.Tensor, r: torch.Tensor
    ) -> torch.Tensor:
        """Predict this step's chunk, buffer it, execute the temporal ensemble (B, A)."""
        if self.config.action_chunk == 1:  # nothing to ensemble: the model's action, as before
            return self.model.act(states, actions, start, r)
        chunk = self.model.act_chunk(states, actions, start, r)  # (B, k, A)
        buf = self._chunks  # (B, k, k, A), updated in place (reset_envs writes to it)
        buf[:, 1:] = buf[:, :-1].clone()  # each chunk ages by one step; the oldest drops out
        buf[:, 0] = chunk
        self._made.add_(1).clamp_(max=self.config.action_chunk)
        return temporal_ensemble(buf, self._made, self.config.ensemble_decay)
