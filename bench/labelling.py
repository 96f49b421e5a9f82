"""The labeller protocol and registry.

A labeller maps a trajectory to `num_slots` key-state observation indices (int array, -1 where a
slot is absent). Slot order is the labeller's own (time order for AWE / ground truth / last state,
concept id for InfoCon). Register a labeller with `@register(name, description=...)` on its class;
ablations are extra `@register` lines with a `preset` of config overrides, never copied code.

    @register("awe", description="AWE, fixed K by min-max segment error")
    class AWE:
        Config = AWEConfig                      # frozen dataclass, JSON-serialisable fields
        profile_defaults = {"smoke": {...}}     # per-profile config overrides: when given, one
                                                # entry per profile but `paper` (the defaults)
        def __init__(self, config, task): ...
        def fit(self, train, tracker=None): ...
        def label(self, traj) -> np.ndarray: ...
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

from bench.data import content_hash
from bench.errors import BenchError
from bench.overrides import check_overrides
from bench.profiles import check_profile_keys
from bench.tasks import Task
from bench.types import Trajectory


@runtime_checkable
class Labeller(Protocol):
    name: str
    config: Any
    num_slots: int

    def fit(self, train: Sequence[Trajectory], tracker: Any = None) -> None:
        """Learn from training trajectories (no-op for labellers that learn nothing)."""

    def label(self, traj: Trajectory) -> np.ndarray:
        """(num_slots,) int64 observation indices in [0, T], -1 for absent slots."""


@dataclass(frozen=True)
class LabellerSpec:
    name: str
    description: str
    cls: type[Any]  # the labeller class; its `Config` is a frozen dataclass
    preset: dict[str, Any] = field(default_factory=dict)
    stub: bool = False  # output comes from a stub component: reports must say so
    control: bool = False  # a baseline that discovers nothing (uniform, random): reports mark it
    ablation_of: str = ""  # the registered labeller this preset ablates: reports' ablation tables

    def make_config(self, profile: str = "quick", overrides: dict[str, Any] | None = None) -> Any:
        """The labeller's Config for `profile`: profile defaults < preset < overrides.

        Every value is checked against its field's type first (bench.overrides), so a bad
        `--set` fails here with one line instead of deep inside fit or label.
        """
        defaults = getattr(self.cls, "profile_defaults", {}).get(profile, {})
        kw = {**defaults, **self.preset, **(overrides or {})}
        return self.cls.Config(**check_overrides(self.cls.Config, kw, self.name))

    def build(
        self, task: Task, profile: str = "quick", overrides: dict[str, Any] | None = None
    ) -> Labeller:
        labeller = self.cls(self.make_config(profile, overrides), task)
        labeller.name = self.name
        return labeller


_REGISTRY: dict[str, LabellerSpec] = {}


def register(
    name: str,
    *,
    description: str,
    preset: dict[str, Any] | None = None,
    stub: bool = False,
    control: bool = False,
    ablation_of: str = "",
) -> Callable[[type], type]:
    """Class decorator adding a labeller (or a preset of one) to the registry, validated.

    `control=True` marks a control (key states chosen without looking at what happens, e.g.
    evenly spaced): reports list controls apart so every table reads "method vs controls".
    `ablation_of="infocon"` marks a preset as an ablation of that labeller: reports show it in
    the ablation tables (paper Tables 3-4) beside its method, not in the main ones.
    """

    def deco(cls: Any) -> type:
        if name in _REGISTRY:
            raise ValueError(f"labeller {name!r} is registered twice")
        if not description or "\n" in description:
            raise ValueError(f"labeller {name!r}: description must be one line")
        if not _is_dataclass_type(getattr(cls, "Config", None)):
            raise TypeError(f"labeller {name!r}: {cls.__name__}.Config must be a dataclass")
        if not cls.Config.__dataclass_params__.frozen:
            raise TypeError(f"labeller {name!r}: {cls.__name__}.Config must be frozen")
        for m in ("fit", "label"):
            if not callable(getattr(cls, m, None)):
                raise TypeError(f"labeller {name!r}: {cls.__name__} lacks {m}()")
        check_profile_keys(f"labeller {name!r}", getattr(cls, "profile_defaults", {}))
        if ablation_of == name or (control and ablation_of):
            raise ValueError(
                f"labeller {name!r}: ablation_of must name another, non-control method"
            )
        spec = LabellerSpec(name, description, cls, dict(preset or {}), stub, control, ablation_of)
        json.dumps(config_to_dict(spec.make_config("quick")))  # must serialise
        _REGISTRY[name] = spec
        return cls

    return deco


def _is_dataclass_type(obj: Any) -> bool:
    return isinstance(obj, type) and dataclasses.is_dataclass(obj)


def _load_methods() -> None:
    import methods  # noqa: F401  (fills the registry; bench never imports a specific method)


def registry() -> dict[str, LabellerSpec]:
    _load_methods()
    return dict(sorted(_REGISTRY.items()))


def controls() -> list[str]:
    """Names of the registered controls (`register(control=True)`), sorted."""
    return [n for n, s in registry().items() if s.control]


def ablations() -> dict[str, list[str]]:
    """Ablated method -> the names of its registered ablations (`ablation_of`), both sorted."""
    out: dict[str, list[str]] = {}
    for n, s in registry().items():
        if s.ablation_of:
            out.setdefault(s.ablation_of, []).append(n)
    return dict(sorted(out.items()))


def get_spec(name: str) -> LabellerSpec:
    reg = registry()
    if name not in reg:
        raise BenchError(f"unknown method {name!r}; valid methods: {', '.join(reg)}")
    return reg[name]


def config_to_dict(config: Any) -> dict[str, Any]:
    d = dataclasses.asdict(config)
    return json.loads(json.dumps(d, sort_keys=True, default=list))


def config_hash(*parts: Any) -> str:
    """Stable short hash of JSON-serialisable parts (configs, data hashes)."""
    return content_hash(json.dumps(parts, sort_keys=True, default=str))


def check_labels(keys: np.ndarray, num_slots: int, traj: Trajectory) -> np.ndarray:
    """Validate a labeller's output for one trajectory; returns it as int64."""
    keys = np.asarray(keys)
    if keys.shape != (num_slots,) or not np.issubdtype(keys.dtype, np.integer):
        raise ValueError(
            f"labels must be an int array of shape ({num_slots},), got {keys.dtype} {keys.shape}"
        )
    present = keys[keys >= 0]
    if (keys < -1).any() or (present > traj.num_obs - 1).any():
        raise ValueError(f"labels out of range [-1, {traj.num_obs - 1}]: {keys.tolist()}")
    return keys.astype(np.int64)


class NoFit:
    """Mixin for labellers that learn nothing."""

    name: ClassVar[str]

    def fit(self, train: Sequence[Trajectory], tracker: Any = None) -> None:
        return None
