"""The pipeline that the CLI and the sweeps share: demos → labels (cached) → policy → evaluation.

Each stage is a plain function; `run_label` and `run` compose them into one tracked MLflow run.
Labels are data: computed once per (labeller config, seed if learned, demo set), cached under the
workdir by a hash, and handed to the trainer. The policy is the registry's (bench/policies/,
`cotpc` by default); one without key states runs with `--method none`: no labeller, no HIS.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.data import data_hash, load_demos, select_obs
from bench.demos import (
    SetIdentity,
    check_demo_file,
    default_workers,
    describe_set,
    ensure_demos,
    read_meta,
)
from bench.errors import BenchError
from bench.io import atomic_write_text, file_lock
from bench.labelling import (
    Labeller,
    LabellerSpec,
    check_labels,
    config_hash,
    config_to_dict,
    get_spec,
)
from bench.metrics import HISResult, his, key_state_metrics, per_traj_means
from bench.policies import DEFAULT_POLICY, NO_LABELS, PolicySpec, check_pairing, get_policy
from bench.profiles import Profile, get_profile
from bench.tasks import DEFAULT_GT_CONVENTION, Task, check_gt_convention, get_task
from bench.tracking import Tracker, tracked_run, write_json_artifact
from bench.types import Trajectory
from bench.validate import check_seed
from bench.variants import TAG_CONFIG_ID, TAG_OVERRIDES, identity_tags, parse_overrides_tag

# A callback for intermediate values (sweeps use it for pruning): (name, value, step).
Reporter = Callable[[str, float, int], None]


@dataclass
class LabelSet:
    method: str
    task: str
    num_slots: int
    labels: dict[int, np.ndarray]  # episode seed -> (K,) int64
    cache_key: str
    config: dict[str, Any]
    cached: bool
    components: dict[str, str] = field(default_factory=dict)  # e.g. {"scorer": "stub"}
    diagnostics: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0

    def to_json(
        self, trajs: list[Trajectory], task: Task, gt_convention: str = DEFAULT_GT_CONVENTION
    ) -> dict[str, Any]:
        """labels.json: the labels, and the ground truth (under `gt_convention`) they are scored by."""
        return {
            "method": self.method,
            "task": self.task,
            "num_slots": self.num_slots,
            "config": self.config,
            "components": self.components,
            "labels": {str(s): v.tolist() for s, v in self.labels.items()},
            "ground_truth": {
                str(t.seed): task.ground_truth_keys(t.flags, gt_convention).tolist()
                for t in trajs
                if t.flags
            },
            "gt_convention": gt_convention,
            "lengths": {str(t.seed): t.num_obs for t in trajs},
        }


def git_info() -> dict[str, str]:
    root = Path(__file__).resolve().parent.parent

    def git(*args: str) -> str:
        try:
            return subprocess.run(
                ["git", *args], cwd=root, capture_output=True, text=True, timeout=10
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    commit = git("rev-parse", "HEAD") or "unknown"
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    return {"git_commit": commit, "git_dirty": str(dirty).lower()}


@dataclass
class DemoStage:
    """The trajectories learners see, and what the run records about their set."""

    trajs: list[Trajectory]
    metrics: dict[str, float]
    identity: SetIdentity


def demos_stage(
    task: Task,
    profile: Profile,
    workdir: Path,
    workers: int | None = None,
    progress: bool = True,
    env_states: bool = False,
    privileged_obs: bool = False,
    demos: Path | None = None,
    strict: bool = False,
    num_demos: int | None = None,
) -> DemoStage:
    """Reuse or generate the profile's demo set, or use the file `demos` (`--demos PATH`, made
    elsewhere and shared); `env_states` for labellers that render frames. `num_demos` (the run
    option `--num-demos`) asks for a set of that size instead of the profile's: sets of each
    size are cached apart, and a smaller one is cut from a larger one's first seeds (nested).

    The trajectories hold the observation columns learners may see: the task's privileged
    entries (Task.privileged_obs) are dropped unless `privileged_obs` (the files keep them).
    The set's identity (seeds, hashes, manifest match) is computed on the full observation.
    """
    if demos is not None and num_demos is not None:
        raise BenchError("--demos and --num-demos exclude each other (the file has its own count)")
    if demos is not None:
        full = check_demo_file(Path(demos), task, env_states=env_states)
        path, reused, seconds = Path(demos), True, 0.0
        task = task.with_demo_noise((read_meta(path) or {}).get("demo_noise", 0.0))
    else:
        # the profile's demo recipe (DART noise) names the set and its manifest (Task.demo_version)
        task = task.for_profile(profile)
        info = ensure_demos(
            task,
            profile.num_demos if num_demos is None else num_demos,
            workdir,
            workers=workers or default_workers(),
            progress=progress,
            strict=strict,
        )
        path, reused, seconds = info.path, info.reused, info.seconds
        full = load_demos(path, env_states=env_states)
    ident = describe_set(task, path, full)
    if ident.match is not None and progress:
        print(ident.match.summary())
    if demos is not None and len(full) != profile.num_demos and progress:
        print(
            f"--demos: the file's {len(full)} demos are used as they are (profile "
            f"{profile.name} would generate {profile.num_demos})"
        )
    trajs = select_obs(full, task.obs_index(privileged_obs), task.obs_dim)
    metrics = {"time/demos_s": seconds, "demos/reused": float(reused), "demos/count": len(trajs)}
    return DemoStage(trajs, metrics | ident.metrics(), ident)


def label_stage(
    spec: LabellerSpec,
    task: Task,
    profile: Profile,
    trajs: list[Trajectory],
    workdir: Path,
    overrides: Mapping[str, Any] | None = None,
    seed: int = 0,
    tracker: Tracker | None = None,
    run_id: str | None = None,
    progress: bool = True,
) -> LabelSet:
    """Fit + label, or reuse cached labels for (config, seed if learned, demo set).

    The run's `seed` reaches the labeller: a Config with a `seed` field gets it (unless the
    overrides set one), and torch/numpy's global generators are seeded with it as well.
    Processes that need the same cache entry at once (`bench reproduce` workers, sweeps) take
    turns under a file lock (bench.io.file_lock): one labels, the others then read its file.
    """
    overrides = seeded_overrides(spec, overrides, seed)
    cfg, key = label_key(spec, profile, trajs, overrides, seed)
    cache = Path(workdir) / "labels" / task.name / f"{spec.name}-{key}.json"
    with file_lock(cache):
        if cache.exists():
            return _read_labels(cache, spec, task, cfg, key)
        run = _FitContext(seed, tracker, run_id, progress)
        return _fit_and_label(spec, task, profile, overrides, trajs, cache, cfg, key, run)


def label_key(
    spec: LabellerSpec,
    profile: Profile,
    trajs: list[Trajectory],
    overrides: Mapping[str, Any] | None = None,
    seed: int = 0,
) -> tuple[dict[str, Any], str]:
    """(resolved config, cache key) of the labels of (config, seed if the fit uses it, demo set)."""
    overrides = seeded_overrides(spec, overrides, seed)
    cfg = config_to_dict(spec.make_config(profile.name, dict(overrides or {})))
    seeded = spec.cls.uses_seed()
    return cfg, config_hash(spec.name, cfg, data_hash(trajs), seed if seeded else None)


def _read_labels(
    cache: Path, spec: LabellerSpec, task: Task, cfg: dict[str, Any], key: str
) -> LabelSet:
    doc = json.loads(cache.read_text())
    return LabelSet(
        spec.name,
        task.name,
        doc["num_slots"],
        {int(s): np.array(v, np.int64) for s, v in doc["labels"].items()},
        key,
        cfg,
        True,
        doc.get("components", {}),
        doc.get("diagnostics", {}),
        0.0,
    )


@dataclass(frozen=True)
class _FitContext:
    seed: int
    tracker: Tracker | None
    run_id: str | None
    progress: bool


def _fit_and_label(
    spec: LabellerSpec,
    task: Task,
    profile: Profile,
    overrides: dict[str, Any],
    trajs: list[Trajectory],
    cache: Path,
    cfg: dict[str, Any],
    key: str,
    run: _FitContext,
) -> LabelSet:
    """Build the labeller with the seeded global generators, fit it (or load its checkpoint),
    label every trajectory, write `cache`."""
    import torch

    torch.manual_seed(run.seed)
    np.random.seed(run.seed)
    t0 = time.perf_counter()
    labeller = spec.build(task, profile.name, overrides)
    labeller.cache_dir = cache.parent / "checkpoints"  # e.g. InfoCon pretraining shared by presets
    labeller.progress = run.progress
    try:
        ckpt = labeller.cache_dir / f"{spec.name}-{key}.pt"
        fit_or_load(labeller, trajs, ckpt, run.tracker, run.run_id)
        labels = {t.seed: check_labels(labeller.label(t), labeller.num_slots, t) for t in trajs}
        diag = {k: float(v) for k, v in labeller.diagnostics(list(labels.values())).items()}
    finally:
        labeller.close()
    ls = LabelSet(
        spec.name,
        task.name,
        labeller.num_slots,
        labels,
        key,
        cfg,
        False,
        dict(labeller.components),
        diag,
        time.perf_counter() - t0,
    )
    atomic_write_text(cache, json.dumps(ls.to_json(trajs, task) | {"diagnostics": diag}))
    return ls


def fit_or_load(
    labeller: Labeller,
    trajs: list[Trajectory],
    ckpt: Path,
    tracker: Tracker | None = None,
    run_id: str | None = None,
) -> None:
    """Fit `labeller` on `trajs` and save what it learned to `ckpt`, or, when `ckpt` exists
    (a fit of the same config, seed and demo set), load it instead. Labellers that learn
    nothing just run their no-op fit."""
    if labeller.learns() and ckpt.exists():
        labeller.load(ckpt)
        return
    labeller.fit(trajs, tracker, run_id)
    if labeller.learns():
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        labeller.save(ckpt)


def seeded_overrides(
    spec: LabellerSpec, overrides: Mapping[str, Any] | None, seed: int
) -> dict[str, Any]:
    """`overrides` plus `seed=<run seed>` for labellers whose Config has a seed field."""
    out = dict(overrides or {})
    if "seed" in {f.name for f in dataclasses.fields(spec.cls.Config)}:
        out.setdefault("seed", seed)
    return out


def scored_keys(
    labels: LabelSet, trajs: list[Trajectory], task: Task, gt_convention: str
) -> tuple[list[np.ndarray], list[np.ndarray], list[int]]:
    """(predicted, ground-truth keys under `gt_convention`, final observation) per trajectory."""
    gts = [task.ground_truth_keys(t.flags, gt_convention) for t in trajs]
    return [labels.labels[t.seed] for t in trajs], gts, [t.num_obs - 1 for t in trajs]


def his_stage(
    labels: LabelSet,
    trajs: list[Trajectory],
    task: Task,
    gt_convention: str = DEFAULT_GT_CONVENTION,
) -> HISResult:
    """HIS of the labels against the task's ground truth under `gt_convention` (bench/tasks.py)."""
    return his(*scored_keys(labels, trajs, task, gt_convention))


