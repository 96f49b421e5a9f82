"""bench.render: which camera renders what (sensor for labellers, the task's figure view for
reports), the crop arithmetic, and (sim) that the figure view shows the objects."""

from __future__ import annotations

import numpy as np
import pytest

from bench.errors import BenchError
from bench.render import (
    FIGURE_RESOLUTION,
    HUMAN_CAMERA,
    StateRenderer,
    crop_box,
    figure_renderer,
    render_size,
)
from bench.tasks import CameraView, all_tasks, get_task
from bench.types import Trajectory

PICK = get_task("PickCube")


def test_sensor_camera_is_the_default_and_renders_observations():
    r = StateRenderer(PICK, resolution=64)
    assert r.camera == "base_camera" and not r.human
    assert r.env_kwargs() == {"obs_mode": "rgb", "sensor_configs": {"width": 64, "height": 64}}
    assert not r.started


@pytest.mark.parametrize("task", all_tasks(), ids=lambda t: t.name)
def test_figures_use_the_human_camera_at_the_task_view(task):
    r = figure_renderer(task)
    assert r.camera == HUMAN_CAMERA and r.view is task.figure_view
    assert r.resolution == FIGURE_RESOLUTION == 256
    cfg = r.env_kwargs()["human_render_camera_configs"][HUMAN_CAMERA]
    full = render_size(256, task.figure_view)
    assert cfg["width"] == cfg["height"] == full >= 256
    if task.figure_view is None:  # the env's own render-camera pose, uncropped
        assert set(cfg) == {"width", "height"} and full == 256
    else:
        assert cfg["fov"] == task.figure_view.fov and "pose" in cfg
        rows, cols = crop_box(256, task.figure_view)
        assert rows.stop - rows.start == cols.stop - cols.start == 256
        assert 0 <= rows.start and rows.stop <= full and 0 <= cols.start and cols.stop <= full


def test_crop_box_keeps_the_requested_square():
    view = CameraView(eye=(1, 1, 1), target=(0, 0, 0), crop=(0.15, 0.0, 0.8))
    assert render_size(256, view) == 320
    assert crop_box(256, view) == (slice(0, 256), slice(48, 304))
    edge = CameraView(eye=(1, 1, 1), target=(0, 0, 0), crop=(0.2, 0.2, 0.8))
    rows, cols = crop_box(256, edge)
    assert rows.stop == cols.stop == 320  # rounding never runs past the image
    assert crop_box(100, None) == (slice(0, 100), slice(0, 100))


@pytest.mark.parametrize("crop", [(0.5, 0.0, 0.8), (0.0, 0.0, 0.0), (-0.1, 0.0, 0.5)])
def test_camera_view_rejects_a_crop_outside_the_image(crop):
    with pytest.raises(ValueError, match="crop"):
        CameraView(eye=(1, 1, 1), target=(0, 0, 0), crop=crop)


def test_a_view_places_only_the_human_camera():
    with pytest.raises(BenchError, match="human render camera"):
        StateRenderer(PICK, "base_camera", 64, view=PICK.figure_view)


def test_render_needs_env_states_before_any_simulator():
    r = figure_renderer(PICK)
    traj = Trajectory(np.zeros((3, 4), np.float32), np.zeros((2, 8), np.float32), 0, "PickCube")
    with pytest.raises(BenchError, match="env states"):
        r.render(traj, [0])
    assert not r.started


def _red_fraction(img: np.ndarray) -> float:
    """Share of pixels that are the red cube (R high, G and B low)."""
    rgb = img.astype(int)
    return float(((rgb[..., 0] > 120) & (rgb[..., 1] < 60) & (rgb[..., 2] < 60)).mean())


@pytest.mark.sim
def test_figure_view_shows_the_cube_larger_than_the_sensor_camera():
    """The reason for the figure view: in the sensor camera the cube is a few pixels."""
    sensor = StateRenderer(PICK, resolution=128)
    env = sensor.env
    env.reset(seed=3)
    state = env.unwrapped.get_state_dict()

    def stack(s):
        return {k: stack(v) for k, v in s.items()} if isinstance(s, dict) else s.cpu().numpy()

    traj = Trajectory(
        np.zeros((1, 4), np.float32),
        np.zeros((0, 8), np.float32),
        3,
        "PickCube",
        env_states=stack(state),
    )
    small = sensor.render(traj, [0])[0]
    sensor.close()
    with figure_renderer(PICK) as fig:
        big = fig.render(traj, [0])[0]
    assert big.shape == (256, 256, 3) and small.shape == (128, 128, 3)
    assert _red_fraction(big) > 2 * _red_fraction(small) and _red_fraction(big) > 0.002
