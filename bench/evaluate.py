"""Policy evaluation in ManiSkill: seen and unseen seeds, parallel simulator processes.

`evaluate(policy, task, seeds, num_workers)` runs every episode for exactly the task's horizon
(terminations ignored), records `success_once` (success at any step: the paper's metric) and
`success_at_end`, and returns per-episode records. It logs nothing itself.

Simulators run in `num_workers` processes (gymnasium `AsyncVectorEnv`, `spawn` context — fork hangs
with SAPIEN); the policy runs once per step for all environments in the parent (batched inference).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from bench.metrics import wilson
from bench.tasks import Task, get_task


class BatchPolicy(Protocol):
    def reset(self, num_envs: int) -> None: ...
    def act(self, obs: np.ndarray) -> np.ndarray: ...  # (B, S) -> (B, A)


class RandomPolicy:
    """Uniform random actions in [-1, 1] (the throughput baseline)."""

    def __init__(self, action_dim: int, seed: int = 0):
        self.action_dim, self.rng = action_dim, np.random.default_rng(seed)

    def reset(self, num_envs: int) -> None:
        self.n = num_envs

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1, 1, size=(len(obs), self.action_dim)).astype(np.float32)


@dataclass
class SplitResult:
    split: str
    seeds: list[int]
    success_once: np.ndarray  # (N,) bool
    success_at_end: np.ndarray  # (N,) bool
    first_success_step: np.ndarray  # (N,) int, -1 if never

    @property
    def n(self) -> int:
        return len(self.seeds)

    @property
    def rate(self) -> float:
        return float(self.success_once.mean()) if self.n else float("nan")

    @property
    def ci(self) -> tuple[float, float]:
        return wilson(int(self.success_once.sum()), self.n)


@dataclass
class EvalResult:
    task: str
    horizon: int
    splits: dict[str, SplitResult] = field(default_factory=dict)
    env_steps: int = 0
    seconds: float = 0.0

    @property
    def steps_per_s(self) -> float:
        return self.env_steps / self.seconds if self.seconds else float("nan")

    def metrics(self) -> dict[str, float]:
        """Flat metrics in the tracking module's naming contract."""
        m: dict[str, float] = {}
        for s, r in self.splits.items():
            lo, hi = r.ci
            m |= {
                f"success_once/{s}": r.rate,
                f"success_once/{s}_ci_low": lo,
                f"success_once/{s}_ci_high": hi,
                f"success_at_end/{s}": float(r.success_at_end.mean()) if r.n else float("nan"),
                f"episodes/{s}": r.n,
            }
        m["eval/env_steps_per_s"] = self.steps_per_s
        return m

    def episodes_csv(self) -> str:
        rows = ["split,seed,success_once,success_at_end,first_success_step,steps"]
        for s, r in self.splits.items():
            for i, seed in enumerate(r.seeds):
                rows.append(
                    f"{s},{seed},{int(r.success_once[i])},{int(r.success_at_end[i])},{int(r.first_success_step[i])},{self.horizon}"
                )
        return "\n".join(rows) + "\n"


def _make_worker_env(task_name: str, split: str) -> Any:
    """Runs inside a worker process: one CPU env, numpy in/out, terminations ignored."""
    import torch

    torch.set_num_threads(1)
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    from bench.sim import make_env

    task = get_task(task_name)
    return CPUGymWrapper(make_env(task, split=split), ignore_terminations=True)


def _vector_env(task: Task, split: str, n_env: int) -> Any:
    import gymnasium as gym

    fns = [functools.partial(_make_worker_env, task.name, split) for _ in range(n_env)]
    return gym.vector.AsyncVectorEnv(fns, context="spawn", shared_memory=False)


def _run_split(policy: BatchPolicy, task: Task, venv: Any, split: str, seeds: Sequence[int], progress: Any) -> tuple[SplitResult, int]:
    n_env = venv.num_envs
    once = np.zeros(len(seeds), bool)
    at_end = np.zeros(len(seeds), bool)
    first = np.full(len(seeds), -1)
    steps = 0
    for w0 in range(0, len(seeds), n_env):
        wave = list(seeds[w0 : w0 + n_env])
        live = len(wave)
        wave += [wave[-1]] * (n_env - live)  # pad the last wave; padded results are dropped
        obs, _ = venv.reset(seed=wave)
        policy.reset(n_env)
        succ = np.zeros(n_env, bool)
        fst = np.full(n_env, -1)
        info: dict = {}
        for t in range(task.horizon):
            action = policy.act(np.asarray(obs, np.float32))
            obs, _, _, _, info = venv.step(action)
            s = np.asarray(info["success"], bool)
            fst[(fst < 0) & s] = t + 1
            succ |= s
            steps += live
        once[w0 : w0 + live] = succ[:live]
        at_end[w0 : w0 + live] = np.asarray(info["success"], bool)[:live]
        first[w0 : w0 + live] = fst[:live]
        if progress is not None:
            progress.update(live)
    return SplitResult(split, list(seeds), once, at_end, first), steps


def evaluate(
    policy: BatchPolicy,
    task: Task,
    seeds: Mapping[str, Sequence[int]],
    num_workers: int = 2,
    progress: bool = True,
) -> EvalResult:
    """Roll `policy` out on every seed of every split; returns per-episode records."""
    from tqdm import tqdm

    res = EvalResult(task=task.name, horizon=task.horizon)
    total = sum(len(v) for v in seeds.values())
    bar = tqdm(total=total, desc=f"eval {task.name}", unit="ep", disable=not progress)
    n_env = max(1, min(num_workers, max((len(v) for v in seeds.values()), default=1)))
    venvs: dict[str, Any] = {}  # one set of worker processes per distinct env configuration
    t0 = time.perf_counter()
    try:
        for split, split_seeds in seeds.items():
            if not split_seeds:
                continue
            key = repr(sorted(task.split_env_kwargs.get(split, {}).items()))
            if key not in venvs:
                venvs[key] = _vector_env(task, split, n_env)
            bar.set_postfix(split=split)
            res.splits[split], steps = _run_split(policy, task, venvs[key], split, split_seeds, bar)
            res.env_steps += steps
    finally:
        for v in venvs.values():
            v.close()
    res.seconds = time.perf_counter() - t0
    bar.close()
    return res


def eval_seeds(task: Task, demo_seeds: Sequence[int], episodes_seen: int, episodes_unseen: int) -> dict[str, list[int]]:
    """Seen = the training demos' own seeds (cycled if fewer); unseen = the task's disjoint range.

    Splits other than seen/unseen (e.g. TurnFaucet's unseen object types) use unseen seeds too.
    """
    seen = [int(demo_seeds[i % len(demo_seeds)]) for i in range(episodes_seen)] if demo_seeds else []
    out = {"seen": seen}
    for split in task.splits:
        if split != "seen":
            out[split] = task.unseen_seeds(episodes_unseen)
    return out
