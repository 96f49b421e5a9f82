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
)
from bench.io import atomic_write_text, file_lock
from bench.labelling import Labeller, LabellerSpec, check_labels, config_hash, config_to_dict
from bench.metrics import HISResult, his, key_state_metrics, per_traj_means
from bench.policies import DEFAULT_POLICY, NO_LABELS, PolicySpec
from bench.spec import DemoSetRef, RunSpec
from bench.tasks import DEFAULT_GT_CONVENTION, Task
from bench.tracking import Tracker, tracked_run, write_json_artifact
from bench.types import Trajectory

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
    ref: DemoSetRef,
    workdir: Path,
    workers: int | None = None,
    progress: bool = True,
    env_states: bool = False,
    privileged_obs: bool = False,
    strict: bool = False,
) -> DemoStage:
    """Reuse or generate the set `ref` names (bench.spec.DemoSetRef: the profile's recipe, of
    its size or `--num-demos`'s), or read its `--demos` file (made elsewhere and shared);
    `env_states` for labellers that render frames. Sets of each size are cached apart, and a
    smaller one is cut from a larger one's first seeds (nested).

    The trajectories hold the observation columns learners may see: the task's privileged
    entries (Task.privileged_obs) are dropped unless `privileged_obs` (the files keep them).
    The set's identity (seeds, hashes, manifest match) is computed on the full observation.
    """
    task = ref.task  # with the recipe's noise: it names the set and its manifest
    if ref.file is not None:
        full = check_demo_file(ref.file, task, env_states=env_states)
        path, reused, seconds = ref.file, True, 0.0
    else:
        info = ensure_demos(
            task,
            ref.num_demos,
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
    if ref.file is not None and len(full) != ref.num_demos and progress:
        print(
            f"--demos: the file's {len(full)} demos are used as they are (the profile "
            f"would generate {ref.num_demos})"
        )
    trajs = select_obs(full, task.obs_index(privileged_obs), task.obs_dim)
    metrics = {"time/demos_s": seconds, "demos/reused": float(reused), "demos/count": len(trajs)}
    return DemoStage(trajs, metrics | ident.metrics(), ident)


def label_stage(
    spec: RunSpec,
    trajs: list[Trajectory],
    workdir: Path,
    tracker: Tracker | None = None,
    run_id: str | None = None,
    progress: bool = True,
) -> LabelSet:
    """Fit + label, or reuse cached labels for (config, seed if learned, demo set).

    The run's seed reached the labeller's config at `resolve` (a Config with a `seed` field
    gets it unless `--set` gave one); torch/numpy's global generators are seeded with it too.
    Processes that need the same cache entry at once (`bench reproduce` workers, sweeps) take
    turns under a file lock (bench.io.file_lock): one labels, the others then read its file.
    """
    assert spec.labeller is not None
    cfg, key = label_key(spec, trajs)
    cache = Path(workdir) / "labels" / spec.task.name / f"{spec.labeller.name}-{key}.json"
    with file_lock(cache):
        if cache.exists():
            return _read_labels(cache, spec.labeller, spec.task, cfg, key)
        run = _FitContext(spec.seed, tracker, run_id, progress)
        return _fit_and_label(spec, trajs, cache, cfg, key, run)


def label_key(spec: RunSpec, trajs: list[Trajectory]) -> tuple[dict[str, Any], str]:
    """(resolved labeller config, cache key) of the labels of (config, seed if the fit uses it,
    demo set)."""
    assert spec.labeller is not None
    cfg = config_to_dict(spec.labeller_config)
    seeded = spec.labeller.cls.uses_seed()
    return cfg, config_hash(
        spec.labeller.name, cfg, data_hash(trajs), spec.seed if seeded else None
    )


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
    spec: RunSpec,
    trajs: list[Trajectory],
    cache: Path,
    cfg: dict[str, Any],
    key: str,
    run: _FitContext,
) -> LabelSet:
    """Build the labeller with the seeded global generators, fit it (or load its checkpoint),
    label every trajectory, write `cache`."""
    import torch

    assert spec.labeller is not None
    task = spec.task
    torch.manual_seed(run.seed)
    np.random.seed(run.seed)
    t0 = time.perf_counter()
    labeller = spec.labeller.instantiate(task, spec.labeller_config)
    labeller.cache_dir = cache.parent / "checkpoints"  # e.g. InfoCon pretraining shared by presets
    labeller.progress = run.progress
    try:
        ckpt = labeller.cache_dir / f"{spec.labeller.name}-{key}.pt"
        fit_or_load(labeller, trajs, ckpt, run.tracker, run.run_id)
        labels = {t.seed: check_labels(labeller.label(t), labeller.num_slots, t) for t in trajs}
        diag = {k: float(v) for k, v in labeller.diagnostics(list(labels.values())).items()}
    finally:
        labeller.close()
    ls = LabelSet(
        spec.labeller.name,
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


def _start_tags(spec: RunSpec, kind: str) -> dict[str, str]:
    """The tags a run starts with: what identifies its cell (bench.reproduce.run_keys), so
    that even a run stopped before its labels were logged is known as that cell's attempt."""
    who = {"kind": kind, "method": spec.method, "task": spec.task.name}
    return who | {"profile": spec.profile.name, "seed": str(spec.seed)} | spec.tags()


def _tags(spec: RunSpec, kind: str, demo: DemoStage, labels: LabelSet | None) -> dict[str, str]:
    """Every tag reports read (bench/tracking.py lists them): the run's identity (`_start_tags`),
    the demo set's (bench.demos), the stub components."""
    components = labels.components if labels else {}
    stubs = sorted(k for k, v in components.items() if "stub" in v)
    if spec.labeller is not None and spec.labeller.stub and not components:
        stubs = ["labeller"]  # a stub that names no components
    return {
        **_start_tags(spec, kind),
        "task_label": spec.task.display_name,
        "data_hash": data_hash(demo.trajs),
        "privileged_obs": str(spec.options.privileged_obs).lower(),
        "gt_convention": spec.options.gt_convention,
        "stub": ",".join(stubs),
        **{f"component.{k}": v for k, v in components.items()},
        **demo.identity.tags(),
        **git_info(),
    }


@dataclass
class LabelOutcome:
    labels: LabelSet
    his: HISResult
    run_id: str | None
    quality: dict[str, float] = field(default_factory=dict)  # his_metrics | keys_stage, as logged


def run_label(
    spec: RunSpec,
    *,
    workdir: Path,
    tracker: Tracker,
    out: Path | None = None,
    parent_run_id: str | None = None,
    progress: bool = True,
    kind: str = "label",
) -> LabelOutcome:
    """`bench label`: demos → fit + label (cached) → HIS, as one tracked run of `spec` (a
    label-only RunSpec: bench.spec.resolve without a policy). `out`: export the labels."""
    assert spec.labeller is not None
    demo = demos_stage(
        spec.demos,
        workdir,
        progress=progress,
        env_states=spec.labeller.cls.needs_env_states,
        privileged_obs=spec.options.privileged_obs,
    )
    name = f"{kind}-{spec.method}-{spec.task.name}"
    with tracked_run(tracker, name, _start_tags(spec, kind), parent_run_id) as run_id:
        stage = _LabelRun(spec, demo, workdir, progress)
        labels, res, quality = stage.label_and_log(tracker, run_id, {"profile": spec.profile.name})
        tracker.set_tags(run_id, _tags(spec, kind, demo, labels))
        write_json_artifact(tracker, run_id, demo.identity.to_json(), "demos.json")
        write_json_artifact(tracker, run_id, spec.to_json(), "spec.json")
        if out is not None:
            doc = labels.to_json(demo.trajs, spec.task, spec.options.gt_convention)
            export = {k: doc[k] for k in ("method", "task", "num_slots", "labels")}
            atomic_write_text(out, json.dumps(export, indent=1))
    return LabelOutcome(labels, res, run_id, quality)


@dataclass(frozen=True)
class _LabelRun:
    """What labelling within a tracked run needs besides the run (`label_and_log`)."""

    spec: RunSpec
    demo: DemoStage
    workdir: Path
    progress: bool

    def label_and_log(
        self,
        tracker: Tracker,
        run_id: str,
        params: Mapping[str, Any],
        report: Reporter | None = None,
    ) -> tuple[LabelSet, HISResult, dict[str, float]]:
        """Fit + label (cached), HIS and the key-state metrics, logged to the run (params,
        metrics, labels.json); returns the labels, HIS and the label-quality metrics logged."""
        spec, trajs = self.spec, self.demo.trajs
        task, conv = spec.task, spec.options.gt_convention
        labels = label_stage(spec, trajs, self.workdir, tracker, run_id, self.progress)
        res = his_stage(labels, trajs, task, conv)
        quality = his_metrics(res) | keys_stage(labels, trajs, task, spec.seed, conv)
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
        write_json_artifact(tracker, run_id, labels.to_json(trajs, task, conv), "labels.json")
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
    spec: RunSpec,
    *,
    workdir: Path,
    tracker: Tracker,
    resume: bool = False,
    parent_run_id: str | None = None,
    progress: bool = True,
    kind: str = "run",
    report: Reporter | None = None,
) -> RunOutcome:
    """`bench run`: demos → labels → policy → evaluation (seen/unseen) → one MLflow run of
    `spec` (bench.spec.resolve with a policy; `--method none`: no labeller, no HIS).

    The spec's `options.eval_splits` overrides the task's report splits: sweeps evaluate on
    ("val",) only, so tuning never sees the unseen (test) seeds that reports show. `resume`
    continues training from the checkpoint folder of the same configuration. `kind` tags the
    run (`run`, or a sweep's trial kind); `report` receives intermediate values (pruning).
    """
    pol, profile, task = spec.policy, spec.profile, spec.task
    assert pol is not None
    if progress:
        shown = profile.to_dict() | {"policy": pol.name} | _budget(spec)
        print(f"profile {profile.name}: {json.dumps(shown)}")
    t_all = time.perf_counter()
    demo = demos_stage(
        spec.demos,
        workdir,
        progress=progress,
        env_states=spec.labeller is not None and spec.labeller.cls.needs_env_states,
        privileged_obs=spec.options.privileged_obs,
    )
    prefix = "" if pol.name == DEFAULT_POLICY else f"{pol.name}-"
    name = f"{prefix}{spec.method}-{task.name}-{profile.name}-s{spec.seed}"
    start_tags = _start_tags(spec, kind) | {"policy": pol.name}
    with tracked_run(tracker, name, start_tags, parent_run_id) as run_id:
        labels, res = _label_and_record(
            spec, demo, kind, workdir, tracker, run_id, progress, report
        )
        t0 = time.perf_counter()
        trained = _fit_policy(spec, demo.trajs, labels, workdir, tracker, run_id, resume, progress)
        t_train = time.perf_counter() - t0
        ev = _evaluate_policy(trained, spec, demo.trajs, workdir, progress)
        _log_eval(tracker, run_id, ev, workdir, report)
        seconds = {
            "time/train_s": t_train,
            "time/eval_s": ev.seconds,
            "time/total_s": time.perf_counter() - t_all,
        }
        rate = spec.train.iters / max(t_train, 1e-9)
        tracker.log_metrics(run_id, seconds | {"train/iters_per_s": rate})
    return RunOutcome(run_id, pol.name, labels, res, ev, seconds)