def keys_stage(
    labels: LabelSet,
    trajs: list[Trajectory],
    task: Task,
    seed: int,
    gt_convention: str = DEFAULT_GT_CONVENTION,
) -> dict[str, float]:
    """Key-state precision beside HIS (bench.metrics.key_state_metrics), means over trajectories:
    `keys/...` of the labels and of the matched-K controls (seeded by the run's `seed`)."""
    preds, gts, lasts = scored_keys(labels, trajs, task, gt_convention)
    seeds = [t.seed for t in trajs]
    return per_traj_means(key_state_metrics(preds, gts, lasts, seeds, seed))


def his_metrics(res: HISResult) -> dict[str, float]:
    """HIS, its undefined-case share, the trajectories left out for missing ground truth, per key."""
    m = {
        "his": res.mean,
        "his/undefined_frac": float(res.undefined.mean()) if res.undefined.size else 0.0,
        "his/missing_gt": float(res.n_missing),
        "his/missing_gt_frac": res.missing_frac,
    }
    for g, st in enumerate(res.key_stats()):
        m |= {f"his/key{g}/{k}": v for k, v in st.items()}
    return m


RUN_OPTION_DEFAULTS: dict[str, Any] = {
    "privileged_obs": False,
    "gt_convention": DEFAULT_GT_CONVENTION,
}  # and `num_demos`, whose default is the profile's own count (run_options)


