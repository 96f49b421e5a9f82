"""InfoCon's options for the public code's choices (methods/infocon/config.py, issue 25 item 2):
each gives the public code's formula on a hand-made case, computed here by an independent
few-line formula, and the default keeps ours. The golden test (tests/test_infocon_golden.py)
pins the default fit itself."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bench.errors import BenchError
from bench.labelling import get_spec
from methods.infocon import InfoCon, InfoConConfig
from methods.infocon.config import PRESETS, PUBLIC_CODE
from methods.infocon.labeller import phase_lr
from methods.infocon.nets import MLP, Codebook, Compatibility
from tests.conftest import synthetic_traj

torch.set_num_threads(1)
S, A = 6, 3


# ---- 1. gradient clipping ------------------------------------------------------------------
@pytest.mark.parametrize("clip", [0.0, 1.0])
def test_grad_clip_zero_never_clips(monkeypatch, clip):
    """The public code clips nothing: `grad_clip=0` never calls the clipper; 1.0 clips every step."""
    calls: list[float] = []
    real = torch.nn.utils.clip_grad_norm_

    def spy(params, max_norm, *a, **kw):  # type: ignore[no-untyped-def]
        calls.append(float(max_norm))
        return real(params, max_norm, *a, **kw)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", spy)
    cfg = InfoConConfig.baby(grad_clip=clip, pretrain_iters=3, iters=4)
    lab = get_spec("infocon").instantiate(None, cfg)
    lab.progress = False
    lab.fit([synthetic_traj(seed=s, T=40, S=S, A=A) for s in range(2)])
    assert calls == ([] if clip == 0 else [1.0] * 7)


# ---- 2. MLP activation and head depth -------------------------------------------------------
def test_relu_two_hidden_layer_mlp_is_the_public_formula():
    torch.manual_seed(0)
    m = MLP(3, 5, 2, act="relu", layers=2)
    shapes = {k: tuple(v.shape) for k, v in m.state_dict().items()}
    assert shapes == {
        "fc1.weight": (5, 3),
        "fc1.bias": (5,),
        "fc2.weight": (2, 5),
        "fc2.bias": (2,),
        "mid.0.weight": (5, 5),
        "mid.0.bias": (5,),
    }
    x = torch.randn(4, 3)
    W1, b1, W2, b2 = m.fc1.weight, m.fc1.bias, m.mid[0].weight, m.mid[0].bias
    h = torch.clamp(x @ W1.T + b1, min=0)  # module_util.MLP: Linear, ReLU, Linear, ReLU, Linear
    h = torch.clamp(h @ W2.T + b2, min=0)
    want = h @ m.fc2.weight.T + m.fc2.bias
    assert torch.allclose(m(x), want, atol=1e-6)


def test_default_mlp_is_gelu_one_hidden_layer():
    torch.manual_seed(0)
    m = MLP(3, 5, 2)
    assert set(m.state_dict()) == {"fc1.weight", "fc1.bias", "fc2.weight", "fc2.bias"}
    x = torch.randn(4, 3)
    h = x @ m.fc1.weight.T + m.fc1.bias
    gelu = 0.5 * h * (1 + torch.erf(h / math.sqrt(2)))
    assert torch.allclose(m(x), gelu @ m.fc2.weight.T + m.fc2.bias, atol=1e-6)


def test_public_heads_have_two_hidden_layers_and_relu():
    cfg = InfoConConfig.baby(mlp_act="relu", head_layers=2)
    H = cfg.mlp_hidden
    model = InfoCon(cfg, S, A)
    for name in ("future", "policy", "recon"):  # θg, π, φ⁻¹: hidden_dims=[256, 256]
        head = getattr(model, name).head
        assert len(head.mid) == 1 and head.mid[0].weight.shape == (H, H) and head.act == "relu"
    assert len(model.encoder.head.mid) == 0  # KeyNet's key_predictor: hidden_dims=[256]
    embs = [e for n in ("encoder", "future", "policy", "recon") for e in getattr(model, n).embs]
    assert all(len(e.mid) == 0 and e.act == "relu" for e in embs)  # embeddings: [256]
    default = InfoCon(InfoConConfig.baby(), S, A)
    assert not any(".mid." in k for k in default.state_dict())


# ---- 3. hyper-network biases ----------------------------------------------------------------
def test_hyper_network_without_biases_is_the_public_reward():
    torch.manual_seed(0)
    C, R, K, N, tau = 4, 2, 3, 5, 0.1
    comp = Compatibility(S, C, R, tau, bias=False)
    names = {n for n, _ in comp.named_parameters()}
    assert names == {"x.weight", "x.bias", "to_rank.weight", "to_mu.weight", "hyper.gen.weight"}
    assert {"to_rank.bias", "to_mu.bias", "hyper.gen.bias"} <= {
        n for n, _ in Compatibility(S, C, R, tau).named_parameters()
    }
    s, codes = torch.randn(N, S), torch.randn(K, 2 * C)
    # ExplicitSAHNGPT.get_reward (n_state_layer 2): per-token weights from the code, no biases
    want = torch.empty(K, N)
    for k in range(K):
        params = comp.hyper.gen.weight @ (comp.to_rank.weight @ codes[k, :C])  # (C·C + C,)
        W, b = params[: C * C].view(C, C), params[C * C :]
        h = (s @ comp.x.weight.T + comp.x.bias) @ W + b  # (N, C)
        mu = comp.to_mu.weight @ codes[k, C:]
        want[k] = F.cosine_similarity(mu[None], h, dim=-1) / tau
    xw = comp.project(s)
    assert xw.shape == (N, R, C)  # J = R bases: no bias basis
    assert torch.allclose(comp.all(xw, codes), want, atol=1e-5)
    assert torch.allclose(comp.all_naive(xw, codes), want, atol=1e-5)
    own = comp.own(xw, codes[torch.tensor([0, 2, 1, 1, 0])])
    assert torch.allclose(own, want[torch.tensor([0, 2, 1, 1, 0]), torch.arange(N)], atol=1e-5)


def test_public_model_has_no_hyper_network_biases():
    model = InfoCon(InfoConConfig.baby(hyper_bias=False), S, A)
    keys = {k for k in model.state_dict() if k.startswith("compat.")}
    assert keys == {"compat.x.weight", "compat.x.bias"} | {
        f"compat.{m}.weight" for m in ("to_rank", "to_mu", "hyper.gen")
    }


# ---- 4. L_ent normalisation -----------------------------------------------------------------
def _ent(norm: str) -> float:
    model = InfoCon(InfoConConfig.baby(num_concepts=3, ent_norm=norm), S, A)
    idx = torch.tensor([0, 0, 1, 2, 0])
    w_max = torch.tensor([0.4, 0.9, 0.3, 0.45, 0.2])
    w = torch.full((5, 3), 0.05)
    w[torch.arange(5), idx] = w_max
    valid = torch.tensor([True, True, True, True, False])
    onehot = F.one_hot(idx, 3).float() * valid[:, None].float()
    return float(model._ent({"w": w, "idx": idx}, onehot, progress=0.0))  # gate: w_max < 0.5


def test_ent_code_norm_is_count_weighted_sum_over_k():
    # valid tokens per concept: 2, 1, 1; gated (w_max < 0.5, valid): tokens 0, 2, 3
    want = (-math.log(0.4) / 3 - math.log(0.3) / 2 - math.log(0.45) / 2) / 3
    assert _ent("code") == pytest.approx(want, rel=1e-6)


def test_ent_default_is_mean_over_concepts_of_gated_mean():
    want = (-math.log(0.4) - math.log(0.3) - math.log(0.45)) / 3
    assert _ent("concept") == pytest.approx(want, rel=1e-6)


# ---- 5. L_gen normalisation -----------------------------------------------------------------
def _public_future(states: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """AutoCoT.get_future_state, re-written: target = last state of each step's run, and
    last_mask = 0 on the window's last run."""
    B, T = idx.shape
    change = idx[:, 1:] != idx[:, :-1]  # (B, T-1)
    last = (change.int() + change.sum(-1, keepdim=True) - change.cumsum(-1)) > 0
    last = torch.cat([last, torch.zeros(B, 1, dtype=torch.bool)], 1).float()
    fut = torch.full((B, T), T - 1)
    for i in range(T - 2, -1, -1):
        fut[:, i] = torch.where(change[:, i], i, fut[:, i + 1])
    return states.gather(1, fut[..., None].expand_as(states)), last


