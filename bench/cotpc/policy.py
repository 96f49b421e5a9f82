"""A trained CoTPC model wrapped for evaluation: batched over environments, history kept inside.

    policy = Policy.load(path)
    policy.reset(num_envs)
    for t in range(horizon):
        actions = policy.act(obs)      # obs (B, S) -> actions (B, A) in [-1, 1]

The window bookkeeping is bench.policies.inference.WindowPolicy's (shared with the Decision
Transformer): the model sees exactly the window layout it was trained on (window start step
for the global position embedding, query tokens allowed up to the current state).
"""

from __future__ import annotations

from bench.cotpc.config import CoTPCConfig
from bench.cotpc.model import CoTPC
from bench.policies.inference import WindowPolicy


class Policy(WindowPolicy):
    """Batched CoTPC inference with per-environment history.

    dtype "bfloat16" measured on this project's CPU (which has AMX): no faster — 10.8 vs 6.8 ms
    per call for 2 envs, 312 vs 315 env-steps/s in the evaluator with 16 envs (2026-12-16).
    """

    kind = "cotpc"
    model_cls = CoTPC
    config_cls = CoTPCConfig
