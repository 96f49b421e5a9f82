"""InfoCon: time embedding, codebook EMA, gradient routing, ablations, hyper-network, labelling."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bench.errors import BenchError
from bench.labelling import check_labels, get_spec
from bench.metrics import his
from bench.tasks import get_task
from bench.tracking import NullTracker
from bench.types import Trajectory
from methods.infocon import PRESETS, InfoCon, InfoConConfig
from methods.infocon.labeller import keys_from_concepts
from methods.infocon.model import run_ends
from methods.infocon.nets import (
    Codebook,
    Compatibility,
    HyperLinear,
    time_angle,
    time_decode,
    time_embed,
)

torch.set_num_threads(1)
S, A = 10, 4


def synth_traj(rng: np.random.Generator, seed: int) -> Trajectory:
    """Piecewise-linear reach -> grasp -> carry; `is_grasped` once the gripper has closed."""
    t1, t2, t3 = int(rng.integers(25, 40)), 6, int(rng.integers(25, 40))
    ee0, cube, goal = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
    ee, grip, obj = [], [], []
    for i in range(t1):  # reach
        ee.append(ee0 + (cube - ee0) * (i / t1)), grip.append(1.0), obj.append(cube)
    for i in range(t2):  # grasp
        ee.append(cube), grip.append(1.0 - (i + 1) / t2), obj.append(cube)
    for i in range(t3 + 1):  # carry
        p = cube + (goal - cube) * (i / t3)
        ee.append(p), grip.append(0.0), obj.append(p)
    ee_a, grip_a, obj_a = np.array(ee), np.array(grip)[:, None], np.array(obj)
    obs = np.concatenate([ee_a, grip_a, obj_a, np.repeat(goal[None], len(ee_a), 0)], 1).astype(
        np.float32
    )
    actions = (np.diff(obs[:, :4], axis=0) * 10).astype(np.float32)
    return Trajectory(
        obs=obs,
        actions=actions,
        seed=seed,
        task="PickCube",
        flags={"is_grasped": grip_a[:, 0] <= 0},
    )


def synth_set(n: int, seed: int = 0) -> list[Trajectory]:
    rng = np.random.default_rng(seed)
    return [synth_traj(rng, i) for i in range(n)]


def batch(cfg: InfoConConfig, B: int = 4, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    L = cfg.context
    length = torch.tensor([L + 30, L + 30, L, L // 2])[:B]
    start = torch.tensor([0, 17, 0, 0])[:B]
    t = start[:, None] + torch.arange(L)[None]
    return {
        "states": torch.randn(B, L, S, generator=g),
        "actions": torch.randn(B, L, A, generator=g),
        "t": t,
        "mask": t < length[:, None],
        "length": length,
    }


# ---- time embedding ------------------------------------------------------------------------
def test_time_embedding_unit_norm_and_cosine_bound():
    g = torch.Generator().manual_seed(0)
    amp = 0.2
    z1, z2 = torch.randn(500, 16, generator=g), torch.randn(500, 16, generator=g)
    u1, u2 = torch.rand(500, generator=g), torch.rand(500, generator=g)
    e1, e2 = time_embed(z1, u1, amp), time_embed(z2, u2, amp)
    assert torch.allclose(e1.norm(dim=-1), torch.ones(500), atol=1e-6)
    bound = torch.cos(time_angle(u1, amp) - time_angle(u2, amp))  # = cos((u1-u2)·π/(1+A))
    assert torch.allclose(bound, torch.cos((u1 - u2) * math.pi / (1 + amp)), atol=1e-6)
    cos = (e1 * e2).sum(-1)
    assert (cos <= bound + 1e-6).all()
    same = (time_embed(z1, u2, amp) * time_embed(z1, u1, amp)).sum(-1)
    assert torch.allclose(same, bound, atol=1e-5)  # equal features reach the bound
    # the ends of the episode are never identical, even for identical features (A > 0)
    far = (time_embed(z1[:1], torch.zeros(1), amp) * time_embed(z1[:1], torch.ones(1), amp)).sum()
    assert far == pytest.approx(math.cos(math.pi / (1 + amp)), abs=1e-6) and far < 1.0
    d, u = time_decode(e1, amp)
    assert torch.allclose(u, u1, atol=1e-4) and torch.allclose(
        d, torch.nn.functional.normalize(z1, dim=-1), atol=1e-4
    )


def test_ema_moves_assigned_prototype_and_leaves_the_others():
    torch.manual_seed(0)
    cb = Codebook(4, 8, 16, amp=0.2, tau=0.1, ema=0.9, learn_radius=False)
    before = cb.table().clone()
    e = time_embed(
        torch.randn(6, 8), torch.full((6,), 0.3), 0.2
    )  # 6 states, all assigned to concept 1
    idx = torch.ones(6, dtype=torch.long)
    cb.ema_update(e, idx)
    after = cb.table()
    mean = e.sum(0) / (1 + 6)
    expect = torch.nn.functional.normalize(0.9 * before[1] + 0.1 * mean, dim=0)
    assert torch.allclose(after[1], expect, atol=1e-5)
    target = torch.nn.functional.normalize(e.mean(0), dim=0)
    assert (after[1] @ target) > (before[1] @ target) + 1e-3  # moved toward the assigned mean
    for k in (0, 2, 3):
        assert torch.allclose(after[k], before[k], atol=1e-6)
    assert not cb.direction.requires_grad and "direction" not in dict(cb.named_parameters())


# ---- gradient routing ----------------------------------------------------------------------
def _grads_after(model: InfoCon, loss: torch.Tensor) -> dict[str, float]:
    model.zero_grad(set_to_none=True)
    loss.backward(retain_graph=True)
    groups = {
        "encoder": model.encoder,
        "future": model.future,
        "policy": model.policy,
        "recon": model.recon,
        "compat": model.compat,
    }
    out = {
        k: sum(float(p.grad.abs().sum()) for p in m.parameters() if p.grad is not None)
        for k, m in groups.items()
    }
    c = model.codebook.codes.grad
    out["codes"] = 0.0 if c is None else float(c.abs().sum())
    return out


def test_gradient_routing():
    cfg = InfoConConfig.baby()
    torch.manual_seed(0)
    model = InfoCon(cfg, S, A).train()
    terms = model.losses(batch(cfg), progress=0.3)
    assert set(terms) == {"a", "gen", "rec", "dis", "ent"}
    g = {k: _grads_after(model, v) for k, v in terms.items()}
    # the hyper-network codes are trained by L_dis only
    assert g["dis"]["codes"] > 0
    for k in ("a", "gen", "rec", "ent"):
        assert g[k]["codes"] == 0.0, k
    # the encoder learns from L_a through ∂C/∂s (second order), and from L_gen / L_rec
    assert g["a"]["encoder"] > 0 and g["gen"]["encoder"] > 0 and g["rec"]["encoder"] > 0
    assert g["a"]["compat"] > 0 and g["a"]["policy"] > 0 and g["a"]["future"] == 0.0
    assert g["gen"]["policy"] == 0.0 and g["gen"]["compat"] == 0.0 and g["gen"]["future"] > 0
    # prototypes are buffers moved by EMA only: nothing can route a gradient into them
    for name in ("direction", "anchor"):
        assert not getattr(model.codebook, name).requires_grad
    assert "codebook.direction" not in dict(model.named_parameters())


def test_second_order_term_is_what_trains_the_encoder_from_l_a():
    """Without create_graph the policy input g would be a constant: L_a would not reach φ."""
    cfg = InfoConConfig.baby()
    torch.manual_seed(0)
    model = InfoCon(cfg, S, A).train()
    a = model.losses(batch(cfg), progress=0.3, update_ema=False)["a"]
    (ge,) = torch.autograd.grad(a, [model.encoder.gpt.blocks[0].c_attn.weight], allow_unused=True)
    assert ge is not None and float(ge.abs().sum()) > 0


@pytest.mark.parametrize("name", list(PRESETS))
def test_each_ablation_preset_removes_its_terms(name):
    cfg = get_spec(name).make_config("smoke", {"context": 20})
    torch.manual_seed(0)
    model = InfoCon(cfg, S, A).train()
    terms = model.losses(batch(cfg), progress=0.7)
    g = _grads_after(model, model.total(terms, 0.7))
    if name == "infocon_generative_only":
        assert set(terms) == {"gen", "rec", "ent"}
        assert g["policy"] == 0.0 and g["compat"] == 0.0 and g["codes"] == 0.0 and g["future"] > 0
    elif name == "infocon_discriminative_only":
        assert set(terms) == {"a", "dis", "rec", "ent"}
        assert g["future"] == 0.0 and g["policy"] > 0 and g["codes"] > 0
    else:
        assert set(terms) == {"a", "gen", "dis", "rec", "ent"}
        assert all(v > 0 for v in g.values())
        assert (cfg.pretrain_iters == 0) == (name == "infocon_no_pretrain")


def test_generative_term_schedules():
    ramp = InfoCon(InfoConConfig.baby(), S, A)
    half = InfoCon(InfoConConfig.baby(gen_schedule="half"), S, A)
    assert [ramp.c_gen(p) for p in (0.0, 0.25, 0.5, 0.9)] == [0.0, 0.5, 1.0, 1.0]
    assert [half.c_gen(p) for p in (0.0, 0.49, 0.5, 0.9)] == [0.0, 0.0, 1.0, 1.0]


# ---- hyper-network -------------------------------------------------------------------------
def test_factorised_hyper_network_equals_per_token_weights():
    torch.manual_seed(0)
    h = HyperLinear(rank=2, n_in=16, n_out=12)
    torch.nn.init.normal_(h.gen.weight)
    torch.nn.init.normal_(h.gen.bias)
    x, r = torch.randn(50, 16), torch.randn(50, 2)
    fast, naive = h(x, r), h.forward_naive(x, r)
    assert torch.allclose(fast, naive, atol=1e-4 * float(naive.abs().max()))
    gf = torch.autograd.grad(fast.square().sum(), [h.gen.weight, h.gen.bias])
    gn = torch.autograd.grad(naive.square().sum(), [h.gen.weight, h.gen.bias])
    for a, b in zip(gf, gn, strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-4 * float(b.abs().max()))
    c = Compatibility(S, 16, rank=2, tau=0.1)
    xw, codes = c.project(torch.randn(40, S)), torch.randn(5, 32)
    assert torch.allclose(c.all(xw, codes), c.all_naive(xw, codes), atol=1e-4)
    own = c.own(xw, codes[torch.arange(40) % 5])
    assert torch.allclose(
        own, c.all_naive(xw, codes)[torch.arange(40) % 5, torch.arange(40)], atol=1e-4
    )


def test_discriminative_convention_own_states_low():
    """Minimising L_dis drives C_k low on concept k's states and high elsewhere."""
    torch.manual_seed(0)
    model = InfoCon(InfoConConfig.baby(), S, A)
    cls = torch.arange(64) % 3
    xw_s = torch.randn(64, S) + 3.0 * torch.randn(3, S)[cls]  # three clusters of states
    onehot = torch.nn.functional.one_hot(cls, model.cfg.num_concepts).float()
    opt = torch.optim.Adam(list(model.compat.parameters()) + [model.codebook.codes], lr=1e-2)
    for _ in range(60):
        logits = model.compat.all(
            model.compat.project(xw_s), model.codebook.norm_codes(model.codebook.codes)
        )
        loss = model._dis(logits, onehot, torch.ones(64, dtype=torch.bool), 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    c = torch.sigmoid(logits.detach())[:3]  # (3, 64)
    own = onehot[:, :3].t().bool()
    assert c[own].mean() < 0.3 and c[~own].mean() > 0.7


# ---- labelling -----------------------------------------------------------------------------
def test_run_ends_and_keys_from_concepts():
    idx = torch.tensor([[0, 0, 1, 1, 1, 2], [3, 3, 3, 3, 0, 0]])
    valid = torch.tensor([[True] * 6, [True, True, True, False, False, False]])
    assert run_ends(idx, valid).tolist() == [[1, 1, 4, 4, 4, 5], [2, 2, 2, 3, 4, 5]]
    keys = keys_from_concepts(np.array([0, 0, 1, 1, 0, 2, 2]), 4)
    assert keys.tolist() == [4, 3, 6, -1]


def _fitted(name: str = "infocon", n: int = 6, **over):
    lab = get_spec(name).build(
        get_task("PickCube"),
        "smoke",
        {"pretrain_iters": 3, "iters": 4, "batch_size": 4, "context": 20, **over},
    )
    trajs = synth_set(n)
    lab.fit(trajs)
    return lab, trajs


def test_sliding_window_labels_equal_one_window_per_state():
    lab, trajs = _fitted()
    tr = trajs[0]
    L = lab.config.context
    got = lab.concepts(tr)
    assert got.shape == (tr.num_obs,)
    for t in (0, L - 1, L, tr.num_obs - 1):
        s = max(0, t - L + 1)
        steps = s + np.arange(L)
        st = np.zeros((L, S), np.float32)
        ac = np.zeros((L, A), np.float32)
        n = min(L, tr.num_obs - s)
        st[:n] = tr.obs[s : s + n]
        na = min(L, tr.num_steps - s)
        ac[:na] = tr.actions[s : s + na]
        b = {
            "states": torch.from_numpy(st)[None],
            "actions": torch.from_numpy(ac)[None],
            "t": torch.from_numpy(steps)[None],
            "mask": torch.from_numpy(steps < tr.num_obs)[None],
            "length": torch.tensor([tr.num_obs]),
        }
        assert lab.model.assign(b)[0, t - s].item() == got[t]


def test_fit_label_save_load_and_pretrain_reuse(tmp_path):
    tracker = NullTracker()
    run = tracker.start_run("t")
    trajs = synth_set(6)
    lab = get_spec("infocon").build(
        get_task("PickCube"),
        "smoke",
        {"pretrain_iters": 3, "iters": 4, "batch_size": 4, "context": 20},
    )
    lab.cache_dir = tmp_path / "cache"
    lab.fit(trajs, tracker=tracker, run_id=run)
    labels = [lab.label(t) for t in trajs]
    for lb, tr in zip(labels, trajs, strict=True):
        check_labels(lb, lab.num_slots, tr)
        assert lb.max() == tr.num_obs - 1  # the final run ends at the last state
    metrics = tracker.runs[run].metrics
    for k in ("rec", "gen", "a", "dis", "ent", "loss", "pretrain_rec", "pretrain_ent", "his"):
        assert f"infocon/{k}" in metrics, k
    assert len(list((tmp_path / "cache").glob("infocon_pretrain_*.pt"))) == 1
    # save -> load round-trip
    lab.save(tmp_path / "m.pt")
    other = get_spec("infocon").build(
        get_task("PickCube"),
        "smoke",
        {"pretrain_iters": 3, "iters": 4, "batch_size": 4, "context": 20},
    )
    other.load(tmp_path / "m.pt")
    assert all((other.label(t) == lb).all() for t, lb in zip(trajs, labels, strict=True))
    wrong = get_spec("infocon").build(get_task("PickCube"), "smoke", {"iters": 5, "context": 20})
    with pytest.raises(BenchError):
        wrong.load(tmp_path / "m.pt")
    # a preset with the same pretraining reuses the checkpoint; the result equals a fresh fit
    abl = get_spec("infocon_discriminative_only").build(
        get_task("PickCube"),
        "smoke",
        {"pretrain_iters": 3, "iters": 4, "batch_size": 4, "context": 20},
    )
    abl.cache_dir = tmp_path / "cache"
    abl.fit(trajs)
    assert any("infocon/pretrain_reused" in h for h in abl.history)
    fresh, _ = _fitted("infocon_discriminative_only")
    assert all((abl.label(t) == fresh.label(t)).all() for t in trajs)


def test_deterministic_for_a_seed():
    a, trajs = _fitted()
    b, _ = _fitted()
    assert all((a.label(t) == b.label(t)).all() for t in trajs)


def test_diagnostics():
    lab = get_spec("infocon").build(get_task("PickCube"), "smoke", {"num_concepts": 3})
    d = lab.diagnostics([np.array([0, -1, 3]), np.array([1, -1, -1])])
    assert d == {
        "concepts/activated": 1.5,
        "concepts/rate/0": 1.0,
        "concepts/rate/1": 0.0,
        "concepts/rate/2": 0.5,
    }


def test_presets_are_registered():
    names = {
        "infocon",
        "infocon_generative_only",
        "infocon_discriminative_only",
        "infocon_no_pretrain",
    }
    from bench.labelling import registry

    assert names <= set(registry())
    assert get_spec("infocon").make_config("paper").iters == 1_600_000
    assert get_spec("infocon").make_config("paper").batch_size == 256


# ---- learning ------------------------------------------------------------------------------
@pytest.mark.slow
def test_small_infocon_beats_last_state_on_his():
    """Held-out synthetic pick trajectories; determinism itself is checked by the fast tests."""
    task = get_task("PickCube")
    train, test = synth_set(40, seed=0), synth_set(20, seed=1)
    lab = get_spec("infocon").build(
        task,
        "smoke",
        {
            "pretrain_iters": 200,
            "iters": 400,
            "batch_size": 16,
            "lr": 5e-4,
            "warmup_iters": 20,
            "his_checkpoints": 0,
        },
    )
    lab.fit(train)
    gt = [task.ground_truth_keys(t.flags) for t in test]
    ours = his([lab.label(t) for t in test], gt).mean
    last = his([np.array([t.num_obs - 1]) for t in test], gt).mean
    print(f"HIS infocon {ours:.2f} vs last_state {last:.2f}")
    assert ours < 0.6 * last, (ours, last)


@pytest.mark.sim
def test_bench_label_smoke_gives_k_slots_for_every_demo(sim_workdir, demo_sets):
    import json
    import subprocess
    import sys

    demo_sets("PickCube", 4)  # the smoke profile's demo count (shared with other tests)
    out_json = sim_workdir / "infocon_labels.json"
    cmd = [
        sys.executable,
        "-m",
        "bench.cli",
        "label",
        "--method",
        "infocon",
        "--task",
        "PickCube",
        "--profile",
        "smoke",
        "--out",
        str(out_json),
        "--workdir",
        str(sim_workdir),
        "--tracking-uri",
        "none",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    doc = json.loads(out_json.read_text())
    assert doc["num_slots"] == 10 and len(doc["labels"]) == 4
    assert all(len(v) == 10 and max(v) >= 0 for v in doc["labels"].values())


@pytest.mark.parametrize("recompute", [False, True])
def test_fused_block_matches_reference_composition(recompute):
    """The memory-lean fused backward gives the same values and gradients as plain modules."""
    from methods.infocon.nets import Block

    torch.manual_seed(0)
    blk = Block(16, 4, 0.0, recompute=recompute).double()
    for p in blk.parameters():
        torch.nn.init.normal_(p, 0.0, 0.3)
    x = torch.randn(3, 7, 16, dtype=torch.double, requires_grad=True)
    assert torch.autograd.gradcheck(blk, (x,))
    g1 = torch.autograd.grad(blk(x).square().sum(), [x, *blk.parameters()])
    g2 = torch.autograd.grad(blk.forward_reference(x).square().sum(), [x, *blk.parameters()])
    assert torch.allclose(blk(x), blk.forward_reference(x))
    for a, b in zip(g1, g2, strict=True):
        assert torch.allclose(a, b, atol=1e-10)


def _stage_fit(tmp_path, seed: int):
    """label_stage (the pipeline's) on a synthetic set: labels and the saved codebook."""
    from bench.pipeline import label_stage
    from bench.spec import resolve

    trajs = synth_set(6)
    over = {"pretrain_iters": 3, "iters": 4, "batch_size": 4, "context": 20}
    spec = resolve("infocon", "PickCube", "smoke", overrides=over, seed=seed)
    ls = label_stage(spec, trajs, tmp_path)
    ckpt = tmp_path / "labels" / "PickCube" / "checkpoints" / f"infocon-{ls.cache_key}.pt"
    state = torch.load(ckpt, map_location="cpu", weights_only=True)["state_dict"]
    codebook = {k: v for k, v in state.items() if k.endswith(("direction", "codes"))}
    return ls, codebook


def test_run_seed_reaches_infocon(tmp_path):
    """`--seed` is InfoCon's seed: two seeds give different codebooks (and cache keys); the same
    seed twice (fresh workdirs, no cache) gives identical labels. Failed before: the fit
    re-seeded from its config's seed (0) whatever the run seed."""
    a, cb_a = _stage_fit(tmp_path / "a", 0)
    b, cb_b = _stage_fit(tmp_path / "b", 1)
    a2, cb_a2 = _stage_fit(tmp_path / "a2", 0)
    assert a.config["seed"] == 0 and b.config["seed"] == 1
    assert a.cache_key != b.cache_key
    assert any(not torch.equal(cb_a[k], cb_b[k]) for k in cb_a)
    assert all(torch.equal(cb_a[k], cb_a2[k]) for k in cb_a)
    assert all((a.labels[s] == a2.labels[s]).all() for s in a.labels)
