"""Network parts that several models share: the GPT block (CoTPC, the Decision Transformer),
MLPs and GPT-style initialisation (CoTPC, BC, DT, InfoCon), masked MSE losses, and the
allocator setting a CPU training loop runs under. A neutral home, so that no policy imports
another (issue 28)."""

from __future__ import annotations

import contextlib
import ctypes
import platform
from collections.abc import Iterator
from typing import Protocol

import torch
import torch.nn as nn
import torch.nn.functional as F


class BlockShape(Protocol):
    """What a transformer block reads from a model config (CoTPC's, the Decision Transformer's)."""

    @property
    def n_embd(self) -> int: ...
    @property
    def n_head(self) -> int: ...


def mlp(dims: list[int]) -> nn.Sequential:
    """Linear layers with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class SelfAttention(nn.Module):
    def __init__(self, cfg: BlockShape):
        super().__init__()
        assert cfg.n_embd % cfg.n_head == 0
        self.n_head = cfg.n_head
        self.c_attn = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)  # fused q, k, v
        self.c_proj = nn.Linear(cfg.n_embd, cfg.n_embd)

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, N, C) -> (B, N, C); with `rows` (B,) only those query positions -> (B, 1, C)."""
        B, N, C = x.shape
        H, hs = self.n_head, C // self.n_head
        if rows is None:
            q, k, v = self.c_attn(x).split(C, dim=2)  # 3 x (B, N, C)
        else:  # evaluation: keys/values for every token, a query for one token per sample
            w, b = self.c_attn.weight, self.c_attn.bias
            k, v = F.linear(x, w[C:], b[C:]).split(C, dim=2)  # 2 x (B, N, C)
            bi = torch.arange(B, device=x.device)
            q = F.linear(x[bi, rows][:, None], w[:C], b[:C])  # (B, 1, C)
            mask = mask[bi, :, rows][:, :, None]  # (B, 1, 1, N)
        M = q.shape[1]
        q = q.view(B, M, H, hs).transpose(1, 2)  # (B, H, M, hs)
        k = k.view(B, N, H, hs).transpose(1, 2)  # (B, H, N, hs)
        v = v.view(B, N, H, hs).transpose(1, 2)  # (B, H, N, hs)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, H, M, hs)
        y = y.transpose(1, 2).reshape(B, M, C)  # (B, M, C)
        return self.c_proj(y)


class Block(nn.Module):
    def __init__(self, cfg: BlockShape):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.n_embd)
        self.attn = SelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.n_embd)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.n_embd, 4 * cfg.n_embd), nn.GELU(), nn.Linear(4 * cfg.n_embd, cfg.n_embd)
        )

    def forward(
        self, x: torch.Tensor, mask: torch.Tensor, rows: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, N, C) -> (B, N, C), or only the positions `rows` (B,) -> (B, 1, C)."""
        h = self.ln_1(x)
        if rows is not None:
            x = x[torch.arange(x.shape[0], device=x.device), rows][:, None]  # (B, 1, C)
        x = x + self.attn(h, mask, rows)
        return x + self.mlp(self.ln_2(x))


def init_weights(m: nn.Module) -> None:
    """GPT-style initialisation of every Linear: N(0, 0.02) weights, zero biases (if any)."""
    if isinstance(m, nn.Linear):
        nn.init.normal_(m.weight, 0.0, 0.02)
        if m.bias is not None:
            nn.init.zeros_(m.bias)


def action_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared action error over the entries where `mask` is True: (B, L, A) inputs with a
    (B, L) mask, or (B, L, k, A) action chunks with a (B, L, k) mask (any leading shape)."""
    assert pred.shape == target.shape, f"{tuple(pred.shape)} != {tuple(target.shape)}"
    w = mask.to(pred.dtype)  # (B, L) or (B, L, k)
    return (((pred - target) ** 2).mean(-1) * w).sum() / w.sum().clamp_min(1.0)


def key_mse(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared key-state error over the entries where `mask` (B, M) is True; (B, M, S)
    inputs. A masked entry contributes exactly 0, whatever its target holds."""
    km = mask.to(pred.dtype)  # (B, M)
    err = torch.where(mask[..., None], pred - target, 0.0)  # absent -> exactly 0
    return ((err**2).mean(-1) * km).sum() / km.sum().clamp_min(1.0)


# glibc's mallopt parameters (malloc.h); on leaving, its default mmap count and the trim
# threshold its dynamic rule reaches with large tensors (2 x the 32 MiB mmap ceiling: a setting
# as low as the 128 KiB start value would trim the heap on nearly every free)
_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_GLIBC_AFTER = {_M_TRIM_THRESHOLD: 64 * 2**20, _M_MMAP_MAX: 65536}


def _glibc() -> ctypes.CDLL | None:
    return ctypes.CDLL(None) if platform.libc_ver()[0] == "glibc" else None


@contextlib.contextmanager
def retained_freed_memory() -> Iterator[None]:
    """Within: large tensors come from the process heap and freed memory stays there (glibc).

    glibc maps every allocation above its threshold (at most 32 MiB) afresh and unmaps it when
    freed, so each training step page-faults its activations in again: at InfoCon's batch 256,
    ~0.3 M faults and ~0.5-1.5 CPU-s per step, and fresh output tensors make a (46 080 x 128)
    x (128 x 512) matmul run at half the matmul rate. Within this context no allocation is
    mapped and the heap is not trimmed below 2 GiB of free memory; on exit mapping returns (trim
    threshold 64 MiB) and the free memory goes back to the system (malloc_trim). Values are
    unchanged; the process keeps its peak memory while inside. A no-op off glibc.
    """
    libc = _glibc()
    if libc is None:
        yield
        return
    libc.mallopt(_M_MMAP_MAX, 0)
    libc.mallopt(_M_TRIM_THRESHOLD, 2**31 - 1)  # an int: the largest it takes
    try:
        yield
    finally:
        for param, value in _GLIBC_AFTER.items():
            libc.mallopt(param, value)
        libc.malloc_trim(0)
