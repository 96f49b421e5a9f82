"""A run, resolved once: `RunSpec` and the configuration ids that follow its contents.

The command line, the sweeps and `bench reproduce` name a run by strings (method, task, profile,
policy, `--set`, `--train`, run options). `resolve` turns them into a frozen `RunSpec` at the
edge, after one validation (bench.validate and the registries' own checks), and everything past
the edge receives that object: the pipeline, the sweep engine and tracking never look a name up
again.

    spec = resolve("infocon", "StackCube", "cpu", policy="cotpc", seed=1)
    spec.config_id   # hash of what the run does, minus the seed
    spec.label_id    # hash of the labelling part only (demos, labeller, HIS convention)

Identity. `config_id` hashes the resolved contents (`identity()`): the task's definition and
the demo recipe (noise, count, or a `--demos` file), the labeller and its whole config, the
policy with its model and trainer configs, the evaluation budget and the run options. Never
the seed (seeds of one configuration pool into one report cell), nor what cannot change a
result (simulator worker counts, log and checkpoint cadence are kept: they are part of the
recipe a user reads). So two runs share a cell only if they ran the same configuration: a
changed profile recipe gets a new id even under the same profile name. A label-only run's
`config_id` is its `label_id`; a full run also carries its `label_id`, so the HIS tables pool
a label run and a full run of the same labels.

Every run carries the tag `spec` = `spec_version()`: the id scheme (`SCHEME`) and a hash of the
field names the ids cover (the task's, the profile's, every registered labeller's and policy's
config fields). A config field added with a default changes every id (the identity has one key
more) but not what the old runs did, so it changes `spec_version()` too: `bench reproduce`
then asks for `bench migrate` (bench/migrate.py), which recomputes each run's ids from its
spec.json (the new field at its default), or, for runs older than spec.json (ids of the
profile's name and the overrides, bench/variants.py), from config.json / labels.json. A field
whose default is the behaviour from before it existed can instead be declared `LATER`
(bench/labelling.py): left out of the identity at its default, and of `spec_version()`, so no
run needs migrating (InfoCon's `matmul_dtype`).
"""

from __future__ import annotations

import dataclasses
import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.errors import BenchError
from bench.labelling import LabellerSpec, config_hash, config_to_dict, get_spec
from bench.policies import NO_LABELS, PolicySpec, check_pairing, get_policy
from bench.profiles import EvalConfig, Profile, get_profile
from bench.tasks import DEFAULT_GT_CONVENTION, Task, check_gt_convention, get_task
from bench.validate import check_seed
from bench.variants import canonical_overrides

SCHEME = "2"  # how `identity()` becomes the ids; bump when that changes
TAG_SPEC, TAG_LABEL_ID = "spec", "label_id"

# Task fields that name or draw a task but never change what a run measures, and
# `profile_demo_noise`, which the resolved `demo_noise` already is (DemoSetRef.of).
_TASK_PRESENTATION = ("description", "label", "figure_view", "profile_demo_noise")
# Evaluation fields that only place the work (processes, environments per process).
_EVAL_PLACEMENT = ("num_workers", "envs_per_worker")


@dataclass(frozen=True)
class DemoSetRef:
    """The demonstrations a run learns from: the task with its demo recipe's noise, the set's
    size (the profile's unless `--num-demos`), or a `--demos` file made elsewhere."""

    task: Task
    num_demos: int
    file: Path | None = None

    @classmethod
    def of(
        cls, task: Task, profile: Profile, num_demos: int | None = None, file: Path | None = None
    ) -> DemoSetRef:
        """The profile's set of `task` (its noise, its count unless `num_demos`), or `file`'s."""
        if file is not None and num_demos is not None:
            raise BenchError(
                "--demos and --num-demos exclude each other (the file has its own count)"
            )
        if num_demos is not None and num_demos < 1:
            raise BenchError(f"--num-demos must be >= 1, got {num_demos}")
        n = profile.num_demos if num_demos is None else num_demos
        if file is not None:
            return cls(task.with_demo_noise(_file_noise(Path(file))), n, Path(file))
        # the task's own noise under the profile where it has one, else the profile's
        return cls(task.for_profile(profile), n)

    def identity(self) -> dict[str, Any]:
        return {
            "task": task_identity(self.task),
            "num_demos": self.num_demos,
            "file": str(self.file) if self.file else None,
        }


