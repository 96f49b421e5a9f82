"""Optuna search spaces: a labeller's and a policy's, both data on their class, drawn here.

A labeller declares `search_space` on its class (bench.labelling.Labeller; presets share their
class's), a policy on its registry class (bench.policies.registry.PolicyKind): field ->
bench.search_space.Param. One function, `suggest`, draws either in its declared order and
returns *config overrides* (field -> value); `labeller_overrides` validates them through
`get_spec(name).make_config(profile, overrides)` and `train_overrides` through the policy's own
`make_configs` (the same validator, bench.overrides.check_overrides), so a space can never
produce a field the labeller or policy does not have or a value of the wrong type. `base` is
the profile's resolved config: budget-shaped fields (`Param.scales`: InfoCon's pretraining
length) scale the profile's own value, so one space serves `smoke`, `quick` and `paper`.

Ranges are centred (in log space where the paper's value is a scale) on the values of the
InfoCon paper and its public code (reports/reference/paper.md §1-2) and reach about one decade /
a factor 2-4 either side; each Param's note names the paper's value.

Parameter names are the config field names (the trainer's are prefixed `train.`; a Param's
`key` renames one, e.g. InfoCon's `pretrain_scale`); parameters that a preset fixes (e.g.
`pretrain_iters` for `infocon_no_pretrain`) are not suggested. Success sweeps (full pipeline)
of a labeller without a space (ground_truth, `--method none`) tune the policy alone.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import optuna

from bench.errors import BenchError
from bench.labelling import get_spec, registry
from bench.overrides import check_overrides
from bench.policies import DEFAULT_POLICY, get_policy
from bench.search_space import Param

Overrides = dict[str, Any]
Space = Mapping[str, Param]


def draw(trial: optuna.Trial, key: str, p: Param) -> Any:
    """One trial parameter `key` drawn as `p` says."""
    if p.kind == "choice":
        return trial.suggest_categorical(key, list(p.choices))
    if p.kind == "int":
        return trial.suggest_int(key, int(p.low), int(p.high), log=p.log)
    return trial.suggest_float(key, p.low, p.high, log=p.log)


def suggest(
    trial: optuna.Trial,
    space: Space,
    base: Any = None,
    fixed: Iterable[str] = (),
    prefix: str = "",
) -> Overrides:
    """Draw every field of `space` but the `fixed` ones, in the space's order, as trial
    parameters `prefix + (p.key or field)`; a `scales` field is the drawn factor times `base`'s
    value of the field."""
    fixed = set(fixed)
    out: Overrides = {}
    for name, p in space.items():
        if name in fixed:
            continue
        value = draw(trial, prefix + (p.key or name), p)
        if p.scales:
            if base is None:
                raise BenchError(f"{name}: a scaled search-space field needs the profile's config")
            value = p.scaled(getattr(base, name), value)
        out[name] = value
    return out


def suggest_labeller(
    trial: optuna.Trial, method: str, base: Any = None, fixed: Iterable[str] = ()
) -> Overrides:
    """The labeller's Config fields from its class's `search_space` (params named by field);
    `base`: the profile's config, for scaled fields."""
    return suggest(trial, space_for(method), base, fixed)


def suggest_policy(
    trial: optuna.Trial, policy: str = DEFAULT_POLICY, fixed: Iterable[str] = ()
) -> Overrides:
    """The policy's trainer fields from its registry `search_space` (params named `train.<field>`)."""
    return suggest(trial, get_policy(policy).search_space, fixed=fixed, prefix="train.")


def labeller_space(method: str) -> Space | None:
    """The space of `method` (a preset's is its class's: infocon_no_pretrain -> infocon's);
    None for a labeller with nothing to tune."""
    return get_spec(method).search_space or None


def tunable() -> list[str]:
    """The labellers with a search space, presets and ablations left out (they share it)."""
    return [n for n, s in registry().items() if s.search_space and not s.ablation_of]


def space_for(method: str) -> Space:
    """`labeller_space`, or a BenchError naming the tunable labellers."""
    space = labeller_space(method)
    if space is None:
        raise BenchError(f"method {method!r} has no search space; tunable: {', '.join(tunable())}")
    return space


def labeller_overrides(
    trial: optuna.Trial, method: str, profile: str, fixed: Overrides | None = None
) -> Overrides:
    """Suggest a labeller config for `trial`; validated against the labeller's Config.

    `fixed` (e.g. `--set` options of the sweep) wins over the space and is not suggested. A
    labeller without a space (or `--method none`) gets `fixed` only. Raises BenchError (the
    trial fails) when the resulting config is invalid.
    """
    from bench.spec import labeller_for

    fixed = dict(fixed or {})
    spec = labeller_for(None, method, fixed, profile)
    if spec is None:  # --method none
        return {}
    space = spec.search_space
    if not space:
        return fixed
    base = spec.make_config(profile, fixed)
    out = suggest(trial, space, base, fixed=set(spec.preset) | set(fixed)) | fixed
    spec.make_config(profile, out)  # validate (unknown fields, __post_init__ checks)
    return out


def train_overrides(
    trial: optuna.Trial,
    profile: str,
    fixed: Overrides | None = None,
    policy: str = DEFAULT_POLICY,
) -> Overrides:
    """Suggest the policy's trainer overrides, validated against its Train config at `profile`."""
    fixed = dict(fixed or {})
    out = suggest_policy(trial, policy, fixed=set(fixed)) | fixed
    get_policy(policy).make_configs(profile, out)  # field types and the config's own checks
    return check_overrides(get_policy(policy).cls.Train, out, "train")