def run_options(
    profile: Profile,
    privileged_obs: bool = False,
    gt_convention: str = DEFAULT_GT_CONVENTION,
    num_demos: int | None = None,
) -> dict[str, Any]:
    """The run options that change what is measured (the identity group `run`)."""
    if num_demos is not None and num_demos < 1:
        raise BenchError(f"--num-demos must be >= 1, got {num_demos}")
    return {
        "privileged_obs": privileged_obs,
        "gt_convention": gt_convention,
        "num_demos": profile.num_demos if num_demos is None else num_demos,
    }


def run_identity(
    spec: LabellerSpec | None,
    profile: Profile,
    overrides: Mapping[str, Any] | None,
    train_overrides: Mapping[str, Any] | None = None,
    options: Mapping[str, Any] | None = None,
    policy: PolicySpec | None = None,
) -> dict[str, str]:
    """The tags `overrides` and `config_id` (bench/variants.py) of a run's override groups.

    `labeller` is `--set` (none for `--method none`), `train` is `--train` (none for label-only
    runs), `run` the run options that change what is measured (`privileged_obs`,
    `gt_convention`, `num_demos`; RUN_OPTION_DEFAULTS and the profile's demo count are the pure
    profile's); a new group is one more entry here. `--train` overrides are compared with the
    `policy`'s own profile budget (CoTPC's when None, as for label-only runs, which have no
    train group), and the policy enters the config_id (the default `cotpc` leaves it as it was
    before policies were registered). The trainer's `seed` is the run seed (`--seed`), which is
    never part of a configuration: seeds of one configuration pool into one report cell.
    """
    groups = {
        "labeller": dict(overrides or {}),
        "train": {k: v for k, v in (train_overrides or {}).items() if k != "seed"},
        "run": dict(options or {}),
    }
    policy = policy or get_policy(DEFAULT_POLICY)
    defaults = {
        "labeller": config_to_dict(spec.make_config(profile.name)) if spec else {},
        "train": policy.train_defaults(profile.name),
        "run": RUN_OPTION_DEFAULTS | {"num_demos": profile.num_demos},
    }
    return identity_tags(profile.name, groups, defaults, policy=policy.name)