@dataclass(frozen=True)
class RunOptions:
    """The run options that change what is measured (bench.options: the CLI's flags)."""

    privileged_obs: bool = False  # learners see the task's privileged observation entries
    gt_convention: str = DEFAULT_GT_CONVENTION  # the ground truth HIS is scored against
    eval_splits: tuple[str, ...] | None = None  # only these splits (sweeps: ("val",))


@dataclass(frozen=True)
class RunSpec:
    """Everything a run does, resolved: objects, not names; built by `resolve` (or `from_json`).

    `labeller` None is `--method none` (a policy without key states); `policy` None a label-only
    run (`bench label`, HIS cells). `demos` is the set it learns from (its `task` carries the
    recipe's noise). `overrides` are the canonical `group.field` changes against the profile
    (bench/variants.py): the report's variant label, not part of the identity (the resolved
    configs are).
    """

    demos: DemoSetRef
    profile: Profile
    labeller: LabellerSpec | None
    labeller_config: Any  # the labeller's Config (None without a labeller)
    policy: PolicySpec | None
    model: Any  # the policy's Model config (None for a label-only run)
    train: Any  # the policy's Train config, its seed the run's (None for a label-only run)
    options: RunOptions
    seed: int = 0
    overrides: tuple[tuple[str, Any], ...] = ()

    @property
    def task(self) -> Task:
        return self.demos.task

    @property
    def method(self) -> str:
        """The labeller's registry name, or `none`."""
        return self.labeller.name if self.labeller else NO_LABELS

    @property
    def overrides_map(self) -> dict[str, Any]:
        return dict(self.overrides)

    # -- identity ---------------------------------------------------------------------------

    def labelling_identity(self) -> dict[str, Any]:
        """What the labels and their scores depend on (no seed)."""
        cfg = config_to_dict(self.labeller_config) if self.labeller else None
        if cfg is not None:
            cfg.pop("seed", None)  # the run seed; seeds pool into one cell
        return {
            "demos": self.demos.identity(),
            "labeller": {"name": self.labeller.name, "config": cfg} if self.labeller else None,
            "privileged_obs": self.options.privileged_obs,
            "gt_convention": self.options.gt_convention,
        }

    def identity(self) -> dict[str, Any]:
        """The resolved contents `config_id` hashes: the labelling, plus for a full run the
        policy's configs (trainer seed left out), the evaluation budget and splits."""
        ident = self.labelling_identity()
        if self.policy is None:
            return ident
        train = dataclasses.asdict(self.train)
        train.pop("seed", None)
        evaluation = dataclasses.asdict(self.profile.eval)
        for k in _EVAL_PLACEMENT:
            evaluation.pop(k, None)
        return ident | {
            "policy": {
                "name": self.policy.name,
                "model": dataclasses.asdict(self.model),
                "train": train,
            },
            "eval": evaluation,
            "eval_splits": list(self.options.eval_splits) if self.options.eval_splits else None,
        }

    @property
    def label_id(self) -> str:
        return config_hash("label_id", SCHEME, self.labelling_identity())

    @property
    def config_id(self) -> str:
        if self.policy is None:
            return self.label_id
        return config_hash("config_id", SCHEME, self.identity())

    def tags(self) -> dict[str, str]:
        """The identity tags every run of this spec carries (bench/tracking.py lists them)."""
        return {
            "overrides": json.dumps(self.overrides_map, sort_keys=True),
            "config_id": self.config_id,
            TAG_LABEL_ID: self.label_id,
            TAG_SPEC: spec_version(),
        }

    # -- JSON ---------------------------------------------------------------------------

    def to_json(self) -> dict[str, Any]:
        """spec.json: names and resolved configs, enough for `from_json` to rebuild it."""
        return {
            "spec": spec_version(),
            "task": self.task.name,
            "demo_noise": self.task.demo_noise,
            "num_demos": self.demos.num_demos,
            "demos": str(self.demos.file) if self.demos.file else None,
            "profile": self.profile.to_dict(),
            "method": self.method,
            "labeller_config": (
                config_to_dict(self.labeller_config) if self.labeller is not None else None
            ),
            "policy": self.policy.name if self.policy else None,
            "model": dataclasses.asdict(self.model) if self.policy else None,
            "train": dataclasses.asdict(self.train) if self.policy else None,
            "options": dataclasses.asdict(self.options),
            "seed": self.seed,
            "overrides": self.overrides_map,
            "config_id": self.config_id,
            "label_id": self.label_id,
        }

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> RunSpec:
        """The spec `to_json` wrote (its configs rebuilt and type-checked; the task from the
        registry, with the recorded demo noise)."""
        from bench.overrides import check_overrides

        task = get_task(doc["task"]).with_demo_noise(doc.get("demo_noise", 0.0))
        file = Path(doc["demos"]) if doc.get("demos") else None
        p = doc["profile"]
        profile = Profile(**{**p, "eval": EvalConfig(**p["eval"])})
        labeller = None if doc["method"] == NO_LABELS else get_spec(doc["method"])
        lcfg = None
        if labeller is not None:
            kw = check_overrides(labeller.cls.Config, doc["labeller_config"], labeller.name)
            lcfg = labeller.cls.Config(**kw)
        pol = get_policy(doc["policy"]) if doc.get("policy") else None
        model = train = None
        if pol is not None:
            model = pol.cls.Model(**check_overrides(pol.cls.Model, doc["model"], pol.name))
            train = pol.cls.Train(**check_overrides(pol.cls.Train, doc["train"], "train"))
        o = dict(doc["options"])
        o["eval_splits"] = tuple(o["eval_splits"]) if o.get("eval_splits") else None
        return cls(
            demos=DemoSetRef(task, int(doc["num_demos"]), file),
            profile=profile,
            labeller=labeller,
            labeller_config=lcfg,
            policy=pol,
            model=model,
            train=train,
            options=RunOptions(**o),
            seed=int(doc["seed"]),
            overrides=tuple(sorted(doc.get("overrides", {}).items())),
        )


