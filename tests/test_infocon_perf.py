"""The faster InfoCon step computes what the plain one did, and `bench perf infocon`'s baseline
(the public step, re-stated in methods/infocon/baseline.py) runs and trains."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import platform
import resource
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from bench.nn import retained_freed_memory
from methods.infocon.baseline import PublicInfoCon, public_batch
from methods.infocon.config import InfoConConfig
from methods.infocon.model import InfoCon
from methods.infocon.nets import GPT, MLP, Block, Compatibility, HyperLinear, matmuls
from methods.infocon.perf import infocon_throughput, synthetic_batch

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(("every", "read"), [(3, 1), (2, 0), (3, 2)])
def test_gpt_reading_one_stream_equals_slicing_the_full_output(one_thread, every, read):
    torch.manual_seed(0)
    g = GPT(2, 32, 4, 0.0, recompute=True).train()
    for p in g.parameters():
        p.data.normal_(0.0, 0.1)
    x = torch.randn(3, 8 * every, 32, requires_grad=True)
    full, sub = g(x)[:, read::every], g(x, read, every)
    assert sub.shape == (3, 8, 32)
    torch.testing.assert_close(sub, full, rtol=1e-5, atol=1e-6)
    w = torch.randn_like(full)
    gf = torch.autograd.grad((full * w).sum(), [x, *g.parameters()])
    gs = torch.autograd.grad((sub * w).sum(), [x, *g.parameters()])
    for a, b in zip(gf, gs, strict=True):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-6)
    # another stream's tokens give other values: the test can fail
    assert not torch.allclose(g(x, (read + 1) % every, every), sub)


@pytest.mark.parametrize("x_grad", [True, False])
def test_fused_mlp_with_in_place_gelu_equals_the_plain_composition(one_thread, x_grad):
    """The token MLP's backward (GELU backward written into its own buffer, no input gradient
    for data) gives autograd's values on Linear -> GELU -> Linear."""
    torch.manual_seed(0)
    m = MLP(5, 16, 3).double()
    for p in m.parameters():
        torch.nn.init.normal_(p, 0.0, 0.5)
    x = torch.randn(4, 6, 5, dtype=torch.double, requires_grad=x_grad)
    w = torch.randn(4, 6, 3, dtype=torch.double)
    assert torch.equal(m(x), m.forward_reference(x))
    wrt = [x, *m.parameters()] if x_grad else list(m.parameters())
    got = torch.autograd.grad((m(x) * w).sum(), wrt)
    want = torch.autograd.grad((m.forward_reference(x) * w).sum(), wrt)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    if x_grad:
        assert torch.autograd.gradcheck(m, (x,))


@pytest.mark.parametrize("recompute", [True, False])
def test_fused_block_with_in_place_gelu_equals_the_plain_composition(one_thread, recompute):
    """A block whose MLP backward shares the recomputed LayerNorm and runs GELU in place gives
    the plain modules' values and gradients, and a second backward of the same graph (retained)
    gives the same gradients again: a saved pre-activation is never overwritten."""
    torch.manual_seed(0)
    blk = Block(16, 4, 0.0, recompute=recompute)
    for p in blk.parameters():
        torch.nn.init.normal_(p, 0.0, 0.3)
    x = torch.randn(3, 7, 16, requires_grad=True)
    w = torch.randn(3, 7, 16)
    y = blk(x)
    torch.testing.assert_close(y, blk.forward_reference(x), rtol=1e-6, atol=1e-6)
    wrt = [x, *blk.parameters()]
    got = torch.autograd.grad((y * w).sum(), wrt, retain_graph=True)
    want = torch.autograd.grad((blk.forward_reference(x) * w).sum(), wrt)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    again = torch.autograd.grad((y * w).sum(), wrt)
    for a, b in zip(again, got, strict=True):
        assert torch.equal(a, b)


def _previous_combine(xw, r):  # the einsum formulation before issue 25's step work
    return xw[:, 0] + torch.einsum("nr,nro->no", r, xw[:, 1:])


def _previous_all(c, xw, codes):
    c1, c2 = codes.chunk(2, dim=-1)
    rho = torch.nn.functional.pad(c.to_rank(c1), (1, 0), value=1.0)
    mu = c.to_mu(c2)
    num = (torch.einsum("njc,kc->nkj", xw, mu) * rho).sum(-1)
    h2 = torch.einsum("ki,nij,kj->nk", rho, xw @ xw.transpose(1, 2), rho)
    cos = num / (h2.clamp(min=1e-16).sqrt() * mu.norm(dim=-1).clamp(min=1e-8))
    return cos.t() / c.tau


