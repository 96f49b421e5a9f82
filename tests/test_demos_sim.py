"""Simulator tests of the demo pipeline: real motion planning, conversion, flags, ManiSkill tools."""

import subprocess
import sys

import numpy as np
import pytest

from bench.data import load_demos
from bench.tasks import get_task

pytestmark = pytest.mark.sim

TASKS = ["PickCube", "StackCube", "PegInsertion"]


@pytest.mark.parametrize("task_name", TASKS)
def test_demos_flags_fire_in_order_and_replay(task_name, demo_sets):
    task = get_task(task_name)
    info = demo_sets(task_name)
    trajs = load_demos(info.path, env_states=True)
    assert len(trajs) == 2 and len({t.seed for t in trajs}) == 2
    for tr in trajs:
        assert tr.env_states is not None and tr.num_obs == tr.num_steps + 1
        keys = task.ground_truth_keys(tr.flags)
        assert (keys >= 0).all(), f"a key-state predicate never held: {keys}"
        assert (np.diff(keys) > 0).all(), (
            f"key states out of order: {keys}"
        )  # grasp < place/align < end
        assert not any(f[0] for f in tr.flags.values())

    # converted actions replay to success in a fresh env (pd_joint_delta_pos, same seed)
    from bench.sim import make_env

    env = make_env(task, max_episode_steps=10_000)
    for tr in trajs:
        obs, _ = env.reset(seed=tr.seed, options=dict(reconfigure=True))  # fresh contact buffer
        np.testing.assert_allclose(np.asarray(obs[0]), tr.obs[0], atol=1e-5)
        for a in tr.actions:
            _, _, _, _, info_ = env.step(a)
        assert bool(info_["success"]), f"seed {tr.seed} does not replay to success"
    env.close()


def test_reused_when_present(demo_sets):
    from bench.demos import ensure_demos

    info = demo_sets("PickCube")
    again = ensure_demos(get_task("PickCube"), 2, info.path.parents[3], workers=1, progress=False)
    assert again.reused and again.path == info.path
    from bench.demos import existing_demo_sets

    sets = existing_demo_sets(get_task("PickCube"), info.path.parents[3])
    assert info.path in sets
    sizes = [int(p.name[1:].split("-")[0]) for p in sets]
    assert sizes == sorted(sizes, reverse=True)


def test_maniskill_tools_read_the_file(demo_sets):
    from mani_skill.trajectory.dataset import ManiSkillTrajectoryDataset

    info = demo_sets("StackCube")
    ds = ManiSkillTrajectoryDataset(str(info.path), load_count=-1)
    trajs = load_demos(info.path)
    assert len(ds) == sum(t.num_steps for t in trajs)
    # ManiSkill's own replay tool replays our converted actions to success
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "mani_skill.trajectory.replay_trajectory",
            "--traj-path",
            str(info.path),
            "-b",
            "physx_cpu",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "2/2=100.00%" in out.stdout + out.stderr, out.stdout[-2000:] + out.stderr[-2000:]


def test_workers_do_not_change_the_data(sim_workdir, demo_sets):
    """--workers 2 keeps the same first-N successful seeds as --workers 1."""
    from bench.demos import ensure_demos

    one = demo_sets("PickCube")
    two = ensure_demos(get_task("PickCube"), 2, sim_workdir / "w2", workers=2, progress=False)
    a, b = load_demos(one.path), load_demos(two.path)
    assert [t.seed for t in a] == [t.seed for t in b]
    np.testing.assert_allclose(a[0].obs, b[0].obs, atol=1e-5)


def test_a_demo_does_not_depend_on_the_seeds_simulated_before_it():
    """A seed's demo is the same bytes whatever its worker simulated before (both envs are
    rebuilt per seed). With the planning env only reset, PickCube seed 1 planned after seed 0
    and after seed 5 gave two different trajectories."""
    from bench.data import traj_hash
    from bench.demos import run_seed

    def demo_hash(seed: int) -> str:
        ep = run_seed("PickCube", seed).episode
        assert ep is not None
        return traj_hash(ep.seed, ep.obs, ep.actions, ep.flags)

    demo_hash(0)
    after_0 = demo_hash(1)
    demo_hash(5)
    assert demo_hash(1) == after_0


