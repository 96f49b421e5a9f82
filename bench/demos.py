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
succeed, so `--workers` never changes which seeds are kept, nor their bytes: both envs are
rebuilt (reconfigured) for every seed, so a seed's trajectory is the one a fresh process makes,
whatever this process simulated before it. (Before, the planning env was only reset, and a plan
made after another seed differed by ~1e-5 to 1e-4 from a fresh process's, issue 17; trajectory
lengths and key states agreed, bench.manifest's hashes did not.) Where a seed manifest pins (task, N)
(bench.manifest), its seeds are used instead, and one that fails here is named, never replaced.
The `.json` also records the set's identity (`bench_identity`: seeds, per-trajectory hashes,
set hash, manifest, ManiSkill/SAPIEN/mplib versions and simulator backend of the machine that
generated it).
"""

from __future__ import annotations

import gc
import importlib
import itertools
import json
import multiprocessing as mp
import os
import pickle
import shutil
import signal
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.data import seed_ranges, set_hash, traj_hash, traj_hashes
from bench.errors import BenchError
from bench.io import atomic_path, atomic_write_text
from bench.manifest import (
    Match,
    Pin,
    compare,
    missing_warning,
    pin_for,
    pinned_eval_seeds,
    select_seeds,
    warn,
)
from bench.progress import progress_bar
from bench.tasks import Task, get_task
from bench.types import Trajectory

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
    pin: Pin | None = None  # the manifest's seeds for this set, if one pins it
    missing: list[int] = field(default_factory=list)  # pinned seeds that failed here

    @property
    def per_minute(self) -> float:
        return 60.0 * self.kept / self.seconds if self.seconds > 0 else float("nan")


def demo_path(task: Task, num: int, workdir: Path) -> Path:
    return (
        Path(workdir) / "demos" / task.name / task.control_mode / f"n{num}-{task.demo_version}.h5"
    )


def existing_demo_sets(task: Task, workdir: Path) -> list[Path]:
    """The workdir's current demo files for `task` (this solver version), largest set first."""
    files = demo_path(task, 0, workdir).parent.glob(f"n*-{task.demo_version}.h5")
    return sorted(files, key=lambda f: -int(f.name[1:].split("-", 1)[0]))


def demo_meta(task: Task, num: int) -> dict[str, Any]:
    """The metadata a set of `num` demos of `task` is written with (and reused by: read_meta)."""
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
    } | ({"demo_noise": task.demo_noise} if task.demo_noise else {})


def sim_versions() -> dict[str, str]:
    """ManiSkill, SAPIEN and mplib versions and the simulator backend of this machine."""
    from importlib.metadata import PackageNotFoundError, version

    from bench.sim import backend_kwargs

    out = {}
    for dist in ("mani_skill", "sapien", "mplib"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "absent"
    return out | {"sim_backend": str(backend_kwargs()["sim_backend"])}


def identity(
    hashes: dict[int, str],
    pin: Pin | None,
    failed: list[int],
    versions: dict[str, str] | None = None,
) -> dict[str, Any]:
    """The `bench_identity` block of a set's `.json`: what makes two sets the same data.

    `versions` are those of the machine that simulated the trajectories (a set cut from a
    larger one keeps the larger one's); `failed` are pinned seeds that failed there.
    """
    return {
        "format_version": FORMAT_VERSION,
        "generator": versions or sim_versions(),
        "seeds": sorted(hashes),
        "hashes": {str(s): hashes[s] for s in sorted(hashes)},
        "set_hash": set_hash(hashes),
        "manifest": pin.manifest if pin else None,
        "failed_seeds": sorted(failed),
    }


def read_identity(path: Path) -> dict[str, Any]:
    """The `bench_identity` block of a set's `.json` ({} for files written before it existed)."""
    try:
        return json.loads(path.with_suffix(".json").read_text()).get("bench_identity") or {}
    except (OSError, json.JSONDecodeError, AttributeError):
        return {}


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
        # ManiSkill's reconfiguring reset (every conversion, `_convert`) runs gc.collect, which
        # walks every tracked object: ~0.3 M after torch, SAPIEN and ManiSkill are imported.
        # Freezing them (they live as long as the process) leaves only the new scene's to walk.
        gc.freeze()
    return _ENVS[task.name, split]


def _solver(task: Task) -> Any:
    mod, fn = task.solver.split(":")
    return getattr(importlib.import_module(mod), fn)


def _solve(task: Task, env: Any, seed: int) -> Any:
    """The task's solver on `env`: its result, or -1 where it gives up or raises."""
    import contextlib
    import io

    try:
        with contextlib.redirect_stdout(io.StringIO()):  # the solvers print on failure
            return _solver(task)(env, seed=seed, debug=False, vis=False)
    except Exception:
        return -1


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
        self._env = env
        self.actions: list[np.ndarray] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)

    def step(self, action: Any) -> Any:
        self.actions.append(np.asarray(action, dtype=np.float32).copy())
        return self._env.step(action)


