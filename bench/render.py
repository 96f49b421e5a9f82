"""Frames of stored simulator states: one renderer for the labellers that look and for figures.

A demonstration keeps ManiSkill's `env_states` (a nested dict of (T+1, D) arrays, or a flat
(T+1, E) array). A `StateRenderer` owns one env (created on first use, a few seconds on the CPU
backend), resets it with the episode's seed, restores each requested state with
`set_state_dict` and captures one camera. Nothing else about the trajectory is read.

Two kinds of camera:

- a sensor camera (`camera="base_camera"`): what an agent would see; goal markers and other
  `_hidden_objects` are hidden, exactly as in ManiSkill's `get_obs` (llm_clip scores these);
- the human render camera (`camera=HUMAN_CAMERA`): ManiSkill's camera for videos, with goal
  markers shown as in ManiSkill's `render()`; `view` (a task's `figure_view`) places it and
  crops its image to the workspace. `figure_renderer(task)` is the reports' choice.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from bench.errors import BenchError
from bench.tasks import CameraView, Task
from bench.types import Trajectory

HUMAN_CAMERA = "render_camera"  # ManiSkill's name for the human render camera
FIGURE_RESOLUTION = 256  # px, the key-state frame strips' frames


def state_at(states: Any, t: int) -> Any:
    """The simulator state of observation t from a nested dict (or flat array) of (T+1, ...) arrays."""
    if isinstance(states, dict):
        return {k: state_at(v, t) for k, v in states.items()}
    return np.asarray(states[t])


def num_states(states: Any) -> int:
    while isinstance(states, dict):
        states = next(iter(states.values()))
    return len(states)


def render_size(resolution: int, view: CameraView | None) -> int:
    """Square size to render so that the view's crop keeps `resolution` pixels."""
    size = view.crop[2] if view is not None else 1.0
    return math.ceil(resolution / size - 1e-9)


def crop_box(resolution: int, view: CameraView | None) -> tuple[slice, slice]:
    """(rows, columns) of the rendered image that the view keeps: `resolution` px square."""
    if view is None:
        return slice(0, resolution), slice(0, resolution)
    full = render_size(resolution, view)
    left, top, _ = view.crop
    x0 = min(round(left * full), full - resolution)
    y0 = min(round(top * full), full - resolution)
    return slice(y0, y0 + resolution), slice(x0, x0 + resolution)


class StateRenderer:
    """Renders (F, H, W, 3) uint8 frames of one camera at the given observation indices."""

    def __init__(
        self,
        task: Task,
        camera: str = "base_camera",
        resolution: int = 128,
        view: CameraView | None = None,
    ) -> None:
        if view is not None and camera != HUMAN_CAMERA:
            raise BenchError(f"a camera view places the human render camera, not {camera!r}")
        self.task, self.camera, self.resolution, self.view = task, camera, resolution, view
        self._env: Any = None

    @property
    def human(self) -> bool:
        return self.camera == HUMAN_CAMERA

    def env_kwargs(self) -> dict[str, Any]:
        """Extra `make_env` arguments: the camera's size (and the human camera's pose)."""
        if not self.human:
            size = {"width": self.resolution, "height": self.resolution}
            return {"obs_mode": "rgb", "sensor_configs": size}
        full = render_size(self.resolution, self.view)
        cfg: dict[str, Any] = {"width": full, "height": full}
        if self.view is not None:
            from mani_skill.utils import sapien_utils  # noqa: PLC0415

            cfg["pose"] = sapien_utils.look_at(list(self.view.eye), list(self.view.target))
            cfg["fov"] = self.view.fov
        return {"human_render_camera_configs": {HUMAN_CAMERA: cfg}}

    @property
    def started(self) -> bool:
        """Whether the simulator env exists yet (it is created on the first render)."""
        return self._env is not None

    @property
    def env(self) -> Any:
        if self._env is None:
            import torch  # noqa: PLC0415

            from bench.sim import make_env  # noqa: PLC0415

            torch.set_num_threads(1)
            self._env = make_env(self.task, **self.env_kwargs())
        return self._env

    def render(self, traj: Trajectory, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        states = traj.env_states
        if states is None:
            raise BenchError(
                f"frames are rendered from stored env states; trajectory {traj.seed} has none "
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
        cams = env.scene.human_render_cameras if self.human else env.scene.sensors
        if self.camera not in cams:
            raise BenchError(
                f"no camera {self.camera!r} in {self.task.name}; cameras: {', '.join(cams)}"
            )
        for obj in env._hidden_objects:  # goal markers etc.: shown to people, not to agents
            if self.human:
                obj.show_visual()
            else:
                obj.hide_visual()
        env.scene.update_render(
            update_sensors=not self.human, update_human_render_cameras=self.human
        )
        cam = cams[self.camera]
        cam.capture()
        rgb = cam.get_obs(rgb=True, depth=False, position=False, segmentation=False)["rgb"]
        if self.human:
            for obj in env._hidden_objects:  # hidden again, as ManiSkill's render() leaves them
                obj.hide_visual()
        img = np.asarray(rgb[0].cpu().numpy(), dtype=np.uint8)  # (H, W, 3)
        if self.human:
            rows, cols = crop_box(self.resolution, self.view)
            img = np.ascontiguousarray(img[rows, cols])  # (resolution, resolution, 3)
        return img

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    def __enter__(self) -> StateRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def figure_renderer(task: Task, resolution: int = FIGURE_RESOLUTION) -> StateRenderer:
    """The key-state figures' renderer: the human render camera at the task's figure view."""
    return StateRenderer(task, HUMAN_CAMERA, resolution, task.figure_view)


def _to_torch(s: Any) -> Any:
    import torch  # noqa: PLC0415

    if isinstance(s, dict):
        return {k: _to_torch(v) for k, v in s.items()}
    return torch.as_tensor(np.asarray(s))
