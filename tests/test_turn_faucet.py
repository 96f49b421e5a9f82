"""TurnFaucet (procedural faucets): model pools, env determinism, scripted solver."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch

from bench.envs import turn_faucet_proc as tfp
from bench.tasks import get_task


def _geometry(m: tfp.FaucetParams) -> tuple:
    return tuple(v for k, v in dataclasses.asdict(m).items() if k != "model_id")


def test_seen_and_unseen_faucet_types_are_disjoint() -> None:
    seen, unseen = tfp.select_models("seen"), tfp.select_models("unseen")
    assert len(seen) == tfp.NUM_SEEN and len(unseen) == tfp.NUM_UNSEEN
    assert not {m.model_id for m in seen} & {m.model_id for m in unseen}
    assert not {_geometry(m) for m in seen} & {_geometry(m) for m in unseen}
    assert len({_geometry(m) for m in tfp.FAUCET_MODELS}) == len(tfp.FAUCET_MODELS)
    # every shape appears among the seen types, each placement too
    assert {m.shape for m in seen} == set(tfp.SHAPES)
    assert {m.placement for m in seen} == set(tfp.PLACEMENTS)


def test_faucet_pool_is_fixed_by_seed() -> None:
    assert tfp.make_faucet_models() == tfp.FAUCET_MODELS
    assert tfp.make_faucet_models(seed=tfp.FAUCET_SEED + 1) != tfp.FAUCET_MODELS


def test_models_fit_the_workspace() -> None:
    for m in tfp.FAUCET_MODELS:
        assert 0 < m.target_angle < m.joint_limit
        start, end = m.handle_points(0.0), m.handle_points(m.target_angle)
        assert max(start[:, 2].max(), end[:, 2].max()) <= tfp.MAX_HANDLE_Z
        assert end[0, 2] >= tfp.MIN_CONTACT_Z
        T = m.joint_frame()
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)


def test_task_splits_select_the_pools() -> None:
    task = get_task("TurnFaucet")
    assert task.env_id == "TurnFaucetProc-v1" and task.horizon == 250
    assert task.splits == ("seen", "unseen", "unseen_faucet")
    assert "procedural" in task.display_name
    pools = {
        s: {m.model_id for m in tfp.select_models(task.split_env_kwargs[s]["faucet_types"])}
        for s in task.splits
    }
    assert pools["seen"] == pools["unseen"] == set(tfp.SEEN_MODEL_IDS)
    assert pools["unseen_faucet"] == set(tfp.UNSEEN_MODEL_IDS)
    with pytest.raises(ValueError):
        tfp.select_models(["proc-999"])


class _RecordFlags(gym.Wrapper):
    """Evaluates the task's predicates after every step the solver takes."""

    def __init__(self, env: gym.Env, task) -> None:
        super().__init__(env)
        self.task, self.flags = task, []

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self.flags = [self._flags(info)]
        return obs, info

    def step(self, action):
        out = self.env.step(action)
        self.flags.append(self._flags(out[-1]))
        return out

    def _flags(self, info) -> bool:
        return bool(self.task.predicates["is_handle_contacted"](self.env.unwrapped, info)[0])


@pytest.fixture(scope="module")
def task_env():
    from bench.sim import make_env

    torch.set_num_threads(1)
    task = get_task("TurnFaucet")
    env = make_env(task, control_mode=task.solver_control_mode)
    yield task, env
    env.close()


@pytest.mark.sim
def test_reset_is_deterministic_per_seed(task_env) -> None:
    task, env = task_env
    obs_a, _ = env.reset(seed=11)
    model_a = env.unwrapped.faucet_params[0].model_id
    env.reset(seed=12)
    obs_b, _ = env.reset(seed=11)
    assert env.unwrapped.faucet_params[0].model_id == model_a
    torch.testing.assert_close(obs_a, obs_b)
    assert obs_a.shape == (1, 36)  # TurnFaucet-v1's state + handle_link_pos
    models = set()
    for seed in range(8):
        obs, _ = env.reset(seed=seed)
        models.add(env.unwrapped.faucet_params[0].model_id)
        assert not torch.allclose(obs, obs_a) or seed == 11
    assert len(models) > 2 and models <= set(tfp.SEEN_MODEL_IDS)


@pytest.mark.sim
def test_unseen_faucet_split_builds_only_unseen_models() -> None:
    from bench.sim import make_env

    task = get_task("TurnFaucet")
    env = make_env(task, split="unseen_faucet")
    models = set()
    for seed in task.unseen_seeds(4):
        env.reset(seed=seed)
        models.add(env.unwrapped.faucet_params[0].model_id)
    env.close()
    assert models and models <= set(tfp.UNSEEN_MODEL_IDS)


@pytest.mark.sim
def test_solver_turns_the_faucet_and_contact_fires_before_the_end(task_env) -> None:
    from bench.solvers.turn_faucet import solve

    task, env = task_env
    rec = _RecordFlags(env, task)
    wins = 0
    for seed in range(5):
        res = solve(rec, seed=seed)
        assert res != -1
        wins += bool(res[-1]["success"][0])
        flags = np.asarray(rec.flags)
        assert not flags[0], "no contact at reset"
        hit = np.flatnonzero(flags)
        assert len(hit) and hit[0] < len(flags) - 1
        assert len(flags) - 1 < task.horizon
    assert wins >= 4


@pytest.mark.sim
def test_bench_demos_contacted_flag_fires_before_the_end(demo_sets) -> None:
    """`bench demos --task TurnFaucet --num 3` path: flags recorded, contact key state before the end."""
    from bench.data import load_demos
    from bench.sim import make_env

    task = get_task("TurnFaucet")
    info = demo_sets("TurnFaucet", 3)
    trajs = load_demos(info.path, env_states=True)
    assert len(trajs) == 3 and len({t.seed for t in trajs}) == 3
    for tr in trajs:
        keys = task.ground_truth_keys(tr.flags)
        assert 0 < keys[0] < keys[-1] == tr.num_steps, keys
        assert tr.num_steps < task.horizon
    # the converted (pd_joint_delta_pos) actions replay to success in a fresh env
    env = make_env(task, max_episode_steps=10_000)
    tr = trajs[0]
    obs, _ = env.reset(seed=tr.seed)
    np.testing.assert_allclose(np.asarray(obs[0]), tr.obs[0], atol=1e-5)
    for a in tr.actions:
        *_, info_ = env.step(a)
    env.close()
    assert bool(info_["success"])