def run_seed(
    task_name: str,
    seed: int,
    split: str = "seen",
    reset_only: bool = False,
    demo_noise: float = 0.0,
    noise_until: str | None = None,
    closed_loop: bool = False,
) -> Attempt:
    """Plan and convert one seed (in a worker process); `reset_only`: stop after the reset check
    (status "ok" without an episode when the task is not already solved at reset).

    `demo_noise` > 0 (Task.demo_noise): DART-style noise injection (Laskey et al. 2017). While
    converting, the arm action *executed* is the recorded one plus N(0, demo_noise^2) noise
    (clipped to [-1, 1]; seeded by the seed), and the action *recorded* is the clean delta from
    where the arm actually is to the planner's next joint target. The states drift off the
    plan and every label steers back onto it: corrective labels at perturbed states, the
    covariate-shift remedy of issue 11. The gripper command is never perturbed. A seed whose
    noisy episode fails is dropped like a failed plan. `noise_until`, one of the task's
    predicates: noise only until it first holds, clean steps after it; or GRIPPER_PHASE: only
    until the plan first changes its gripper command (the approach, before the fingers close).
    `closed_loop`: no fixed plan; the solver runs in the conversion env itself, so each of its
    segments is planned from the state the noise left (a re-planning expert, DART's own
    setting), where the fixed plan, replayed open-loop, misses a peg the noise has moved.
    `noise_until` and `closed_loop` are experiments of scripts/phase_demos.py, not yet demo
    recipes of the registry.
    """
    import torch

    torch.set_num_threads(1)
    task = get_task(task_name)
    check_phase(task, noise_until)
    if closed_loop:
        at_reset = _plan(task, seed, split, reset_only=True)
        assert isinstance(at_reset, Attempt)  # reset_only: no plan is made
        if reset_only or at_reset.status != "ok":
            return at_reset
        return _closed_loop(task, seed, split, demo_noise, noise_until)
    plan = _plan(task, seed, split, reset_only)
    if isinstance(plan, Attempt):
        return plan
    return _convert(task, _envs(task, split)[1], plan, seed, demo_noise, noise_until)


def noise_attempts(task_name: str, seed: int, levels: Sequence[float]) -> dict[float, str]:
    """The attempt status of demo `seed` at each DART noise level in `levels` (run_seed's), from
    one plan: the plan does not depend on the noise, only the conversion does (what
    scripts/demo_noise_curve.py counts, paired across levels)."""
    import torch

    torch.set_num_threads(1)
    task = get_task(task_name)
    plan = _plan(task, seed, "seen", False)
    if isinstance(plan, Attempt):
        return dict.fromkeys(levels, plan.status)
    conv_env = _envs(task, "seen")[1]
    return {x: _convert(task, conv_env, plan, seed, x).status for x in levels}


# `noise_until` value ending the noisy phase where the plan first changes its gripper command.
GRIPPER_PHASE = "gripper"


def check_phase(task: Task, noise_until: str | None) -> None:
    """A BenchError naming the valid ones unless `noise_until` ends a noisy phase of `task`."""
    if noise_until is not None and noise_until not in (*task.predicates, GRIPPER_PHASE):
        raise BenchError(
            f"noise_until {noise_until!r}: not a predicate of {task.name} "
            f"(valid: {', '.join((*task.predicates, GRIPPER_PHASE))})"
        )


