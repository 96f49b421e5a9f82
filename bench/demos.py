"""Motion-planned demonstrations with ground-truth key-state flags.

One seed becomes one demonstration in two simulator passes (ManiSkill's own pipeline takes three:
plan, then replay-convert, then a pass for the flags):

1. plan  — the task's solver (ManiSkill's motion-planning solution) drives an env in
           `pd_joint_pos`; we record the joint targets it sends.
2. convert — a second env in the task's control mode (`pd_joint_delta_pos`, state obs) follows
           those targets the way ManiSkill's `replay_trajectory` converts them (up to two delta
           steps per target), and every observation, action, env state and ground-truth predicate
           is recorded in the same pass.

The set is stored in ManiSkill's trajectory format (`.h5` + `.json`, one `traj_<id>` group per
episode with `obs` (T+1), `actions` (T), `env_states`, plus `flags/<name>` (T+1)), written
atomically and reused when task, control mode, count and solver version match.
Seeds are tried in increasing order in batches; the kept set is always the first N seeds that
succeed, so `--workers` changes speed, never the data.
"""

from __future__ import annotations

import importlib
import json
import multiprocessing as mp
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import BenchError
from bench.io import atomic_path, atomic_write_text
from bench.tasks import Task, get_task

FORMAT_VERSION = 1


@dataclass
class Episode:
    """One converted demonstration as arrays (what a worker sends back)."""

    seed: int
    obs: np.ndarray  # (T+1, S)
    actions: np.ndarray  # (T, A)
    flags: dict[str, np.ndarray]  # name -> (T+1,) bool
    env_states: dict[str, Any]  # nested dict of (T+1, D) arrays
    success: np.ndarray  # (T,) bool
    plan_steps: int


@dataclass
class Attempt:
    seed: int
    status: str  # "ok" | "plan_failed" | "convert_failed" | "success_at_reset"
    episode: Episode | None = None


@dataclass
class DemoSetInfo:
    path: Path
    kept: int
    attempted: int
    seconds: float
    reused: bool

    @property
    def per_minute(self) -> float:
        return 60.0 * self.kept / self.seconds if self.seconds > 0 else float("nan")


def demo_path(task: Task, num: int, workdir: Path) -> Path:
    return (
        Path(workdir) / "demos" / task.name / task.control_mode / f"n{num}-{task.solver_version}.h5"
    )


def existing_demo_sets(task: Task, workdir: Path) -> list[Path]:
    """The workdir's current demo files for `task` (this solver version), largest set first."""
    files = demo_path(task, 0, workdir).parent.glob(f"n*-{task.solver_version}.h5")
    return sorted(files, key=lambda f: -int(f.name[1:].split("-", 1)[0]))


def _meta(task: Task, num: int) -> dict[str, Any]:
    return {
        "format_version": FORMAT_VERSION,
        "task": task.name,
        "env_id": task.env_id,
        "control_mode": task.control_mode,
        "obs_mode": task.obs_mode,
        "num": num,
        "solver": task.solver,
        "solver_version": task.solver_version,
        "flags": list(task.predicates),
    }


# ---------------------------------------------------------------------------------------------
# Worker side (one process, envs cached across seeds)

_ENVS: dict[tuple[str, str], tuple[Any, Any]] = {}


def _envs(task: Task, split: str = "seen") -> tuple[Any, Any]:
    if (task.name, split) not in _ENVS:
        from bench.sim import make_env

        plan = make_env(
            task,
            control_mode=task.solver_control_mode,
            obs_mode="none",
            max_episode_steps=10_000,
            split=split,
        )
        conv = make_env(task, max_episode_steps=10_000, split=split)
        _ENVS[task.name, split] = (plan, conv)
    return _ENVS[task.name, split]


def _solver(task: Task) -> Any:
    mod, fn = task.solver.split(":")
    return getattr(importlib.import_module(mod), fn)


def _to_np(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _to_np(v) for k, v in x.items()}
    return x.cpu().numpy()[0] if hasattr(x, "cpu") else np.asarray(x)[0]


def _stack(items: list[Any]) -> Any:
    if isinstance(items[0], dict):
        return {k: _stack([it[k] for it in items]) for k in items[0]}
    return np.stack(items)