def _tags(
    spec: LabellerSpec | None,
    task: Task,
    profile: Profile,
    seed: int,
    kind: str,
    demo: DemoStage,
    labels: LabelSet | None,
    identity: Mapping[str, str],
    privileged_obs: bool = False,
) -> dict[str, str]:
    """Every tag reports read (bench/tracking.py lists them): `identity` from `run_identity`,
    the demo set's identity (bench.demos); `spec` None is `--method none`."""
    components = labels.components if labels else {}
    stubs = sorted(k for k, v in components.items() if "stub" in v)
    if spec is not None and spec.stub and not components:  # a stub that names no components
        stubs = ["labeller"]
    return {
        "kind": kind,
        "method": spec.name if spec else NO_LABELS,
        "task": task.name,
        "task_label": task.display_name,
        "profile": profile.name,
        "seed": str(seed),
        "data_hash": data_hash(demo.trajs),
        "privileged_obs": str(privileged_obs).lower(),
        "stub": ",".join(stubs),
        **identity,
        **{f"component.{k}": v for k, v in components.items()},
        **demo.identity.tags(),
        **git_info(),
    }


@dataclass(frozen=True)
class RunArgs:
    """A run's arguments, resolved and checked before anything is created (`check_args`)."""

    spec: LabellerSpec | None  # None for `--method none`
    task: Task
    profile: Profile
    policy: PolicySpec | None  # None for a label-only run
    model_cfg: Any  # the policy's configs (None for a label-only run)
    train_cfg: Any
    options: dict[str, Any]  # run_options
    identity: dict[str, str]  # run_identity's tags