def _plan(task: Task, seed: int, split: str, reset_only: bool) -> Attempt | list[np.ndarray]:
    """The solver's joint targets for `seed`, or the Attempt that ends it (solved at reset, the
    plan failed, or `reset_only` and not solved at reset)."""
    plan_env = _envs(task, split)[0]
    # Reconfigure on reset, as `_convert` does: a reset that only moves the actors keeps the
    # physics scene of the previous seed's episode, and the plan (each segment planned from the
    # qpos where the simulated last one ended) then depends on which seed this process planned
    # before: PickCube seed 6 gave three different trajectories after three predecessors, its
    # joint targets 1e-6 apart from step 39 of 71 on. Rebuilding the scene (~25 ms) gives every
    # seed the plan of a fresh process, whatever the worker arrangement. PegInsertion and
    # TurnFaucet rebuild on every reset anyway (reconfiguration_freq=1).
    plan_env.reset(seed=seed, options=dict(reconfigure=True))
    if bool(_to_np(plan_env.unwrapped.evaluate()["success"])):
        return Attempt(seed, "success_at_reset")
    if reset_only:
        return Attempt(seed, "ok")
    rec = _ActionRecorder(plan_env)
    res = _solve(task, rec, seed)
    if res == -1 or not bool(_to_np(res[-1]["success"])):
        return Attempt(seed, "plan_failed")
    return rec.actions


class _Tracker:
    """Executes the planner's joint targets in the task's control mode on `conv_env`, recording
    observations, actions, env states, flags and success in this one pass; DART noise on the
    executed arm actions as run_seed says. `_convert` feeds it a fixed plan; `_ClosedLoop`
    lets the solver feed it, planning each segment from where the noisy episode is."""

    def __init__(
        self, task: Task, conv_env: Any, seed: int, demo_noise: float, noise_until: str | None
    ):
        self.task, self.conv_env, self.seed = task, conv_env, seed
        self.demo_noise, self.noise_until = demo_noise, noise_until
        self.steps = 0  # joint targets tracked

    def reset(self) -> Any:
        # Reconfigure on reset: SAPIEN's contact buffer still holds the previous episode's last
        # step, and contact-based observations (PickCube's is_grasped) would otherwise depend on
        # which seed this worker converted before. Rebuilding the scene (~0.15 s) makes obs[0]
        # what a fresh environment gives, so the data do not depend on the number of workers.
        obs, info = self.conv_env.reset(seed=self.seed, options=dict(reconfigure=True))
        env = self.conv_env.unwrapped
        self.ctrl = env.agent.controller
        self.obs_l, self.act_l = [_to_np(obs)], list[np.ndarray]()
        self.state_l, self.succ_l = [_to_np(env.get_state_dict())], list[bool]()
        # Contact-based predicates read SAPIEN's contact buffer, which at reset still holds the
        # last step of the previous episode; nothing holds before the first step: flags[0] False.
        self.flag_l = [dict.fromkeys(self.task.predicates, False)]
        self.noise = np.random.default_rng([self.seed, 0xDA27]) if self.demo_noise > 0 else None
        self.grip0: np.ndarray | None = None
        self.steps = 0
        return obs, info

    def track(self, ori: np.ndarray) -> tuple[Any, Any, Any, Any, dict]:
        """Steer to joint target `ori` (one step, two where the delta is clipped); the last
        step's (obs, reward, terminated, truncated, info)."""
        import torch
        from mani_skill.trajectory.utils.actions.conversion import qpos_to_pd_joint_delta_pos

        ctrl, task, env = self.ctrl, self.task, self.conv_env.unwrapped
        target = ctrl.to_action_dict(ori)  # CombinedController: {"arm": ..., "gripper": ...}
        out_dict = dict(target)
        if self.grip0 is None:
            self.grip0 = np.asarray(target["gripper"])
        if self.noise_until == GRIPPER_PHASE and not np.array_equal(target["gripper"], self.grip0):
            self.noise = None  # the plan moves the fingers: clean from here on
        self.steps += 1
        for _ in range(2):
            arm = qpos_to_pd_joint_delta_pos(ctrl.controllers["arm"], target["arm"])
            clipped = np.max(np.abs(arm)) > 1 + 1e-3
            out_dict["arm"] = np.clip(arm, -1, 1)
            action = ctrl.from_action_dict({k: torch.as_tensor(v) for k, v in out_dict.items()})
            executed = action
            until = self.noise_until
            if self.noise is not None and until in task.predicates and self.flag_l[-1][until]:
                self.noise = None  # the noisy phase is over: clean from the step after it held
            if self.noise is not None:
                noise = self.noise.normal(0, self.demo_noise, arm.shape)
                noisy = out_dict | {"arm": np.clip(out_dict["arm"] + noise, -1, 1)}
                executed = ctrl.from_action_dict({k: torch.as_tensor(v) for k, v in noisy.items()})
            step = self.conv_env.step(executed)
            obs, info = step[0], step[4]
            self.act_l.append(np.asarray(action.cpu(), dtype=np.float32).reshape(-1))
            self.obs_l.append(_to_np(obs))
            self.state_l.append(_to_np(env.get_state_dict()))
            self.flag_l.append(task.flags(env, info))
            self.succ_l.append(bool(_to_np(info["success"])))
            if not clipped:
                break
        return step

    def attempt(self) -> Attempt:
        """The recorded episode, or "convert_failed" where it does not end in success."""
        if not self.succ_l or not self.succ_l[-1]:
            return Attempt(self.seed, "convert_failed")
        ep = Episode(
            seed=self.seed,
            obs=np.stack(self.obs_l).astype(np.float32),
            actions=np.stack(self.act_l),
            flags={k: np.array([f[k] for f in self.flag_l]) for k in self.task.predicates},
            env_states=_stack(self.state_l),
            success=np.array(self.succ_l),
            plan_steps=self.steps,
        )
        return Attempt(self.seed, "ok", ep)