@pytest.mark.parametrize("norm", ["code", "masked"])
def test_gen_norm(norm):
    cfg = InfoConConfig.baby(context=8, gen_norm=norm, use_dis=False)
    torch.manual_seed(0)
    model = InfoCon(cfg, S, A).train()
    L, g = cfg.context, torch.Generator().manual_seed(1)
    length = torch.tensor([12, 8])  # window 2 ends at its trajectory's last observation
    t = torch.arange(L)[None].repeat(2, 1)
    b = {
        "states": torch.randn(2, L, S, generator=g),
        "actions": torch.randn(2, L, A, generator=g),
        "t": t,
        "mask": t < length[:, None],
        "length": length,
    }
    pred = torch.randn(2, L, S, generator=g)
    model.future.forward = lambda streams, start: pred  # type: ignore[method-assign]
    idx = model.assign(b)  # losses' assignment (no EMA update below)
    assert len(set(idx[0].tolist())) > 1, "the case needs more than one run per window"
    got = float(model.losses(b, progress=0.7, update_ema=False)["gen"])
    target, last = _public_future(b["states"], idx)
    mse = ((pred - target) ** 2).mean(-1)  # (B, L)  util.get_loss, lengths = L (no padding)
    if norm == "code":
        want = float((mse * last).mean())  # torch.mean(ls_future * last_mask)
    else:  # ours: mean over the tokens with a target; window 2's last run has one (its end)
        keep = last.clone()
        keep[1] = 1.0
        want = float((mse * keep).sum() / keep.sum())
    assert got == pytest.approx(want, rel=1e-5)


