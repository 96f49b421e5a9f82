"""CoTPC model, trainer and policy on tiny synthetic data (fast)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from bench.errors import BenchError
from bench.policies.cotpc.config import CoTPCConfig, TrainConfig
from bench.policies.cotpc.inference import Policy
from bench.policies.cotpc.model import CoTPC, attention_mask, cotpc_loss
from bench.policies.cotpc.train import CKPT_NAME, train
from bench.policies.training import STD_FLOOR, Batcher, lr_at, state_stats
from bench.tracking import NullTracker
from bench.types import Trajectory
from bench.windows import WindowDataset

S, A, K = 5, 3, 2


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


def synthetic(n: int = 6, seed: int = 0) -> tuple[list[Trajectory], list[np.ndarray]]:
    """Trajectories whose action is a fixed linear function of the state (learnable)."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(S, A)) * 0.3
    trajs, keys = [], []
    for i in range(n):
        T = int(rng.integers(12, 30))
        obs = np.cumsum(rng.normal(size=(T + 1, S)) * 0.2, 0).astype(np.float32)
        act = np.tanh(obs[:-1] @ w).astype(np.float32)
        trajs.append(Trajectory(obs=obs, actions=act, seed=i, task="Synthetic"))
        keys.append(np.array([T // 2, T] if i % 2 else [-1, T], dtype=np.int64))
    return trajs, keys


def tiny_cfg(**kw) -> CoTPCConfig:
    return CoTPCConfig.baby(
        state_dim=S, action_dim=A, num_slots=K, context=8, max_timestep=64, **kw
    )


# -- mask ----------------------------------------------------------------------------------
def test_attention_mask_pattern():
    k, L = 3, 4
    r = torch.tensor([0, 2, 3])
    m = attention_mask(k, L, r)[:, 0]  # (B, N, N)
    N = k + 2 * L
    assert m.shape == (3, N, N) and m.dtype == torch.bool
    for b, rb in enumerate(r.tolist()):
        for i in range(N):
            for j in range(N):
                if j < k:
                    want = True  # everything sees the query tokens
                elif i < k:
                    want = (j - k) <= 2 * rb  # queries: s_0, a_0, .., s_r (not a_r)
                else:
                    want = j <= i  # causal among state/action tokens
                assert bool(m[b, i, j]) == want, (b, i, j)
    # query rows of sample 1 (r=2) see s_0..s_2 = token offsets 0..4, not a_2 (offset 5)
    assert m[1, 0, k + 4] and not m[1, 0, k + 5]


def test_model_respects_mask():
    """State token t's output does not depend on later tokens; queries ignore history after r."""
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = CoTPC(cfg).eval()
    torch.nn.init.normal_(model.query, std=0.5)
    torch.nn.init.normal_(model.local_pos, std=0.5)
    B, L = 2, cfg.context
    s, a = torch.randn(B, L, S), torch.randn(B, L, A)
    start, r = torch.tensor([0, 5]), torch.tensor([3, 3])
    act, key = model(s, a, start, r)
    s2, a2 = s.clone(), a.clone()
    s2[:, 4:] += 1.0  # change states after r
    a2[:, 3:] += 1.0  # change actions from a_r on
    act2, key2 = model(s2, a2, start, r)
    torch.testing.assert_close(key, key2)  # queries only see s_0..s_3, a_0..a_2
    torch.testing.assert_close(act[:, :4], act2[:, :4])  # s_t sees s_<=t, a_<t and the queries
    assert not torch.allclose(act[:, 4:], act2[:, 4:])
    # the evaluation path returns the action of state r
    torch.testing.assert_close(model.act(s, a, start, r), act[torch.arange(B), r, 0])


# -- loss ----------------------------------------------------------------------------------
def test_loss_ignores_absent_slots_and_padding():
    g = torch.Generator().manual_seed(0)
    act_pred, actions = torch.randn(2, 4, A, generator=g), torch.randn(2, 4, A, generator=g)
    key_pred, key_states = torch.randn(2, K, S, generator=g), torch.randn(2, K, S, generator=g)
    action_mask = torch.tensor([[True, True, True, False], [True, True, False, False]])
    key_mask = torch.tensor([[True, False], [True, True]])
    base = cotpc_loss(act_pred, key_pred, actions, action_mask, key_states, key_mask, 0.1)
    ks2 = key_states.clone()
    ks2[0, 1] = 1e6  # absent slot's target
    a2 = actions.clone()
    a2[1, 3] = 1e6  # padded step's target
    other = cotpc_loss(act_pred, key_pred, a2, action_mask, ks2, key_mask, 0.1)
    for x, y in zip(base, other, strict=True):
        assert torch.equal(x, y)
    ks3 = key_states.clone()
    ks3[0, 0] += 1.0  # a present slot does count
    assert cotpc_loss(act_pred, key_pred, actions, action_mask, ks3, key_mask, 0.1)[2] > base[2]
    total, act_l, key_l = base
    torch.testing.assert_close(total, act_l + 0.1 * key_l)
    want_key = ((key_pred - key_states) ** 2).mean(-1)[key_mask].mean()
    torch.testing.assert_close(key_l, want_key)


def test_lr_schedule():
    cfg = TrainConfig(iters=100, lr=1.0, warmup_iters=10, min_lr_ratio=0.1)
    assert lr_at(0, cfg) == pytest.approx(0.1)
    assert lr_at(10, cfg) == pytest.approx(1.0)
    assert lr_at(100, cfg) == pytest.approx(0.1)
    lrs = [lr_at(i, cfg) for i in range(10, 101)]
    assert all(a >= b for a, b in zip(lrs, lrs[1:], strict=False))


# -- training ------------------------------------------------------------------------------
def test_training_reduces_loss():
    trajs, keys = synthetic()
    tcfg = TrainConfig(
        iters=60, batch_size=16, lr=3e-3, warmup_iters=5, log_every=10, ckpt_every=1000
    )
    tracker = NullTracker()
    rid = tracker.start_run("t")
    policy = train(
        trajs, keys, tiny_cfg(), tcfg, tracker=tracker, run_id=rid, progress=False, device="cpu"
    )
    m = tracker.runs[rid].metrics
    assert {"train/loss", "train/action_loss", "train/key_loss", "train/lr"} <= set(m)
    losses = [v for _, v in m["train/loss"]]
    assert [s for s, _ in m["train/loss"]] == list(range(10, 61, 10))
    assert losses[-1] < 0.5 * losses[0], losses
    assert policy.config.state_dim == S and policy.config.num_slots == K
    obs = np.concatenate([t.obs for t in trajs])
    np.testing.assert_allclose(policy.state_mean, obs.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(policy.state_std, np.maximum(obs.std(0), STD_FLOOR), rtol=1e-5)
    assert not policy.model.training


def test_state_stats_floor_and_identity():
    obs = np.zeros((10, 3), np.float32)
    obs[:, 0] = np.arange(10)
    obs[:, 1] = 5.0 + 1e-5 * np.arange(10)  # near-constant: scale floored, not blown up
    tr = [Trajectory(obs=obs, actions=np.zeros((9, 1), np.float32), seed=0, task="x")]
    mean, std = state_stats(tr, True)
    np.testing.assert_allclose(mean, obs.mean(0), rtol=1e-6)
    np.testing.assert_allclose(std, [obs[:, 0].std(), STD_FLOOR, STD_FLOOR], rtol=1e-6)
    mean, std = state_stats(tr, False)
    assert np.all(mean == 0) and np.all(std == 1)


class InterruptAt(NullTracker):
    """Raises KeyboardInterrupt (as Ctrl-C or SIGTERM would) when step `at` is logged."""

    def __init__(self, at: int):
        super().__init__()
        self.at = at

    def log_metrics(self, run_id, metrics, step=None):
        super().log_metrics(run_id, metrics, step)
        if step == self.at:
            raise KeyboardInterrupt


def test_resume_matches_uninterrupted(tmp_path):
    trajs, keys = synthetic()
    cfg = tiny_cfg()
    tcfg = TrainConfig(iters=12, batch_size=8, lr=1e-3, warmup_iters=3, log_every=2, ckpt_every=4)
    full_tracker = NullTracker()
    fid = full_tracker.start_run("full")
    full = train(
        trajs, keys, cfg, tcfg, tracker=full_tracker, run_id=fid, progress=False, device="cpu"
    )
    for stop in (8, 6):  # on a periodic checkpoint; between checkpoints (saved on interrupt)
        d = tmp_path / f"ck{stop}"
        tracker = InterruptAt(stop)
        rid = tracker.start_run("killed")
        with pytest.raises(KeyboardInterrupt):
            train(
                trajs,
                keys,
                cfg,
                tcfg,
                tracker=tracker,
                run_id=rid,
                ckpt_dir=d,
                progress=False,
                device="cpu",
            )
        assert torch.load(d / CKPT_NAME, weights_only=False)["iter"] == stop
        resumed = train(
            trajs,
            keys,
            cfg,
            tcfg,
            tracker=tracker,
            run_id=rid,
            ckpt_dir=d,
            resume=True,
            progress=False,
            device="cpu",
        )
        assert (
            tracker.runs[rid].metrics["train/loss"] == full_tracker.runs[fid].metrics["train/loss"]
        )
        for (n1, p1), (_, p2) in zip(
            full.model.state_dict().items(), resumed.model.state_dict().items(), strict=True
        ):
            assert torch.equal(p1, p2), n1


def test_resume_rejects_other_config(tmp_path):
    trajs, keys = synthetic()
    tcfg = TrainConfig(iters=4, batch_size=4, warmup_iters=1, log_every=2, ckpt_every=2)
    train(trajs, keys, tiny_cfg(), tcfg, ckpt_dir=tmp_path, progress=False, device="cpu")
    with pytest.raises(BenchError, match="differs"):
        train(
            trajs,
            keys,
            tiny_cfg(),
            dataclasses.replace(tcfg, lr=1.0),
            ckpt_dir=tmp_path,
            resume=True,
            progress=False,
        )
    other_keys = [k.copy() for k in keys]
    other_keys[0][0] = 3
    with pytest.raises(BenchError, match="data differs"):
        train(trajs, other_keys, tiny_cfg(), tcfg, ckpt_dir=tmp_path, resume=True, progress=False)


# -- policy --------------------------------------------------------------------------------
def test_policy_act_and_roundtrip(tmp_path):
    torch.manual_seed(0)
    cfg = tiny_cfg()
    model = CoTPC(cfg)
    with torch.no_grad():  # a large last layer so that clipping matters
        model.action_head[-1].weight.mul_(1e4)
    pol = Policy(model, np.full(S, 0.5, np.float32), np.full(S, 2.0, np.float32))
    path = pol.save(tmp_path / "p.pt")
    pol2 = Policy.load(path)
    B = 3
    rng = np.random.default_rng(0)
    pol.reset(B)
    pol2.reset(B)
    outs = []
    for _ in range(cfg.context + 5):  # past the context: the window slides
        obs = rng.normal(size=(B, S)).astype(np.float32)
        a = pol.act(obs)
        assert a.shape == (B, A) and a.dtype == np.float32
        assert np.all(np.abs(a) <= 1.0)
        np.testing.assert_array_equal(a, pol2.act(obs))
        outs.append(a)
    assert np.any(np.abs(np.stack(outs)) == 1.0)  # clipped somewhere
    np.testing.assert_array_equal(pol2.state_mean, pol.state_mean)
    with pytest.raises(ValueError):
        pol.act(np.zeros((B + 1, S), np.float32))


def test_policy_matches_model_window():
    """act() at step t equals the model's action of state t on the window it was trained on."""
    torch.manual_seed(1)
    cfg = tiny_cfg()
    model = CoTPC(cfg).eval()
    for p in (model.query, model.local_pos, model.global_pos):
        torch.nn.init.normal_(p, std=0.5)
    mean, std = np.zeros(S, np.float32), np.ones(S, np.float32)
    pol = Policy(model, mean, std)
    pol.reset(2)
    T = cfg.context + 4
    obs = np.random.default_rng(0).normal(size=(T, 2, S)).astype(np.float32)
    acts = np.stack([pol.act(o) for o in obs])  # (T, 2, A)
    L = cfg.context
    for t in (0, 3, L - 1, L + 3):
        lo = max(0, t - L + 1)
        s = torch.from_numpy(obs[lo : t + 1].transpose(1, 0, 2))  # (2, n, S)
        a = torch.from_numpy(acts[lo : t + 1].transpose(1, 0, 2)).clone()  # (2, n, A)
        n = t + 1 - lo
        with torch.no_grad():
            want = model.act(s, a, torch.full((2,), lo), torch.full((2,), n - 1))
        np.testing.assert_allclose(acts[t], want.clamp(-1, 1).numpy(), atol=1e-5)


def test_policy_reset_envs_independent_histories():
    torch.manual_seed(2)
    model = CoTPC(tiny_cfg()).eval()
    torch.nn.init.normal_(model.local_pos, std=0.5)
    pol = Policy(model, np.zeros(S, np.float32), np.ones(S, np.float32))
    ref = Policy(model, np.zeros(S, np.float32), np.ones(S, np.float32))
    rng = np.random.default_rng(0)
    pol.reset(2)
    for _ in range(5):
        pol.act(rng.normal(size=(2, S)).astype(np.float32))
    pol.reset_envs([1])  # env 1 starts over; its actions equal a fresh single-env policy's
    ref.reset(1)
    for _ in range(3):
        o = rng.normal(size=(2, S)).astype(np.float32)
        np.testing.assert_allclose(pol.act(o)[1], ref.act(o[1:])[0], atol=1e-5)


def test_policy_bfloat16_close_to_float32(tmp_path):
    torch.manual_seed(3)
    model = CoTPC(tiny_cfg())
    pol = Policy(model, np.zeros(S, np.float32), np.ones(S, np.float32))
    path = pol.save(tmp_path / "p.pt")
    fast = Policy.load(path, dtype="bfloat16")
    assert fast.model.query.dtype == torch.bfloat16 and pol.model.query.dtype == torch.float32
    assert Policy.load(fast.save(tmp_path / "q.pt")).model.query.dtype == torch.float32
    rng = np.random.default_rng(0)
    pol.reset(2)
    fast.reset(2)
    for _ in range(12):
        o = rng.normal(size=(2, S)).astype(np.float32)
        a, b = pol.act(o), fast.act(o)
        assert b.dtype == np.float32
        np.testing.assert_allclose(a, b, atol=2e-2)


# -- remedies against compounding error -----------------------------------------------------
def test_input_noise_perturbs_training_inputs_only():
    """state_noise / action_noise change what the model conditions on, never the targets."""
    from bench.policies.training import Batcher
    from bench.windows import WindowDataset

    trajs, keys = synthetic()
    mean, std = state_stats(trajs, True)
    ds = WindowDataset(trajs, 8, keys)

    def batch(**noise):
        b = Batcher(ds, mean, std, torch.device("cpu"), **noise)
        return b(16, np.random.default_rng(0), torch.Generator().manual_seed(0))

    clean, noisy = batch(), batch(state_noise=0.2, action_noise=0.1)
    for k in ("actions", "key_states", "r", "start", "action_mask"):
        assert torch.equal(clean[k], noisy[k]), k  # targets and the window are unchanged
    assert torch.equal(
        clean["states"],
        (ds.batch(16, np.random.default_rng(0))["states"] - torch.from_numpy(mean))
        / torch.from_numpy(std),
    )
    assert torch.equal(clean["action_inputs"], clean["actions"])
    ds_ = (noisy["states"] - clean["states"]).std().item()
    da_ = (noisy["action_inputs"] - clean["actions"]).std().item()
    assert 0.15 < ds_ < 0.25 and 0.07 < da_ < 0.13, (ds_, da_)


def test_input_noise_is_seeded_and_off_by_default():
    trajs, keys = synthetic()
    tcfg = TrainConfig(iters=8, batch_size=8, warmup_iters=2, log_every=4, ckpt_every=100)
    run = lambda c: train(trajs, keys, tiny_cfg(), c, progress=False, device="cpu")  # noqa: E731
    w = lambda p: torch.cat([v.flatten() for v in p.model.state_dict().values()])  # noqa: E731
    base, noisy = run(tcfg), run(dataclasses.replace(tcfg, state_noise=0.2))
    assert not torch.equal(w(base), w(noisy))
    assert torch.equal(w(noisy), w(run(dataclasses.replace(tcfg, state_noise=0.2))))
    # evaluation inputs are never perturbed: the policy is deterministic
    obs = np.stack([t.obs[0] for t in trajs[:3]])
    noisy.reset(3)
    a1 = noisy.act(obs)
    noisy.reset(3)
    np.testing.assert_array_equal(a1, noisy.act(obs))


def test_policy_obs_index_drops_columns_and_survives_save(tmp_path):
    """A policy trained on some observation columns reads exactly those from the full obs."""
    trajs, keys = synthetic()
    tcfg = TrainConfig(iters=4, batch_size=8, warmup_iters=2, log_every=2, ckpt_every=100)
    idx = np.array([0, 1, 3, 4])  # of a 6-wide env observation: columns 2 and 5 are dropped
    view = [dataclasses.replace(t, obs=np.insert(t.obs, 2, 7.0, axis=1)[:, idx]) for t in trajs]
    p = train(view, keys, tiny_cfg(), tcfg, progress=False, device="cpu", obs_index=idx)
    full = np.insert(np.stack([t.obs[0] for t in trajs[:2]]), 2, 7.0, axis=1)  # (2, 6)
    p.reset(2)
    a = p.act(full)
    p.save(tmp_path / "p.pt")
    q = Policy.load(tmp_path / "p.pt")
    np.testing.assert_array_equal(q.obs_index, idx)
    q.reset(2)
    np.testing.assert_array_equal(a, q.act(full))
    p.reset(2)
    with pytest.raises(ValueError):
        p.act(full[:, idx])  # the learner view is not what a policy with obs_index takes


# -- action chunking with temporal ensembling (ACT, Zhao et al. 2023) ------------------------
def weights(policy: Policy) -> torch.Tensor:
    return torch.cat([v.flatten() for v in policy.model.state_dict().values()])


def test_chunk_of_one_is_todays_cotpc():
    """k = 1: today's head shape, loss and actions (the golden test pins the trained weights)."""
    cfg = tiny_cfg()
    assert cfg.action_chunk == 1
    torch.manual_seed(0)
    model = CoTPC(cfg)
    assert model.action_head[-1].weight.shape == (A, 256)
    trajs, keys = synthetic()
    ds = WindowDataset(trajs, cfg.context, keys)
    b = Batcher(ds, *state_stats(trajs, True), torch.device("cpu"))(
        8, np.random.default_rng(0), torch.Generator().manual_seed(0)
    )
    raw = ds.batch(8, np.random.default_rng(0))  # the same windows
    assert torch.equal(b["action_chunks"][:, :, 0], b["actions"])
    assert torch.equal(b["action_mask"], raw["t"] < (raw["length"] - 1)[:, None])  # old rule
    act, key = model(b["states"], b["action_inputs"], b["start"], b["r"])  # (B, L, 1, A)
    ks, km = b["key_states"], b["key_mask"]
    new = cotpc_loss(act, key, b["action_chunks"], b["chunk_mask"], ks, km, 0.1)
    old = cotpc_loss(act[:, :, 0], key, b["actions"], b["action_mask"], ks, km, 0.1)
    for x, y in zip(new, old, strict=True):
        assert torch.equal(x, y)
    # the policy executes the model's own action: the ensemble of one prediction is exact
    pol = Policy(model, np.zeros(S, np.float32), np.ones(S, np.float32))
    pol.reset(2)
    obs = np.random.default_rng(0).normal(size=(cfg.context + 3, 2, S)).astype(np.float32)
    hist_s, hist_a = torch.zeros(2, 0, S), torch.zeros(2, 0, A)
    for t, o in enumerate(obs):
        hist_s = torch.cat([hist_s, torch.from_numpy(o)[:, None]], 1)[:, -cfg.context :]
        hist_a = torch.cat([hist_a, torch.zeros(2, 1, A)], 1)[:, -cfg.context :]
        n = hist_s.shape[1]
        with torch.no_grad():
            start = torch.full((2,), t + 1 - n)
            want = model.act(hist_s, hist_a, start, torch.full((2,), n - 1)).clamp(-1, 1)
        got = pol.act(o)
        # the same model on the same history; the policy's batch of one step may take another
        # SIMD path than this call (seen on an AMD EPYC: 3e-9 apart), hence a float tolerance
        np.testing.assert_allclose(got, want.numpy(), rtol=1e-5, atol=1e-7)
        hist_a[:, -1] = torch.from_numpy(got)


def test_chunk_targets_reach_past_the_window_and_mask_the_trajectory_end():
    """Hand-made trajectories: action t is (t+1, -(t+1)); windows of 3 steps, chunks of 3."""
    acts = [np.stack([np.arange(1, T + 1), -np.arange(1, T + 1)], 1) for T in (5, 2)]
    trajs = [
        Trajectory(np.zeros((len(a) + 1, 1), np.float32), a.astype(np.float32), 0, "Synthetic")
        for a in acts
    ]
    ds = WindowDataset(trajs, context=3, chunk=3)
    b = ds.batch(64, np.random.default_rng(0))
    ch, m = b["action_chunks"].numpy(), b["chunk_mask"].numpy()  # (B, 3, 3, 2), (B, 3, 3)
    assert ch.shape == (64, 3, 3, 2) and m.shape == (64, 3, 3)
    for row in range(64):
        T = int(b["length"][row]) - 1  # actions in the trajectory
        for i, t in enumerate(b["t"][row].tolist()):
            for j in range(3):
                real = t + j < T
                assert m[row, i, j] == real
                want = [t + j + 1, -(t + j + 1)] if real else [0, 0]
                np.testing.assert_array_equal(ch[row, i, j], want)
    starts = {(int(b["traj"][r]), int(b["t"][r, 0])) for r in range(64)}
    assert {(0, 0), (0, 3), (1, 0)} <= starts  # every corner below was drawn
    first = next(r for r in range(64) if (int(b["traj"][r]), int(b["t"][r, 0])) == (0, 0))
    # the window's last step (t = 2) predicts a_2, a_3, a_4: two of them past the window's end
    np.testing.assert_array_equal(ch[first, 2, :, 0], [3, 4, 5])
    assert m[first, 2].all()
    last = next(r for r in range(64) if (int(b["traj"][r]), int(b["t"][r, 0])) == (0, 3))
    np.testing.assert_array_equal(m[last], [[True, True, False], [True, False, False], [False] * 3])


class FakeChunker(torch.nn.Module):
    """A stand-in CoTPC whose chunk made at absolute step s for env b predicts, for step s + i,
    the value f(b, s, i); it records the action history it was handed at each step."""

    def __init__(self, cfg: CoTPCConfig):
        super().__init__()
        self.config = cfg
        self.dummy = torch.nn.Parameter(torch.zeros(1))
        self.seen: list[torch.Tensor] = []

    @staticmethod
    def f(b: int, s: int, i: int) -> float:
        return (b * 300 + s * 7 + i * 3 + (s * i) % 5) / 1000.0  # distinct, within [-1, 1]

    def act_chunk(self, states, actions, start, r):  # noqa: ANN001
        self.seen.append(actions.clone())
        s = (start + r).tolist()
        k, a_dim = self.config.action_chunk, self.config.action_dim
        vals = [[self.f(b, s[b], i) for i in range(k)] for b in range(len(s))]
        return torch.tensor(vals)[:, :, None].expand(-1, -1, a_dim).clone()  # (B, k, A)


def ensemble_reference(b: int, t: int, t0: int, k: int, m: float) -> float:
    """The documented average for env b at step t of an episode started at step t0: the
    predictions made at s = max(t0, t-k+1) .. t, weights exp(-m i) with i = 0 the oldest."""
    made = list(range(max(t0, t - k + 1), t + 1))
    w = np.exp(-m * np.arange(len(made)))
    x = np.array([FakeChunker.f(b, s - t0, t - s) for s in made])
    return float((w * x).sum() / w.sum())


@pytest.mark.parametrize("lockstep", [True, False])
def test_temporal_ensemble_step_by_step_and_reset(lockstep):
    k, m, B = 3, 0.5, 2
    cfg = dataclasses.replace(tiny_cfg(action_chunk=k, ensemble_decay=m), context=4)
    model = FakeChunker(cfg)
    pol = Policy(model, np.zeros(S, np.float32), np.ones(S, np.float32))
    pol.reset(B)
    if not lockstep:
        pol.reset_envs([])  # the per-env path
    obs = np.zeros((B, S), np.float32)
    executed = []
    for t in range(cfg.context + 4):  # the first k-1 steps, a full buffer, a sliding window
        a = pol.act(obs)
        for b in range(B):
            np.testing.assert_allclose(a[b], ensemble_reference(b, t, 0, k, m), atol=1e-6)
        executed.append(a)
    # the history holds the executed (ensembled) actions: step 5's window is steps 2..5
    np.testing.assert_allclose(model.seen[5][:, :3].numpy(), np.stack(executed[2:5], 1))
    pol.reset_envs([1])  # env 1 starts over: its buffer is empty; env 0 carries on
    t1 = cfg.context + 4
    for t in range(t1, t1 + k + 1):
        a = pol.act(obs)
        np.testing.assert_allclose(a[0], ensemble_reference(0, t, 0, k, m), atol=1e-6)
        np.testing.assert_allclose(a[1], ensemble_reference(1, t, t1, k, m), atol=1e-6)
    pol.reset(B)  # everything starts over
    np.testing.assert_allclose(pol.act(obs)[:, 0], [FakeChunker.f(b, 0, 0) for b in range(B)])


def test_chunked_training_runs_acts_and_round_trips(tmp_path):
    """A few iterations of a baby chunk-4 CoTPC; its policy acts batched and survives save."""
    trajs, keys = synthetic()
    tcfg = TrainConfig(iters=4, batch_size=8, warmup_iters=1, log_every=2, ckpt_every=100)
    tracker = NullTracker()
    rid = tracker.start_run("t")
    cfg = tiny_cfg(action_chunk=4, ensemble_decay=0.1)
    pol = train(trajs, keys, cfg, tcfg, tracker=tracker, run_id=rid, progress=False, device="cpu")
    assert np.isfinite([v for _, v in tracker.runs[rid].metrics["train/action_loss"]]).all()
    assert pol.model.action_head[-1].weight.shape == (4 * A, 256)
    q = Policy.load(pol.save(tmp_path / "p.pt"))
    assert (q.config.action_chunk, q.config.ensemble_decay) == (4, 0.1)
    assert torch.equal(weights(pol), weights(q))
    obs = np.stack([np.stack([t.obs[i] for t in trajs[:3]]) for i in range(cfg.context + 3)])
    pol.reset(3)
    q.reset(3)
    for o in obs:  # the evaluator's lockstep path
        a = pol.act(o)
        assert a.shape == (3, A) and np.all(np.abs(a) <= 1.0)
        np.testing.assert_array_equal(a, q.act(o))
    assert pol._lockstep == cfg.context


def test_checkpoints_from_before_chunking_still_load(tmp_path):
    pol = Policy(CoTPC(tiny_cfg()), np.zeros(S, np.float32), np.ones(S, np.float32))
    path = pol.save(tmp_path / "p.pt")
    blob = torch.load(path, weights_only=False)
    for field in ("action_chunk", "ensemble_decay"):
        del blob["model_config"][field]
    torch.save(blob, path)
    assert Policy.load(path).config == pol.config


@pytest.mark.parametrize(
    "options, needle",
    [
        ({"action_chunk": 0}, "action_chunk must be >= 1"),
        ({"ensemble_decay": -1.0}, "ensemble_decay must be >= 0"),
        ({"action_chunk": "four"}, "action_chunk='four' is a string, expected int"),
        ({"action_chunks": 4}, "unknown config field.*valid: action_chunk, action_noise"),
    ],
)
def test_chunk_options_are_checked(options, needle):
    from bench.policies import get_policy

    with pytest.raises(BenchError, match=needle):
        get_policy("cotpc").make_configs("cpu", options)


def test_chunk_options_route_from_train_to_the_model_config():
    """`bench run --train action_chunk=4`: the Model config gets it; on (4) in `cpu` only."""
    from bench.policies import get_policy
    from bench.profiles import PROFILES
    from bench.spec import resolve

    spec = get_policy("cotpc")
    for profile in PROFILES:
        model, train_cfg = spec.make_configs(profile)
        assert model.action_chunk == (4 if profile in ("quick", "cpu") else 1)
    model, train_cfg = spec.make_configs("quick", {"action_chunk": 1, "lr": 1e-3})
    assert (model.action_chunk, train_cfg.lr) == (1, 1e-3)
    assert model.context == spec.make_configs("quick")[0].context  # the profile's shape stays

    def tags(profile, train):
        return resolve("awe", "PickCube", profile, policy="cotpc", train_overrides=train).tags()

    assert tags("quick", {"action_chunk": 1})["overrides"] == '{"train.action_chunk": 1}'
    assert tags("quick", {"action_chunk": 4}) == tags("quick", {})
    assert tags("cpu", {"action_chunk": 4}) == tags("cpu", {})
