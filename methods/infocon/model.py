"""The InfoCon model: encoder φ, codebook, θg, C, π and φ⁻¹, and every loss term.

Token layouts (L steps per window):
  φ    [s0, a0, s1, a1, ...]        (B, 2L, C)  z_t from state tokens (sees s_<=t, a_<t)
  θg   [s_t, α_t, a_t] * L          (B, 3L, C)  key state of t's run from the concept token
  π    [s_t, g_t, a_t] * L          (B, 3L, C)  a_t from the gradient token, g_t = ∂C_t/∂s_t
  φ⁻¹  [α_0, α_1, ...]              (B, L, C)   s_t from α_<=t, no position embedding
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from bench.nn import init_weights
from methods.infocon.config import InfoConConfig
from methods.infocon.nets import (
    GPT,
    Codebook,
    Compatibility,
    PositionEmbedding,
    at_least_float32,
    interleave,
    matmuls,
    mlp,
    time_embed,
)


def run_ends(idx: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B, L) concept ids -> (B, L) window position of the last step of each step's run."""
    B, L = idx.shape
    pos = torch.arange(L, device=idx.device).expand(B, L)
    nxt_diff = torch.ones_like(valid)
    nxt_diff[:, :-1] = (idx[:, 1:] != idx[:, :-1]) | ~valid[:, 1:]
    ends = torch.where(nxt_diff, pos, torch.full_like(pos, L))  # run end at itself, else L
    return torch.flip(
        torch.cummin(torch.flip(ends, [1]), dim=1).values, [1]
    )  # next run end at or after


class Net(nn.Module):
    """Embed token streams, add positions, run a causal stack, read one token stream out."""

    def __init__(
        self,
        cfg: InfoConConfig,
        ins: list[int],
        out: int,
        n_layer: int,
        read: int,
        pos: bool,
        head_layers: int = 1,
    ):
        super().__init__()
        C, H, act = cfg.n_embd, cfg.mlp_hidden, cfg.mlp_act
        self.embs = nn.ModuleList(mlp(n, H, C, act) for n in ins)
        self.pos = PositionEmbedding(cfg.max_timestep, len(ins) * cfg.context, C) if pos else None
        self.gpt = GPT(n_layer, C, cfg.n_head, cfg.dropout, cfg.recompute_mlp)
        self.head = mlp(C, H, out, act, head_layers)
        self.read = read  # which stream the head reads
        self.dtype = getattr(torch, cfg.matmul_dtype)

    def forward(self, streams: list[torch.Tensor], start: torch.Tensor) -> torch.Tensor:
        with matmuls(self.dtype):
            x = interleave(*(e(s) for e, s in zip(self.embs, streams, strict=True)))  # (B, m·L, C)
            if self.pos is not None:
                x = x + self.pos(start, x.shape[1])
            y = self.head(self.gpt(x, self.read, len(streams)))  # (B, L, out)
        return at_least_float32(y)