def _convert(
    task: Task,
    conv_env: Any,
    targets: list[np.ndarray],
    seed: int,
    demo_noise: float,
    noise_until: str | None = None,
) -> Attempt:
    """Replay the planner's joint `targets` in the task's control mode (`conv_env`), recording
    observations, actions, env states, flags and success in this one pass (run_seed)."""
    tracker = _Tracker(task, conv_env, seed, demo_noise, noise_until)
    tracker.reset()
    for ori in targets:
        tracker.track(ori)
    return tracker.attempt()


class _SolverView:
    """The conversion env's unwrapped env as the solver sees it: its control mode the solver's
    (pd_joint_pos), everything else the env's own (scene, agent, actors, goal)."""

    def __init__(self, env: Any, control_mode: str):
        self._env, self.control_mode = env, control_mode

    def __getattr__(self, name: str) -> Any:
        return getattr(self._env, name)


class _ClosedLoop:
    """The env a solver runs in for a closed-loop expert (run_seed `closed_loop`): its joint
    targets go to a `_Tracker` at once, so each segment is planned from where the (noisy)
    episode actually is, objects included, and the solver's own refinements (PegInsertion's
    re-alignment to the peg's pose) see the perturbed state."""

    def __init__(self, tracker: _Tracker, control_mode: str):
        self._tracker = tracker
        self.unwrapped = _SolverView(tracker.conv_env.unwrapped, control_mode)

    def reset(self, seed: int | None = None, options: dict | None = None) -> Any:
        return self._tracker.reset()

    def step(self, action: Any) -> Any:
        return self._tracker.track(np.asarray(action, dtype=np.float32))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._tracker.conv_env, name)


def _closed_loop(
    task: Task, seed: int, split: str, demo_noise: float, noise_until: str | None
) -> Attempt:
    """Run the task's solver in the conversion env itself (see _ClosedLoop), recording the
    episode as `_convert` does; "plan_failed" where the solver gives up."""
    tracker = _Tracker(task, _envs(task, split)[1], seed, demo_noise, noise_until)
    res = _solve(task, _ClosedLoop(tracker, task.solver_control_mode), seed)
    if res == -1:
        return Attempt(seed, "plan_failed")
    return tracker.attempt()


def _run_seed_star(args: tuple[str, int, str, bool, float]) -> Attempt:
    return run_seed(*args)


# ---------------------------------------------------------------------------------------------
# Parent side


