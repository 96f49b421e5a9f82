"""Throughput benchmarks (not run in tests): the machine's matmul peak and policy training speed.

`bench perf cotpc` calls `cotpc_throughput` (the paper shape, against the matmul peak);
`bench perf policies` calls `policy_throughput` (every registered policy at a profile's shape,
through its real trainer); `bench perf group` calls `group_throughput` (M policies trained one
after another, in two 1-thread processes, or grouped). Other stages may reuse `matmul_peak` so
every "fraction of peak" number is measured against the same machine in the same process.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from bench.policies.cotpc.config import CoTPCConfig


def _device(device: str | None) -> torch.device:
    return torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def matmul_peak(
    n: int = 2048, iters: int = 10, device: str | None = None, repeats: int = 3
) -> float:
    """Best-of-`repeats` fp32 FLOP/s of an (n x n) @ (n x n) torch.matmul on `device`."""
    dev = _device(device)
    a = torch.randn(n, n, device=dev)
    b = torch.randn(n, n, device=dev)
    for _ in range(2):
        a @ b
    best = 0.0
    for _ in range(repeats):
        _sync(dev)
        t0 = time.perf_counter()
        for _ in range(iters):
            a @ b
        _sync(dev)
        best = max(best, 2 * n**3 * iters / (time.perf_counter() - t0))
    return best


def cotpc_forward_flops(cfg: CoTPCConfig) -> float:
    """Matmul FLOPs of one sample's forward pass (2 per multiply-add), counted analytically.

    Attention scores and values are counted over the full N x N square, which is what
    scaled_dot_product_attention computes with an explicit mask.
    """
    C, L, K, S, A = cfg.n_embd, cfg.context, cfg.num_slots, cfg.state_dim, cfg.action_dim
    N = K + 2 * L
    per_layer = N * (2 * C * 3 * C + 2 * C * C + 2 * 2 * C * 4 * C) + 2 * 2 * N * N * C
    embed = L * 2 * (S * 256 + 256 * C) + (L - 1) * 2 * (A * 256 + 256 * C)
    heads = L * 2 * (C * 256 + 256 * 256 + 256 * A) + K * 2 * (C * 256 + 256 * S)
    return float(cfg.n_layer * per_layer + embed + heads)


def _synthetic_batch(
    cfg: CoTPCConfig, batch_size: int, dev: torch.device
) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    B, L, K = batch_size, cfg.context, cfg.num_slots
    b = {
        "states": torch.randn(B, L, cfg.state_dim, generator=g),
        "actions": torch.rand(B, L, cfg.action_dim, generator=g) * 2 - 1,
        "start": torch.randint(0, 100, (B,), generator=g),
        "r": torch.randint(0, L, (B,), generator=g),
        "action_mask": torch.ones(B, L, dtype=torch.bool),
        "key_states": torch.randn(B, K, cfg.state_dim, generator=g),
        "key_mask": torch.rand(B, K, generator=g) < 0.8,
    }
    return {k: v.to(dev) for k, v in b.items()}


# Samples/s of the public CoTPC model code (github SeanJia/CoTPC) timed on this 2-core CPU on
# synthetic data at the paper's shape (issue 3); the goal is >= 2x these.
PUBLIC_COTPC_SAMPLES_PER_S = {256: 49.0, 64: 100.0}


def cotpc_throughput(
    batch_size: int = 256,
    iters: int = 8,
    warmup: int = 2,
    state_dim: int = 42,
    action_dim: int = 8,
    device: str | None = None,
    threads: int | None = None,
    verbose: bool = True,
) -> dict[str, float]:
    """Time full training steps (forward, backward, clip, AdamW) of the paper-shape CoTPC.

    Synthetic data, batch `batch_size`, 60 steps, 4 layers, 128-d, 8 heads, K = 10. Returns
    samples/s (best and median step), achieved matmul FLOP/s (3 x the analytic forward FLOPs)
    and the fp32 matmul peak of the same device measured in the same process, before and after
    the timed steps (the best of both, so a busy machine lowers the ratio, never raises it).
    """
    from bench.policies.cotpc.model import CoTPC, cotpc_loss  # noqa: PLC0415

    if threads:
        torch.set_num_threads(threads)
    dev = _device(device)
    cfg = dataclasses.replace(CoTPCConfig(), state_dim=state_dim, action_dim=action_dim)
    torch.manual_seed(0)
    model = CoTPC(cfg).to(dev)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.9, 0.95), fused=True)
    b = _synthetic_batch(cfg, batch_size, dev)

    def step() -> None:
        act, key = model(b["states"], b["actions"], b["start"], b["r"])
        chunks, chunk_mask = b["actions"][:, :, None], b["action_mask"][:, :, None]  # k = 1
        loss, _, _ = cotpc_loss(act, key, chunks, chunk_mask, b["key_states"], b["key_mask"], 0.1)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    peak = matmul_peak(device=str(dev))
    for _ in range(warmup):
        step()
    _sync(dev)
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        step()
        _sync(dev)
        times.append(time.perf_counter() - t0)
    peak = max(peak, matmul_peak(device=str(dev)))
    best, med = min(times), sorted(times)[len(times) // 2]
    fps = 3 * cotpc_forward_flops(cfg)
    out = {
        "batch_size": float(batch_size),
        "threads": float(torch.get_num_threads()),
        "samples_per_s": batch_size / best,
        "samples_per_s_median": batch_size / med,
        "step_s": best,
        "flops_per_sample": fps,
        "achieved_flops": fps * batch_size / best,
        "matmul_peak_flops": peak,
        "fraction_of_peak": fps * batch_size / best / peak,
    }
    public = PUBLIC_COTPC_SAMPLES_PER_S.get(batch_size)
    if public and dev.type == "cpu":
        out["speedup_vs_public"] = out["samples_per_s"] / public
    if verbose:
        load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
        line = (
            f"CoTPC train step on {dev} ({torch.get_num_threads()} threads{load}), batch {batch_size}: "
            f"{out['samples_per_s']:.1f} samples/s best, {out['samples_per_s_median']:.1f} median "
            f"({iters} steps); {out['achieved_flops'] / 1e9:.1f} GFLOP/s vs fp32 matmul peak "
            f"{peak / 1e9:.1f} GFLOP/s = {100 * out['fraction_of_peak']:.1f}% of peak"
        )
        if "speedup_vs_public" in out:
            line += f"; {out['speedup_vs_public']:.2f}x the public code's {public:.0f} samples/s"
        print(line)
    return out


def cotpc_inference(
    num_envs: int = 8,
    steps: int = 150,
    state_dim: int = 42,
    action_dim: int = 8,
    device: str | None = None,
    dtype: str | None = None,
    verbose: bool = True,
) -> dict[str, float]:
    """Policy.act cost alone at the paper shape: one episode of `steps` steps for `num_envs` envs.

    The evaluator's policy-in-the-loop env-steps/s can be no higher than `env_steps_per_s`.
    """
    from bench.policies.cotpc.inference import Policy  # noqa: PLC0415
    from bench.policies.cotpc.model import CoTPC  # noqa: PLC0415

    cfg = dataclasses.replace(CoTPCConfig(), state_dim=state_dim, action_dim=action_dim)
    torch.manual_seed(0)
    pol = Policy(
        CoTPC(cfg),
        np.zeros(state_dim, np.float32),
        np.ones(state_dim, np.float32),
        device=device,
        dtype=dtype,
    )
    obs = np.random.default_rng(0).normal(size=(num_envs, state_dim)).astype(np.float32)
    pol.reset(num_envs)
    pol.act(obs)
    pol.reset(num_envs)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        pol.act(obs)
        times.append(time.perf_counter() - t0)
    total = sum(times)
    out = {
        "num_envs": float(num_envs),
        "ms_per_call": 1e3 * total / steps,
        "ms_per_call_full_context": 1e3
        * sorted(times[cfg.context :])[len(times[cfg.context :]) // 2]
        if steps > cfg.context
        else float("nan"),
        "env_steps_per_s": num_envs * steps / total,
    }
    if verbose:
        print(
            f"CoTPC Policy.act on {pol.device} ({pol.dtype}, {torch.get_num_threads()} threads), {num_envs} envs x "
            f"{steps} steps: {out['ms_per_call']:.1f} ms/call "
            f"({out['ms_per_call_full_context']:.1f} ms with a full {cfg.context}-step window) "
            f"= {out['env_steps_per_s']:.0f} env-steps/s for the policy alone"
        )
    return out


def synthetic_demos(
    n: int, steps: int, state_dim: int, action_dim: int, num_slots: int = 3, seed: int = 0
) -> tuple[list, list[np.ndarray]]:
    """`n` random-walk trajectories of `steps` actions and `num_slots` time-ordered key states
    (the last at the end): the shapes of real demos, for timing only."""
    from bench.types import Trajectory  # noqa: PLC0415

    rng = np.random.default_rng(seed)
    trajs, keys = [], []
    for i in range(n):
        obs = np.cumsum(rng.normal(size=(steps + 1, state_dim)) * 0.1, 0).astype(np.float32)
        act = rng.uniform(-1, 1, size=(steps, action_dim)).astype(np.float32)
        trajs.append(Trajectory(obs=obs, actions=act, seed=i, task="Synthetic"))
        keys.append(np.linspace(steps // num_slots, steps, num_slots).astype(np.int64))
    return trajs, keys


def policy_throughput(
    name: str,
    profile: str,
    task: Any,
    iters: int = 20,
    warmup: int = 3,
    demos: int = 100,
    device: str | None = None,
    verbose: bool = True,
) -> dict[str, float]:
    """Training throughput of policy `name` at `profile`'s shape and batch, through its trainer.

    Synthetic demos as wide as the task's learner observation (`demos` trajectories of
    task.horizon // 2 steps, 3 key slots); `iters` iterations timed after `warmup` (the
    batcher, loss, backward, clipping and AdamW step included). A sample is what a batch holds
    (a window for the sequence policies, a single step for bc); action targets are the
    supervised actions in them (samples x context). Rates per CPU-second of this process (its
    threads' time) are what a budget costs on a busy machine; samples/s is the wall clock.
    """
    from bench.policies import get_policy  # noqa: PLC0415

    spec = get_policy(name)
    s_dim, a_dim = len(task.obs_index()), task.arm_joints + 1  # joint deltas + gripper command
    trajs, keys = synthetic_demos(demos, task.horizon // 2, s_dim, a_dim)
    model, train = spec.make_configs(profile)
    model = spec.for_data(model, trajs, len(keys[0]))
    total = warmup + iters
    train = dataclasses.replace(train, iters=total, ckpt_every=warmup, log_every=total)
    marks: dict[int, tuple[float, float]] = {}

    def mark(it: int, _policy: Any) -> None:
        marks[it] = (time.perf_counter(), time.process_time())

    spec.fit(trajs, keys, model, train, progress=False, device=device, on_checkpoint=mark)
    wall = marks[total][0] - marks[warmup][0]
    cpu = marks[total][1] - marks[warmup][1]
    context = getattr(model, "context", 1)  # bc has no window: one step per sample
    samples = iters * train.batch_size
    out = {
        "batch_size": float(train.batch_size),
        "context": float(context),
        "samples_per_s": samples / wall,
        "samples_per_cpu_s": samples / cpu,
        "action_targets_per_cpu_s": samples * context / cpu,
        "cpu_s_per_iter": cpu / iters,
        "threads": float(torch.get_num_threads()),
    }
    if verbose:
        load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
        print(
            f"{name:<8} {profile} shape, batch {train.batch_size} x context {context}: "
            f"{out['samples_per_cpu_s']:.0f} samples and {out['action_targets_per_cpu_s']:.0f} "
            f"action targets per CPU-second ({1e3 * out['cpu_s_per_iter']:.0f} CPU-ms an "
            f"iteration; {out['samples_per_s']:.0f} samples/s wall clock; {iters} timed "
            f"iterations, {torch.get_num_threads()} threads{load})"
        )
    return out


# ---- many policies at once: arrangements of M fits on this machine's cores -----------------

# (name, processes, torch threads each, grouped): how `group_throughput` trains M policies.
ARRANGEMENTS = {
    "one": (1, 2, False),  # (a) one after another in one process of 2 threads
    "split": (2, 1, False),  # (b) two 1-thread processes, each training its share in turn
    "grouped": (2, 1, True),  # (c) two 1-thread processes, each its share as one vmapped group
    "grouped-2t": (1, 2, True),  # all M as one vmapped group in one process of 2 threads
}
DEFAULT_ARRANGEMENTS = ("one", "split", "grouped")


def _fits(profile: str, task: Any, n: int, iters: int, first_seed: int) -> tuple[list, Any, Any]:
    """`n` CoTPC fits of `profile`'s shape on synthetic demos as wide as `task`'s learner
    observation (100 demos of task.horizon // 2 steps, 3 key slots): (members, model, train)."""
    from bench.policies import get_policy  # noqa: PLC0415
    from bench.policies.cotpc.group import Member  # noqa: PLC0415

    spec = get_policy("cotpc")
    s_dim, a_dim = len(task.obs_index()), task.arm_joints + 1
    trajs, keys = synthetic_demos(100, task.horizon // 2, s_dim, a_dim)
    model, train = spec.make_configs(profile)
    model = spec.for_data(model, trajs, len(keys[0]))
    train = dataclasses.replace(train, iters=iters, log_every=iters, ckpt_every=iters)
    members = [
        Member(trajs, keys, dataclasses.replace(train, seed=first_seed + j)) for j in range(n)
    ]
    return members, model, train


def _arrangement_worker(job: dict[str, Any], barrier: Any, out: Any) -> None:
    """One process of an arrangement: build its fits, wait for the others, train, report
    (start, end, peak RSS in bytes, CPU seconds of training)."""
    import resource  # noqa: PLC0415

    from bench.policies.cotpc.group import train_group  # noqa: PLC0415
    from bench.policies.cotpc.train import train  # noqa: PLC0415
    from bench.tasks import get_task  # noqa: PLC0415

    torch.set_num_threads(job["threads"])
    members, model, _ = _fits(
        job["profile"], get_task(job["task"]), job["n"], job["iters"], job["first_seed"]
    )
    barrier.wait()
    t0, c0 = time.time(), time.process_time()
    if job["grouped"]:
        train_group(members, model, progress=False, device="cpu")
    else:
        for m in members:
            train(m.trajs, m.keys, model, m.train, progress=False, device="cpu")
    t1, c1 = time.time(), time.process_time()
    out.put((t0, t1, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024, c1 - c0))


def _run_arrangement(name: str, M: int, profile: str, task: str, iters: int) -> dict[str, float]:
    """Wall seconds (from the common start, process start-up excluded), summed peak RSS and
    summed CPU seconds of training M fits in arrangement `name`."""
    import multiprocessing as mp  # noqa: PLC0415

    procs, threads, grouped = ARRANGEMENTS[name]
    shares = [M // procs + (i < M % procs) for i in range(procs)]
    shares = [n for n in shares if n]  # M = 1: the second process has nothing to do
    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(len(shares)), ctx.Queue()
    first = [sum(shares[:i]) for i in range(len(shares))]
    ps = [
        ctx.Process(
            target=_arrangement_worker,
            args=(
                dict(
                    threads=threads,
                    grouped=grouped,
                    n=n,
                    first_seed=f,
                    profile=profile,
                    task=task,
                    iters=iters,
                ),
                barrier,
                out,
            ),
        )
        for n, f in zip(shares, first, strict=True)
    ]
    for p in ps:
        p.start()
    rows = [out.get() for _ in ps]
    for p in ps:
        p.join()
    if any(p.exitcode for p in ps):
        raise RuntimeError(f"a {name} worker failed (exit codes {[p.exitcode for p in ps]})")
    wall = max(r[1] for r in rows) - min(r[0] for r in rows)
    return {
        "wall_s": wall,
        "policies_per_s": M / wall,
        "peak_rss": float(sum(r[2] for r in rows)),
        "policies_per_cpu_s": M / sum(r[3] for r in rows),
    }


def group_throughput(
    sizes: Sequence[int] = (1, 3, 7, 21),
    iters: int = 10,
    repeats: int = 2,
    profile: str = "cpu",
    task: str = "PickCube",
    arrangements: Sequence[str] = DEFAULT_ARRANGEMENTS,
    verbose: bool = True,
) -> list[dict[str, Any]]:
    """Policies trained per wall-second for M fits of `profile`'s CoTPC in each arrangement
    (ARRANGEMENTS), and their ratio to the first ("one": one after another, 2 threads).

    Each fit is the real trainer (`bench.policies.cotpc.train.train`, or `train_group` for the
    grouped arrangement) for `iters` iterations on synthetic demos of `task`'s width. Every
    measurement runs in fresh processes started together (start-up excluded, model building
    and batching included); the arrangements alternate within each repeat (their order
    rotating), so a busy machine slows all of them alike, and each ratio is the median over
    repeats of the ratios measured side by side. peak_rss: the processes' peak resident memory,
    summed. policies_per_cpu_s (the processes' CPU time, threads included) is what a busy machine
    distorts least: a 2-thread process waiting on a preempted thread shows it as wall time.
    Returns one row per (M, arrangement).
    """
    raw: dict[tuple[int, str], list[dict[str, float]]] = {}
    for rep in range(repeats):
        for M in sizes:
            order = list(arrangements)
            order = order[rep % len(order) :] + order[: rep % len(order)]
            for name in order:
                got = _run_arrangement(name, M, profile, task, iters)
                raw.setdefault((M, name), []).append(got)
                if verbose:
                    print(
                        f"  repeat {rep + 1}, M = {M}, {name}: {got['wall_s']:.1f} s, "
                        f"{got['policies_per_cpu_s']:.3f} policies per CPU-s",
                        flush=True,
                    )
    rows: list[dict[str, Any]] = []
    for M in sizes:
        ref = raw[(M, arrangements[0])]
        for name in arrangements:
            runs = raw[(M, name)]
            ratios = [
                g["policies_per_s"] / r["policies_per_s"] for g, r in zip(runs, ref, strict=True)
            ]
            rows.append(
                {
                    "M": M,
                    "arrangement": name,
                    "policies_per_s": float(np.median([g["policies_per_s"] for g in runs])),
                    "ratio": float(np.median(ratios)),
                    "ratios": ratios,
                    "peak_rss_mib": max(g["peak_rss"] for g in runs) / 2**20,
                    "policies_per_cpu_s": float(np.median([g["policies_per_cpu_s"] for g in runs])),
                }
            )
    if verbose:
        load = f"load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
        print(
            f"{profile} CoTPC fits of {iters} iterations, {repeats} repeats alternated "
            f"({os.cpu_count()} CPUs, {load}); ratio = policies/s over '{arrangements[0]}'"
        )
        print(
            f"{'M':>3} {'arrangement':<10} {'policies/s':>10} {'ratio':>6} {'per CPU-s':>9} "
            f"{'peak RSS':>9}  ratios"
        )
        for r in rows:
            print(
                f"{r['M']:>3} {r['arrangement']:<10} {r['policies_per_s']:>10.3f} "
                f"{r['ratio']:>6.2f} {r['policies_per_cpu_s']:>9.3f} {r['peak_rss_mib']:>5.0f} MiB  "
                + " ".join(f"{x:.2f}" for x in r["ratios"])
            )
    return rows


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="CoTPC training and inference throughput")
    ap.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's)"
    )
    ap.add_argument("--iters", type=int, default=8, help="timed training steps per batch size")
    args = ap.parse_args()
    for bs in (256, 64):
        cotpc_throughput(bs, iters=args.iters, threads=args.threads)
    for dtype in ("float32", "bfloat16"):
        for n in (1, 8):
            cotpc_inference(n, dtype=dtype)
