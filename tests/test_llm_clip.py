"""LLM+CLIP labeller: the midpoint rule, the stub scorer, rendering from env states, open_clip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench.errors import BenchError
from bench.labelling import get_spec
from bench.render import StateRenderer, state_at
from bench.tasks import get_task
from bench.types import Trajectory
from methods.llm_clip import StubScorer, first_reaching_midpoint, frame_indices

PICK, STACK = get_task("PickCube"), get_task("StackCube")


def _open_clip_importable() -> bool:
    try:
        import open_clip  # noqa: F401
    except Exception:  # ImportError, or a torchvision built for another torch (RuntimeError)
        return False
    return True


# ------------------------------------------------------------------------- rule (hand-built curves)


def test_midpoint_rule_on_hand_built_curves():
    scores = np.array(
        [
            [0.0, 0.0, 1.0, 2.0, 3.0, 4.0],  # rising: mid 2 -> frame 3
            [4.0, 3.0, 2.0, 1.0, 0.0, 0.0],  # falling: frame 0 already reaches mid 2
            [1.0, 1.0, 1.0, 1.0, 1.0, 1.0],  # constant: every frame reaches it -> 0
            [-0.3, -0.2, -0.25, 0.1, -0.1, 0.0],  # mid -0.1 -> first >= is frame 3 (not 4)
            [0.0, 0.9, 0.0, 0.0, 1.0, 0.0],  # an early spike over the midpoint counts -> 1
        ]
    )
    assert first_reaching_midpoint(scores).tolist() == [3, 0, 0, 3, 1]


def test_midpoint_rule_threshold_is_inclusive():
    assert first_reaching_midpoint(np.array([[0.0, 0.5, 0.5, 1.0]])).tolist() == [1]


def test_frame_indices_cover_the_last_frame():
    assert frame_indices(10, 3).tolist() == [0, 3, 6, 9]
    assert frame_indices(11, 3).tolist() == [0, 3, 6, 9, 10]
    assert frame_indices(5, 1).tolist() == [0, 1, 2, 3, 4]
    assert frame_indices(1, 4).tolist() == [0]


def test_keys_map_frame_positions_to_observations_and_append_end():
    lab = get_spec("llm_clip").build(STACK)
    assert lab.num_slots == 3 and lab.subgoals == STACK.llm_subgoals
    scores = np.array([[0.0, 0.1, 0.9, 1.0], [0.0, 0.0, 0.0, 1.0]])  # at observations 0, 4, 8, 10
    assert lab.keys_from_scores(scores, [0, 4, 8, 10], 11).tolist() == [8, 10, 10]


def test_components_name_the_stub():
    spec = get_spec("llm_clip")
    lab = spec.build(PICK)
    assert spec.stub is True and lab.stub is True
    assert lab.components == {"planner": "pinned", "scorer": "stub"}
    assert lab.num_slots == 2
    assert "STUB" in spec.description


def test_label_needs_env_states():
    lab = get_spec("llm_clip").build(PICK)
    traj = Trajectory(
        obs=np.zeros((5, 3), np.float32),
        actions=np.zeros((4, 2), np.float32),
        seed=0,
        task="PickCube",
    )
    with pytest.raises(BenchError, match="env states"):
        lab.label(traj)
    assert not lab.renderer.started  # failed before creating a simulator


def test_open_clip_scorer_fails_clearly_without_package_or_checkpoint(tmp_path):
    spec = get_spec("llm_clip")
    if _open_clip_importable():
        with pytest.raises(BenchError, match="local checkpoint file"):
            spec.build(
                PICK,
                overrides={"scorer": "open_clip", "clip_checkpoint": str(tmp_path / "none.pt")},
            )
    else:
        with pytest.raises(BenchError, match="open_clip_torch"):
            spec.build(
                PICK,
                overrides={"scorer": "open_clip", "clip_checkpoint": str(tmp_path / "none.pt")},
            )


def test_unknown_scorer_is_a_bench_error():
    with pytest.raises(BenchError, match="scorer must be one of"):
        get_spec("llm_clip").build(PICK, overrides={"scorer": "gpt"})


# ------------------------------------------------------------------------- stub scorer


def test_stub_scorer_is_deterministic_and_reads_only_pixels_and_text():
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(6, 40, 48, 3), dtype=np.uint8)
    texts = list(STACK.llm_subgoals)
    a = StubScorer(seed=0).score(frames, texts)
    b = StubScorer(seed=0).score(frames.copy(), texts)
    assert a.shape == (2, 6)
    np.testing.assert_array_equal(a, b)  # same inputs, fresh instance: identical
    assert np.all(np.abs(a) <= 1 + 1e-9)  # cosine similarities
    assert not np.allclose(a[0], a[1])  # texts differ -> rows differ
    assert not np.allclose(StubScorer(seed=1).score(frames, texts), a)  # the seed matters
    changed = frames.copy()
    changed[2] = 255 - changed[2]
    c = StubScorer(seed=0).score(changed, texts)
    assert not np.allclose(c[:, 2], a[:, 2]) and np.allclose(np.delete(c, 2, 1), np.delete(a, 2, 1))


# ------------------------------------------------------------------------- simulator (rendering)


@pytest.fixture(scope="module")
def rendered():
    """A renderer (one CPU env, 64 px) and a short random-action PickCube trajectory with env states."""
    import torch

    renderer = StateRenderer(PICK, resolution=64)
    env = renderer.env
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    states, observations, actions = [env.unwrapped.get_state_dict()], [], []
    low, high = env.action_space.low, env.action_space.high
    for _ in range(16):
        a = rng.uniform(low, high).astype(np.float32)
        env.step(torch.as_tensor(a))
        actions.append(a)
        states.append(env.unwrapped.get_state_dict())

    def stack(items):
        if isinstance(items[0], dict):
            return {k: stack([d[k] for d in items]) for k in items[0]}
        return np.stack([np.asarray(x.cpu().numpy()[0]) for x in items])  # (T+1, D)

    env_states = stack(states)
    # labels must not depend on obs: the renderer reads only the states
    observations = np.zeros((17, 4), np.float32)
    traj = Trajectory(
        observations, np.stack(actions), seed=3, task="PickCube", env_states=env_states
    )
    yield renderer, traj
    renderer.close()


@pytest.mark.sim
def test_frames_render_from_env_states(rendered):
    renderer, traj = rendered
    frames = renderer.render(traj, [0, 8, 16])
    assert frames.shape == (3, 64, 64, 3) and frames.dtype == np.uint8
    assert frames.std() > 5  # a real image, not blank
    assert np.abs(frames[0].astype(int) - frames[2].astype(int)).mean() > 0.5  # the arm moved
    again = renderer.render(traj, [16, 8])  # restoring is not path-dependent
    np.testing.assert_array_equal(again[0], frames[2])
    np.testing.assert_array_equal(again[1], frames[1])
    # the single-camera capture is exactly the frame ManiSkill's own get_obs renders
    env = renderer.env.unwrapped
    env.set_state_dict(state_at(traj.env_states, 8))
    via_obs = env.get_obs()["sensor_data"]["base_camera"]["rgb"][0].cpu().numpy()
    np.testing.assert_array_equal(via_obs, frames[1])


@pytest.mark.sim
def test_stub_labeller_end_to_end(rendered):
    renderer, traj = rendered
    lab = get_spec("llm_clip").build(PICK, profile="smoke")
    lab.renderer = renderer  # share the module's env (a real StateRenderer, same config)
    keys = lab.label(traj)
    assert keys.dtype == np.int64 and keys.shape == (2,) and keys[-1] == 16
    assert 0 <= keys[0] <= 16 and keys[0] % 4 == 0  # smoke renders every 4th frame
    assert lab.label(traj).tolist() == keys.tolist()  # deterministic
    assert lab.timing["frames"] == 10


@pytest.mark.sim
@pytest.mark.skipif(
    not _open_clip_importable(), reason="open_clip (with a working torchvision) not importable"
)
def test_open_clip_scorer_end_to_end_with_random_tiny_model(rendered, tmp_path):
    import open_clip
    import torch

    torch.manual_seed(0)
    cfg = {
        "embed_dim": 32,
        "vision_cfg": {
            "image_size": 32,
            "layers": 1,
            "width": 32,
            "head_width": 16,
            "patch_size": 8,
        },
        "text_cfg": {
            "context_length": 77,
            "vocab_size": 49408,
            "width": 32,
            "heads": 2,
            "layers": 1,
        },
    }
    cfg_path = tmp_path / "TinyCLIP-test.json"
    cfg_path.write_text(json.dumps(cfg))
    open_clip.add_model_config(cfg_path)
    model = open_clip.create_model("TinyCLIP-test")
    ckpt = tmp_path / "tiny.pt"
    torch.save(model.state_dict(), ckpt)

    renderer, traj = rendered
    over = {
        "scorer": "open_clip",
        "clip_checkpoint": str(ckpt),
        "clip_model_config": str(cfg_path),
        "device": "cpu",
    }
    lab = get_spec("llm_clip").build(PICK, profile="smoke", overrides=over)
    lab.renderer = renderer
    assert lab.stub is False and lab.components["scorer"] == "open_clip:TinyCLIP-test:tiny.pt"
    frames = renderer.render(traj, frame_indices(traj.num_obs, 4))
    scores = lab.scorer.score(frames, lab.subgoals)
    assert scores.shape == (1, len(frames)) and np.isfinite(scores).all() and scores.std() > 0
    keys = lab.label(traj)
    assert keys.tolist() == [int(frame_indices(17, 4)[first_reaching_midpoint(scores)[0]]), 16]


@pytest.mark.sim
def test_bench_label_llm_clip_cli_export(sim_workdir, demo_sets, tmp_path):
    import subprocess
    import sys

    demo_sets("PickCube", 4)  # the smoke profile's demo count (shared with other tests)
    out = tmp_path / "labels.json"
    cmd = [sys.executable, "-m", "bench.cli", "label", "--method", "llm_clip", "--task", "PickCube"]
    cmd += ["--profile", "smoke", "--out", str(out), "--workdir", str(sim_workdir)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "scorer=stub" in res.stdout
    doc = json.loads(out.read_text())
    assert doc["method"] == "llm_clip" and doc["num_slots"] == 2 and len(doc["labels"]) == 4
    for keys in doc["labels"].values():
        assert 0 <= keys[0] <= keys[1]
