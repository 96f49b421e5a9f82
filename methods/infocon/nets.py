"""InfoCon building blocks (nanoGPT style): causal blocks, token MLPs, time embedding,
the concept codebook and the factorised hyper-network.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F


# ---- memory-lean fused ops -----------------------------------------------------------------
# Each saves only what its backward cannot cheaply recompute (LayerNorm outputs, GELU outputs
# and the head-merge copy are recomputed), which cuts the activation memory of a block by
# ~1/4; `Block.forward_reference` is the plain composition they are tested against.
# In-place GELU and GELU backward on a tensor the caller owns: the same values as F.gelu and
# aten.gelu_backward, without a fresh (tokens, hidden) tensor (on CPU each fresh one is
# page-faulted in anew).
def _gelu_(h: torch.Tensor) -> torch.Tensor:
    return torch._C._nn.gelu_(h)  # type: ignore[attr-defined]


def _gelu_backward_(dh: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """dh <- dh · gelu'(h), in place."""
    return torch.ops.aten.gelu_backward.grad_input(dh, h, grad_input=dh)


def _ln(x: torch.Tensor, g: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return F.layer_norm(x, x.shape[-1:], g, b)


def _ln_backward(x: torch.Tensor, g: torch.Tensor, b: torch.Tensor, dxn_fn) -> tuple:  # type: ignore[no-untyped-def]
    """Recompute LN(x), let dxn_fn(xn) give (dxn, extra grads), chain dxn through the LN."""
    with torch.enable_grad():
        xd, gd, bd = (t.detach().requires_grad_() for t in (x, g, b))
        xn = _ln(xd, gd, bd)
    dxn, *extra = dxn_fn(xn.detach())
    dx, dg, db = torch.autograd.grad(xn, (xd, gd, bd), dxn)
    return (dx, dg, db, *extra)


# Under `matmuls(torch.bfloat16)` each fused op's backward runs in the autocast state its forward
# ran in (so its matmuls are bf16 too); without autocast both decorators do nothing.
_fwd = torch.amp.custom_fwd(device_type="cpu")
_bwd = torch.amp.custom_bwd(device_type="cpu")


def matmuls(dtype: torch.dtype) -> contextlib.AbstractContextManager[None]:
    """Within: Linear layers and matmuls run in `dtype` (CPU autocast; a no-op for float32).

    bfloat16 keeps the weights, their gradients and every accumulation in float32 and rounds
    the matmul inputs and outputs to bfloat16 (8 bits of mantissa); the attention is run in
    float32 (`Block._attend`: the CPU flash kernel is slower in bfloat16)."""
    if dtype == torch.float32:
        return contextlib.nullcontext()
    return torch.autocast("cpu", dtype=dtype)


def at_least_float32(t: torch.Tensor) -> torch.Tensor:
    """A bf16 tensor (a matmul's output under `matmuls`) in float32; float32 / float64 as is."""
    return t.to(torch.promote_types(t.dtype, torch.float32))


class _LNLinear(torch.autograd.Function):
    """y = LN(x) Wᵀ + b, saving x (not LN(x))."""

    @staticmethod
    @_fwd
    def forward(ctx, x, g, b, w, bias):  # type: ignore[override]
        ctx.save_for_backward(x, g, b, w)
        return F.linear(_ln(x, g, b), w, bias)

    @staticmethod
    @_bwd
    def backward(ctx, dy):  # type: ignore[override]
        x, g, b, w = ctx.saved_tensors
        dy2 = dy.reshape(-1, dy.shape[-1])

        def inner(xn):  # type: ignore[no-untyped-def]
            return dy @ w, dy2.t() @ xn.reshape(-1, xn.shape[-1]), dy2.sum(0)

        return _ln_backward(x, g, b, inner)


class _LNMLP(torch.autograd.Function):
    """y = gelu(LN(x) W1ᵀ + b1) W2ᵀ + b2, saving x and the pre-activation only; with
    `recompute`, saving x alone and recomputing the first matmul in backward (+1/9 block FLOPs,
    -40% block activation memory)."""

    @staticmethod
    @_fwd
    def forward(ctx, x, g, b, w1, b1, w2, b2, recompute):  # type: ignore[override]
        h = F.linear(_ln(x, g, b), w1, b1)  # (..., H)
        ctx.recompute = recompute
        ctx.save_for_backward(x, g, b, w1, b1, w2, *(() if recompute else (h,)))
        return F.linear(_gelu_(h) if recompute else F.gelu(h), w2, b2)

    @staticmethod
    @_bwd
    def backward(ctx, dy):  # type: ignore[override]
        x, g, b, w1, b1, w2, *rest = ctx.saved_tensors
        dy2 = dy.reshape(-1, dy.shape[-1])  # (N, C)

        def inner(xn):  # type: ignore[no-untyped-def]
            xn2 = xn.reshape(-1, xn.shape[-1])  # (N, C): LN(x), recomputed once for both uses
            h2 = F.linear(xn2, w1, b1) if ctx.recompute else rest[0].reshape(-1, w1.shape[0])
            dh = _gelu_backward_(dy2 @ w2, h2)  # (N, H)
            # a recomputed h is ours to overwrite with gelu(h); a saved one is left intact
            dw2 = dy2.t() @ (_gelu_(h2) if ctx.recompute else F.gelu(h2))
            return (dh @ w1).view(x.shape), dh.t() @ xn2, dh.sum(0), dw2, dy2.sum(0)

        return (*_ln_backward(x, g, b, inner), None)


class _LinearGeluLinear(torch.autograd.Function):
    """y = gelu(x W1ᵀ + b1) W2ᵀ + b2, saving x and the pre-activation only."""

    @staticmethod
    @_fwd
    def forward(ctx, x, w1, b1, w2, b2):  # type: ignore[override]
        h = F.linear(x, w1, b1)  # (..., H)
        ctx.save_for_backward(x, h, w1, w2)
        return F.linear(F.gelu(h), w2, b2)

    @staticmethod
    @_bwd
    def backward(ctx, dy):  # type: ignore[override]
        x, h, w1, w2 = ctx.saved_tensors
        dy2, x2, h2 = (
            dy.reshape(-1, dy.shape[-1]),
            x.reshape(-1, x.shape[-1]),
            h.reshape(-1, h.shape[-1]),
        )
        dh = _gelu_backward_(dy2 @ w2, h2)  # (N, H)
        dx = (dh @ w1).view(x.shape) if ctx.needs_input_grad[0] else None  # none for data
        return dx, dh.t() @ x2, dh.sum(0), dy2.t() @ F.gelu(h2), dy2.sum(0)


class _MergeHeadsLinear(torch.autograd.Function):
    """(B, H, T, hs) attention output -> merge heads -> Linear, without saving the merged copy
    (the attention output itself is already kept by scaled_dot_product_attention)."""

    @staticmethod
    @_fwd
    def forward(ctx, y, w, bias):  # type: ignore[override]
        ctx.save_for_backward(y, w)
        B, H, T, hs = y.shape
        return F.linear(y.transpose(1, 2).reshape(B, T, H * hs), w, bias)

    @staticmethod
    @_bwd
    def backward(ctx, dy):  # type: ignore[override]
        y, w = ctx.saved_tensors
        B, H, T, hs = y.shape
        dy2 = dy.reshape(-1, dy.shape[-1])
        dw = dy2.t() @ y.transpose(1, 2).reshape(B * T, H * hs)
        dm = (dy @ w).to(y.dtype).view(B, T, H, hs).transpose(1, 2)  # (B, H, T, hs)
        return dm, dw, dy2.sum(0)


class Block(nn.Module):
    """Pre-LayerNorm causal transformer block, 4x GELU MLP (nanoGPT), with fused backward."""

    def __init__(self, n_embd: int, n_head: int, dropout: float, recompute: bool = False):
        super().__init__()
        self.ln_1, self.ln_2 = nn.LayerNorm(n_embd), nn.LayerNorm(n_embd)
        self.c_attn, self.c_proj = nn.Linear(n_embd, 3 * n_embd), nn.Linear(n_embd, n_embd)
        self.fc, self.proj = nn.Linear(n_embd, 4 * n_embd), nn.Linear(4 * n_embd, n_embd)
        self.n_head, self.dropout, self.recompute = n_head, dropout, recompute

    def _attend(self, qkv: torch.Tensor, read: int = 0, every: int = 1) -> torch.Tensor:
        # in float32 whatever the matmuls' dtype (`matmuls`): the CPU flash kernel's backward
        # is several times slower in bfloat16
        with torch.autocast("cpu", enabled=False):
            return self._attend_f32(at_least_float32(qkv), read, every)

    def _attend_f32(self, qkv: torch.Tensor, read: int, every: int) -> torch.Tensor:
        B, T, C3 = qkv.shape
        q, k, v = (
            t.view(B, T, self.n_head, -1).transpose(1, 2) for t in qkv.split(C3 // 3, dim=2)
        )  # (B, H, T, hs)
        p = self.dropout if self.training else 0.0
        if every == 1:
            return F.scaled_dot_product_attention(q, k, v, dropout_p=p, is_causal=True)
        pos = torch.arange(read, T, every, device=qkv.device)  # (Tq,) the query tokens kept
        mask = torch.arange(T, device=qkv.device)[None] <= pos[:, None]  # (Tq, T) causal
        q = q[:, :, read::every]  # (B, H, Tq, hs)
        return F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=p
        )  # (B, H, Tq, hs)

    def forward(self, x: torch.Tensor, read: int = 0, every: int = 1) -> torch.Tensor:
        """(B, T, C) -> (B, T, C); with `every` > 1 only tokens read, read + every, ... are
        returned (B, T / every, C), and only they are computed past the keys and values."""
        qkv = _LNLinear.apply(
            x, self.ln_1.weight, self.ln_1.bias, self.c_attn.weight, self.c_attn.bias
        )
        x = x if every == 1 else x[:, read::every]  # (B, Tq, C)
        x = x + F.dropout(
            _MergeHeadsLinear.apply(
                self._attend(qkv, read, every), self.c_proj.weight, self.c_proj.bias
            ),
            self.dropout,
            self.training,
        )
        m = _LNMLP.apply(
            x,
            self.ln_2.weight,
            self.ln_2.bias,
            self.fc.weight,
            self.fc.bias,
            self.proj.weight,
            self.proj.bias,
            self.recompute,
        )
        return x + F.dropout(m, self.dropout, self.training)  # (B, T, C)

    def forward_reference(self, x: torch.Tensor) -> torch.Tensor:
        B, T, C = x.shape
        y = self._attend(self.c_attn(self.ln_1(x))).transpose(1, 2).reshape(B, T, C)
        x = x + self.c_proj(y)
        return x + self.proj(F.gelu(self.fc(self.ln_2(x))))


class GPT(nn.Module):
    """A stack of causal blocks with a final LayerNorm (input: already-embedded tokens)."""

    def __init__(
        self, n_layer: int, n_embd: int, n_head: int, dropout: float, recompute: bool = False
    ):
        super().__init__()
        self.blocks = nn.ModuleList(
            Block(n_embd, n_head, dropout, recompute) for _ in range(n_layer)
        )
        self.ln_f = nn.LayerNorm(n_embd)

    def forward(self, x: torch.Tensor, read: int = 0, every: int = 1) -> torch.Tensor:
        """(B, T, C) -> (B, T, C), or only the tokens read, read + every, ... (B, T / every, C):
        the last block computes no other token past its keys and values (the same values)."""
        for b in self.blocks[:-1]:
            x = b(x)
        return self.ln_f(self.blocks[-1](x, read, every))


_ACTS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {"gelu": F.gelu, "relu": F.relu}


class MLP(nn.Module):
    """Linear -> act -> (Linear -> act) * (layers - 1) -> Linear (token embeddings and heads).

    The default (GELU, one hidden layer) runs the memory-lean fused backward; other forms (the
    public code's ReLU and 256-256 heads, `InfoConConfig.mlp_act` / `head_layers`) run plainly.
    """

    def __init__(self, n_in: int, n_hidden: int, n_out: int, act: str = "gelu", layers: int = 1):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(n_in, n_hidden), nn.Linear(n_hidden, n_out)
        # the extra hidden layers (none by default: no parameters, the same state dict)
        self.mid = nn.ModuleList(nn.Linear(n_hidden, n_hidden) for _ in range(layers - 1))
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.act != "gelu" or len(self.mid):
            return self.forward_reference(x)
        return _LinearGeluLinear.apply(
            x, self.fc1.weight, self.fc1.bias, self.fc2.weight, self.fc2.bias
        )

    def forward_reference(self, x: torch.Tensor) -> torch.Tensor:
        act = _ACTS[self.act]
        h = act(self.fc1(x))  # (..., H)
        for m in self.mid:
            h = act(m(h))  # (..., H)
        return self.fc2(h)  # (..., out)


def mlp(n_in: int, n_hidden: int, n_out: int, act: str = "gelu", layers: int = 1) -> MLP:
    """Token embedding / head MLP: in -> hidden (x layers) -> out."""
    return MLP(n_in, n_hidden, n_out, act, layers)


class PositionEmbedding(nn.Module):
    """Decision-Transformer style: global table at the window's start step + local per-token table."""

    def __init__(self, max_timestep: int, n_tokens: int, n_embd: int):
        super().__init__()
        self.global_pos = nn.Parameter(torch.zeros(max_timestep, n_embd))
        self.local_pos = nn.Parameter(torch.zeros(n_tokens, n_embd))

    def forward(self, start: torch.Tensor, n_tokens: int) -> torch.Tensor:
        g = self.global_pos[start.clamp(0, self.global_pos.shape[0] - 1)]  # (B, C)
        return g[:, None, :] + self.local_pos[None, :n_tokens]  # (B, n_tokens, C)


def interleave(*xs: torch.Tensor) -> torch.Tensor:
    """[(B, L, C)] * m -> (B, m·L, C) ordered x0_0, x1_0, ..., x0_1, x1_1, ..."""
    B, L, C = xs[0].shape
    return torch.stack(xs, dim=2).reshape(B, L * len(xs), C)


# ---- spherical time embedding --------------------------------------------------------------
def time_angle(u: torch.Tensor, amp: float) -> torch.Tensor:
    """u in [0, 1] -> φ = (2u - 1)·π / (2 + 2A) in (-π/2, π/2)."""
    return (2.0 * u - 1.0) * math.pi / (2.0 + 2.0 * amp)


def time_embed(z: torch.Tensor, u: torch.Tensor, amp: float) -> torch.Tensor:
    """(..., D) features, (...) times -> (..., D+1) unit vectors [sin φ, cos φ · z/|z|].

    For unit z1, z2: <e1, e2> = sin φ1 sin φ2 + cos φ1 cos φ2 <z1, z2> <= cos(φ1 - φ2),
    so states far apart in time can never be close, whatever their features.
    """
    phi = time_angle(u, amp).unsqueeze(-1)  # (..., 1)
    return torch.cat([torch.sin(phi), torch.cos(phi) * F.normalize(z, dim=-1)], dim=-1)


def time_decode(e: torch.Tensor, amp: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of `time_embed` for unit vectors: (..., D+1) -> direction (..., D), time (...)."""
    phi = torch.asin(e[..., 0].clamp(-1.0, 1.0))
    u = (phi * (2.0 + 2.0 * amp) / math.pi + 1.0) / 2.0
    return F.normalize(e[..., 1:], dim=-1), u


# ---- concept codebook -----------------------------------------------------------------------
class Codebook(nn.Module):
    """K prototypes (unit directions + time anchors, EMA-updated buffers), optional learnable
    radii, and the concept codes p_k of the hyper-network (trained by L_dis only)."""

    direction: torch.Tensor  # buffers (EMA-updated, no gradient)
    anchor: torch.Tensor

    def __init__(
        self,
        num_concepts: int,
        dim: int,
        code_dim: int,
        amp: float,
        tau: float,
        ema: float,
        learn_radius: bool,
        ema_scaled: bool = False,
    ):
        super().__init__()
        K = num_concepts
        self.K, self.amp, self.tau, self.ema = K, amp, tau, ema
        self.ema_scaled = ema_scaled  # blend r_k·α_k (the public code) instead of α_k
        direction = F.normalize(torch.empty(K, dim).uniform_(-1.0 / K, 1.0 / K), dim=-1)
        anchor = (torch.arange(K, dtype=torch.float32) + torch.rand(K)) / K  # in [k/K, (k+1)/K)
        self.register_buffer("direction", direction)  # (K, D) — moved by EMA only
        self.register_buffer("anchor", anchor)  # (K,)
        self.radius_raw = nn.Parameter(torch.full((K,), 0.999), requires_grad=learn_radius)
        self.codes = nn.Parameter(torch.empty(K, code_dim).uniform_(-1.0 / K, 1.0 / K))  # (K, P)

    def radius(self) -> torch.Tensor:
        return self.radius_raw.clamp(0.1, 1.0)  # (K,)

    def table(self) -> torch.Tensor:
        """Time-embedded prototypes (K, D+1), unit norm, detached."""
        return time_embed(self.direction, self.anchor, self.amp)

    def norm_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """Normalise the two halves of (..., P) codes separately."""
        a, b = codes.chunk(2, dim=-1)
        return torch.cat([F.normalize(a, dim=-1), F.normalize(b, dim=-1)], dim=-1)

    def scores(self, e: torch.Tensor) -> torch.Tensor:
        """(N, D+1) embedded states -> (N, K) scores <e, r_k·SG(α_k)>."""
        return e @ (self.table() * self.radius()[:, None]).t()

    @torch.no_grad()
    def ema_update(self, e: torch.Tensor, idx: torch.Tensor) -> None:
        """α_k <- normalise(ema·α_k + (1-ema)·sum_{assigned} e / (1 + count)); unassigned stay
        (their direction; a scaled one is renormalised, so it stays too). With `ema_scaled`
        α_k is blended at its radius, r_k·α_k, as the public code does."""
        onehot = F.one_hot(idx, self.K).to(e.dtype)  # (N, K)
        mean = onehot.t() @ e / (1.0 + onehot.sum(0))[:, None]  # (K, D+1)
        old = self.table() * self.radius().detach()[:, None] if self.ema_scaled else self.table()
        new = F.normalize(self.ema * old + (1.0 - self.ema) * mean, dim=-1)
        direction, anchor = time_decode(new, self.amp)
        self.direction.copy_(direction)
        self.anchor.copy_(anchor)

    def forward(
        self, e: torch.Tensor, valid: torch.Tensor, update: bool
    ) -> dict[str, torch.Tensor]:
        """Assign (N, D+1) embedded states; straight-through hard prototype and code.

        Returns idx (N,), w (N, K), proto (N, D+1) and code (N, P): forward values are the hard
        entries of the assigned concept, gradients flow only through w (tables detached).
        """
        with torch.no_grad():
            idx = self.scores(e).argmax(-1)  # (N,) taken before the EMA update
        if update:
            self.ema_update(e.detach()[valid], idx[valid])
        w = F.softmax(self.scores(e) / self.tau, dim=-1)  # (N, K)
        protos = self.table() * self.radius().detach()[:, None]  # (K, D+1)
        codes = self.norm_codes(self.codes).detach()  # (K, P)
        soft_p, soft_c = F.normalize(w @ protos, dim=-1), self.norm_codes(w @ codes)
        proto = soft_p + (protos[idx] - soft_p).detach()  # (N, D+1)
        code = soft_c + (codes[idx] - soft_c).detach()  # (N, P)
        return {"idx": idx, "w": w, "proto": proto, "code": code}


# ---- compatibility function C -------------------------------------------------------------
class HyperLinear(nn.Module):
    """x -> x·W(r) + b(r) with [W | b] = Linear(rank -> n_in·n_out + n_out)(r).

    The generated weights are affine in the rank-`R` code r, so
        h = x·W_0 + b_0 + sum_j r_j (x·W_j + b_j)
    with fixed matrices W_j: `forward` never builds per-token weights (R+1 small matmuls, shared
    by every concept). Without `bias` (the public code's `bias=False` generator) the W_0, b_0
    term is absent: J = R bases instead of R+1. `forward_naive` materialises the weights, for
    tests.
    """

    def __init__(self, rank: int, n_in: int, n_out: int, bias: bool = True):
        super().__init__()
        self.rank, self.n_in, self.n_out, self.bias = rank, n_in, n_out, bias
        self.n_basis = rank + int(bias)  # J
        self.gen = nn.Linear(rank, n_in * n_out + n_out, bias=bias)

    def basis(self) -> tuple[torch.Tensor, torch.Tensor]:
        """W: (n_in, J, n_out) with W[:, 0] the bias part (if any); b: (J, n_out)."""
        full = (
            torch.cat([self.gen.bias[:, None], self.gen.weight], dim=1)
            if self.bias
            else self.gen.weight
        )  # (n_in·n_out + n_out, J)
        W = full[: self.n_in * self.n_out].view(self.n_in, self.n_out, self.n_basis).transpose(1, 2)
        b = full[self.n_in * self.n_out :].t()  # (J, n_out)
        return W, b

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """(N, n_in) -> (N, J, n_out): x·W_j + b_j for every basis j (one matmul)."""
        W, b = self.basis()
        return (x @ W.reshape(self.n_in, -1)).view(-1, self.n_basis, self.n_out) + b

    def weights(self, r: torch.Tensor) -> torch.Tensor:
        """Codes r (..., R) -> the weights of the bases (..., J): [1, r] with a bias, else r."""
        return F.pad(r, (1, 0), value=1.0) if self.bias else r

    def combine(self, xw: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """(N, J, O) projections with per-token codes r (N, R) -> (N, O).

        R elementwise multiply-adds (R is small): a batched matmul of N (1 x R)(R x O) products
        and slices of xw (each with a zero-filled (N, J, O) gradient) cost more, and this
        graph is differentiated twice (the ∂C/∂s term)."""
        xs = xw.unbind(1)  # J x (N, O)
        if self.bias:  # h = x_0 + sum_j r_j x_{j+1}
            h, rest = xs[0], xs[1:]
        else:  # h = sum_j r_j x_j
            h, rest, r = r[:, :1] * xs[0], xs[1:], r[:, 1:]
        for j, xj in enumerate(rest):
            h = h + r[:, j, None] * xj
        return h  # (N, O)

    def combine_all(self, xw: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """(N, J, O) projections with per-concept codes r (K, R) -> (K, N, O)."""
        if not self.bias:
            return torch.einsum("kr,nro->kno", r, xw)
        return xw[None, :, 0] + torch.einsum("kr,nro->kno", r, xw[:, 1:])

    def forward(self, x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        return self.combine(self.project(x), r)  # (N, O)

    def forward_naive(self, x: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        wb = self.gen(r)  # (N, n_in·n_out + n_out) per-token weights
        W = wb[:, : self.n_in * self.n_out].view(-1, self.n_in, self.n_out)  # (N, I, O)
        return torch.einsum("ni,nio->no", x, W) + wb[:, self.n_in * self.n_out :]


class Compatibility(nn.Module):
    """C_k(s) = sigmoid(logit), logit = (cos(μ_k, x(s)·W(r_k) + b(r_k)) / τ) with r_k, μ_k from the code p_k."""

    def __init__(self, state_dim: int, n_embd: int, rank: int, tau: float, bias: bool = True):
        super().__init__()
        self.x = nn.Linear(state_dim, n_embd)  # with a bias in the public code too
        # the hyper-network's layers; the public code's have none (`hyper_bias=False`)
        self.to_rank = nn.Linear(n_embd, rank, bias=bias)
        self.to_mu = nn.Linear(n_embd, n_embd, bias=bias)
        self.hyper = HyperLinear(rank, n_embd, n_embd, bias)
        self.tau = tau

    def project(self, s: torch.Tensor) -> torch.Tensor:
        return self.hyper.project(self.x(s))  # (N, J, C)

    def own(self, xw: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """Projections xw (N, J, C), each token's own code (N, P) -> logit of C (N,)."""
        c1, c2 = code.chunk(2, dim=-1)
        h = self.hyper.combine(xw, self.to_rank(c1))  # (N, C)
        return F.cosine_similarity(self.to_mu(c2), h, dim=-1) / self.tau

    def all(self, xw: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        """Projections xw (N, J, C), every concept's code (K, P) -> logit of C (K, N).

        With ρ_k = [1, r_k] (r_k without a bias) and h_kn = sum_j ρ_kj xw_nj, both <μ_k, h_kn> =
        sum_j ρ_kj <μ_k, xw_nj> and |h_kn|² = ρ_k^T G_n ρ_k (G_n = xw_n xw_n^T, J²) are small contractions, so no
        (K, N, C) tensor is ever built. `all_naive` is the direct computation, for tests.
        """
        c1, c2 = codes.chunk(2, dim=-1)
        rho = self.hyper.weights(self.to_rank(c1))  # (K, J)
        mu = self.to_mu(c2)  # (K, C)
        N, J, C = xw.shape
        dots = (xw.reshape(N * J, C) @ mu.t()).view(N, J, -1)  # (N, J, K) one plain matmul
        num = (dots * rho.t()).sum(1)  # (N, K)
        gram = xw @ xw.transpose(1, 2)  # (N, J, J)
        h2 = torch.einsum("ki,nij,kj->nk", rho, gram, rho)  # (N, K)
        cos = num / (h2.clamp(min=1e-16).sqrt() * mu.norm(dim=-1).clamp(min=1e-8))
        return cos.t() / self.tau

    def all_naive(self, xw: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        c1, c2 = codes.chunk(2, dim=-1)
        h = self.hyper.combine_all(xw, self.to_rank(c1))  # (K, N, C)
        return F.cosine_similarity(self.to_mu(c2)[:, None], h, dim=-1) / self.tau