def _attempts(
    task: Task,
    workers: int,
    batch: int,
    split: str = "seen",
    reset_only: bool = False,
    seeds: Iterable[int] | None = None,
) -> Iterator[Attempt]:
    """Yield attempts over `seeds` (default: the split's seed range) in order, as they finish.

    Simulator workers ignore SIGINT (the parent decides; a Ctrl-C reaches the whole process
    group) and are terminated by the pool when the parent unwinds, so an interrupt prints no
    worker traceback."""
    seeds = task.seed_range(split) if seeds is None else seeds
    if workers <= 1:
        for s in seeds:
            yield run_seed(task.name, s, split, reset_only, task.demo_noise)
        return
    ctx = mp.get_context("spawn")  # fork hangs with sapien/vulkan
    todo = iter(seeds)
    with ctx.Pool(workers, initializer=_worker_init) as pool:
        while chunk := list(itertools.islice(todo, batch)):
            yield from pool.imap(
                _run_seed_star, [(task.name, s, split, reset_only, task.demo_noise) for s in chunk]
            )


def _worker_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


class AttemptCache:
    """Finished attempts of a generation that has not written its set yet (`<demos
    folder>/.partial-<demo_version>/<seed>.pkl`, each written atomically), so an interrupted
    `bench demos --num 20` that had made 16 makes only the rest on the next call. Seeds are keyed
    by the task's recipe (solver version, demo noise), not by the count: any set size reuses
    them. Removed once the set is written."""

    def __init__(self, task: Task, workdir: Path):
        self.dir = demo_path(task, 0, workdir).parent / f".partial-{task.demo_version}"

    def load(self) -> dict[int, Attempt]:
        out: dict[int, Attempt] = {}
        for f in self.dir.glob("*.pkl") if self.dir.is_dir() else ():
            try:
                a = pickle.loads(f.read_bytes())
            except Exception:  # an unreadable entry is only recomputed
                continue
            if isinstance(a, Attempt) and f.stem == str(a.seed):
                out[a.seed] = a
        return out

    def save(self, a: Attempt) -> None:
        with atomic_path(self.dir / f"{a.seed}.pkl") as tmp:
            tmp.write_bytes(pickle.dumps(a, protocol=pickle.HIGHEST_PROTOCOL))

    def kept(self) -> str:
        """What an interrupt keeps: '16 finished demos (3 failed seeds) kept in DIR; ...'."""
        done = self.load()
        ok = sum(a.episode is not None for a in done.values())
        if not done:
            return "no demo had finished; nothing was written"
        return (
            f"{ok} finished demos ({len(done) - ok} failed seeds) kept in {self.dir}; "
            "the next call reuses them"
        )

    def clear(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


@dataclass
class Generated:
    """What `generate` returns: the kept episodes, seeds attempted, pinned seeds that failed."""

    episodes: list[Episode]
    attempted: int
    failed: list[int]


def _cached_attempts(
    task: Task, seeds: Sequence[int], workers: int, batch: int, cache: AttemptCache | None
) -> Iterator[Attempt]:
    """`_attempts` over `seeds` in order, the cache's attempts taken from it (and new ones saved)."""
    done = cache.load() if cache is not None else {}
    fresh = _attempts(task, workers, batch, seeds=(s for s in seeds if s not in done))
    for s in seeds:
        if s in done:
            yield done[s]
            continue
        a = next(fresh)
        if cache is not None:
            cache.save(a)
        yield a


def _collect(
    task: Task,
    seeds: Sequence[int],
    want: int,
    workers: int,
    out: Generated,
    bar: Any,
    cache: AttemptCache | None = None,
) -> None:
    """Append to `out` the episodes of `seeds` (in order) until `want` succeeded; a seed that
    fails is added to `out.failed` (pinned seeds are tried exactly once each)."""
    found = 0
    batch = max(4 * workers, min(16, want))
    for a in _cached_attempts(task, seeds, workers, batch, cache):
        out.attempted += 1
        if a.episode is not None:
            out.episodes.append(a.episode)
            found += 1
            bar.update(1)
        else:
            out.failed.append(a.seed)
        bar.set_postfix(failed=len(out.failed), attempted=out.attempted)
        if found >= want:
            break


def generate(
    task: Task,
    num: int,
    workers: int = 1,
    progress: bool = True,
    pin: Pin | None = None,
    cache: AttemptCache | None = None,
) -> Generated:
    """The first `num` seeds whose plan and conversion succeed; with a `pin`, its seeds (each
    tried once: one that fails is reported, not replaced), then `pin.extra` searched after them.
    `cache`: attempts finished by an interrupted call are reused, new ones saved there.

    `failed` lists the pinned seeds that failed (unpinned failures are only skipped)."""
    out = Generated([], 0, [])
    kept = cache.kept if cache is not None else ""
    bar = progress_bar(num, f"demos {task.name}", progress, unit="demo", kept=kept)
    try:
        if pin and pin.seeds:
            _collect(task, pin.seeds, len(pin.seeds), workers, out, bar, cache)
        extra = pin.extra if pin else num
        if extra:
            rng = task.seed_range("seen")
            start = max(max(pin.seeds, default=-1) + 1 if pin else 0, rng.start)
            searched = Generated([], 0, [])
            _collect(task, range(start, rng.stop), extra, workers, searched, bar, cache)
            out.episodes += searched.episodes
            out.attempted += searched.attempted
    finally:
        bar.close()
    return out


def _write_group(g: Any, d: dict[str, Any]) -> None:
    for k, v in d.items():
        if isinstance(v, dict):
            _write_group(g.create_group(k), v)
        else:
            g.create_dataset(k, data=v)


def write_demos(
    path: Path,
    task: Task,
    episodes: list[Episode],
    meta: dict[str, Any],
    pin: Pin | None = None,
    failed: Sequence[int] = (),
) -> None:
    """Write `.h5` + `.json` in ManiSkill's trajectory format, atomically (h5 first, json last).

    The `.json` carries the set's identity (`bench_identity`, see `identity`).
    """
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
        "bench_identity": identity(
            {ep.seed: traj_hash(ep.seed, ep.obs, ep.actions, ep.flags) for ep in episodes},
            pin,
            list(failed),
        ),
        "episodes": json_eps,
    }
    with atomic_path(path.with_suffix(".json")) as tmp:
        tmp.write_text(json.dumps(doc, indent=1))