# ---- 6. EMA of radius-scaled prototypes ----------------------------------------------------
def _embed(d: torch.Tensor, u: torch.Tensor, amp: float) -> torch.Tensor:
    phi = (2 * u - 1) * math.pi / (2 + 2 * amp)
    return torch.cat([torch.sin(phi)[:, None], torch.cos(phi)[:, None] * F.normalize(d, dim=-1)], 1)


@pytest.mark.parametrize("scaled", [True, False])
def test_ema_update_blends_radius_scaled_prototypes(scaled):
    amp, ema = 0.2, 0.9
    cb = Codebook(2, 2, 4, amp, 0.1, ema, learn_radius=True, ema_scaled=scaled)
    d0 = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    u0 = torch.tensor([0.2, 0.7])
    r = torch.tensor([0.5, 0.8])
    with torch.no_grad():
        cb.direction.copy_(d0)
        cb.anchor.copy_(u0)
        cb.radius_raw.copy_(r)
    e = _embed(torch.tensor([[0.6, 0.8], [0.0, 1.0]]), torch.tensor([0.3, 0.25]), amp)
    cb.ema_update(e, torch.tensor([0, 0]))  # both states to concept 0; concept 1 unassigned
    # VQClassifierNNTime.ema_forward: keys_norm (× r with use_r) blended with sum / (1 + count)
    old = _embed(d0, u0, amp) * (r[:, None] if scaled else 1.0)
    mean = torch.stack([e.sum(0) / 3, torch.zeros(3)])
    new = F.normalize(ema * old + (1 - ema) * mean, dim=-1)
    u = (torch.asin(new[:, 0]) * (2 + 2 * amp) / math.pi + 1) / 2  # TimeSphereEncoder.split_t_f
    assert torch.allclose(cb.anchor, u, atol=1e-6)
    assert torch.allclose(cb.direction, F.normalize(new[:, 1:], dim=-1), atol=1e-6)
    assert torch.allclose(cb.direction[1], d0[1]) and float(cb.anchor[1]) == pytest.approx(0.7)


