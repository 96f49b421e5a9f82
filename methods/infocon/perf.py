"""InfoCon training throughput at the paper's shape (for `bench perf infocon`).

One training step = every network, every loss term, the second-order ∂C/∂s term and an AdamW
update, on synthetic windows (batch 256, 60 steps). FLOPs are counted by torch's
FlopCounterMode on one step (forward + backward + double backward, matmuls and attention),
and compared with a big fp32 torch.matmul measured in the same process.
"""

from __future__ import annotations

import dataclasses
import resource
import time
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from bench.optim import decay_groups
from bench.perf import matmul_peak
from methods.infocon.config import InfoConConfig
from methods.infocon.model import InfoCon


def synthetic_batch(
    cfg: InfoConConfig, batch_size: int, state_dim: int, action_dim: int, seed: int = 0
) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    B, L = batch_size, cfg.context
    length = torch.randint(L, 4 * L, (B,), generator=g)
    start = (torch.rand(B, generator=g) * (length - L + 1)).long()
    t = start[:, None] + torch.arange(L)[None]  # (B, L)
    return {
        "states": torch.randn(B, L, state_dim, generator=g),
        "actions": torch.randn(B, L, action_dim, generator=g),
        "t": t,
        "mask": t < length[:, None],
        "length": length,
    }


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # KiB on Linux


def infocon_throughput(
    batch_size: int = 256,
    iters: int = 3,
    warmup: int = 1,
    state_dim: int = 42,
    action_dim: int = 8,
    threads: int | None = None,
    **overrides: Any,
) -> dict[str, float]:
    """Samples/s, achieved FLOP/s vs measured matmul FLOP/s and peak RSS of InfoCon training."""
    if threads:
        torch.set_num_threads(threads)
    cfg = dataclasses.replace(InfoConConfig(), batch_size=batch_size, **overrides)
    torch.manual_seed(0)
    model = InfoCon(cfg, state_dim, action_dim).train()
    opt = torch.optim.AdamW(
        decay_groups(model, cfg.weight_decay), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2)
    )
    batch = synthetic_batch(cfg, batch_size, state_dim, action_dim)

    def step(i: int) -> None:
        terms = model.losses(batch, 0.6, "main", step=i)
        loss = model.total(terms, 0.6, "main")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    rss0 = _peak_rss_gb()
    with FlopCounterMode(display=False) as fc:
        step(0)
    flops = float(fc.get_total_flops())
    for i in range(warmup):
        step(i)
    t0 = time.perf_counter()
    for i in range(iters):
        step(i)
    dt = (time.perf_counter() - t0) / iters
    peak = matmul_peak()
    return {
        "batch_size": float(batch_size),
        "threads": float(torch.get_num_threads()),
        "step_s": dt,
        "samples_per_s": batch_size / dt,
        "flops_per_step": flops,
        "achieved_flops": flops / dt,
        "matmul_flops": peak,
        "fraction_of_matmul_peak": flops / dt / peak,
        "peak_rss_gb": _peak_rss_gb(),
        "peak_rss_before_gb": rss0,
    }


if __name__ == "__main__":
    import json
    import sys

    bs = int(sys.argv[1]) if len(sys.argv) > 1 else 256
    print(json.dumps(infocon_throughput(batch_size=bs), indent=2))