def test_compatibility_terms_equal_the_previous_einsum_formulation(one_thread, monkeypatch):
    """C's own-code logit, its ∂/∂s (differentiated again, as L_a does) and every concept's
    logit, with the elementwise combine and the plain-matmul dots: the previous einsum
    formulation's values and gradients (float64, to rounding)."""
    torch.manual_seed(0)
    c = Compatibility(7, 16, rank=2, tau=0.1).double()
    for p in c.parameters():
        torch.nn.init.normal_(p, 0.0, 0.3)
    s = torch.randn(40, 7, dtype=torch.double, requires_grad=True)
    codes = torch.randn(5, 32, dtype=torch.double, requires_grad=True)
    wrt = [s, codes, *c.parameters()]

    def terms(all_fn):  # the L_a-like and L_dis-like parts of the loss, then their gradients
        xw = c.project(s)
        own = torch.sigmoid(c.own(xw, codes[torch.arange(40) % 5]))
        (g,) = torch.autograd.grad(own.sum(), s, create_graph=True)  # (40, 7) the ∂C/∂s term
        logits = all_fn(xw, codes)
        loss = g.square().sum() + torch.nn.functional.softplus(logits).sum()
        return [own, g, logits, *torch.autograd.grad(loss, wrt)]

    got = terms(c.all)
    monkeypatch.setattr(HyperLinear, "combine", staticmethod(_previous_combine))
    want = terms(lambda xw, codes: _previous_all(c, xw, codes))
    assert len(got) == len(want) == 3 + len(wrt)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    assert float(got[1].abs().max()) > 1e-3  # the second-order term is not trivially zero


_FAULTS = """
import resource, torch
from bench.nn import retained_freed_memory
def faults():  # minor page faults of five fresh 64 MiB tensors (above glibc's mmap threshold)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        torch.ones(16 * 2**20)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
out = [faults()]
with retained_freed_memory():
    faults(), faults()  # the heap grows (it takes glibc two rounds to settle)
    out.append(faults())
print(out)
"""


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="a glibc allocator setting")
def test_retained_freed_memory_keeps_big_tensors_from_faulting_in_again():
    """In a fresh process: each fresh 64 MiB tensor is mapped and faulted in anew; within the
    context, once the heap has grown, the same five allocations fault almost nothing in (in an
    InfoCon step at batch 256: ~5-20 k faults instead of ~0.1-0.5 M)."""
    res = subprocess.run(
        [sys.executable, "-c", _FAULTS], capture_output=True, text=True, check=True, cwd=ROOT
    )
    default, retained = json.loads(res.stdout.strip().splitlines()[-1])
    pages = 16 * 2**20 * 4 // resource.getpagesize()
    assert default > 4 * pages
    assert retained < pages // 2


def test_a_step_under_retained_freed_memory_is_bit_identical(one_thread):
    cfg = InfoConConfig.baby()
    b = synthetic_batch(cfg, 4, 6, 2)
    grads = []
    for ctx in (contextlib.nullcontext(), retained_freed_memory()):
        torch.manual_seed(0)
        model = InfoCon(cfg, 6, 2).train()
        with ctx:
            model.total(model.losses(b, 0.6, "main"), 0.6).backward()
        grads.append([p.grad for p in model.parameters() if p.grad is not None])
    assert len(grads[0]) > 20
    assert all(torch.equal(a, c) for a, c in zip(*grads, strict=True))


def test_public_baseline_step_runs_and_trains(one_thread):
    cfg = dataclasses.replace(InfoConConfig(), context=8)
    b = synthetic_batch(cfg, 3, 5, 2)
    pb = public_batch(b)
    assert pb["t"].shape == (3, 1) and pb["unified_t"].shape == (3, 8)
    assert pb["lengths"].tolist() == [8, 8, 8]
    torch.manual_seed(0)
    model = PublicInfoCon(5, 2, cfg.context, int(b["length"].max())).train()
    opt = model.optimizer()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    losses = []
    for _ in range(2):
        loss = model.losses(dict(pb, s=pb["s"].clone()), 0.6)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert all(torch.isfinite(torch.tensor(losses)))
    after = model.state_dict()
    for name in ("sa_net.hn_hidden_1.weight", "key_net.state_encoder.net.0.weight"):
        assert not torch.equal(before[name], after[name]), name  # trained by the losses
    assert not torch.equal(before["key_book.keys.weight"], after["key_book.keys.weight"])  # EMA
    assert model.vq_turn != 0  # the round-robin concept moved


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_perf_infocon_prints_both_and_their_ratio(capsys, dtype):
    out = infocon_throughput(batch_size=2, repeats=2, context=8, matmul_dtype=dtype)
    assert out["matmul_dtype"] == dtype
    assert out["samples_per_cpu_s"] > 0 and out["public_samples_per_cpu_s"] > 0
    assert out["ratio_cpu"] == pytest.approx(
        sorted(out["ratios_cpu"])[0] / 2 + sorted(out["ratios_cpu"])[1] / 2
    )
    assert out["peak_rss_mib"] > 50 and out["public_peak_rss_mib"] > 50
    assert out["flops_per_step"] > 0
    text = capsys.readouterr().out
    assert "ours" in text and "public" in text and "x (wall clock" in text
    assert f"{dtype} matmuls (public: float32)" in text