def _budget(spec: RunSpec) -> dict[str, Any]:
    """The policy's model and trainer configs (the profile's; dims filled in policy.pt)."""
    return {"model": dataclasses.asdict(spec.model), "train": dataclasses.asdict(spec.train)}


def _label_and_record(
    spec: RunSpec,
    demo: DemoStage,
    kind: str,
    workdir: Path,
    tracker: Tracker,
    run_id: str,
    progress: bool,
    report: Reporter | None,
) -> tuple[LabelSet | None, HISResult | None]:
    """What a `bench run` records before training: the budget, the labels (none for
    `--method none`) and their HIS, the tags, demos.json, config.json and spec.json."""
    pol, profile = spec.policy, spec.profile
    assert pol is not None
    tracker.log_params(run_id, {"profile": profile.to_dict() | _budget(spec), "policy": pol.name})
    labels, res = None, None
    if spec.labeller is not None:
        stage = _LabelRun(spec, demo, workdir, progress)
        labels, res, _ = stage.label_and_log(tracker, run_id, {}, report)
    else:
        tracker.log_params(run_id, {"num_demos": len(demo.trajs)})
        tracker.log_metrics(run_id, demo.metrics)
    extra = {"policy": pol.name, "eval_seed_filter": profile.eval.seed_filter}
    tracker.set_tags(run_id, _tags(spec, kind, demo, labels) | extra)
    write_json_artifact(tracker, run_id, demo.identity.to_json(), "demos.json")
    write_json_artifact(tracker, run_id, _config_doc(spec, labels), "config.json")
    write_json_artifact(tracker, run_id, spec.to_json(), "spec.json")
    return labels, res