@functools.cache
def spec_version() -> str:
    """The `spec` tag of runs whose ids this code computes: `SCHEME` and a hash of the field
    names of every config the ids cover (see the module docstring)."""
    from bench.labelling import registry as labellers
    from bench.policies import registry as policies
    from bench.tasks import KeyState

    def names(cls: Any) -> list[str]:  # a LATER field changes no id at its default: not here
        return [f.name for f in dataclasses.fields(cls) if not f.metadata.get("omit_at_default")]

    fields = {
        "task": names(Task),
        "key_state": names(KeyState),
        "profile": names(Profile),
        "eval": names(EvalConfig),
        "options": names(RunOptions),
        "labellers": {n: names(s.cls.Config) for n, s in labellers().items()},
        "policies": {n: [names(p.cls.Model), names(p.cls.Train)] for n, p in policies().items()},
    }
    return f"{SCHEME}.{config_hash(fields)[:6]}"


def task_identity(task: Task) -> dict[str, Any]:
    """A task's definition as data (its predicates by name): what `config_id` hashes of it."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(task):
        if f.name in _TASK_PRESENTATION:
            continue
        value = getattr(task, f.name)
        out[f.name] = sorted(value) if f.name == "predicates" else value
    out["key_states"] = [dataclasses.asdict(k) for k in task.key_states]
    return json.loads(json.dumps(out, sort_keys=True, default=str))


def labeller_for(
    policy: PolicySpec | None,
    method: str,
    overrides: dict[str, Any] | None,
    profile: str = "quick",
) -> LabellerSpec | None:
    """The labeller a run uses (None for `--method none`, which takes no `--set`), its
    `--set` overrides checked against its config at `profile`; with `policy`, also whether
    that policy takes key states (bench.policies.check_pairing). Sweeps check a trial's
    suggested labeller config through here."""
    method = canonical_method(method)
    if policy is not None:
        check_pairing(policy, method)
    if method == NO_LABELS:
        if overrides:
            raise BenchError(f"--set configures a labeller; --method {NO_LABELS} has none")
        return None
    spec = get_spec(method)
    spec.make_config(profile, dict(overrides or {}))
    return spec


def canonical_method(name: str) -> str:
    """The registry's spelling of a `--method` value (`none`, or a labeller: case-insensitive)."""
    return NO_LABELS if name.casefold() == NO_LABELS else get_spec(name).name


