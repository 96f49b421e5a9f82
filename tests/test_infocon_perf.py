"""The faster InfoCon step computes what the plain one did, and `bench perf infocon`'s baseline
(the public step, re-stated in methods/infocon/baseline.py) runs and trains."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from methods.infocon.baseline import PublicInfoCon, public_batch
from methods.infocon.config import InfoConConfig
from methods.infocon.nets import GPT
from methods.infocon.perf import infocon_throughput, synthetic_batch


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
def test_perf_infocon_prints_both_and_their_ratio(capsys):
    out = infocon_throughput(batch_size=2, repeats=2, context=8)
    assert out["samples_per_cpu_s"] > 0 and out["public_samples_per_cpu_s"] > 0
    assert out["ratio_cpu"] == pytest.approx(
        sorted(out["ratios_cpu"])[0] / 2 + sorted(out["ratios_cpu"])[1] / 2
    )
    assert out["peak_rss_mib"] > 50 and out["public_peak_rss_mib"] > 50
    assert out["flops_per_step"] > 0
    text = capsys.readouterr().out
    assert "ours" in text and "public" in text and "x (wall clock" in text
