"""Simulator checks of the task registry's observation facts (layout, privileged entries)."""

import numpy as np
import pytest

from bench.data import load_demos, select_obs
from bench.tasks import all_tasks, get_task

pytestmark = pytest.mark.sim


def _flat_layout(d: dict) -> tuple[tuple[str, int], ...]:
    """(name, size) of every leaf of ManiSkill's state-observation dict, in flattening order."""
    out: list[tuple[str, int]] = []
    for k, v in d.items():
        if isinstance(v, dict):
            out += _flat_layout(v)
        else:
            out.append((k, int(np.prod(v.shape[1:])) if v.ndim > 1 else 1))
    return tuple(out)


@pytest.mark.parametrize("task", all_tasks(), ids=lambda t: t.name)
def test_obs_layout_matches_the_simulator(task):
    from bench.sim import make_env

    env = make_env(task)
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    layout = _flat_layout(u._get_obs_state_dict(u.get_info()))
    env.close()
    assert layout == task.obs_layout
    assert obs.shape[-1] == task.obs_dim


def test_pickcube_privileged_flag_is_the_ground_truth_predicate(demo_sets):
    """The column PickCube-v1 adds (is_grasped) equals the key-state predicate at every step,
    and the default learner view drops exactly that column."""
    task = get_task("PickCube")
    trajs = load_demos(demo_sets("PickCube").path)
    col = task.obs_slice("is_grasped").start
    for t in trajs:
        np.testing.assert_array_equal(t.obs[:, col] > 0.5, t.flags["is_grasped"])
    view = select_obs(trajs, task.obs_index(), task.obs_dim)
    assert view[0].obs.shape[1] == task.obs_dim - 1
    np.testing.assert_array_equal(view[0].obs, np.delete(trajs[0].obs, col, axis=1))
    full = select_obs(trajs, task.obs_index(privileged=True), task.obs_dim)
    np.testing.assert_array_equal(full[0].obs, trajs[0].obs)