def test_demo_noise_perturbs_the_states_and_keeps_corrective_labels():
    """DART-style demos (Task.demo_noise): the executed arm actions carry noise, so the states
    leave the clean plan's; the recorded actions are clean corrective ones (replaying them
    open loop does not reproduce the noisy states), and the recipe is a separate file."""
    from pathlib import Path

    from bench.demos import demo_meta, demo_path, run_seed
    from bench.manifest import pin_for
    from bench.sim import make_env

    task = get_task("StackCube")
    noisy_task = task.with_demo_noise(0.1)
    clean, noisy = run_seed(task.name, 0), run_seed(task.name, 0, demo_noise=0.1)
    assert clean.status == noisy.status == "ok"
    c, n = clean.episode, noisy.episode
    np.testing.assert_allclose(c.obs[0], n.obs[0])  # same reset
    assert np.abs(c.obs[1:20] - n.obs[1:20]).max() > 1e-3  # the noise moved the arm
    assert np.abs(n.actions).max() <= 1.0 and n.success[-1]
    assert (n.actions[:, -1] == c.actions[: len(n.actions), -1]).mean() > 0.9  # gripper untouched

    env = make_env(task, max_episode_steps=10_000)
    obs, _ = env.reset(seed=0, options=dict(reconfigure=True))
    for a in n.actions[:20]:
        obs, *_ = env.step(a)
    assert np.abs(np.asarray(obs[0]) - n.obs[20]).max() > 1e-3  # labels != executed actions
    env.close()

    assert demo_path(noisy_task, 100, Path("w")) != demo_path(task, 100, Path("w"))
    assert demo_meta(noisy_task, 100)["demo_noise"] == 0.1 and "demo_noise" not in demo_meta(
        task, 100
    )
    # each recipe is pinned by its own manifest (reports/reference/demos/), never the other's
    noisy_pin, clean_pin = pin_for(noisy_task, 100), pin_for(task, 100)
    assert noisy_pin is not None and noisy_pin.manifest == "StackCube-n100-dart0.1"
    assert clean_pin is not None and clean_pin.manifest == "StackCube-n100"


def test_noise_until_a_predicate_is_the_noisy_episode_until_it_held_then_clean():
    """`noise_until` (scripts/phase_demos.py): the episode is the fully noisy one (same noise
    draws) up to the step after the predicate first held, then only clean actions are executed,
    so it leaves the noisy episode; an unknown predicate is a BenchError naming the valid ones."""
    from bench.demos import run_seed
    from bench.errors import BenchError

    task = get_task("StackCube")
    noisy = run_seed(task.name, 0, demo_noise=0.1).episode
    phase = run_seed(task.name, 0, demo_noise=0.1, noise_until="is_cubeA_grasped").episode
    assert noisy is not None and phase is not None
    first = int(np.argmax(phase.flags["is_cubeA_grasped"]))  # obs index where it first held
    assert first > 0
    np.testing.assert_allclose(phase.obs[: first + 1], noisy.obs[: first + 1])
    n = min(len(phase.obs), len(noisy.obs))
    assert np.abs(phase.obs[first + 1 : n] - noisy.obs[first + 1 : n]).max() > 1e-3
    # GRIPPER_PHASE: clean from the plan's first gripper command on, which comes before the
    # grasp holds: the same noisy prefix, a shorter one
    grip = run_seed(task.name, 0, demo_noise=0.1, noise_until="gripper").episode
    assert grip is not None
    closed = int(np.argmax(grip.actions[:, -1] != grip.actions[0, -1]))  # its first such step
    assert 0 < closed < first
    np.testing.assert_allclose(grip.obs[: closed + 1], noisy.obs[: closed + 1])
    assert np.abs(grip.obs[closed + 1 : first + 1] - noisy.obs[closed + 1 : first + 1]).max() > 1e-4
    with pytest.raises(BenchError, match="valid: is_cubeA_grasped"):
        run_seed(task.name, 0, demo_noise=0.1, noise_until="is_bogus")


def test_a_closed_loop_expert_replans_each_segment_from_where_the_noise_left_it():
    """`closed_loop` (scripts/phase_demos.py --closed-loop): the solver runs in the conversion
    env. Its first segment is planned from the reset state, so up to its end the episode is the
    open-loop one (the same noise draws); the next segment is planned from the noisy state, and
    the episodes part. Without noise it is the replayed plan, re-made from where tracking left
    the arm: equal through the first segment, then within 1e-4."""
    from bench.demos import run_seed

    open_loop = run_seed("StackCube", 1, demo_noise=0.1).episode
    closed = run_seed("StackCube", 1, demo_noise=0.1, closed_loop=True).episode
    assert open_loop is not None and closed is not None and closed.success[-1]
    n = min(len(open_loop.actions), len(closed.actions))
    parted = int(np.argmax(np.any(open_loop.actions[:n] != closed.actions[:n], axis=1)))
    assert parted >= 10  # the first segment (the reach) is the same plan
    np.testing.assert_array_equal(closed.obs[: parted + 1], open_loop.obs[: parted + 1])
    assert np.abs(closed.actions[parted:n] - open_loop.actions[parted:n]).max() > 1e-3
    replay = run_seed("StackCube", 1).episode
    clean = run_seed("StackCube", 1, closed_loop=True).episode
    assert replay is not None and clean is not None and clean.obs.shape == replay.obs.shape
    np.testing.assert_array_equal(clean.obs[: parted + 1], replay.obs[: parted + 1])
    np.testing.assert_allclose(clean.obs, replay.obs, atol=1e-4)