class _ActionRecorder:
    """Wraps the planning env; records every action the solver sends."""

    def __init__(self, env: Any):
        self._env, self.actions = env, []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def step(self, action: Any) -> Any:
        self.actions.append(np.asarray(action, dtype=np.float32).copy())
        return self._env.step(action)


def _flags(task: Task, env: Any, info: dict) -> dict[str, bool]:
    return {k: bool(np.asarray(_to_np(p(env, info)))) for k, p in task.predicates.items()}


def run_seed(task_name: str, seed: int, split: str = "seen", reset_only: bool = False) -> Attempt:
    """Plan and convert one seed (in a worker process); `reset_only`: stop after the reset check
    (status "ok" without an episode when the task is not already solved at reset)."""
    import contextlib
    import io

    import torch
    from mani_skill.trajectory.utils.actions.conversion import qpos_to_pd_joint_delta_pos

    torch.set_num_threads(1)
    task = get_task(task_name)
    plan_env, conv_env = _envs(task, split)
    plan_env.reset(seed=seed)
    if bool(_to_np(plan_env.unwrapped.evaluate()["success"])):
        return Attempt(seed, "success_at_reset")
    if reset_only:
        return Attempt(seed, "ok")
    rec = _ActionRecorder(plan_env)
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # the solvers print on failure
            res = _solver(task)(rec, seed=seed, debug=False, vis=False)
    except Exception:
        res = -1
    if res == -1 or not bool(_to_np(res[-1]["success"])):
        return Attempt(seed, "plan_failed")

    # Convert joint targets to the task's control mode, recording everything in this pass.
    # Reconfigure on reset: SAPIEN's contact buffer still holds the previous episode's last
    # step, and contact-based observations (PickCube's is_grasped) would otherwise depend on
    # which seed this worker converted before. Rebuilding the scene (~0.15 s) makes obs[0] what
    # a fresh environment gives, so the data do not depend on the number of workers.
    obs, _ = conv_env.reset(seed=seed, options=dict(reconfigure=True))
    env = conv_env.unwrapped
    ctrl = env.agent.controller
    obs_l, act_l, state_l, succ_l = [_to_np(obs)], [], [_to_np(env.get_state_dict())], []
    # Contact-based predicates read SAPIEN's contact buffer, which at reset still holds the last
    # step of the previous episode; nothing can hold before the first step, so flags[0] is False.
    flag_l = [dict.fromkeys(task.predicates, False)]
    info: dict = {}
    for ori in rec.actions:
        target = ctrl.to_action_dict(ori) if hasattr(ctrl, "to_action_dict") else None
        out_dict = dict(target)
        for _ in range(2):
            arm = qpos_to_pd_joint_delta_pos(ctrl.controllers["arm"], target["arm"])
            clipped = np.max(np.abs(arm)) > 1 + 1e-3
            out_dict["arm"] = np.clip(arm, -1, 1)
            action = ctrl.from_action_dict({k: torch.as_tensor(v) for k, v in out_dict.items()})
            obs, _, _, _, info = conv_env.step(action)
            act_l.append(np.asarray(action.cpu(), dtype=np.float32).reshape(-1))
            obs_l.append(_to_np(obs))
            state_l.append(_to_np(env.get_state_dict()))
            flag_l.append(_flags(task, env, info))
            succ_l.append(bool(_to_np(info["success"])))
            if not clipped:
                break
    if not succ_l or not succ_l[-1]:
        return Attempt(seed, "convert_failed")
    ep = Episode(
        seed=seed,
        obs=np.stack(obs_l).astype(np.float32),
        actions=np.stack(act_l),
        flags={k: np.array([f[k] for f in flag_l]) for k in task.predicates},
        env_states=_stack(state_l),
        success=np.array(succ_l),
        plan_steps=len(rec.actions),
    )
    return Attempt(seed, "ok", ep)


def _run_seed_star(args: tuple[str, int, str, bool]) -> Attempt:
    return run_seed(*args)


# ---------------------------------------------------------------------------------------------
# Parent side