def write_prefix(
    src: Path,
    dst: Path,
    seeds: Sequence[int],
    meta: dict[str, Any],
    pin: Pin | None = None,
    failed: Sequence[int] = (),
) -> None:
    """The episodes of `seeds` from a larger set as a set of its own, without simulating.

    Sets keep seeds in increasing order, so a smaller set *is* a larger one's prefix (nested
    training sets, as the paper's Table 6 needs), or, where a manifest pins the seeds, the
    larger set's episodes of the pinned seeds (`select_seeds`); copied atomically, and the
    identity keeps the generating machine's versions.
    """
    import h5py

    doc = json.loads(src.with_suffix(".json").read_text())
    by_seed = {int(ep["episode_seed"]): ep for ep in doc["episodes"]}
    episodes = [by_seed[s] for s in seeds]
    hashes = {}
    with atomic_path(dst) as tmp:
        with h5py.File(src, "r") as f, h5py.File(tmp, "w") as g:
            for ep in episodes:
                grp = f[f"traj_{ep['episode_id']}"]
                f.copy(grp, g)
                flags = {k: v[()] for k, v in grp["flags"].items()} if "flags" in grp else {}
                hashes[int(ep["episode_seed"])] = traj_hash(
                    ep["episode_seed"], grp["obs"][()], grp["actions"][()], flags
                )
    unrecorded = dict.fromkeys(("mani_skill", "sapien", "mplib", "sim_backend"), "unrecorded")
    versions = (doc.get("bench_identity") or {}).get("generator", unrecorded)
    doc = doc | {
        "bench": meta,
        "bench_identity": identity(hashes, pin, list(failed), versions),
        "episodes": episodes,
    }
    atomic_write_text(dst.with_suffix(".json"), json.dumps(doc, indent=1))


def read_meta(path: Path) -> dict[str, Any] | None:
    j = path.with_suffix(".json")
    if not (path.exists() and j.exists()):
        return None
    try:
        return json.loads(j.read_text()).get("bench")
    except (OSError, json.JSONDecodeError):
        return None


def set_seeds(path: Path) -> list[int]:
    """The episode seeds of a set, from its `.json` (increasing)."""
    doc = json.loads(path.with_suffix(".json").read_text())
    return sorted(int(ep["episode_seed"]) for ep in doc["episodes"])


