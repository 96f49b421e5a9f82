"""The policy registry: which policy a run trains on the labels (`bench run --policy P`).

A policy is a class deriving `PolicyKind`, registered with a decorator (ManiSkill's
`@register_env` is the model: the decorator validates the entry and the contract test in
tests/test_policies.py runs over the registry itself):

    @register_policy("bc", description="vanilla behaviour cloning: an MLP on the current state")
    class BC(PolicyKind):
        Model = BCConfig                  # frozen dataclass: the network (dims filled from data)
        Train = FitConfig                 # frozen dataclass: the trainer budget (`--train`)
        uses_key_states = False           # runs pair it with `--method none`
        profile_defaults = {"smoke": {"model": {...}, "train": {...}}, ...}   # every profile
        search_space = {"lr": log_range(1e-4, 2e-3)}                         # sweeps tune these
        model_options = ()                # Model fields `--train` may set (CoTPC: action_chunk)
        @classmethod
        def for_data(cls, model, trajs, num_slots): ...   # the Model config for this data
        @classmethod
        def fit(cls, trajs, keys, model, train, **kw): ...  # -> a trained, savable BatchPolicy
        @classmethod
        def load(cls, path, device=None): ...

Config defaults are the paper's budget; `profile_defaults[profile]` overrides `model` and
`train` fields per profile (as labellers' `profile_defaults` do) and, when given, names every
profile but `paper`. A profile's optional `tasks` group gives a task its own budget on top,
`{"tasks": {"PegInsertion": {"train": {...}}}}`, where the profile's recipe was measured not to
learn that task (the measurements beside the entry); a run of that task under that profile
takes it as its defaults, so it is the profile's row, not a variant.

The CLI reaches the Train config only (`--train`); `model_options` names
the Model fields a user may set there too (options such as CoTPC's `action_chunk`, not the
shape a profile fixes): `make_configs` routes them to the Model config, and they are compared
with the profile's values like any `--train` field. A policy that ignores key states runs with
`--method none`: no labeller is fitted, no HIS is computed, and the run is tagged
`method=none` (`check_pairing`).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from bench.errors import BenchError
from bench.overrides import check_overrides
from bench.profiles import PROFILES, check_profile_keys
from bench.search_space import Param
from bench.types import Trajectory

DEFAULT_POLICY = "cotpc"
NO_LABELS = "none"  # `--method none`: the labeller argument of a policy without key states
CONFIG_GROUPS = ("model", "train")
TASKS_GROUP = "tasks"  # profile_defaults[profile][TASKS_GROUP][task]: that task's own groups


class PolicyKind:
    """Base of every registered policy: class attributes declare it, classmethods train it.

    `fit` returns a policy the evaluator can roll out (bench.evaluate.BatchPolicy: `reset`,
    `act`) that also has `save(path)`; `load(path)` reads it back with identical actions.
    """

    Model: ClassVar[type]
    Train: ClassVar[type]
    uses_key_states: ClassVar[bool] = False
    profile_defaults: ClassVar[dict[str, dict[str, dict[str, Any]]]] = {}
    search_space: ClassVar[dict[str, Param]] = {}
    model_options: ClassVar[tuple[str, ...]] = ()  # Model fields `--train` also sets

    @classmethod
    def for_data(cls, model: Any, trajs: Sequence[Trajectory], num_slots: int) -> Any:
        """The Model config with the dimensions of `trajs` (and `num_slots` key slots) filled."""
        raise NotImplementedError

    @classmethod
    def fit(
        cls,
        trajs: Sequence[Trajectory],
        keys: Sequence[np.ndarray] | None,
        model: Any,
        train: Any,
        **kw: Any,
    ) -> Any:
        """Train on `trajs` (with one (K,) key-state index array each, or None) -> a policy.

        Keywords (every policy takes them): tracker, run_id, ckpt_dir, resume, progress,
        device, obs_index, on_checkpoint (bench.policies.cotpc.train.train documents each).
        """
        raise NotImplementedError

    @classmethod
    def load(cls, path: str | Path, device: str | None = None) -> Any:
        raise NotImplementedError


@dataclass(frozen=True)
class PolicySpec:
    """A registered policy: its name, one-line description and class."""

    name: str
    description: str
    cls: type[PolicyKind]

    @property
    def uses_key_states(self) -> bool:
        return self.cls.uses_key_states

    @property
    def search_space(self) -> dict[str, Param]:
        return dict(self.cls.search_space)

    def make_configs(
        self,
        profile: str = "quick",
        train_overrides: Mapping[str, Any] | None = None,
        task: str | None = None,
        **train_extra: Any,
    ) -> tuple[Any, Any]:
        """(Model, Train) configs for `profile` (and `task`): defaults < profile defaults < the
        task's entry in the profile's `tasks` group < extra < overrides.

        `train_extra` carries the run's own values (the seed); `train_overrides` is `--train`,
        whose `model_options` fields go to the Model config. Every value is type-checked
        (bench.overrides) before any work: a bad `--train` is one line, exit 2.
        """
        defaults = self.cls.profile_defaults.get(profile, {})
        own = defaults.get(TASKS_GROUP, {}).get(task, {}) if task else {}
        over = dict(train_overrides or {})
        model_over = {k: over.pop(k) for k in self.cls.model_options if k in over}
        model_kw = {**defaults.get("model", {}), **own.get("model", {}), **model_over}
        model_kw = check_overrides(self.cls.Model, model_kw, f"{self.name} model")
        train_kw = {**defaults.get("train", {}), **own.get("train", {}), **train_extra, **over}
        train_kw = check_overrides(self.cls.Train, train_kw, "train", self.cls.model_options)
        train = self.cls.Train(**train_kw)
        return self.cls.Model(**model_kw), train

    def train_defaults(self, profile: str, task: str | None = None) -> dict[str, Any]:
        """The profile's Train config (for `task`) as a dict, with its `model_options` values
        (what `--train` overrides are compared with)."""
        model, train = self.make_configs(profile, task=task)
        return dataclasses.asdict(train) | {k: getattr(model, k) for k in self.cls.model_options}

    def for_data(self, model: Any, trajs: Sequence[Trajectory], num_slots: int) -> Any:
        return self.cls.for_data(model, trajs, num_slots)

    def fit(
        self,
        trajs: Sequence[Trajectory],
        keys: Sequence[np.ndarray] | None,
        model: Any,
        train: Any,
        **kw: Any,
    ) -> Any:
        if self.uses_key_states and keys is None:
            raise BenchError(f"policy {self.name!r} trains on key states: pass the labels")
        return self.cls.fit(trajs, keys if self.uses_key_states else None, model, train, **kw)

    def load(self, path: str | Path, device: str | None = None) -> Any:
        return self.cls.load(path, device)


_REGISTRY: dict[str, PolicySpec] = {}


def register_policy(name: str, *, description: str) -> Callable[[type], type]:
    """Class decorator adding a policy to the registry, validated (configs for every profile
    are built here, so a typo in `profile_defaults` or `search_space` fails at import)."""

    def deco(cls: type) -> type:
        if name in _REGISTRY:
            raise ValueError(f"policy {name!r} is registered twice")
        if name == NO_LABELS:
            raise ValueError(f"{NO_LABELS!r} is the labeller argument of key-state-free policies")
        if not description or "\n" in description:
            raise ValueError(f"policy {name!r}: description must be one line")
        if not issubclass(cls, PolicyKind):
            raise TypeError(f"policy {name!r}: {cls.__name__} must derive PolicyKind")
        for attr in ("Model", "Train"):
            cfg: Any = getattr(cls, attr, None)
            if cfg is None or not dataclasses.is_dataclass(cfg):
                raise TypeError(f"policy {name!r}: {cls.__name__}.{attr} must be a dataclass")
            if not cfg.__dataclass_params__.frozen:  # type: ignore[union-attr]
                raise TypeError(f"policy {name!r}: {cls.__name__}.{attr} must be frozen")
        _check_defaults(name, cls)
        spec = PolicySpec(name, description, cls)
        for profile in PROFILES:
            tasks = cls.profile_defaults.get(profile, {}).get(TASKS_GROUP, {})
            for task in (None, *tasks):
                model, train = spec.make_configs(profile, task=task)
                json.dumps([dataclasses.asdict(model), dataclasses.asdict(train)])  # serialises
        _REGISTRY[name] = spec
        return cls

    return deco


def _check_defaults(name: str, cls: type[PolicyKind]) -> None:
    """profile_defaults names every profile, only `model`/`train` groups (and `tasks`, naming
    registered tasks, each with `model`/`train` groups); search_space names Train fields."""
    from bench.tasks import all_tasks  # noqa: PLC0415 (the task registry; it imports no policy)

    names = {t.name for t in all_tasks()}
    check_profile_keys(f"policy {name!r}", cls.profile_defaults)
    for profile, groups in cls.profile_defaults.items():
        bad = sorted(set(groups) - {*CONFIG_GROUPS, TASKS_GROUP})
        for task, own in groups.get(TASKS_GROUP, {}).items():
            bad += [f"{TASKS_GROUP}.{task}"] if task not in names else []
            bad += [f"{TASKS_GROUP}.{task}.{g}" for g in sorted(set(own) - set(CONFIG_GROUPS))]
        if bad:
            raise ValueError(f"policy {name!r}: profile_defaults[{profile!r}] has {bad}")
    train_fields = {f.name for f in dataclasses.fields(cls.Train)}
    unknown = sorted(set(cls.search_space) - train_fields)
    if unknown:
        raise ValueError(f"policy {name!r}: search_space names no Train field {unknown}")
    model_fields = {f.name for f in dataclasses.fields(cls.Model)}
    bad = sorted(set(cls.model_options) - model_fields) + sorted(
        set(cls.model_options) & train_fields
    )
    if bad:
        raise ValueError(f"policy {name!r}: model_options {bad} must be Model-only fields")


def _load_builtin() -> None:
    import bench.policies.bc  # noqa: F401
    import bench.policies.cotpc  # noqa: F401  (each module or package registers itself)
    import bench.policies.dt  # noqa: F401


def registry() -> dict[str, PolicySpec]:
    """Every registered policy: the default first, then by name."""
    _load_builtin()
    names = sorted(_REGISTRY, key=lambda n: (n != DEFAULT_POLICY, n))
    return {n: _REGISTRY[n] for n in names}


def get_policy(name: str) -> PolicySpec:
    """The policy `name`, matched case-insensitively (bench.validate.lookup)."""
    from bench.validate import lookup

    return lookup(registry(), name, "policy", "policies")[1]


def check_pairing(policy: PolicySpec, method: str) -> None:
    """A policy with key states needs a labeller; one without takes `--method none` only (a
    labeller would be fitted for nothing and only change the run's tag)."""
    if method == NO_LABELS and policy.uses_key_states:
        raise BenchError(
            f"policy {policy.name!r} learns from key states: choose a labeller for --method "
            f"(see `bench methods`), not {NO_LABELS!r}"
        )
    if method != NO_LABELS and not policy.uses_key_states:
        raise BenchError(
            f"policy {policy.name!r} uses no key states: run it with --method {NO_LABELS}"
        )