class InfoCon(nn.Module):
    def __init__(self, cfg: InfoConConfig, state_dim: int, action_dim: int):
        super().__init__()
        self.cfg, self.state_dim, self.action_dim = cfg, state_dim, action_dim
        S, A, C, K = state_dim, action_dim, cfg.n_embd, cfg.num_concepts
        hl = cfg.head_layers  # θg, π and φ⁻¹ heads (φ's head has one hidden layer, as the code's)
        self.encoder = Net(cfg, [S, A], C, cfg.n_layer_enc, read=0, pos=True)
        self.codebook = Codebook(
            K, C, cfg.code_dim, cfg.time_amp, cfg.tau, cfg.ema, cfg.learn_radius, cfg.ema_scaled
        )
        self.future = Net(cfg, [S, C + 1, A], S, cfg.n_layer_gen, read=1, pos=True, head_layers=hl)
        self.compat = Compatibility(S, C, cfg.hyper_rank, cfg.compat_tau, cfg.hyper_bias)
        self.policy = Net(cfg, [S, S, A], A, cfg.n_layer_pol, read=1, pos=True, head_layers=hl)
        self.recon = Net(cfg, [C + 1], S, cfg.n_layer_rec, read=0, pos=False, head_layers=hl)
        self.apply(init_weights)  # N(0, 0.02) Linear weights, zero biases (as CoTPC's)

    # ---- φ and assignment ------------------------------------------------------------------
    def embed_states(self, b: dict[str, torch.Tensor]) -> torch.Tensor:
        """φ then the spherical time embedding: (B, L, C+1)."""
        z = self.encoder([b["states"], b["actions"]], b["t"][:, 0])  # (B, L, C)
        u = (b["t"].float() / (b["length"].float()[:, None] - 1.0).clamp(min=1.0)).clamp(
            0.0, 1.0
        )  # (B, L)
        return time_embed(z, u, self.cfg.time_amp)

    @torch.no_grad()
    def assign(self, b: dict[str, torch.Tensor]) -> torch.Tensor:
        """Concept id of every step (B, L), no EMA update."""
        e = self.embed_states(b)
        return self.codebook.scores(e.flatten(0, 1)).argmax(-1).view(e.shape[:2])

    # ---- losses ----------------------------------------------------------------------------
    def losses(
        self,
        b: dict[str, torch.Tensor],
        progress: float,
        phase: str = "main",
        step: int = 0,
        update_ema: bool = True,
    ) -> dict[str, torch.Tensor]:
        """Every active loss term for one batch (see `total`); phase "pretrain" or "main"."""
        cfg, K = self.cfg, self.cfg.num_concepts
        states, actions, valid = b["states"], b["actions"], b["mask"]
        B, L, S = states.shape
        e = self.embed_states(b)  # (B, L, C+1)
        cb = self.codebook(e.flatten(0, 1), valid.flatten(), update=update_ema and self.training)
        idx = cb["idx"].view(B, L)
        proto = cb["proto"].view(B, L, -1)
        onehot = F.one_hot(cb["idx"], K).float() * valid.flatten()[:, None].float()  # (N, K)
        out = {"ent": self._ent(cb, onehot, progress)}
        rec = self.recon([proto], b["t"][:, 0])  # (B, L, S)
        out["rec"] = _masked_mse(rec, states, valid)
        if phase == "pretrain":
            return out
        start = b["t"][:, 0]
        if cfg.use_gen:
            ends = run_ends(idx, valid)  # (B, L)
            cut = (ends == L - 1) & (
                b["t"][:, -1:] < b["length"][:, None] - 1
            )  # run reaches the window end
            target = states.gather(1, ends.clamp(max=L - 1)[..., None].expand(B, L, S))
            pred = self.future([states, proto, actions], start)  # (B, L, S)
            if cfg.gen_norm == "masked":
                out["gen"] = _masked_mse(pred, target, valid & ~cut)
            else:  # the code's: mean over all B·L tokens, the window's last run always masked
                out["gen"] = _all_tokens_mse(pred, target, valid & (ends < L - 1))
        if cfg.use_dis:
            s = states.detach().requires_grad_(True)
            xw = self.compat.project(s.flatten(0, 1))  # (N, R+1, C)
            c_own = torch.sigmoid(self.compat.own(xw, cb["code"]))  # (N,) straight-through code
            g = torch.autograd.grad((c_own * valid.flatten()).sum(), s, create_graph=True)[
                0
            ]  # (B, L, S)
            a_hat = self.policy([states, g, actions], start)  # (B, L, A)
            has_action = valid & (b["t"] < b["length"][:, None] - 1)
            out["a"] = _masked_mse(a_hat, actions, has_action)
            logits = self.compat.all(xw, self.codebook.norm_codes(self.codebook.codes))  # (K, N)
            out["dis"] = self._dis(logits, onehot, valid.flatten(), step)
        return out

    def _ent(
        self, cb: dict[str, torch.Tensor], onehot: torch.Tensor, progress: float
    ) -> torch.Tensor:
        """-log w_max averaged per concept (optionally only where w_max < 0.5 + 0.5·min(1, 2p));
        `ent_norm="code"`: summed over the gated tokens, each / (1 + its concept's count), / K."""
        w_max = cb["w"].gather(1, cb["idx"][:, None]).squeeze(1)  # (N,)
        m = onehot
        if self.cfg.ent_gate:
            m = m * (w_max < 0.5 + 0.5 * min(1.0, 2.0 * progress)).float()[:, None]
        nll = -torch.log(w_max + 1e-12)  # (N,)
        if self.cfg.ent_norm == "code":
            return _count_weighted_sum(nll, m, onehot.sum(0))
        return _per_concept_mean(nll, m)

    def _dis(
        self, logits: torch.Tensor, onehot: torch.Tensor, valid: torch.Tensor, step: int
    ) -> torch.Tensor:
        """BCE of C: C_k -> 0 on concept k's own states, -> 1 on every other valid state."""
        inside = F.softplus(logits)  # -log(1 - C)   (K, N)
        outside = F.softplus(-logits)  # -log C
        own, other = onehot.t(), (1.0 - onehot.t()) * valid.float()[None]  # (K, N)
        if self.cfg.dis_form == "balanced":  # paper Eq. 6: class-balanced per concept
            per_in = (inside * own).sum(1) / own.sum(1).clamp(min=1.0)
            per_out = (outside * other).sum(1) / other.sum(1).clamp(min=1.0)
            present = own.sum(1) > 0
            return (
                (0.5 * (per_in + per_out))[present].mean() if present.any() else logits.sum() * 0.0
            )
        cnt = own.sum(
            1, keepdim=True
        )  # code's form: own term / (1+count) / K + one concept per step
        own_term = (inside * own / (1.0 + cnt)).sum() / logits.shape[0]
        i = step % logits.shape[0]
        rr = (inside[i] * own[i] + outside[i] * other[i]).sum() / valid.float().sum().clamp(min=1.0)
        return own_term + rr

    def total(
        self, terms: dict[str, torch.Tensor], progress: float, phase: str = "main"
    ) -> torch.Tensor:
        """L = L_a + c_gen·L_gen + λ_rec·L_rec + λ·(L_dis + L_ent); pretraining L_rec + λ·L_ent."""
        cfg = self.cfg
        if phase == "pretrain":
            return terms["rec"] + cfg.lam * terms["ent"]
        loss = cfg.lam_rec * terms["rec"] + cfg.lam * terms["ent"]
        if "gen" in terms:
            loss = loss + self.c_gen(progress) * terms["gen"]
        if "a" in terms:
            loss = loss + terms["a"] + cfg.lam * terms["dis"]
        return loss

    def c_gen(self, progress: float) -> float:
        if self.cfg.gen_schedule == "ramp":
            return min(1.0, 2.0 * progress)
        return 0.0 if progress < 0.5 else 1.0


def _masked_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.float().unsqueeze(-1)  # (B, L, 1)
    return ((pred - target) ** 2 * m).sum() / (m.sum() * pred.shape[-1]).clamp(min=1.0)


def _all_tokens_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The public code's masked loss: per-token MSE (mean over features) × mask, averaged over
    every token of the batch, masked or not."""
    return (((pred - target) ** 2).mean(-1) * mask.float()).mean()


def _count_weighted_sum(x: torch.Tensor, m: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """x (N,), membership m (N, K), tokens per concept count (K,) -> the public code's
    sum_k sum_{n in m_k} x_n / (1 + count_k) / K."""
    return ((m * x[:, None]).sum(0) / (1.0 + count)).sum() / m.shape[1]


def _per_concept_mean(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """x (N,), membership m (N, K) -> mean over concepts present of their mean x."""
    cnt = m.sum(0)
    per = (m * x[:, None]).sum(0) / cnt.clamp(min=1.0)
    present = cnt > 0
    return per[present].mean() if bool(present.any()) else x.sum() * 0.0