def _from_existing(
    task: Task, num: int, workdir: Path, pin: Pin | None, meta: dict[str, Any]
) -> tuple[Path, list[int]] | None:
    """Reuse the set for `num`, or cut it from a larger one; returns (path, missing) or None.

    A set is reused only if it holds exactly the seeds the pin (or, without one, the seed
    search) asks for; a pinned seed it lacks must have failed when it was made (select_seeds).
    """
    path = demo_path(task, num, workdir)
    if read_meta(path) == meta:
        ident = read_identity(path)
        sel = select_seeds(set_seeds(path), ident.get("failed_seeds", []), pin, num)
        if sel is not None and sel[0] == set_seeds(path):
            return path, sel[1]
    for big in existing_demo_sets(task, workdir):
        big_meta = read_meta(big) or {}
        if (
            big == path
            or big_meta.get("num", 0) <= num
            or big_meta != demo_meta(task, big_meta["num"])
        ):
            continue
        have, ident = set_seeds(big), read_identity(big)
        sel = select_seeds(have, ident.get("failed_seeds", []), pin, num)
        if sel is not None:
            write_prefix(big, path, sel[0], meta, pin, sel[1])  # nested sets: no simulation
            return path, sel[1]
    return None


def ensure_demos(
    task: Task,
    num: int,
    workdir: Path,
    workers: int = 1,
    progress: bool = True,
    force: bool = False,
    strict: bool = False,
) -> DemoSetInfo:
    """Reuse the demo set for (task, control mode, num, solver version), cut it from a larger
    one, or generate it; with a seed manifest for (task, num), from the manifest's seeds.

    A pinned seed that fails here is named in a warning and left out (the set keeps fewer
    demos); with `strict` that is a BenchError instead, and nothing is written.
    """
    if num <= 0:
        raise BenchError(f"--num must be a positive number of demonstrations, got {num}")
    if workers <= 0:
        raise BenchError(f"--workers must be positive, got {workers}")
    pin, meta, t0 = pin_for(task, num), demo_meta(task, num), time.perf_counter()
    found = None if force else _from_existing(task, num, workdir, pin, meta)
    if found is not None:
        path, missing = found
        _check_missing(task, pin, missing, strict)
        n = len(set_seeds(path))
        return DemoSetInfo(path, n, 0, time.perf_counter() - t0, True, pin, missing)
    cache = AttemptCache(task, workdir)
    if force:
        cache.clear()
    gen = generate(task, num, workers, progress, pin, cache)
    want = num - len(gen.failed) if pin else num
    if len(gen.episodes) < want:
        raise BenchError(f"{task.name}: only {len(gen.episodes)} of {num} demonstrations succeeded")
    _check_missing(task, pin, gen.failed, strict)
    path = demo_path(task, num, workdir)
    write_demos(path, task, gen.episodes, meta, pin, gen.failed)
    cache.clear()
    secs = time.perf_counter() - t0
    return DemoSetInfo(path, len(gen.episodes), gen.attempted, secs, False, pin, gen.failed)


def _check_missing(task: Task, pin: Pin | None, missing: list[int], strict: bool) -> None:
    """Pinned seeds that fail here: a warning naming them, or (strict) a BenchError."""
    if pin is None or not missing:
        return
    msg = missing_warning(task, pin, missing)
    if strict:
        raise BenchError(msg.removeprefix("warning: ") + " (--strict)")
    warn(msg + " (--strict stops instead; --demos PATH uses a shared reference file)")


def default_workers() -> int:
    """Simulator processes when --workers is not given: the CPU count, at most 2."""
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
    (the solver check costs a plan per seed); where `reports/reference/eval_seeds/` pins the
    list (bench.manifest), its first `n` seeds are used instead of drawing them. Returns (seeds,
    counts of each attempt status; `{"pinned": n}` for a pinned list).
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
    pinned = pinned_eval_seeds(task, split, seed_filter, n)
    if pinned is not None:
        return pinned, {"pinned": n}
    seeds: list[int] = []
    status: dict[str, int] = {}
    bar = progress_bar(n, f"{split} seeds {task.name} ({seed_filter})", progress)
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


# ---------------------------------------------------------------------------------------------
# Shared files and the identity a run records


