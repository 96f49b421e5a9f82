"""Control labellers (uniform, random) and the keyframe heuristic on hand-built traces."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from bench.errors import BenchError
from bench.labelling import get_spec
from bench.tasks import get_task
from bench.types import Trajectory
from methods.keyframe import gripper_toggles, rest_starts
from methods.uniform import uniform_points
from tests.conftest import synthetic_traj

PICK, STACK = get_task("PickCube"), get_task("StackCube")


def _label(method: str, traj: Trajectory, task=PICK, **overrides) -> list[int]:
    return get_spec(method).build(task, "quick", overrides).label(traj).tolist()


def _still(T: int, task=PICK, privileged: bool = False) -> Trajectory:
    """A trajectory of T steps whose arm never moves and whose gripper stays open (+1)."""
    width = task.obs_dim if privileged else len(task.obs_index())
    obs = np.zeros((T + 1, width), np.float32)
    actions = np.zeros((T, 8), np.float32)
    actions[:, -1] = 1.0
    return Trajectory(obs=obs, actions=actions, seed=0, task=task.name)


def _move_arm(traj: Trajectory, steps: range, task=PICK, per_step: float = 0.05) -> None:
    """Move the first arm joint by `per_step` rad on each step in `steps` (obs t -> t+1)."""
    col = task.view_slice("qpos", traj.obs.shape[1]).start
    for t in steps:
        traj.obs[t + 1 :, col] += per_step


# ------------------------------------------------------------------------------------ uniform


@pytest.mark.parametrize(
    "T,k,expected",
    [
        (10, 3, [3, 7, 10]),  # 3.33, 6.67, 10 rounded
        (100, 4, [25, 50, 75, 100]),
        (9, 2, [5, 9]),  # 4.5 rounds up
        (7, 7, [1, 2, 3, 4, 5, 6, 7]),
        (4, 6, [1, 2, 3, 4]),  # fewer steps than slots: every step once
        (0, 3, [0]),
    ],
)
def test_uniform_points_exact(T, k, expected):
    assert uniform_points(T, k).tolist() == expected


def test_uniform_labeller_right_aligns_short_trajectories():
    assert _label("uniform", _still(12), num_slots=4) == [3, 6, 9, 12]
    assert _label("uniform", _still(3), num_slots=5) == [-1, -1, 1, 2, 3]


# ------------------------------------------------------------------------------------- random


def _random(seed: int, trajs: list[Trajectory], k: int = 5) -> list[list[int]]:
    lab = get_spec("random").build(PICK, "quick", {"seed": seed, "num_slots": k})
    return [lab.label(t).tolist() for t in trajs]


def test_random_same_seed_same_labels_other_seed_differs():
    trajs = [synthetic_traj(seed=s, T=80) for s in range(4)]
    a, b, c = _random(0, trajs), _random(0, trajs), _random(1, trajs)
    assert a == b
    assert a != c and all(x != y for x, y in zip(a, c, strict=True))


def test_random_labels_are_distinct_sorted_and_end_with_t():
    for t, keys in enumerate(_random(3, [synthetic_traj(seed=s, T=60) for s in range(20)])):
        assert keys == sorted(set(keys)) and keys[-1] == 60 and min(keys) >= 1, (t, keys)


def test_random_labels_do_not_depend_on_trajectory_order():
    trajs = [synthetic_traj(seed=s, T=50) for s in range(5)]
    forward = dict(zip(range(5), _random(7, trajs), strict=True))
    backward = dict(zip(range(4, -1, -1), _random(7, trajs[::-1]), strict=True))
    assert forward == backward


def test_random_short_trajectory_takes_every_step():
    assert _random(0, [_still(3)], k=5) == [[-1, -1, 1, 2, 3]]


def test_run_seed_gives_random_its_own_label_cache_entry(tmp_path):
    from bench.pipeline import label_stage
    from bench.spec import resolve

    trajs = [synthetic_traj(seed=s, T=40) for s in range(3)]

    def spec(seed):
        return resolve("random", PICK.name, "smoke", seed=seed)

    a0 = label_stage(spec(0), trajs, tmp_path)
    a1 = label_stage(spec(1), trajs, tmp_path)
    again = label_stage(spec(0), trajs, tmp_path)
    assert a0.config["seed"] == 0 and a1.config["seed"] == 1 and a0.cache_key != a1.cache_key
    assert again.cached and again.cache_key == a0.cache_key
    assert len(list((tmp_path / "labels" / PICK.name).glob("random-*.json"))) == 2
    assert any((a0.labels[s] != a1.labels[s]).any() for s in a0.labels)


# ----------------------------------------------------------------------------------- keyframe


def test_gripper_toggles_and_rest_starts_on_arrays():
    assert gripper_toggles(np.array([1, 1, -1, -1, 0, 0, 1, 1.0])).tolist() == [2, 6]
    assert gripper_toggles(np.array([0, 0, -1, -1.0])).tolist() == []  # first command: no toggle
    speed = np.array([0, 0, 1, 1, 0, 0, 0, 1, 0, 0, 0.0])
    assert rest_starts(speed, 0.5, 3).tolist() == [4, 8]  # the initial stillness is no rest
    assert rest_starts(speed, 0.5, 4).tolist() == []


@pytest.mark.parametrize("t", [1, 17, 39])
def test_keyframe_gripper_toggle_at_step_t_gives_t(t):
    tr = _still(40)
    tr.actions[t:, -1] = -1.0  # close from step t on
    assert _label("keyframe", tr, rest=False) == [-1] * 8 + [t, 40]


def test_keyframe_rest_of_n_steps_gives_its_start():
    tr = _still(40)
    _move_arm(tr, range(0, 10))  # moves on steps 0..9, arrives at obs 10
    _move_arm(tr, range(15, 25))  # rests on steps 10..14 (5 steps), then moves to obs 25
    assert _label("keyframe", tr, min_rest=5) == [-1] * 7 + [10, 25, 40]
    assert _label("keyframe", tr, min_rest=6) == [-1] * 8 + [25, 40]  # 5-step rest too short


def test_keyframe_end_always_present_and_many_events_keep_the_last():
    assert _label("keyframe", _still(30)) == [-1] * 9 + [30]
    tr = _still(60)
    tr.actions[:, -1] = np.where(np.arange(60) % 4 < 2, 1.0, -1.0)  # toggles at 2, 4, 6, ...
    keys = _label("keyframe", tr, num_slots=3, rest=False)
    assert keys == [56, 58, 60]


@pytest.mark.parametrize("task", [PICK, STACK], ids=lambda t: t.name)
@pytest.mark.parametrize("privileged", [False, True])
def test_keyframe_reads_qpos_in_both_observation_views(task, privileged):
    tr = _still(30, task, privileged)
    _move_arm(tr, range(0, 8), task)
    # a signal in the column that follows qpos in the *other* view must not matter
    assert _label("keyframe", tr, task, min_rest=3) == [-1] * 8 + [8, 30]


def test_view_slice_shifts_after_a_privileged_entry():
    full, view = PICK.obs_dim, len(PICK.obs_index())
    assert PICK.view_slice("qpos", view) == PICK.obs_slice("qpos") == slice(0, 9)
    assert PICK.view_slice("tcp_pose", full) == PICK.obs_slice("tcp_pose")
    assert PICK.view_slice("tcp_pose", view).start == PICK.obs_slice("tcp_pose").start - 1
    with pytest.raises(BenchError, match="privileged"):
        PICK.view_slice("is_grasped", view)
    with pytest.raises(BenchError, match="neither"):
        PICK.view_slice("qpos", 9)


def test_keyframe_config_validates():
    with pytest.raises(BenchError, match="min_rest"):
        get_spec("keyframe").make_config("quick", {"min_rest": 0})


@pytest.mark.sim
def test_bench_label_keyframe_cli_export(sim_workdir, demo_sets, tmp_path):
    from bench.data import load_demos

    info = demo_sets("StackCube", 4)  # the smoke profile's demo count (shared with other tests)
    lengths = {str(t.seed): t.num_obs for t in load_demos(info.path)}
    out = tmp_path / "labels.json"
    cmd = [sys.executable, "-m", "bench.cli", "label", "--method", "keyframe"]
    cmd += ["--task", "StackCube", "--profile", "smoke", "--out", str(out)]
    res = subprocess.run(
        [*cmd, "--workdir", str(sim_workdir)], capture_output=True, text=True, timeout=900
    )
    assert res.returncode == 0, res.stderr[-3000:]
    doc = json.loads(out.read_text())
    assert doc["method"] == "keyframe" and doc["num_slots"] == 10 and len(doc["labels"]) == 4
    for seed, keys in doc["labels"].items():
        assert keys[-1] == lengths[seed] - 1  # the end is always a key state
        present = [k for k in keys if k >= 0]
        assert len(present) >= 3 and present == sorted(set(present))  # grasp, release, end at least


def test_keyframe_search_space_suggests_valid_configs():
    import optuna

    from sweeps import spaces

    assert spaces.space_for("keyframe") == get_spec("keyframe").cls.search_space
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for _ in range(10):
        ov = spaces.labeller_overrides(study.ask(), "keyframe", "quick", {"min_rest": 4})
        cfg = get_spec("keyframe").make_config("quick", ov)
        assert 1e-4 <= cfg.rest_threshold <= 1e-2 and cfg.min_rest == 4  # fixed wins
