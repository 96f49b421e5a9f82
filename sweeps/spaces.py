"""Optuna search spaces: one `suggest_<method>(trial, base)` per tunable labeller, plus the policy's.

Each function returns *config overrides* (field -> value) for the method's frozen `Config`;
`labeller_overrides` validates them through `get_spec(name).make_config(profile, overrides)` and
`train_overrides` through the policy's own `make_configs` (the same validator,
bench.overrides.check_overrides), so a space can never produce a field the labeller or policy
does not have or a value of the wrong type. A policy's space is data carried by the policy
registry (`search_space`: train field -> bench.policies.config.Param); `suggest_policy` draws it. `base` is the profile's resolved
config: budget-shaped fields (InfoCon's pretraining length) scale the profile's own value, so one
space serves `smoke`, `quick` and `paper`.

Ranges are centred (in log space where the paper's value is a scale) on the values of the InfoCon
paper and its public code (reports/reference/paper.md §1-2) and reach about one decade / a factor 2-4 either
side; the comment beside each range names the paper's value.

Parameter names are the config field names (the trainer's are prefixed `train.`); parameters
that a preset fixes (e.g. `pretrain_iters` for `infocon_no_pretrain`) are not suggested.
Success sweeps (full pipeline) of a labeller without a space (ground_truth, `--method none`)
tune the policy alone.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import optuna

from bench.errors import BenchError
from bench.labelling import get_spec
from bench.overrides import check_overrides
from bench.policies import DEFAULT_POLICY, get_policy

Overrides = dict[str, Any]
Space = Callable[..., Overrides]


def _skip(fixed: Iterable[str]) -> Callable[[str], bool]:
    fixed = set(fixed)
    return lambda name: name not in fixed


def suggest_infocon(trial: optuna.Trial, base: Any = None, fixed: Iterable[str] = ()) -> Overrides:
    """InfoCon: λ, λ_rec, τ, K, A, c_ema, lr and the pretraining length."""
    use = _skip(fixed)
    out: Overrides = {}
    if use("lam"):  # λ (L_dis + L_ent weight): paper 1e-3
        out["lam"] = trial.suggest_float("lam", 1e-4, 1e-2, log=True)
    if use("lam_rec"):  # λ_rec: paper 0.1
        out["lam_rec"] = trial.suggest_float("lam_rec", 1e-2, 1.0, log=True)
    if use("tau"):  # τ (soft-assignment temperature): paper 0.1
        out["tau"] = trial.suggest_float("tau", 0.03, 0.3, log=True)
    if use("num_concepts"):  # K: paper 10 (5-8 activated, Table 5); ground truth has 2-3 keys
        out["num_concepts"] = trial.suggest_int("num_concepts", 4, 16)
    if use("time_amp"):  # A of the spherical time embedding: paper 0.2
        out["time_amp"] = trial.suggest_float("time_amp", 0.05, 0.5, log=True)
    if use("ema"):  # c_ema (prototype EMA decay): paper 0.9
        out["ema"] = trial.suggest_float("ema", 0.8, 0.99)
    if use("lr"):  # paper 1e-4 at batch 256; the quick profile's small model uses 5e-4
        out["lr"] = trial.suggest_float("lr", 3e-5, 1e-3, log=True)
    if use("pretrain_iters"):  # paper 10^4 L_rec warm-up; scaled from the profile's own length
        default = int(getattr(base, "pretrain_iters", 10_000))
        scale = trial.suggest_float("pretrain_scale", 0.25, 4.0, log=True)
        out["pretrain_iters"] = max(1, round(default * scale))
    return out


def suggest_awe(trial: optuna.Trial, base: Any = None, fixed: Iterable[str] = ()) -> Overrides:
    """AWE (fixed K): K and the feature space.

    Note: HIS only rewards a predicted key at or soon after each ground-truth key, so on the `his`
    objective more slots never hurt; K is a real trade-off for the success objectives and for the
    key-state ones (`f1_5`, `mirror`, ...: sweeps/objectives.py), which charge unmatched keys.
    """
    use = _skip(fixed)
    out: Overrides = {}
    if use("num_slots"):  # K: InfoCon's runs use 10 (the CoTPC default)
        out["num_slots"] = trial.suggest_int("num_slots", 2, 16)
    if use("features"):  # InfoCon's variant: raw states ("full"); AWE as published: end effector
        out["features"] = trial.suggest_categorical("features", ["full", "normalised", "ee"])
    return out


def suggest_awe_threshold(
    trial: optuna.Trial, base: Any = None, fixed: Iterable[str] = ()
) -> Overrides:
    """AWE as published: error threshold, feature space, forced gripper waypoints (K slots fixed)."""
    use = _skip(fixed)
    out: Overrides = {}
    if use("threshold"):  # published AWE: 0.005-0.01 in ee space; raw states need larger values
        out["threshold"] = trial.suggest_float("threshold", 1e-3, 1.0, log=True)
    if use("features"):
        out["features"] = trial.suggest_categorical("features", ["full", "normalised", "ee"])
    if use("force_gripper"):  # published AWE forces gripper changes
        out["force_gripper"] = trial.suggest_categorical("force_gripper", [True, False])
    return out


def suggest_keyframe(trial: optuna.Trial, base: Any = None, fixed: Iterable[str] = ()) -> Overrides:
    """Keyframe heuristic: the rest speed threshold and the minimum rest length (K slots fixed)."""
    use = _skip(fixed)
    out: Overrides = {}
    if use("rest_threshold"):  # default 1e-3 rad/step: gripper rests < 3e-4, moving ~1.5e-2
        out["rest_threshold"] = trial.suggest_float("rest_threshold", 1e-4, 1e-2, log=True)
    if use("min_rest"):  # default 5 steps: planner junctions last 1-4, gripper rests 6-8
        out["min_rest"] = trial.suggest_int("min_rest", 1, 12)
    return out


def suggest_seqnmf(trial: optuna.Trial, base: Any = None, fixed: Iterable[str] = ()) -> Overrides:
    """Seq-NMF: K factors, L lags, λ (x-ortho), the L1 weight, the threshold, the inputs."""
    use = _skip(fixed)
    out: Overrides = {}
    if use("num_factors"):  # K: paper 5 (Kitchen)
        out["num_factors"] = trial.suggest_int("num_factors", 2, 12)
    if use("lag"):  # L: paper 100 for ~230-step demos; default 40 for ~100-step ones
        out["lag"] = trial.suggest_int("lag", 10, 80, log=True)
    if use("lam"):  # λ: paper 1e-4 (Kitchen), 1e-3 (Color)
        out["lam"] = trial.suggest_float("lam", 1e-5, 1e-2, log=True)
    if use("lam_l1"):  # paper 0.01
        out["lam_l1"] = trial.suggest_float("lam_l1", 1e-3, 0.1, log=True)
    if use("threshold"):  # paper 0.5
        out["threshold"] = trial.suggest_float("threshold", 0.2, 0.8)
    if use("inputs"):  # paper: state and action
        out["inputs"] = trial.suggest_categorical("inputs", ["state_action", "state"])
    return out


def suggest_policy(
    trial: optuna.Trial, policy: str = DEFAULT_POLICY, fixed: Iterable[str] = ()
) -> Overrides:
    """The policy's trainer fields from its registry `search_space` (params named `train.<field>`)."""
    use = _skip(fixed)
    out: Overrides = {}
    for name, p in get_policy(policy).search_space.items():
        if not use(name):
            continue
        key = f"train.{name}"
        if p.kind == "choice":
            out[name] = trial.suggest_categorical(key, list(p.choices))
        elif p.kind == "int":
            out[name] = trial.suggest_int(key, int(p.low), int(p.high), log=p.log)
        else:
            out[name] = trial.suggest_float(key, p.low, p.high, log=p.log)
    return out


# Tunable labellers: registry name -> space (presets of a method share its space).
SPACES: dict[str, Space] = {
    "infocon": suggest_infocon,
    "awe": suggest_awe,
    "awe_threshold": suggest_awe_threshold,
    "keyframe": suggest_keyframe,
    "seqnmf": suggest_seqnmf,
}


def labeller_space(method: str) -> Space | None:
    """The space of `method` or of the labeller it is a preset of (infocon_no_pretrain -> infocon);
    None for a labeller with nothing to tune."""
    spec = get_spec(method)
    for name, fn in SPACES.items():
        if get_spec(name).cls is spec.cls:
            return fn
    return None


def space_for(method: str) -> Space:
    """`labeller_space`, or a BenchError naming the tunable labellers."""
    space = labeller_space(method)
    if space is None:
        raise BenchError(f"method {method!r} has no search space; tunable: {', '.join(SPACES)}")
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
    space = labeller_space(method)
    if space is None:
        return fixed
    base = spec.make_config(profile, fixed)
    out = space(trial, base, fixed=set(spec.preset) | set(fixed)) | fixed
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