def check_demo_file(path: Path, task: Task, env_states: bool = False) -> list[Trajectory]:
    """Load a ManiSkill-format demo file made elsewhere (`--demos PATH`) for `task`.

    BenchError (one line) when it is unreadable or truncated, its `.json` does not describe its
    `.h5`, or it is for another task, control mode or observation, or lacks the task's
    ground-truth flags (HIS needs them; `bench demos` writes them).
    """
    from bench.data import load_demos

    path = Path(path)
    if path.suffix != ".h5":
        raise BenchError(f"--demos {path}: expected the .h5 of a ManiSkill trajectory file")
    trajs = load_demos(path, env_states=env_states)
    doc = json.loads(path.with_suffix(".json").read_text())
    env_info = doc.get("env_info") or {}
    named = (doc.get("bench") or {}).get("task") or env_info.get("env_id", "?")
    try:
        other = get_task(named).name
    except BenchError:
        other = named
    if other != task.name:
        raise BenchError(f"--demos {path}: demonstrations of {named}, not {task.name}")
    mode = (env_info.get("env_kwargs") or {}).get("control_mode")
    if mode != task.control_mode:
        raise BenchError(
            f"--demos {path}: control mode {mode}, {task.name} needs {task.control_mode}"
        )
    if not trajs:
        raise BenchError(f"--demos {path}: no episodes")
    for t in trajs:
        if t.obs.shape[1] != task.obs_dim or set(task.predicates) - set(t.flags):
            raise BenchError(
                f"--demos {path}: episode seed {t.seed} has {t.obs.shape[1]} observation dims "
                f"(task: {task.obs_dim}) and flags {sorted(t.flags)} (task: {sorted(task.predicates)})"
            )
    return trajs


def copy_set(src: Path, dst: Path) -> Path:
    """Copy a set's `.h5` and `.json` to `dst` (`bench demos --out`), each atomically."""
    import shutil

    dst = Path(dst)
    if dst.suffix != ".h5":
        raise BenchError(f"--out {dst}: name the .h5 file to write (its .json goes beside it)")
    for s, d in ((src, dst), (src.with_suffix(".json"), dst.with_suffix(".json"))):
        with atomic_path(d) as tmp:
            shutil.copyfile(s, tmp)
    return dst


@dataclass
class SetIdentity:
    """A demo set as a run records it (tags, metrics, the `demos.json` artifact)."""

    name: str  # "<Task>-n<N>" for the workdir's sets, the file name for --demos
    path: Path
    hashes: dict[int, str]  # seed -> bench.data.traj_hash (full observation)
    generator: dict[str, str]  # versions and backend of the machine that simulated it
    match: Match | None  # against the manifest pinning (task, N), if any

    def tags(self) -> dict[str, str]:
        m = self.match
        return {
            "demo_set": self.name,
            "demo_set_hash": set_hash(self.hashes),
            "demo_seeds": seed_ranges(list(self.hashes)),
            "demo_format_version": str(FORMAT_VERSION),
            "demo_file": str(self.path),
            "demo_manifest": m.manifest if m else "",
            "demo_manifest_match": f"{m.exact}/{m.pinned}" if m else "",
            "demo_missing_seeds": seed_ranges(m.missing) if m else "",
            **{f"demo_gen.{k}": v for k, v in self.generator.items()},
            **{f"sim.{k}": v for k, v in sim_versions().items()},
        }

    def metrics(self) -> dict[str, float]:
        m = self.match
        return {"demos/manifest_exact": m.exact, "demos/manifest_pinned": m.pinned} if m else {}

    def to_json(self) -> dict[str, Any]:
        return {"tags": self.tags(), "hashes": {str(s): h for s, h in sorted(self.hashes.items())}}


def describe_set(task: Task, path: Path, trajs: list[Trajectory]) -> SetIdentity:
    """The identity of the set in `path` (trajectories with the full observation), compared
    with the manifest for the count it was made for (`bench.num`, else its size)."""
    doc = json.loads(path.with_suffix(".json").read_text())
    meta, ident = doc.get("bench") or {}, doc.get("bench_identity") or {}
    num = int(meta.get("num") or len(trajs))
    hashes = traj_hashes(trajs)
    pin = pin_for(task, num)
    unrecorded = dict.fromkeys(("mani_skill", "sapien", "mplib", "sim_backend"), "unrecorded")
    return SetIdentity(
        f"{task.name}-n{num}" if meta.get("num") else path.name,
        path,
        hashes,
        ident.get("generator", unrecorded),
        compare(hashes, pin) if pin else None,
    )
