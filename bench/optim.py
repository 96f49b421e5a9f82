"""What every trainer here shares about optimisation: the learning-rate schedule and AdamW's
weight-decay groups (the policies' loop, bench/policies/training.py, and InfoCon's fit).

Schedule: linear warm-up from 0.1 x lr over `warmup` iterations, then a cosine from lr down to
`min_lr_ratio` x lr at `total`. Weight decay applies to Linear weights only (not biases,
LayerNorms, embeddings or other parameters), as nanoGPT and the CoTPC code do.
"""

from __future__ import annotations

import math
from typing import Any

import torch


def warmup_cosine(it: int, total: int, lr: float, warmup: int, min_lr_ratio: float) -> float:
    """Learning rate of iteration `it` (0-based) of `total`."""
    if it < warmup:
        return lr * (0.1 + 0.9 * it / warmup)
    span = max(1, total - warmup)
    p = min(1.0, (it - warmup) / span)
    lo = min_lr_ratio * lr
    return lo + 0.5 * (lr - lo) * (1.0 + math.cos(math.pi * p))


def decay_groups(model: torch.nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    """AdamW parameter groups: `weight_decay` on Linear weights, none on every other trainable
    parameter (the order of `model.parameters()` kept within each group)."""
    decay = {id(m.weight) for m in model.modules() if isinstance(m, torch.nn.Linear)}
    params = [p for p in model.parameters() if p.requires_grad]
    return [
        {"params": [p for p in params if id(p) in decay], "weight_decay": weight_decay},
        {"params": [p for p in params if id(p) not in decay], "weight_decay": 0.0},
    ]