def canonical_method(name: str) -> str:
    """The registry's spelling of a `--method` value (`none`, or a labeller: case-insensitive)."""
    return NO_LABELS if name.casefold() == NO_LABELS else get_spec(name).name


def labeller_for(
    policy: PolicySpec | None,
    method: str,
    overrides: Mapping[str, Any] | None,
    profile: str = "quick",
) -> LabellerSpec | None:
    """The labeller a run uses (None for `--method none`, which takes no `--set`), its
    `--set` overrides checked against its config at `profile`; with `policy`, also whether
    that policy takes key states (bench.policies.check_pairing)."""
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


def check_args(
    method: str,
    task_name: str,
    profile_name: str = "quick",
    *,
    policy: str | None = None,
    overrides: Mapping[str, Any] | None = None,
    train_overrides: Mapping[str, Any] | None = None,
    seed: int = 0,
    privileged_obs: bool = False,
    gt_convention: str = DEFAULT_GT_CONVENTION,
    demos: Path | None = None,
    num_demos: int | None = None,
    read_demos: bool = True,
) -> RunArgs:
    """Every argument of a run (`policy` given) or of a label-only run (`policy` None),
    resolved and checked: names, `--set`/`--train` fields and types, the run options and,
    with `read_demos`, a `--demos` file. The CLI, the pipeline and the sweeps all check
    through here, before any file, run or process exists (BenchError otherwise)."""
    task, profile = get_task(task_name), get_profile(profile_name)
    check_seed(seed)
    check_gt_convention(gt_convention)
    pol = get_policy(policy) if policy is not None else None
    if pol is None:
        get_spec(method)  # a label-only run needs a labeller: `none` is an unknown method here
    spec = labeller_for(pol, method, overrides, profile.name)
    model_cfg, train_cfg = (
        pol.make_configs(profile.name, train_overrides, seed=seed) if pol else (None, None)
    )
    if demos is not None and num_demos is not None:
        raise BenchError("--demos and --num-demos exclude each other (the file has its own count)")
    options = run_options(profile, privileged_obs, gt_convention, num_demos)
    if demos is not None and read_demos:
        check_demo_file(Path(demos), task)
    identity = run_identity(spec, profile, overrides, train_overrides, options, pol)
    return RunArgs(spec, task, profile, pol, model_cfg, train_cfg, options, identity)


@dataclass
class LabelOutcome:
    labels: LabelSet
    his: HISResult
    run_id: str | None
    quality: dict[str, float] = field(default_factory=dict)  # his_metrics | keys_stage, as logged


def run_label(
    method: str,
    task_name: str,
    profile_name: str = "quick",
    *,
    workdir: Path,
    tracker: Tracker,
    overrides: Mapping[str, Any] | None = None,
    seed: int = 0,
    out: Path | None = None,
    parent_run_id: str | None = None,
    progress: bool = True,
    kind: str = "label",
    privileged_obs: bool = False,
    gt_convention: str = DEFAULT_GT_CONVENTION,
    demos: Path | None = None,
    num_demos: int | None = None,
) -> LabelOutcome:
    """`bench label`: demos → fit + label (cached) → HIS, as one tracked run.

    `demos`: an existing ManiSkill-format file to use instead of the workdir's set;
    `num_demos`: a demo set of this size instead of the profile's (`--num-demos`)."""
    args = check_args(
        method,
        task_name,
        profile_name,
        overrides=overrides,
        seed=seed,
        privileged_obs=privileged_obs,
        gt_convention=gt_convention,
        demos=demos,
        num_demos=num_demos,
        read_demos=False,  # demos_stage reads it
    )
    spec, task, profile, identity = args.spec, args.task, args.profile, args.identity
    assert spec is not None
    method = spec.name  # the registry's spelling (names match case-insensitively)
    demo = demos_stage(
        task,
        profile,
        workdir,
        progress=progress,
        env_states=spec.cls.needs_env_states,
        privileged_obs=privileged_obs,
        demos=demos,
        num_demos=num_demos,
    )
    start_tags = {"kind": kind, "method": method, "task": task.name} | identity
    with tracked_run(tracker, f"{kind}-{method}-{task.name}", start_tags, parent_run_id) as run_id:
        stage = _LabelRun(spec, task, profile, demo, workdir, seed, gt_convention, progress)
        labels, res, quality = stage.label_and_log(
            overrides, tracker, run_id, {"profile": profile.name}
        )
        tags = _tags(spec, task, profile, seed, kind, demo, labels, identity, privileged_obs)
        tracker.set_tags(run_id, tags | {"gt_convention": gt_convention})
        write_json_artifact(tracker, run_id, demo.identity.to_json(), "demos.json")
        if out is not None:
            doc = labels.to_json(demo.trajs, task, gt_convention)
            export = {k: doc[k] for k in ("method", "task", "num_slots", "labels")}
            atomic_write_text(out, json.dumps(export, indent=1))
    return LabelOutcome(labels, res, run_id, quality)


