"""Simulator checks of the task registry's observation facts (layout, privileged entries)."""

import dataclasses

import numpy as np
import pytest

from bench.data import load_demos, select_obs
from bench.tasks import all_tasks, get_task

pytestmark = pytest.mark.sim


@pytest.mark.parametrize("task", all_tasks(), ids=lambda t: t.name)
def test_obs_layout_matches_the_simulator(task):
    """Every declared layout is ManiSkill's flattening order (read from the simulator)."""
    from bench.sim import read_obs_layout

    assert read_obs_layout(task) == task.obs_layout


def test_an_entry_without_obs_layout_reads_it_from_the_simulator():
    """A task entry that omits obs_layout (as a newcomer's would) gets PickCube's declared one,
    privileged entry included, read from the env; its learner view drops that entry."""
    pick = get_task("PickCube")
    new = dataclasses.replace(pick, name="PickCubeUndeclared", obs_layout=())
    assert new.layout == pick.obs_layout and new.obs_dim == pick.obs_dim == 42
    assert new.obs_index().tolist() == pick.obs_index().tolist()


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