def resolve(
    method: str,
    task: str,
    profile: str = "quick",
    *,
    policy: str | None = None,
    overrides: dict[str, Any] | None = None,
    train_overrides: dict[str, Any] | None = None,
    seed: int = 0,
    privileged_obs: bool = False,
    gt_convention: str = DEFAULT_GT_CONVENTION,
    demos: Path | None = None,
    num_demos: int | None = None,
    eval_splits: tuple[str, ...] | None = None,
    read_demos: bool = True,
) -> RunSpec:
    """The one validation of a run's arguments, into a `RunSpec` (BenchError on bad input).

    A run (`policy` given) or a label-only run (`policy` None). Names match case-insensitively
    and are kept in the registry's spelling; `--set`/`--train` fields and types are checked
    against the configs; with `read_demos`, a `--demos` file is opened and checked against the
    task. Nothing is created: the CLI, the sweeps and `bench reproduce` call this before any
    file, run or process exists.
    """
    t, prof = get_task(task), get_profile(profile)
    check_seed(seed)
    check_gt_convention(gt_convention)
    pol = get_policy(policy) if policy is not None else None
    if pol is None and canonical_method(method) == NO_LABELS:
        get_spec(method)  # a label-only run needs a labeller: `none` is an unknown method here
    labeller = labeller_for(pol, method, overrides, prof.name)
    lcfg = None
    if labeller is not None:
        lcfg = labeller.make_config(prof.name, seeded(labeller, overrides, seed))
    model = train = None
    if pol is not None:
        model, train = pol.make_configs(prof.name, train_overrides, task=t.name, seed=seed)
    ref = DemoSetRef.of(t, prof, num_demos, demos)
    if demos is not None and read_demos:
        from bench.demos import check_demo_file

        check_demo_file(Path(demos), t)
    options = RunOptions(
        privileged_obs=privileged_obs,
        gt_convention=gt_convention,
        eval_splits=tuple(eval_splits) if eval_splits else None,
    )
    return RunSpec(
        demos=ref,
        profile=prof,
        labeller=labeller,
        labeller_config=lcfg,
        policy=pol,
        model=model,
        train=train,
        options=options,
        seed=seed,
        overrides=tuple(
            _overrides(labeller, prof, overrides, train_overrides, options, ref, pol).items()
        ),
    )


def seeded(labeller: LabellerSpec, overrides: dict[str, Any] | None, seed: int) -> dict[str, Any]:
    """`overrides` plus `seed=<run seed>` for labellers whose Config has a seed field."""
    out = dict(overrides or {})
    if "seed" in {f.name for f in dataclasses.fields(labeller.cls.Config)}:
        out.setdefault("seed", seed)
    return out


def _file_noise(path: Path) -> float:
    """The demo noise a `--demos` file was made with (its metadata; 0 when it says none)."""
    from bench.demos import read_meta

    try:
        return float((read_meta(path) or {}).get("demo_noise", 0.0))
    except OSError:
        return 0.0


# the run options' defaults, as overrides compare them (and `num_demos`: the profile's count)
RUN_OPTION_DEFAULTS: dict[str, Any] = {
    k: getattr(RunOptions(), k) for k in ("privileged_obs", "gt_convention")
}


def _overrides(
    labeller: LabellerSpec | None,
    profile: Profile,
    overrides: dict[str, Any] | None,
    train_overrides: dict[str, Any] | None,
    options: RunOptions,
    demos: DemoSetRef,
    policy: PolicySpec | None,
) -> dict[str, Any]:
    """The canonical `group.field` changes against the profile (bench/variants.py): `labeller`
    is `--set`, `train` is `--train` (its seed is the run's, never an override), `run` the run
    options that change what is measured. `--train` is compared with the policy's own budget
    (CoTPC's for a label-only run)."""
    opts = {
        "privileged_obs": options.privileged_obs,
        "gt_convention": options.gt_convention,
        "num_demos": demos.num_demos,
    }
    groups = {
        "labeller": dict(overrides or {}),
        "train": {k: v for k, v in (train_overrides or {}).items() if k != "seed"},
        "run": opts,
    }
    pol = policy or get_policy("cotpc")
    defaults = {
        "labeller": (
            config_to_dict(labeller.make_config(profile.name), every_field=True) if labeller else {}
        ),
        "train": pol.train_defaults(profile.name, demos.task.name),
        "run": RUN_OPTION_DEFAULTS | {"num_demos": profile.num_demos},
    }
    return canonical_overrides(groups, defaults)
