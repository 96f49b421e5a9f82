"""Grouped CoTPC training (bench/policies/cotpc/group.py): M fits in lockstep equal each fit
alone."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from bench.errors import BenchError
from bench.policies.cotpc.config import TrainConfig
from bench.policies.cotpc.group import Member, clip_grad_norms_, train_group
from bench.policies.cotpc.train import CKPT_NAME, train
from bench.tracking import NullTracker
from tests.test_cotpc import InterruptAt, synthetic, tiny_cfg

# Largest |weight difference| allowed between a member and the same fit alone: batched
# matmuls round differently (measured: <= 1.7e-6 after 20 iterations, weights up to ~1).
TOL = 1e-5


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def recipe(**kw) -> TrainConfig:
    """Every per-member mechanism on: noise on both inputs, weight decay, a tight clip."""
    base = dict(iters=12, batch_size=8, lr=1e-3, warmup_iters=3, log_every=2, ckpt_every=4)
    base |= dict(state_noise=0.1, action_noise=0.05, weight_decay=0.01, grad_clip=0.05)
    return TrainConfig(**(base | kw))


def max_diff(a: torch.nn.Module, b: torch.nn.Module) -> float:
    sa, sb = a.state_dict(), b.state_dict()
    return max((sa[n] - sb[n]).abs().max().item() for n in sa)


def three_members():
    """Three fits: other seeds, and member 1 with another labeller's key states (same K)."""
    trajs, keys = synthetic()
    other = [np.array([max(1, k[1] // 3), k[1]]) for k in keys]
    return trajs, [(keys, 0), (other, 1), (keys, 7)]


def test_group_equals_each_member_alone():
    trajs, data = three_members()
    cfg, tc = tiny_cfg(action_chunk=2), recipe(iters=20)
    alone = [train(trajs, k, cfg, dataclasses.replace(tc, seed=s), progress=False) for k, s in data]
    group = train_group(
        [Member(trajs, k, dataclasses.replace(tc, seed=s)) for k, s in data], cfg, progress=False
    )
    for a, g in zip(alone, group, strict=True):
        assert max_diff(a.model, g.model) < TOL
        np.testing.assert_array_equal(a.state_mean, g.state_mean)
    # the tolerance is far below what each mechanism changes: a seed, the clip, the key states
    assert max_diff(alone[0].model, group[2].model) > 1000 * TOL
    unclipped = train(
        trajs, data[0][0], cfg, dataclasses.replace(tc, grad_clip=0.0), progress=False
    )
    assert max_diff(alone[0].model, unclipped.model) > 100 * TOL
    other_keys = train(trajs, data[1][0], cfg, tc, progress=False)  # seed 0, member 1's keys
    assert max_diff(alone[0].model, other_keys.model) > 100 * TOL


def test_killed_group_resumes_every_member(tmp_path):
    trajs, data = three_members()
    cfg, tc = tiny_cfg(), recipe()
    full_t = NullTracker()
    full = [
        Member(trajs, k, dataclasses.replace(tc, seed=s), full_t, full_t.start_run(f"f{s}"))
        for k, s in data
    ]
    want = train_group(full, cfg, progress=False)
    for stop in (8, 6):  # on a periodic checkpoint; between checkpoints (saved on interrupt)
        t = InterruptAt(stop)
        members = [
            Member(
                trajs,
                k,
                dataclasses.replace(tc, seed=s),
                t,
                t.start_run(f"k{s}"),
                tmp_path / f"{stop}-{s}",
            )
            for k, s in data
        ]
        with pytest.raises(KeyboardInterrupt):
            train_group(members, cfg, progress=False)
        for m in members:
            assert torch.load(m.ckpt, weights_only=False)["iter"] == stop
        got = train_group(members, cfg, resume=True, progress=False)
        for w, g, f, m in zip(want, got, full, members, strict=True):
            assert max_diff(w.model, g.model) == 0.0
            assert (
                t.runs[m.run_id].metrics["train/loss"]
                == full_t.runs[f.run_id].metrics["train/loss"]
            )


def test_a_members_checkpoint_resumes_alone(tmp_path):
    """The checkpoint is the solo trainer's file: a member killed in a group finishes alone."""
    trajs, data = three_members()
    cfg, tc = tiny_cfg(), recipe()
    t = InterruptAt(6)
    members = [
        Member(trajs, k, dataclasses.replace(tc, seed=s), t, t.start_run(str(s)), tmp_path / str(s))
        for k, s in data
    ]
    with pytest.raises(KeyboardInterrupt):
        train_group(members, cfg, progress=False)
    keys, seed = data[1]
    tc1 = dataclasses.replace(tc, seed=seed)
    resumed = train(
        trajs, keys, cfg, tc1, ckpt_dir=tmp_path / str(seed), resume=True, progress=False
    )
    assert max_diff(resumed.model, train(trajs, keys, cfg, tc1, progress=False).model) < TOL


def test_members_at_different_iterations_each_finish(tmp_path):
    trajs, data = three_members()
    cfg, tc = tiny_cfg(), recipe()
    (k0, s0), (k1, s1) = data[:2]
    d0 = tmp_path / "m0"
    train(trajs, k0, cfg, dataclasses.replace(tc, seed=s0, iters=8), ckpt_dir=d0, progress=False)
    # the first member's checkpoint is at 8 of 8 for another budget: refused, as alone
    m0 = Member(trajs, k0, dataclasses.replace(tc, seed=s0), ckpt_dir=d0)
    with pytest.raises(BenchError, match="differs"):
        train_group([m0, Member(trajs, k1, dataclasses.replace(tc, seed=s1))], cfg, resume=True)
    t = InterruptAt(4)
    stopped = Member(
        trajs, k0, dataclasses.replace(tc, seed=s0), t, t.start_run("a"), tmp_path / "a"
    )
    with pytest.raises(KeyboardInterrupt):
        train_group([stopped], cfg, progress=False)
    fresh = Member(trajs, k1, dataclasses.replace(tc, seed=s1), ckpt_dir=tmp_path / "b")
    got = train_group([stopped, fresh], cfg, resume=True, progress=False)  # at 4 and at 0
    for g, (k, s) in zip(got, data[:2], strict=True):
        alone = train(trajs, k, cfg, dataclasses.replace(tc, seed=s), progress=False)
        assert max_diff(g.model, alone.model) < TOL
    assert torch.load(tmp_path / "b" / CKPT_NAME, weights_only=False)["iter"] == tc.iters


def test_group_refuses_members_of_another_shape_or_recipe():
    trajs, keys = synthetic()
    tc = recipe()
    three = [np.array([1, 2, k[-1]]) for k in keys]  # K = 3 beside K = 2
    with pytest.raises(BenchError, match="model shape"):
        train_group([Member(trajs, keys, tc), Member(trajs, three, tc)], tiny_cfg())
    with pytest.raises(BenchError, match="but the seed"):
        train_group([Member(trajs, keys, tc), Member(trajs, keys, recipe(lr=3e-3))], tiny_cfg())


def test_clip_grad_norms_is_torchs_clip_per_member():
    g = torch.Generator().manual_seed(0)
    grads = [torch.randn(3, 4, 5, generator=g), torch.randn(3, 7, generator=g)]
    for x in grads:
        x[1] *= 0.1  # member 1's norm is below the limit: left as it is
    want = []
    for m in range(3):
        ps = [torch.nn.Parameter(torch.zeros_like(x[m])) for x in grads]
        for p, x in zip(ps, grads, strict=True):
            p.grad = x[m].clone()
        torch.nn.utils.clip_grad_norm_(ps, 2.0)
        want.append([p.grad for p in ps])
    norms = clip_grad_norms_(grads, 2.0)
    assert norms[1] < 2.0 < norms[0] and norms[2] > 2.0
    for m in range(3):
        for x, w in zip(grads, want[m], strict=True):
            torch.testing.assert_close(x[m], w, rtol=1e-6, atol=0)