@dataclass(frozen=True)
class _LabelRun:
    """What labelling within a tracked run needs besides the run (`label_and_log`)."""

    spec: LabellerSpec
    task: Task
    profile: Profile
    demo: DemoStage
    workdir: Path
    seed: int
    gt_convention: str
    progress: bool

    def label_and_log(
        self,
        overrides: Mapping[str, Any] | None,
        tracker: Tracker,
        run_id: str,
        params: Mapping[str, Any],
        report: Reporter | None = None,
    ) -> tuple[LabelSet, HISResult, dict[str, float]]:
        """Fit + label (cached), HIS and the key-state metrics, logged to the run (params,
        metrics, labels.json); returns the labels, HIS and the label-quality metrics logged."""
        trajs, task = self.demo.trajs, self.task
        labels = label_stage(
            self.spec,
            task,
            self.profile,
            trajs,
            self.workdir,
            overrides,
            self.seed,
            tracker,
            run_id,
            self.progress,
        )
        res = his_stage(labels, trajs, task, self.gt_convention)
        quality = his_metrics(res) | keys_stage(labels, trajs, task, self.seed, self.gt_convention)
        tracker.log_params(run_id, {"labeller": labels.config, **params, "num_demos": len(trajs)})
        tracker.log_metrics(
            run_id,
            self.demo.metrics
            | quality
            | labels.diagnostics
            | {"time/label_s": labels.seconds, "labels/cached": float(labels.cached)},
        )
        if report:
            report("his", res.mean, 0)
        doc = labels.to_json(trajs, task, self.gt_convention)
        write_json_artifact(tracker, run_id, doc, "labels.json")
        return labels, res, quality


@dataclass
class RunOutcome:
    run_id: str
    policy: str
    labels: LabelSet | None  # None for `--method none`
    his: HISResult | None
    eval: Any
    seconds: dict[str, float]


def checkpoint_dir(
    workdir: Path, task: Task, policy: PolicySpec, labels_key: str, model_cfg: Any, train_cfg: Any
) -> Path:
    """The trainer's checkpoint folder: one per (policy, labels, model, trainer) configuration.

    CoTPC's folder names predate the policy registry and are kept (runs resume across it)."""
    parts: tuple[Any, ...] = (
        labels_key,
        dataclasses.asdict(model_cfg),
        dataclasses.asdict(train_cfg),
    )
    if policy.name != DEFAULT_POLICY:
        parts = (policy.name, *parts)
    return Path(workdir) / "checkpoints" / task.name / config_hash(*parts)


