"""The evaluator without the simulator: how a wave is cut into policy batches, the parent's torch
threads during evaluation, and that the thread count does not change a policy's actions."""

import dataclasses

import numpy as np
import pytest
import torch

from bench.evaluate import _Simulators, _torch_threads, policy_threads


def _sims(parts: list[tuple[int, int]]) -> _Simulators:
    """A _Simulators with no processes whose current wave is `parts` (start, stop) per worker."""
    sims = _Simulators.__new__(_Simulators)
    sims._active = [(f"w{j}", slice(a, b)) for j, (a, b) in enumerate(parts)]
    return sims


def _layout(groups):
    return [([(c, f, k) for c, f, k in g.parts], g.index.tolist()) for g in groups]


@pytest.mark.parametrize(
    "parts, halves",
    [
        # 2 workers x 8 envs: each worker's first 4 envs, then its last 4
        (
            [(0, 8), (8, 16)],
            [
                ([("w0", 0, 4), ("w1", 0, 4)], [0, 1, 2, 3, 8, 9, 10, 11]),
                ([("w0", 4, 4), ("w1", 4, 4)], [4, 5, 6, 7, 12, 13, 14, 15]),
            ],
        ),
        # one env per worker: alternate workers
        ([(0, 1), (1, 2)], [([("w0", 0, 1)], [0]), ([("w1", 0, 1)], [1])]),
        # uneven wave (3 episodes on 2 workers): 2 + 1
        ([(0, 2), (2, 3)], [([("w0", 0, 1)], [0]), ([("w0", 1, 1), ("w1", 0, 1)], [1, 2])]),
        # a single episode: one batch
        ([(0, 1)], [([("w0", 0, 1)], [0])]),
    ],
)
def test_overlap_cuts_each_wave_into_two_halves_covering_every_episode_once(parts, halves):
    sims = _sims(parts)
    assert _layout(sims.groups(overlap=True)) == halves
    n = parts[-1][1]
    whole = _layout(sims.groups(overlap=False))
    assert whole == [([(f"w{j}", 0, b - a) for j, (a, b) in enumerate(parts)], list(range(n)))]


def test_parent_threads_leave_the_workers_their_cores_and_are_restored(monkeypatch):
    monkeypatch.setattr("os.sched_getaffinity", lambda _pid: set(range(8)), raising=False)
    assert policy_threads(2) == 6 and policy_threads(8) == 1 and policy_threads(16) == 1
    before = torch.get_num_threads()
    with _torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before
    with pytest.raises(RuntimeError), _torch_threads(1):
        raise RuntimeError
    assert torch.get_num_threads() == before


def test_cotpc_actions_do_not_depend_on_the_parents_thread_count():
    """The evaluator runs the policy with fewer threads than torch's default: same actions."""
    from bench.policies import get_policy
    from bench.policies.cotpc.inference import Policy
    from bench.policies.cotpc.model import CoTPC

    S, A, B = 42, 8, 16
    cfg = dataclasses.replace(
        get_policy("cotpc").make_configs("cpu")[0], state_dim=S, action_dim=A, max_timestep=128
    )
    torch.manual_seed(0)
    model = CoTPC(cfg)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.3)  # non-trivial outputs (the init gives near-zero actions)
    pol = Policy(model, np.zeros(S, np.float32), np.ones(S, np.float32))
    obs = np.random.default_rng(0).normal(size=(cfg.context + 5, B, S)).astype(np.float32)
    before, out = torch.get_num_threads(), []
    try:
        for n in (2, 1):
            torch.set_num_threads(n)
            pol.reset(B)
            out.append(np.stack([pol.act(o) for o in obs]))
    finally:
        torch.set_num_threads(before)
    assert np.abs(out[0]).max() > 0.1
    # bit-identical where first tested; an AMD EPYC takes other kernels per thread count
    # (max 4e-6 apart, 2026-12-17): float rounding, not a different policy
    np.testing.assert_allclose(out[0], out[1], rtol=0, atol=1e-5)


def test_perf_eval_alternates_the_two_sides_and_reports_the_median_ratio(monkeypatch):
    """`bench perf eval --repeats N`: random and policy runs alternate; the ratio reported is
    the median of the per-pair ratios (a load that comes and goes hits both sides)."""
    import types

    import bench.evaluate
    import bench.sim
    from bench.perf_sim import eval_overhead
    from bench.tasks import get_task

    class FakeEnv:
        action_space = types.SimpleNamespace(shape=(8,))

        def reset(self, seed=None):
            return np.zeros((1, 30), np.float32), {}

        def close(self):
            pass

    order: list[str] = []
    speeds = iter([100.0, 50.0, 100.0, 90.0, 200.0, 140.0])  # pairs: 0.5, 0.9, 0.7

    def fake_evaluate(policy, task, seeds, **kw):
        order.append(type(policy).__name__)
        return types.SimpleNamespace(steps_per_s=next(speeds))

    monkeypatch.setattr(bench.sim, "make_env", lambda task: FakeEnv())
    monkeypatch.setattr(bench.evaluate, "evaluate", fake_evaluate)
    task = get_task("PickCube")
    monkeypatch.setattr(type(task), "unseen_seeds", lambda self, n: list(range(n)))
    out = eval_overhead(task, episodes=2, workers=1, envs_per_worker=1, profile="smoke", repeats=3)
    assert order == ["RandomPolicy", "Policy"] * 3
    assert out["ratios"] == pytest.approx([0.5, 0.9, 0.7])
    assert out["ratio"] == pytest.approx(0.7)
