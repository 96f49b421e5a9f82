"""The labeller contract (a base class with default hooks) and the registry.

A labeller maps a trajectory to `num_slots` key-state observation indices (int array, -1 where a
slot is absent). Slot order is the labeller's own (time order for AWE / ground truth / last state,
concept id for InfoCon). Every labeller subclasses `Labeller` (LeRobot's `PreTrainedPolicy` is
the model: the pipeline calls only the hooks declared there, each with a documented default) and
is registered with `@register(name, description=...)` on its class; ablations are extra
`@register` lines with a `preset` of config overrides, never copied code.

    @register("awe", description="AWE, fixed K by min-max segment error")
    class AWE(Labeller):
        Config = AWEConfig                      # frozen dataclass, JSON-serialisable fields
        profile_defaults = {"smoke": {...}}     # per-profile config overrides: when given, one
                                                # entry per profile but `paper` (the defaults)
        search_space = {"num_slots": int_range(2, 16)}  # what sweeps tune (bench.search_space)
        def label(self, traj) -> np.ndarray:    # K = config.num_slots (the default `num_slots`)
            return to_slots(waypoints(traj), self.num_slots)

A labeller that learns overrides `fit` (and then `save`/`load` for what it learned: the pipeline
caches it beside the labels); one that learns nothing inherits the no-op `fit`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from bench.data import content_hash
from bench.errors import BenchError
from bench.overrides import check_overrides
from bench.profiles import check_profile_keys
from bench.search_space import Param
from bench.tasks import Task
from bench.types import Trajectory

if TYPE_CHECKING:
    from bench.progress import FitLog


class Labeller:
    """Base class of every registered labeller: the hooks the pipeline calls, with defaults.

    Class attributes (read from the class, before an instance exists):
      Config            the frozen config dataclass (required; `@register` checks it)
      profile_defaults  {profile: config overrides} for every profile but `paper` (the Config's
                        defaults), or {} when the defaults serve every profile
      search_space      {Config field: bench.search_space.Param}: what a sweep tunes, drawn in
                        this order (sweeps/spaces.py); {} for a labeller with nothing to tune.
                        Presets share their class's space; the fields a preset fixes are not
                        drawn
      needs_env_states  True if `label` renders frames from Trajectory.env_states (demos are then
                        loaded with them)
      seeded_fit        False if `fit` is deterministic (AWE's normalisation scale): its labels
                        are the same for every run seed, cached once and run once per table cell

    Instance attributes:
      name              the registered name (set by LabellerSpec.build; presets share a class)
      config, task      as given to __init__
      num_slots         K, the length of every `label` output: the Config's `num_slots` field
                        by default; a labeller whose K comes from elsewhere overrides it (InfoCon's
                        concepts, the task's key states)
      components        {part: what it really was} (e.g. {"scorer": "stub"}): tagged on every
                        run and marked in reports; {} when the labeller is all of one piece
      cache_dir         a folder for fitted parts that several configs share (InfoCon's
                        pretraining), set by the pipeline before `fit`; None: nothing shared
      progress          show a progress bar during `fit` (the pipeline passes its own flag)

    Hooks, with their defaults:
      fit(train, tracker, run_id)   learn from the training demos; no-op (nothing learned)
      label(traj)                   (num_slots,) int64 indices; required
      save(path) / load(path)       what `fit` learned; no file (nothing learned). A labeller
                                    that overrides `fit` must round-trip through them: labels
                                    after `load` into a fresh instance equal the fitted ones
      diagnostics(labels)           {metric: value} logged with the labels; {}
      close()                       release resources (a renderer); nothing
      throughput(**kw)              `bench perf labeller`: training speed; none measured

    Provided, not overridden: `learns()` (does the class override `fit`?), `uses_seed()` (learns
    and `seeded_fit`: the label cache names the run seed), and `fit_log(tracker, run_id)`, the
    run-bound logger with the trainers' progress bar that a `fit` logs through.
    """

    Config: ClassVar[type]
    profile_defaults: ClassVar[dict[str, dict[str, Any]]] = {}
    needs_env_states: ClassVar[bool] = False
    seeded_fit: ClassVar[bool] = True
    search_space: ClassVar[dict[str, Param]] = {}
    name: str = ""
    components: Mapping[str, str] = {}
    cache_dir: Path | None = None
    progress: bool = True

    def __init__(self, config: Any, task: Task) -> None:
        self.config, self.task = config, task

    @property
    def num_slots(self) -> int:
        """K slots per `label` output; by default the Config's `num_slots` field."""
        return int(self.config.num_slots)

    @classmethod
    def learns(cls) -> bool:
        """Does `fit` learn anything (the class overrides it)? Learned labels are cached per
        run seed and their fitted state beside them (`save`/`load`)."""
        return cls.fit is not Labeller.fit

    @classmethod
    def uses_seed(cls) -> bool:
        """Do the labels depend on the run seed (a fit that draws random numbers)? Their cache
        key then names the seed."""
        return cls.learns() and cls.seeded_fit

    def fit(
        self, train: Sequence[Trajectory], tracker: Any = None, run_id: str | None = None
    ) -> None:
        """Learn from the training trajectories; metrics go to `tracker` run `run_id` when given
        (through `fit_log`). The default learns nothing."""
        return None

    def label(self, traj: Trajectory) -> np.ndarray:
        """(num_slots,) int64 observation indices in [0, T], -1 for absent slots."""
        raise NotImplementedError(f"{type(self).__name__}.label")

    def save(self, path: Path) -> None:
        """Write what `fit` learned to `path` (the default: nothing learned, no file)."""
        return None

    def load(self, path: Path) -> None:
        """Restore what `save` wrote (the default: nothing to restore)."""
        return None

    def diagnostics(self, labels: Sequence[np.ndarray]) -> dict[str, float]:
        """Metrics about a set of this labeller's labels, logged with them (default: none)."""
        return {}

    def close(self) -> None:
        """Release what the labeller holds (a simulator for rendering); the default: nothing."""
        return None

    def fit_log(self, tracker: Any = None, run_id: str | None = None) -> FitLog:
        """The fit's run-bound logger and progress bar (bench.progress.FitLog), named after the
        labeller; its metric history stays on the logger."""
        from bench.progress import FitLog

        return FitLog(tracker, run_id, label=self.name or type(self).__name__, show=self.progress)

    @classmethod
    def throughput(cls, **kw: Any) -> dict[str, float]:
        """Training throughput of the labeller (`bench perf labeller`); none by default."""
        raise BenchError(f"{cls.__name__} has no throughput measurement")


@dataclass(frozen=True)
class LabellerSpec:
    name: str
    description: str
    cls: type[Labeller]  # its `Config` is a frozen dataclass
    preset: dict[str, Any] = field(default_factory=dict)
    stub: bool = False  # output comes from a stub component: reports must say so
    control: bool = False  # a baseline that discovers nothing (uniform, random): reports mark it
    ablation_of: str = ""  # the registered labeller this preset ablates: reports' ablation tables
    paper_row: bool = True  # False: not a row of the paper's tables; `bench reproduce` skips it

    @property
    def search_space(self) -> dict[str, Param]:
        """What a sweep tunes (the class's `search_space`; a preset's is its class's)."""
        return dict(self.cls.search_space)

    def make_config(self, profile: str = "quick", overrides: dict[str, Any] | None = None) -> Any:
        """The labeller's Config for `profile`: profile defaults < preset < overrides.

        Every value is checked against its field's type first (bench.overrides), so a bad
        `--set` fails here with one line instead of deep inside fit or label.
        """
        defaults = self.cls.profile_defaults.get(profile, {})
        kw = {**defaults, **self.preset, **(overrides or {})}
        return self.cls.Config(**check_overrides(self.cls.Config, kw, self.name))

    def build(
        self, task: Task, profile: str = "quick", overrides: dict[str, Any] | None = None
    ) -> Labeller:
        """The labeller for `task` with `make_config(profile, overrides)`."""
        return self.instantiate(task, self.make_config(profile, overrides))

    def instantiate(self, task: Task, config: Any) -> Labeller:
        """The labeller for `task` with a resolved `config` (bench.spec.RunSpec's)."""
        labeller = self.cls(config, task)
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
    paper_row: bool = True,
) -> Callable[[type], type]:
    """Class decorator adding a labeller (or a preset of one) to the registry, validated.

    `control=True` marks a control (key states chosen without looking at what happens, e.g.
    evenly spaced): reports list controls apart so every table reads "method vs controls".
    `ablation_of="infocon"` marks a preset as an ablation of that labeller: reports show it in
    the ablation tables (paper Tables 3-4) beside its method, not in the main ones.
    `paper_row=False` marks a row the paper has not (`infocon_public`, the public code's
    choices): `bench reproduce` does not queue it; its runs still show where its role puts them.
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
        if not issubclass(cls, Labeller):
            raise TypeError(
                f"labeller {name!r}: {cls.__name__} must subclass bench.labelling.Labeller"
            )
        if cls.label is Labeller.label:
            raise TypeError(f"labeller {name!r}: {cls.__name__} lacks label()")
        if cls.learns() and (cls.save is Labeller.save or cls.load is Labeller.load):
            raise TypeError(
                f"labeller {name!r}: {cls.__name__} learns in fit(), so it needs save() and load()"
            )
        check_profile_keys(f"labeller {name!r}", cls.profile_defaults)
        if ablation_of == name or (control and ablation_of):
            raise ValueError(
                f"labeller {name!r}: ablation_of must name another, non-control method"
            )
        _check_fields(name, cls)
        spec = LabellerSpec(
            name, description, cls, dict(preset or {}), stub, control, ablation_of, paper_row
        )
        json.dumps(config_to_dict(spec.make_config("quick")))  # must serialise
        _REGISTRY[name] = spec
        return cls

    return deco


def _is_dataclass_type(obj: Any) -> bool:
    return isinstance(obj, type) and dataclasses.is_dataclass(obj)


def _check_fields(name: str, cls: type[Labeller]) -> None:
    """search_space names Config fields (Params); K has a source: the Config's `num_slots`
    field, or a `num_slots` of the class's own."""
    fields = {f.name for f in dataclasses.fields(cls.Config)}
    unknown = sorted(set(cls.search_space) - fields)
    if unknown:
        raise ValueError(f"labeller {name!r}: search_space names no Config field {unknown}")
    if not all(isinstance(p, Param) for p in cls.search_space.values()):
        raise TypeError(f"labeller {name!r}: search_space values must be search_space.Param")
    if cls.num_slots is Labeller.num_slots and "num_slots" not in fields:
        raise TypeError(
            f"labeller {name!r}: {cls.__name__}.Config has no num_slots field: override num_slots"
        )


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
    """The labeller `name`, matched case-insensitively (bench.validate.lookup)."""
    from bench.validate import lookup

    return lookup(registry(), name, "method")[1]


# Field metadata of a config field added after results were archived, whose default is the
# behaviour from before it existed: at that default it is left out of `config_to_dict`, so the
# ids and cache keys made from a config (label_id, config_id, label caches, checkpoints) stay
# those of the archived runs. `matmul_dtype: str = field(default="float32", metadata=LATER)`.
LATER: dict[str, bool] = {"omit_at_default": True}


def config_to_dict(config: Any, every_field: bool = False) -> dict[str, Any]:
    """A config's JSON dict (what its ids hash): every field but a `LATER` one at its default;
    with `every_field`, those too (the values an override is compared with)."""
    d = dataclasses.asdict(config)
    for f in dataclasses.fields(config):
        if not every_field and f.metadata.get("omit_at_default") and d[f.name] == f.default:
            del d[f.name]
    return json.loads(json.dumps(d, sort_keys=True, default=list))


def config_hash(*parts: Any) -> str:
    """Stable short hash of JSON-serialisable parts (configs, data hashes)."""
    return content_hash(json.dumps(parts, sort_keys=True, default=str))


def to_slots(points: Sequence[int] | np.ndarray, num_slots: int) -> np.ndarray:
    """Map a variable number of time-ordered key states onto `num_slots` fixed slots.

    Keeps the last `num_slots` points (the final state always survives; the earliest waypoints
    are dropped when there are too many) and right-aligns them, padding the leading slots with
    -1. Every labeller that finds a variable number of key states (AWE with a threshold, the
    keyframe heuristic, Seq-NMF) and the controls map them this way.
    """
    pts = (
        np.asarray(points, dtype=np.int64)[-num_slots:] if num_slots > 0 else np.zeros(0, np.int64)
    )
    out = np.full(num_slots, -1, dtype=np.int64)
    out[num_slots - len(pts) :] = pts
    return out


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


def labeller_throughput(
    method: str, batch_sizes: Sequence[int], overrides: Mapping[str, Any] | None = None
) -> list[dict[str, float]]:
    """`bench perf labeller`: the registered labeller's `throughput` hook at each batch size,
    with its config's fields `overrides` (checked here: BenchError on an unknown one)."""
    cls = get_spec(method).cls
    kw = check_overrides(cls.Config, overrides, method)
    return [cls.throughput(batch_size=bs, **kw) for bs in batch_sizes]