def test_scaled_ema_moves_a_short_prototype_further():
    """The two forms differ where r < 1 (the hand case above, both ways)."""
    moved = {}
    for scaled in (False, True):
        cb = Codebook(2, 2, 4, 0.2, 0.1, 0.9, learn_radius=True, ema_scaled=scaled)
        with torch.no_grad():
            cb.direction.copy_(torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
            cb.radius_raw.copy_(torch.tensor([0.5, 1.0]))
        before = cb.direction.clone()
        cb.ema_update(
            _embed(torch.tensor([[0.0, 1.0]]), torch.tensor([0.5]), 0.2), torch.tensor([0])
        )
        moved[scaled] = float((cb.direction[0] - before[0]).norm())
    assert moved[True] > moved[False] > 0


# ---- 7. pretraining schedule ----------------------------------------------------------------
def test_pretrain_schedule_constant_after_warmup():
    lr, lo = 1e-3, 1e-4  # min_lr_ratio 0.1; warm-up min(2, 20 // 10) = 2 iterations
    const = InfoConConfig.baby(lr=lr, warmup_iters=2, pretrain_schedule="constant")
    cosine = InfoConConfig.baby(lr=lr, warmup_iters=2)
    for cfg in (const, cosine):  # the warm-up, from 0.1·lr, is the same
        assert phase_lr(cfg, "pretrain", 0, 20) == pytest.approx(0.1 * lr)
        assert phase_lr(cfg, "pretrain", 1, 20) == pytest.approx(0.55 * lr)
    assert [phase_lr(const, "pretrain", it, 20) for it in (2, 11, 19)] == pytest.approx([lr] * 3)
    cos_at = [lo + 0.5 * (lr - lo) * (1 + math.cos(math.pi * (it - 2) / 18)) for it in (2, 11, 19)]
    assert [phase_lr(cosine, "pretrain", it, 20) for it in (2, 11, 19)] == pytest.approx(cos_at)
    assert cos_at[1] == pytest.approx(0.55 * lr)
    # the main phase keeps its cosine either way
    assert phase_lr(const, "main", 19, 20) == pytest.approx(cos_at[2])


# ---- config and preset ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, bad, names",
    [
        ("mlp_act", "tanh", "'gelu', 'relu'"),
        ("ent_norm", "sum", "'concept', 'code'"),
        ("gen_norm", "all", "'masked', 'code'"),
        ("pretrain_schedule", "linear", "'cosine', 'constant'"),
        ("dis_form", "x", "'balanced', 'code'"),
    ],
)
def test_bad_choice_names_the_valid_ones(field, bad, names):
    with pytest.raises(BenchError, match=f"infocon: {field} must be one of {names}, got '{bad}'"):
        InfoConConfig(**{field: bad})


def test_bad_head_layers_and_clip():
    with pytest.raises(BenchError, match="head_layers must be >= 1"):
        InfoConConfig(head_layers=0)
    with pytest.raises(BenchError, match="grad_clip must be >= 0"):
        InfoConConfig(grad_clip=-1.0)


def test_defaults_are_ours_and_the_preset_is_every_public_form():
    d = InfoConConfig()
    assert (d.grad_clip, d.mlp_act, d.head_layers, d.hyper_bias) == (1.0, "gelu", 1, True)
    assert (d.ent_norm, d.gen_norm, d.ema_scaled, d.pretrain_schedule) == (
        "concept",
        "masked",
        False,
        "cosine",
    )
    cfg = get_spec("infocon_public").make_config("smoke")
    want = {k: v for o in PUBLIC_CODE.values() for k, v in o.items()}
    assert PRESETS["infocon_public"] == want and len(want) == 9
    assert all(getattr(cfg, k) == v and getattr(d, k) != v for k, v in want.items())
    # an ablation-table row beside infocon in reports, but no row `bench reproduce` queues
    from bench import reproduce as rp
    from reports import tables

    assert get_spec("infocon_public").ablation_of == "infocon"
    assert "infocon_public" in tables.ablation_rows()
    queued = {r.method for n in (1, 2, 3, 4) for r in rp.get_table(n).resolved_rows()}
    assert "infocon_public" not in queued and "infocon_no_pretrain" in queued
    # a smoke step of the whole public form runs and every term is finite
    torch.manual_seed(0)
    model = InfoCon(get_spec("infocon_public").make_config("smoke", {"context": 8}), S, A)
    t = torch.arange(8)[None].repeat(2, 1)
    b = {
        "states": torch.randn(2, 8, S),
        "actions": torch.randn(2, 8, A),
        "t": t,
        "mask": torch.ones(2, 8, dtype=torch.bool),
        "length": torch.tensor([30, 30]),
    }
    terms = model.train().losses(b, progress=0.7)
    assert set(terms) == {"a", "gen", "dis", "rec", "ent"}
    assert all(np.isfinite(float(v.detach())) for v in terms.values())
