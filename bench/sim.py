"""Creating ManiSkill environments on this machine (CPU lavapipe or CUDA)."""

from __future__ import annotations

import functools
import importlib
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
    """A single (CPU) ManiSkill env for `task`; Vulkan failures become one clear BenchError."""
    import gymnasium as gym

    import_task_env(task)
    kw: dict[str, Any] = {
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