def _config_doc(spec: RunSpec, labels: LabelSet | None) -> dict[str, Any]:
    """config.json: everything that configured the run, as runs before spec.json recorded it."""
    assert spec.policy is not None
    return {
        "method": spec.method,
        "task": spec.task.name,
        "profile": spec.profile.to_dict(),
        "policy": spec.policy.name,
        "labeller": labels.config if labels else None,
        **_budget(spec),
        "seed": spec.seed,
        "privileged_obs": spec.options.privileged_obs,
        "overrides": spec.overrides_map,
        "config_id": spec.config_id,
    }


def _fit_policy(
    spec: RunSpec,
    trajs: list[Trajectory],
    labels: LabelSet | None,
    workdir: Path,
    tracker: Tracker,
    run_id: str,
    resume: bool,
    progress: bool,
) -> Any:
    """Train the policy on the labels (resumable from its checkpoint folder); logs policy.pt."""
    pol, task = spec.policy, spec.task
    assert pol is not None
    keys = [labels.labels[t.seed] for t in trajs] if labels else None
    model = pol.for_data(spec.model, trajs, labels.num_slots if labels else 0)
    ckpt_dir = checkpoint_dir(
        workdir, task, pol, labels.cache_key if labels else NO_LABELS, model, spec.train
    )
    policy = pol.fit(
        trajs,
        keys,
        model,
        spec.train,
        tracker=tracker,
        run_id=run_id,
        ckpt_dir=ckpt_dir,
        resume=resume,
        progress=progress,
        obs_index=task.obs_index(spec.options.privileged_obs),
    )
    policy_path = ckpt_dir / "policy.pt"
    policy.save(policy_path)
    tracker.log_artifact(run_id, policy_path)
    return policy


def _evaluate_policy(
    policy: Any, spec: RunSpec, trajs: list[Trajectory], workdir: Path, progress: bool
) -> Any:
    """Roll the policy out on the profile's seen/unseen (or the spec's `eval_splits`) seeds."""
    from bench.evaluate import eval_seeds, evaluate

    task, ev = spec.task, spec.profile.eval
    seeds = eval_seeds(
        task,
        [t.seed for t in trajs],
        ev.episodes_seen,
        ev.episodes_unseen,
        seed_filter=ev.seed_filter,
        workdir=workdir,
        splits=spec.options.eval_splits,
        workers=ev.num_workers,
        progress=progress,
    )
    return evaluate(
        policy,
        task,
        seeds,
        num_workers=ev.num_workers,
        envs_per_worker=ev.envs_per_worker,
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