def test_recomputing_the_mlp_changes_memory_not_a_bit_of_the_values(one_thread):
    """`recompute_mlp` is an execution choice: at one thread a block gives bit-identical outputs
    and gradients either way (the recomputed pre-activation is the saved one)."""
    outs = []
    for recompute in (True, False):
        torch.manual_seed(0)
        blk = Block(32, 4, 0.0, recompute=recompute)
        torch.manual_seed(1)
        x = torch.randn(4, 20, 32, requires_grad=True)
        y = blk(x)
        outs.append(
            (y, torch.autograd.grad((y * torch.randn_like(y)).sum(), [x, *blk.parameters()]))
        )
    (y_on, g_on), (y_off, g_off) = outs
    assert torch.equal(y_on, y_off)
    assert all(torch.equal(a, b) for a, b in zip(g_on, g_off, strict=True))


def test_bf16_matmuls_keep_weights_gradients_and_attention_in_float32(one_thread):
    """`matmul_dtype="bfloat16"`: a block's output and gradients are the float32 ones to bf16
    rounding, its weight gradients stay float32, and the attention runs in float32 (autocast
    would run it in bf16, whose CPU backward is several times slower)."""
    torch.manual_seed(0)
    blk = Block(32, 4, 0.0, recompute=True)
    for p in blk.parameters():
        p.data.normal_(0.0, 0.2)
    x = torch.randn(3, 12, 32, requires_grad=True)
    w = torch.randn(3, 12, 32)
    runs = {}
    for dtype in (torch.float32, torch.bfloat16):
        with matmuls(dtype):
            y = blk(x)
            att = blk._attend(torch.randn(3, 12, 96).to(dtype))
        grads = torch.autograd.grad((y.float() * w).sum(), [x, *blk.parameters()])
        runs[dtype] = (y.float(), grads, att.dtype)
    (y32, g32, a32), (y16, g16, a16) = runs[torch.float32], runs[torch.bfloat16]
    assert a32 == a16 == torch.float32
    assert all(g.dtype == torch.float32 for g in g16)

    def rel(a: torch.Tensor, b: torch.Tensor) -> float:
        a, b = a.detach(), b.detach()
        return float((a - b).norm() / b.norm())

    assert rel(y16, y32) < 2e-2
    assert max(rel(a, b) for a, b in zip(g16, g32, strict=True)) < 5e-2
    assert rel(y16, y32) > 0  # bf16 did run: the test can fail


def test_bf16_matmuls_move_each_loss_term_by_under_half_a_percent(one_thread):
    """The whole model at one set of weights: every loss term in bf16 matmuls is the float32
    one to < 0.5 % (measured at the paper's shape, batch 64: <= 0.12 %), and the gradient
    points the same way (cosine > 0.99; 0.999 there)."""
    cfg = InfoConConfig.baby(context=12)
    batch = synthetic_batch(cfg, 8, 6, 3)
    runs = []
    for dtype in ("float32", "bfloat16"):
        torch.manual_seed(0)
        model = InfoCon(dataclasses.replace(cfg, matmul_dtype=dtype), 6, 3).train()
        for p in model.parameters():
            if p.dim() > 1:  # weights larger than init's, so bf16 rounding shows
                p.data.normal_(0.0, 0.1)
        terms = model.losses(batch, 0.6, "main", update_ema=False)
        model.total(terms, 0.6, "main").backward()
        grad = torch.cat([p.grad.flatten() for p in model.parameters() if p.grad is not None])
        runs.append(({k: float(v.detach()) for k, v in terms.items()}, grad))
    (t32, g32), (t16, g16) = runs
    assert set(t32) == set(t16) == {"ent", "rec", "gen", "a", "dis"}
    for k in t32:
        assert abs(t16[k] - t32[k]) <= 5e-3 * abs(t32[k]), k
    assert float(torch.nn.functional.cosine_similarity(g16, g32, dim=0)) > 0.99
    assert not torch.equal(g16, g32)


def test_matmul_dtype_ratio_times_both_dtypes_at_a_profiles_config(capsys):
    from methods.infocon.perf import matmul_dtype_ratio

    out = matmul_dtype_ratio(profile="smoke", rounds=2, steps=1)
    assert out["batch_size"] > 0 and len(out["ratios"]) == 2 and out["ratio"] > 0
    assert "bf16 matmuls" in capsys.readouterr().out