def _attempts(
    task: Task, workers: int, batch: int, split: str = "seen", reset_only: bool = False
) -> Iterator[Attempt]:
    """Yield attempts over the split's seed range in increasing order, streaming as they finish."""
    seeds = task.seed_range(split)
    if workers <= 1:
        for s in seeds:
            yield run_seed(task.name, s, split, reset_only)
        return
    ctx = mp.get_context("spawn")  # fork hangs with sapien/vulkan
    with ctx.Pool(workers) as pool:
        for i in range(0, len(seeds), batch):
            yield from pool.imap(
                _run_seed_star, [(task.name, s, split, reset_only) for s in seeds[i : i + batch]]
            )


def generate(
    task: Task, num: int, workers: int = 1, progress: bool = True
) -> tuple[list[Episode], int]:
    """The first `num` seeds whose plan and conversion succeed; also returns seeds attempted."""
    from tqdm import tqdm

    kept: list[Episode] = []
    attempted, failed = 0, 0
    bar = tqdm(total=num, desc=f"demos {task.name}", unit="demo", disable=not progress)
    for a in _attempts(task, workers, batch=max(4 * workers, min(16, num))):
        attempted += 1
        if a.episode is not None:
            kept.append(a.episode)
            bar.update(1)
        elif a.status != "success_at_reset":
            failed += 1
        bar.set_postfix(failed=failed, attempted=attempted)
        if len(kept) >= num:
            break
    bar.close()
    return kept, attempted


def _write_group(g: Any, d: dict[str, Any]) -> None:
    for k, v in d.items():
        if isinstance(v, dict):
            _write_group(g.create_group(k), v)
        else:
            g.create_dataset(k, data=v)


def write_demos(path: Path, task: Task, episodes: list[Episode], meta: dict[str, Any]) -> None:
    """Write `.h5` + `.json` in ManiSkill's trajectory format, atomically (h5 first, json last)."""
    import h5py

    from bench.sim import backend_kwargs

    path.parent.mkdir(parents=True, exist_ok=True)
    json_eps = []
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            for i, ep in enumerate(episodes):
                g = f.create_group(f"traj_{i}")
                T = len(ep.actions)
                g.create_dataset("obs", data=ep.obs)
                g.create_dataset("actions", data=ep.actions)
                g.create_dataset("terminated", data=np.zeros(T, bool))
                g.create_dataset("truncated", data=np.zeros(T, bool))
                g.create_dataset("success", data=ep.success)
                _write_group(g.create_group("env_states"), ep.env_states)
                _write_group(g.create_group("flags"), ep.flags)
                json_eps.append(
                    {
                        "episode_id": i,
                        "episode_seed": ep.seed,
                        "reset_kwargs": {"seed": ep.seed},
                        "control_mode": task.control_mode,
                        "elapsed_steps": T,
                        "success": bool(ep.success[-1]),
                        "info": {"plan_steps": ep.plan_steps},
                    }
                )
    doc = {
        "env_info": {
            "env_id": task.env_id,
            "max_episode_steps": task.horizon,
            "env_kwargs": {
                "obs_mode": task.obs_mode,
                "control_mode": task.control_mode,
                **{k: v for k, v in backend_kwargs().items() if k == "sim_backend"},
                **task.env_kwargs,
                **task.split_env_kwargs.get("seen", {}),
            },
        },
        "source_type": "motionplanning",
        "source_desc": f"keystate-bench: {task.solver} converted to {task.control_mode}",
        "bench": meta,
        "episodes": json_eps,
    }
    with atomic_path(path.with_suffix(".json")) as tmp:
        tmp.write_text(json.dumps(doc, indent=1))


def write_prefix(src: Path, dst: Path, num: int, meta: dict[str, Any]) -> None:
    """The first `num` episodes of a larger set as a set of its own, without simulating.

    Sets keep the first N seeds that succeed, in seed order, so a smaller set *is* a larger
    one's prefix (nested training sets, as the paper's Table 6 needs); copied atomically.
    """
    import h5py

    doc = json.loads(src.with_suffix(".json").read_text())
    with atomic_path(dst) as tmp:
        with h5py.File(src, "r") as f, h5py.File(tmp, "w") as g:
            for ep in doc["episodes"][:num]:
                f.copy(f[f"traj_{ep['episode_id']}"], g)
    doc = doc | {"bench": meta, "episodes": doc["episodes"][:num]}
    atomic_write_text(dst.with_suffix(".json"), json.dumps(doc, indent=1))


