"""Policies trained on demonstrations (and key states) and rolled out by the evaluator.

The registry (bench/policies/registry.py) names them; one module or package per policy
registers itself: `cotpc` (bench/policies/cotpc/, the shared policy of the InfoCon paper), `dt`
and `dt_keys` (a Decision Transformer without and with an auxiliary key-state head), `bc` (an
MLP on the current state). What several of them share has a neutral home: the trainer loop
(training.py), inference bookkeeping (inference.py), configs and checks (config.py), the
per-profile recipe (recipes.py) and network parts (bench/nn.py); no policy imports another.
"""

from bench.policies.registry import (
    DEFAULT_POLICY,
    NO_LABELS,
    PolicyKind,
    PolicySpec,
    check_pairing,
    get_policy,
    register_policy,
    registry,
)

__all__ = [
    "DEFAULT_POLICY",
    "NO_LABELS",
    "PolicyKind",
    "PolicySpec",
    "check_pairing",
    "get_policy",
    "register_policy",
    "registry",
]
