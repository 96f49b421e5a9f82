"""What a run changed relative to its profile: the overrides mapping, and the ids of old runs.

A run's *overrides* are what it changed against its profile, in named groups: `labeller`
(`--set`), `train` (`--train`), `run` (the run options that change what is measured), flattened
to `group.field` keys, sorted, with JSON-canonical values (tuples become lists); an override
equal to the profile's own value (`defaults`) changes nothing and is dropped, so `--train
iters=1200` under `quick` is the pure profile:

    {"labeller": {"num_slots": 8}, "train": {"iters": 400}}
        -> overrides {"labeller.num_slots": 8, "train.iters": 400}

They are the MLflow tag `overrides` (canonical JSON) and the report's variant label: a row
`method [k=v]` beside the profile's own. A run's *identity* is not its overrides but its
resolved contents: `config_id` / `label_id` of bench/spec.py.

`config_identity` / `pure_config_id` are the ids of the scheme before it (a hash of the
profile's name, the overrides and a non-default policy): reports give them to runs logged
before any `config_id` tag existed, and `bench migrate` keeps a migrated run's as
`config_id_v1`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

from bench.labelling import config_hash
from bench.policies.registry import DEFAULT_POLICY

TAG_OVERRIDES, TAG_CONFIG_ID = "overrides", "config_id"
Groups = Mapping[str, Mapping[str, Any]]  # group name -> {field: value}


def _canonical(value: Any) -> Any:
    return json.loads(json.dumps(value, sort_keys=True, default=str))


def canonical_overrides(groups: Groups, defaults: Groups | None = None) -> dict[str, Any]:
    """{"train": {"iters": 400}} -> {"train.iters": 400}: sorted, JSON values, defaults dropped.

    `defaults[group][field]` is the profile's value for that field; an override equal to it is
    left out (it changes nothing). A group without defaults keeps every override.
    """
    defaults = defaults or {}
    flat = {}
    for group, values in groups.items():
        base = defaults.get(group, {})
        for name, value in values.items():
            v = _canonical(value)
            if name in base and v == _canonical(base[name]):
                continue
            flat[f"{group}.{name}"] = v
    return dict(sorted(flat.items()))


def config_identity(
    profile: str, groups: Groups, defaults: Groups | None = None, policy: str = DEFAULT_POLICY
) -> tuple[dict[str, Any], str]:
    """(canonical overrides, config_id) of the profile and policy plus the override groups."""
    overrides = canonical_overrides(groups, defaults)
    parts: tuple[Any, ...] = ("config_id", profile, overrides)
    if policy != DEFAULT_POLICY:
        parts = (*parts, policy)
    return overrides, config_hash(*parts)


def pure_config_id(profile: str, policy: str = DEFAULT_POLICY) -> str:
    """The config_id of a profile run without overrides (and of runs logged before the tag)."""
    return config_identity(profile, {}, policy=policy)[1]


def parse_overrides_tag(text: str) -> dict[str, Any]:
    """The `overrides` tag back to its mapping; "" (a run without the tag) or bad JSON -> {}."""
    try:
        doc = json.loads(text) if text else {}
    except json.JSONDecodeError:
        return {}
    return dict(sorted(doc.items())) if isinstance(doc, dict) else {}


def variant_label(overrides: Mapping[str, Any]) -> str:
    """{"train.iters": 400, "labeller.mode": "x"} -> "labeller.mode=x, train.iters=400"; {} -> ""."""
    return ", ".join(
        f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in sorted(overrides.items())
    )