def read_meta(path: Path) -> dict[str, Any] | None:
    j = path.with_suffix(".json")
    if not (path.exists() and j.exists()):
        return None
    try:
        return json.loads(j.read_text()).get("bench")
    except (OSError, json.JSONDecodeError):
        return None


def ensure_demos(
    task: Task,
    num: int,
    workdir: Path,
    workers: int = 1,
    progress: bool = True,
    force: bool = False,
) -> DemoSetInfo:
    """Reuse the demo set for (task, control mode, num, solver version), cut it from a larger
    one (its prefix), or generate it."""
    if num <= 0:
        raise BenchError(f"--num must be a positive number of demonstrations, got {num}")
    if workers <= 0:
        raise BenchError(f"--workers must be positive, got {workers}")
    path = demo_path(task, num, workdir)
    meta = _meta(task, num)
    if not force and read_meta(path) == meta:
        return DemoSetInfo(path, num, 0, 0.0, reused=True)
    t0 = time.perf_counter()
    for big in [] if force else existing_demo_sets(task, workdir):
        big_meta = read_meta(big) or {}
        if big_meta.get("num", 0) > num and big_meta == _meta(task, big_meta["num"]):
            write_prefix(big, path, num, meta)  # nested sets: no simulation
            return DemoSetInfo(path, num, 0, time.perf_counter() - t0, reused=True)
    episodes, attempted = generate(task, num, workers, progress)
    if len(episodes) < num:
        raise BenchError(f"{task.name}: only {len(episodes)} of {num} demonstrations succeeded")
    write_demos(path, task, episodes, meta)
    return DemoSetInfo(path, len(episodes), attempted, time.perf_counter() - t0, reused=False)


def _default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


# ---------------------------------------------------------------------------------------------
# Evaluation seeds drawn like the demos

SEED_FILTERS = {
    "solvable": "the scripted solver plans it and its conversion succeeds (as every demo)",
    "not_at_reset": "not already successful at reset",
    "none": "unfiltered: the first n seeds of the range",
}


def eval_seed_list(
    task: Task,
    split: str,
    n: int,
    seed_filter: str,
    workdir: Path | None,
    workers: int = 1,
    progress: bool = True,
) -> tuple[list[int], dict[str, int]]:
    """The first `n` seeds of `split`'s range (unseen, val) that pass `seed_filter`.

    Demo (seen) seeds are the ones whose motion plan succeeds and that are not solved at reset;
    unseen seeds drawn the same way ("solvable") measure generalisation to configurations a
    demonstration could have covered. Lists are cached under `workdir/demos/<task>/eval_seeds/`
    (the solver check costs a plan per seed). Returns (seeds, counts of each attempt status).
    """
    if seed_filter not in SEED_FILTERS:
        raise BenchError(f"unknown seed filter {seed_filter!r}; valid: {', '.join(SEED_FILTERS)}")
    if seed_filter == "none" or n == 0:
        return list(task.seed_range(split)[:n]), {"ok": n}
    cache = None
    if workdir is not None:
        name = f"{split}-{seed_filter}-n{n}-{task.solver_version}.json"
        cache = demo_path(task, n, workdir).parent.parent / "eval_seeds" / name
        if cache.exists():
            doc = json.loads(cache.read_text())
            return doc["seeds"], doc["status"]
    from tqdm import tqdm

    seeds: list[int] = []
    status: dict[str, int] = {}
    bar = tqdm(total=n, desc=f"{split} seeds {task.name} ({seed_filter})", disable=not progress)
    batch = max(4 * workers, min(16, n))
    for a in _attempts(task, workers, batch, split, reset_only=seed_filter == "not_at_reset"):
        status[a.status] = status.get(a.status, 0) + 1
        if a.status == "ok":
            seeds.append(a.seed)
            bar.update(1)
        if len(seeds) >= n:
            break
    bar.close()
    if cache is not None:
        doc = {"seeds": seeds, "status": status, "filter": seed_filter}
        atomic_write_text(cache, json.dumps(doc))
    return seeds, status
