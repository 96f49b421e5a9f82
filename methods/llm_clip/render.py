"""Frames of a demonstration, rendered from its stored simulator states.

A demonstration keeps ManiSkill's `env_states` (nested dict of (T+1, D) arrays, or a flat
(T+1, E) array). One env per renderer (created on first use, a few seconds on the CPU backend)
is reset with the episode's seed, then each requested state is restored with
`set_state_dict` and the named camera is rendered. No other information is read.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from bench.errors import BenchError
from bench.tasks import Task
from bench.types import Trajectory


def state_at(states: Any, t: int) -> Any:
    """The simulator state of observation t from a nested dict (or flat array) of (T+1, ...) arrays."""
    if isinstance(states, dict):
        return {k: state_at(v, t) for k, v in states.items()}
    return np.asarray(states[t])


def num_states(states: Any) -> int:
    while isinstance(states, dict):
        states = next(iter(states.values()))
    return len(states)


class FrameRenderer:
    """Renders (F, H, W, 3) uint8 frames of one camera at the given observation indices."""

    def __init__(self, task: Task, camera: str = "base_camera", resolution: int = 128) -> None:
        self.task, self.camera, self.resolution = task, camera, resolution
        self._env: Any = None

    @property
    def env(self) -> Any:
        if self._env is None:
            import torch

            from bench.sim import make_env

            torch.set_num_threads(1)
            size = {"width": self.resolution, "height": self.resolution}
            self._env = make_env(self.task, obs_mode="rgb", sensor_configs=size)
        return self._env

    def render(self, traj: Trajectory, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        states = traj.env_states
        if states is None:
            raise BenchError(
                f"llm_clip renders frames from stored env states; trajectory {traj.seed} has none "
                "(load demos with env_states=True)"
            )
        if num_states(states) != traj.num_obs:
            raise BenchError(
                f"trajectory {traj.seed}: {num_states(states)} env states for {traj.num_obs} observations"
            )
        env = self.env.unwrapped
        self.env.reset(seed=int(traj.seed))
        frames = []
        for t in indices:
            s = state_at(states, int(t))
            if isinstance(s, dict):
                env.set_state_dict(_to_torch(s))
            else:
                env.set_state(_to_torch(s)[None])
            frames.append(self._capture(env))
        return np.stack(frames)  # (F, H, W, 3)

    def _capture(self, env: Any) -> np.ndarray:
        """Render only the chosen camera (ManiSkill's get_obs would render every sensor)."""
        cams = env.scene.sensors
        if self.camera not in cams:
            names = ", ".join(cams)
            raise BenchError(
                f"llm_clip: no camera {self.camera!r} in {self.task.name}; cameras: {names}"
            )
        for obj in getattr(env, "_hidden_objects", []):  # goal markers etc., hidden as in get_obs
            obj.hide_visual()
        env.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        cam = cams[self.camera]
        cam.capture()
        rgb = cam.get_obs(rgb=True, depth=False, position=False, segmentation=False)["rgb"]
        return np.asarray(rgb[0].cpu().numpy(), dtype=np.uint8)  # (H, W, 3)

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


def _to_torch(s: Any) -> Any:
    import torch

    if isinstance(s, dict):
        return {k: _to_torch(v) for k, v in s.items()}
    return torch.as_tensor(np.asarray(s))
