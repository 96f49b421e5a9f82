"""CoTPC: Chain-of-Thought Predictive Control (reports/reference/paper.md §2), nanoGPT-style.

Token layout for a window of L steps and K key-state slots (N = K + 2L tokens):

    [q_0 .. q_{K-1}, s_0, a_0, s_1, a_1, .., s_{L-1}, a_{L-1}]

q_k are learnable key-state query tokens (zero-init, no position embedding). State and action
tokens get a global position embedding looked up at the window's first absolute step plus a
local per-step embedding (Decision-Transformer style, shared by s_t and a_t). The action after
the last state is unknown at evaluation, so its token is zero-filled in training as well.

Attention (see `attention_mask`): state/action tokens are causal and all of them see the query
tokens; query tokens see every query token and the state/action history up to state s_r (a
random valid state per sample in training, the current state at evaluation). The action head
reads the final state tokens (s_t predicts a_t; with `action_chunk` k > 1 the chunk a_t ..
a_{t+k-1}, ACT-style: see CoTPCConfig); the key-state head reads the query tokens' output of
block `key_layer`.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from bench.nn import Block, action_mse, init_weights, key_mse, mlp
from bench.policies.cotpc.config import CoTPCConfig


def attention_mask(num_slots: int, steps: int, r: torch.Tensor) -> torch.Tensor:
    """Boolean attention mask, True = may attend; (B, 1, N, N) with N = K + 2L.

    num_slots: K query tokens; steps: L state/action pairs; r: (B,) int, the last state index
    each sample's query tokens may see (tokens s_0, a_0, .., s_r; a_r is not visible).
    Built without in-place writes, so the model runs under torch.func.vmap (grouped training,
    bench/policies/cotpc/group.py).
    """
    k, n = num_slots, num_slots + 2 * steps
    idx = torch.arange(n, device=r.device)  # (N,) token index
    causal = idx[:, None] >= idx[None, :]  # (N, N) lower triangle, queries included
    hist = (idx - k)[None, :] <= 2 * r[:, None]  # (B, N) query rows: other queries (negative
    # index) and the history s_0, a_0, .., s_r
    return torch.where((idx < k)[None, :, None], hist[:, None, :], causal)[:, None]  # (B, 1, N, N)


class CoTPC(nn.Module):
    def __init__(self, cfg: CoTPCConfig):
        super().__init__()
        assert cfg.state_dim > 0 and cfg.action_dim > 0, "state_dim/action_dim must be set"
        assert 0 <= cfg.key_layer < cfg.n_layer
        self.config = cfg
        C = cfg.n_embd
        self.query = nn.Parameter(torch.zeros(1, cfg.num_slots, C))  # key-state query tokens
        self.state_emb = mlp([cfg.state_dim, 256, C])
        self.action_emb = mlp([cfg.action_dim, 256, C])
        self.global_pos = nn.Parameter(torch.zeros(cfg.max_timestep, C))
        self.local_pos = nn.Parameter(torch.zeros(1, cfg.context, 1, C))  # shared by s_t, a_t
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(C)
        self.action_head = mlp([C, 256, 256, cfg.action_chunk * cfg.action_dim])  # k x A
        self.key_head = mlp([C, 256, cfg.state_dim])
        self.apply(init_weights)

    def _tokens(
        self, states: torch.Tensor, actions: torch.Tensor, start: torch.Tensor
    ) -> torch.Tensor:
        """(B, L, S), (B, L, A), (B,) window start step -> (B, K + 2L, C) input tokens."""
        B, L, _ = states.shape
        s = self.state_emb(states)  # (B, L, C)
        a = self.action_emb(actions[:, :-1])  # (B, L-1, C); the last action is unknown
        a = torch.cat([a, a.new_zeros(B, 1, a.shape[-1])], dim=1)  # (B, L, C)
        pos = self.global_pos[start][:, None, None, :] + self.local_pos[:, :L]  # (B, L, 1, C)
        sa = (torch.stack([s, a], dim=2) + pos).reshape(B, 2 * L, -1)  # (B, 2L, C) interleaved
        return torch.cat([self.query.expand(B, -1, -1), sa], dim=1)  # (B, N, C)

    def trunk(
        self,
        states: torch.Tensor,
        actions: torch.Tensor,
        start: torch.Tensor,
        r: torch.Tensor,
        last_rows: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Transformer over the window: (final features, query-token features of `key_layer`).

        Final features are (B, N, C), or (B, 1, C) at token `last_rows` (B,) when given (the
        last block then computes only that position; key features are then not returned).
        """
        K, n_layer = self.config.num_slots, self.config.n_layer
        x = self._tokens(states, actions, start)  # (B, N, C)
        mask = attention_mask(K, states.shape[1], r)  # (B, 1, N, N), shared by every block
        key_feats = None
        for i, block in enumerate(self.blocks):
            x = block(x, mask, last_rows if i == n_layer - 1 else None)
            if i == self.config.key_layer and last_rows is None:
                key_feats = x[:, :K]  # (B, K, C)
        return x, key_feats

    def _chunks(self, feats: torch.Tensor) -> torch.Tensor:
        """(..., C) state-token features -> (..., k, A) action chunks."""
        cfg = self.config
        return self.action_head(self.ln_f(feats)).unflatten(-1, (cfg.action_chunk, cfg.action_dim))

    def forward(
        self, states: torch.Tensor, actions: torch.Tensor, start: torch.Tensor, r: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Action chunks for every state (B, L, k, A): [:, t, i] predicts a_{t+i}; key-state
        predictions (B, K, S)."""
        x, key_feats = self.trunk(states, actions, start, r)
        assert key_feats is not None
        K = self.config.num_slots
        return self._chunks(x[:, K::2]), self.key_head(key_feats)

    def act_chunk(
        self, states: torch.Tensor, actions: torch.Tensor, start: torch.Tensor, r: torch.Tensor
    ) -> torch.Tensor:
        """Action chunk at state r of each window (B, k, A): [:, i] predicts a_{r+i}; the
        evaluation path (queries see s_0..s_r)."""
        x, _ = self.trunk(states, actions, start, r, last_rows=self.config.num_slots + 2 * r)
        return self._chunks(x[:, 0])  # (B, k, A)

    def act(
        self, states: torch.Tensor, actions: torch.Tensor, start: torch.Tensor, r: torch.Tensor
    ) -> torch.Tensor:
        """Action at state r of each window (B, A): the first of its chunk (no ensembling)."""
        return self.act_chunk(states, actions, start, r)[:, 0]  # (B, A)


def cotpc_loss(
    act_pred: torch.Tensor,
    key_pred: torch.Tensor,
    actions: torch.Tensor,
    action_mask: torch.Tensor,
    key_states: torch.Tensor,
    key_mask: torch.Tensor,
    key_loss_weight: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(total, action MSE over real steps, key-state MSE over present slots).

    act_pred/actions (B, L, k, A) action chunks and their targets (WindowDataset's
    `action_chunks`), action_mask (B, L, k) bool (its `chunk_mask`: False past the trajectory's
    last action; (B, L, A) / (B, L) without the chunk axis work too); key_pred/key_states
    (B, K, S), key_mask (B, K) bool (False = slot absent in that trajectory, contributes nothing).
    """
    act_loss = action_mse(act_pred, actions, action_mask)
    key_loss = key_mse(key_pred, key_states, key_mask)
    return act_loss + key_loss_weight * key_loss, act_loss, key_loss
