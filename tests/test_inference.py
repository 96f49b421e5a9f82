"""WindowPolicy's history: the lockstep path (envs started together) gives exactly the actions of
the general per-env path, through the window filling up and sliding, for CoTPC (also with ACT
action chunks: the temporal-ensemble buffers follow both paths) and DT."""

import dataclasses

import numpy as np
import pytest
import torch

from bench.policies import get_policy


def _policy(name: str, S: int = 12, A: int = 4, **options):
    spec = get_policy(name)
    model_cfg, _ = spec.make_configs("cpu", options)
    torch.manual_seed(0)
    if name == "cotpc":
        from bench.policies.cotpc.inference import Policy
        from bench.policies.cotpc.model import CoTPC

        cfg = dataclasses.replace(model_cfg, state_dim=S, action_dim=A, max_timestep=128)
        model = CoTPC(cfg)
        cls = Policy
    else:
        from bench.policies.dt_model import DecisionTransformer, DTPolicy

        cfg = dataclasses.replace(model_cfg, state_dim=S, action_dim=A, max_timestep=128)
        model = DecisionTransformer(cfg)
        cls = DTPolicy
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.3)  # non-trivial outputs (the init gives near-zero actions)
    return cls(model, np.zeros(S, np.float32), np.ones(S, np.float32)), cfg


POLICIES = [("cotpc", {}), ("cotpc", {"action_chunk": 4}), ("dt", {})]  # + chunked CoTPC


@pytest.mark.parametrize("name, options", POLICIES)
@pytest.mark.parametrize("B", [1, 3, 16])
def test_lockstep_path_gives_the_general_paths_actions(name, options, B):
    pol, cfg = _policy(name, **options)
    steps = cfg.context + 7  # fill the window, then slide it
    obs = np.random.default_rng(B).normal(size=(steps, B, cfg.state_dim)).astype(np.float32)
    out = []
    for lockstep in (True, False):
        pol.reset(B)
        if not lockstep:
            pol._lockstep = None  # force the per-env path
        out.append(np.stack([pol.act(o) for o in obs]))
        if lockstep:
            assert pol._lockstep == cfg.context
    assert np.abs(out[0]).max() > 0.1
    np.testing.assert_array_equal(out[0], out[1])


@pytest.mark.parametrize("chunk", [1, 4])
def test_reset_envs_leaves_lockstep_and_restarts_only_those_envs(chunk):
    pol, cfg = _policy("cotpc", action_chunk=chunk)
    B, S = 3, cfg.state_dim
    obs = np.random.default_rng(0).normal(size=(cfg.context + 4, B, S)).astype(np.float32)
    pol.reset(B)
    for o in obs[:5]:
        pol.act(o)
    pol.reset_envs([1])
    assert pol._lockstep is None
    mixed = np.stack([pol.act(o) for o in obs[5:]])
    # env 1 behaves as a fresh episode started at step 5, envs 0 and 2 as if never interrupted
    pol.reset(1)
    fresh = np.stack([pol.act(o[1:2]) for o in obs[5:]])
    pol.reset(B)
    whole = np.stack([pol.act(o) for o in obs])[5:]
    np.testing.assert_allclose(mixed[:, 1], fresh[:, 0], atol=1e-5)
    np.testing.assert_allclose(mixed[:, [0, 2]], whole[:, [0, 2]], atol=1e-5)
