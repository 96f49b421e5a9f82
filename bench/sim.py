"""Creating ManiSkill environments on this machine (CPU lavapipe or CUDA)."""

from __future__ import annotations

import functools
import importlib
import math
import os
from typing import Any

from bench.errors import BenchError
from bench.tasks import Task


@functools.cache
def has_cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except Exception:
        return False


def backend_kwargs() -> dict[str, Any]:
    """Simulation/render backends: CPU physics + CPU (lavapipe) rendering without CUDA."""
    if has_cuda():
        return {"sim_backend": os.environ.get("BENCH_SIM_BACKEND", "auto")}
    return {"sim_backend": "cpu", "render_backend": "cpu"}


def import_task_env(task: Task) -> None:
    """Register ManiSkill's envs (and the task's custom env module, if any) in this process."""
    import mani_skill.envs  # noqa: F401

    if task.env_module:
        importlib.import_module(task.env_module)


_VULKAN_HINT = (
    "no usable Vulkan driver found (ManiSkill3 needs one even for state-only simulation); "
    "run `make setup` (installs Mesa >= 24 lavapipe on Debian) or install Mesa >= 24 / an NVIDIA driver"
)


def make_env(
    task: Task,
    *,
    control_mode: str | None = None,
    obs_mode: str | None = None,
    split: str = "seen",
    max_episode_steps: int | None = None,
    **kwargs: Any,
) -> Any:
    """A single (CPU) ManiSkill env for `task`; Vulkan failures become one clear BenchError.

    No reward is computed (`reward_mode="none"` unless a caller asks for one): nothing here
    reads it, and ManiSkill's dense rewards cost more than the physics on some tasks (cProfile of
    two PegInsertion demo attempts: 30 of 61 s in `compute_dense_reward`). Observations, states
    and `info` do not depend on it.
    """
    import gymnasium as gym

    import_task_env(task)
    kw: dict[str, Any] = {
        "reward_mode": "none",
        "obs_mode": obs_mode or task.obs_mode,
        "control_mode": control_mode or task.control_mode,
        "max_episode_steps": max_episode_steps or task.horizon,
        **backend_kwargs(),
        **task.env_kwargs,
        **task.split_env_kwargs.get(split, {}),
        **kwargs,
    }
    try:
        return gym.make(task.env_id, **kw)
    except RuntimeError as e:
        msg = str(e)
        if "vulkan" in msg.lower() or "physical device" in msg.lower() or "render" in msg.lower():
            raise BenchError(_VULKAN_HINT) from None
        raise


def flat_layout(state: dict) -> tuple[tuple[str, int], ...]:
    """(name, size) of every leaf of a batched ManiSkill state-observation dict, in the order
    ManiSkill's `flatten_state_dict` concatenates them (depth first, insertion order)."""
    out: list[tuple[str, int]] = []
    for k, v in state.items():
        if isinstance(v, dict):
            out += flat_layout(v)
        else:
            out.append((k, int(math.prod(v.shape[1:])) if v.ndim > 1 else 1))  # (N, ...) or (N,)
    return tuple(out)


def read_obs_layout(task: Task) -> tuple[tuple[str, int], ...]:
    """The task's flat `state` observation as (name, size) entries, read from the simulator:
    the unflattened observation at reset, checked against the width of the flat one.

    BenchError when the observation is not a flattened state dict (then the task entry must
    declare `obs_layout` itself)."""
    env = make_env(task)
    try:
        obs, _ = env.reset(seed=0)
        state = env.unwrapped.get_obs(unflattened=True)
    finally:
        env.close()
    layout = flat_layout(state) if isinstance(state, dict) else ()
    width = -1 if isinstance(obs, dict) else int(obs.shape[-1])  # (N, S) when flattened
    if sum(n for _, n in layout) != width:
        raise BenchError(
            f"task {task.name}: the observation layout cannot be read from {task.env_id} "
            f"(obs_mode {task.obs_mode}: not a flattened state dict); declare obs_layout in "
            "bench/tasks.py"
        )
    return layout