def run(
    method: str,
    task_name: str,
    profile_name: str = "quick",
    *,
    workdir: Path,
    tracker: Tracker,
    policy: str = DEFAULT_POLICY,
    seed: int = 0,
    overrides: Mapping[str, Any] | None = None,
    train_overrides: Mapping[str, Any] | None = None,
    resume: bool = False,
    parent_run_id: str | None = None,
    progress: bool = True,
    kind: str = "run",
    report: Reporter | None = None,
    privileged_obs: bool = False,
    eval_splits: tuple[str, ...] | None = None,
    gt_convention: str = DEFAULT_GT_CONVENTION,
    demos: Path | None = None,
    num_demos: int | None = None,
) -> RunOutcome:
    """`bench run`: demos → labels → policy → evaluation (seen/unseen) → one MLflow run.

    `policy` is a registry name (bench/policies/); `method` a labeller, or `none` for a policy
    without key states. `eval_splits` overrides the task's report splits: sweeps evaluate on
    ("val",) only, so tuning never sees the unseen (test) seeds that reports show. `demos`: an
    existing ManiSkill-format file to use instead of the workdir's set; `num_demos`: a demo set
    of this size instead of the profile's (`--num-demos`, paper Table 6).
    """
    args = check_args(
        method,
        task_name,
        profile_name,
        policy=policy,
        overrides=overrides,
        train_overrides=train_overrides,
        seed=seed,
        privileged_obs=privileged_obs,
        gt_convention=gt_convention,
        demos=demos,
        num_demos=num_demos,
        read_demos=False,  # demos_stage reads it
    )
    spec, task, profile, pol = args.spec, args.task, args.profile, args.policy
    assert pol is not None
    method = canonical_method(method)  # the registry's spelling (names match case-insensitively)
    if progress:
        shown = profile.to_dict() | {"policy": pol.name} | _budget(args)
        print(f"profile {profile.name}: {json.dumps(shown)}")
    t_all = time.perf_counter()
    demo = demos_stage(
        task,
        profile,
        workdir,
        progress=progress,
        env_states=spec is not None and spec.cls.needs_env_states,
        privileged_obs=privileged_obs,
        demos=demos,
        num_demos=num_demos,
    )
    prefix = "" if pol.name == DEFAULT_POLICY else f"{pol.name}-"
    name = f"{prefix}{method}-{task.name}-{profile.name}-s{seed}"
    start_tags = {"kind": kind, "method": method, "task": task.name, "policy": pol.name}
    with tracked_run(tracker, name, start_tags | args.identity, parent_run_id) as run_id:
        inputs = _RunInputs(args, demo, method, seed, kind, privileged_obs, gt_convention)
        labels, res = inputs.label_and_record(workdir, overrides, tracker, run_id, progress, report)
        t0 = time.perf_counter()
        trained = _fit_policy(args, demo.trajs, labels, workdir, tracker, run_id, resume, progress)
        t_train = time.perf_counter() - t0
        ev = _evaluate_policy(trained, task, profile, demo.trajs, workdir, eval_splits, progress)
        _log_eval(tracker, run_id, ev, workdir, report)
        seconds = {
            "time/train_s": t_train,
            "time/eval_s": ev.seconds,
            "time/total_s": time.perf_counter() - t_all,
        }
        rate = args.train_cfg.iters / max(t_train, 1e-9)
        tracker.log_metrics(run_id, seconds | {"train/iters_per_s": rate})
    return RunOutcome(run_id, pol.name, labels, res, ev, seconds)


def _budget(args: RunArgs) -> dict[str, Any]:
    """The policy's model and trainer configs (the profile's; dims filled in policy.pt)."""
    return {
        "model": dataclasses.asdict(args.model_cfg),
        "train": dataclasses.asdict(args.train_cfg),
    }


@dataclass(frozen=True)
class _RunInputs:
    """What a `bench run` records before training: params, labels (or none), tags, configs."""

    args: RunArgs
    demo: DemoStage
    method: str
    seed: int
    kind: str
    privileged_obs: bool
    gt_convention: str

    def label_and_record(
        self,
        workdir: Path,
        overrides: Mapping[str, Any] | None,
        tracker: Tracker,
        run_id: str,
        progress: bool,
        report: Reporter | None,
    ) -> tuple[LabelSet | None, HISResult | None]:
        """Log the budget, fit + label (none for `--method none`), tag the run, write
        demos.json and config.json; the labels and their HIS."""
        a, demo = self.args, self.demo
        pol, profile = a.policy, a.profile
        assert pol is not None
        tracker.log_params(
            run_id, {"profile": profile.to_dict() | _budget(self.args), "policy": pol.name}
        )
        labels, res = None, None
        if a.spec is not None:
            stage = _LabelRun(
                a.spec, a.task, profile, demo, workdir, self.seed, self.gt_convention, progress
            )
            labels, res, _ = stage.label_and_log(overrides, tracker, run_id, {}, report)
        else:
            tracker.log_params(run_id, {"num_demos": len(demo.trajs)})
            tracker.log_metrics(run_id, demo.metrics)
        tags = _tags(
            a.spec,
            a.task,
            profile,
            self.seed,
            self.kind,
            demo,
            labels,
            a.identity,
            self.privileged_obs,
        )
        extra = {"gt_convention": self.gt_convention, "eval_seed_filter": profile.eval.seed_filter}
        tracker.set_tags(run_id, tags | {"policy": pol.name} | extra)
        write_json_artifact(tracker, run_id, demo.identity.to_json(), "demos.json")
        write_json_artifact(tracker, run_id, self.config_doc(labels), "config.json")
        return labels, res

    def config_doc(self, labels: LabelSet | None) -> dict[str, Any]:
        """config.json: everything that configured the run."""
        a = self.args
        assert a.policy is not None
        return {
            "method": self.method,
            "task": a.task.name,
            "profile": a.profile.to_dict(),
            "policy": a.policy.name,
            "labeller": labels.config if labels else None,
            **_budget(self.args),
            "seed": self.seed,
            "privileged_obs": self.privileged_obs,
            "overrides": parse_overrides_tag(a.identity[TAG_OVERRIDES]),
            "config_id": a.identity[TAG_CONFIG_ID],
        }


def _fit_policy(
    args: RunArgs,
    trajs: list[Trajectory],
    labels: LabelSet | None,
    workdir: Path,
    tracker: Tracker,
    run_id: str,
    resume: bool,
    progress: bool,
) -> Any:
    """Train the policy on the labels (resumable from its checkpoint folder); logs policy.pt."""
    pol, task = args.policy, args.task
    assert pol is not None
    keys = [labels.labels[t.seed] for t in trajs] if labels else None
    model = pol.for_data(args.model_cfg, trajs, labels.num_slots if labels else 0)
    ckpt_dir = checkpoint_dir(
        workdir, task, pol, labels.cache_key if labels else NO_LABELS, model, args.train_cfg
    )
    policy = pol.fit(
        trajs,
        keys,
        model,
        args.train_cfg,
        tracker=tracker,
        run_id=run_id,
        ckpt_dir=ckpt_dir,
        resume=resume,
        progress=progress,
        obs_index=task.obs_index(args.options["privileged_obs"]),
    )
    policy_path = ckpt_dir / "policy.pt"
    policy.save(policy_path)
    tracker.log_artifact(run_id, policy_path)
    return policy


def _evaluate_policy(
    policy: Any,
    task: Task,
    profile: Profile,
    trajs: list[Trajectory],
    workdir: Path,
    eval_splits: tuple[str, ...] | None,
    progress: bool,
) -> Any:
    """Roll the policy out on the profile's seen/unseen (or `eval_splits`) seeds."""
    from bench.evaluate import eval_seeds, evaluate

    seeds = eval_seeds(
        task,
        [t.seed for t in trajs],
        profile.eval.episodes_seen,
        profile.eval.episodes_unseen,
        seed_filter=profile.eval.seed_filter,
        workdir=workdir,
        splits=eval_splits,
        workers=profile.eval.num_workers,
        progress=progress,
    )
    return evaluate(
        policy,
        task,
        seeds,
        num_workers=profile.eval.num_workers,
        envs_per_worker=profile.eval.envs_per_worker,
        progress=progress,
    )


def _log_eval(
    tracker: Tracker, run_id: str, ev: Any, workdir: Path, report: Reporter | None
) -> None:
    """The evaluation's metrics and episodes.csv; each split's success to `report`."""
    tracker.log_metrics(run_id, ev.metrics())
    _log_text(tracker, run_id, ev.episodes_csv(), "episodes.csv", workdir)
    if report:
        for split, r in ev.splits.items():
            report(f"success_once/{split}", r.rate, 1)


def _log_text(tracker: Tracker, run_id: str, text: str, name: str, workdir: Path) -> None:
    import tempfile

    with tempfile.TemporaryDirectory(dir=workdir) as d:
        p = Path(d) / name
        p.write_text(text)
        tracker.log_artifact(run_id, p)
