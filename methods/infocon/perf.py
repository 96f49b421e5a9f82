"""InfoCon training throughput beside the public step (for `bench perf infocon`).

One training step = every network, every loss term, the second-order ∂C/∂s term and an AdamW
update, on synthetic windows (60 steps) at the paper's shape. It is timed beside the public code's
step (`methods/infocon/baseline.py`, a re-statement of it run on the same windows) in one run:
each runs in its own spawned 1-thread process (so each has its own peak memory), and the two
alternate step by step (ABAB…, the order swapped every repeat), so a loaded machine slows both
alike; the ratio is the median over repeats of the ratios measured side by side.

Our step runs as `InfoConLabeller.fit` runs it, under `bench.nn.retained_freed_memory` (freed
memory kept in the process, so activations are not page-faulted in anew each step); the public
step under the default allocator, as the public code runs.

Time is the worker's CPU time (`time.process_time`: with one thread, the step's compute; what a
shared machine distorts least) and the wall clock beside it. Peak memory is resource-based: the
worker process's peak RSS (`ru_maxrss`) and its growth over the RSS once the model, optimiser and
batch were built. FLOPs are counted by torch's FlopCounterMode on our warm-up step (forward +
backward + double backward, matmuls and attention) against a 1024² matmul in our step's matmul
dtype (`InfoConConfig.matmul_dtype`) timed in the same worker.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import os
import resource
import statistics
import time
from typing import Any

import torch

from bench.nn import retained_freed_memory
from methods.infocon.config import InfoConConfig


def synthetic_batch(
    cfg: InfoConConfig, batch_size: int, state_dim: int, action_dim: int, seed: int = 0
) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    B, L = batch_size, cfg.context
    length = torch.randint(L, 4 * L, (B,), generator=g)
    start = (torch.rand(B, generator=g) * (length - L + 1)).long()
    t = start[:, None] + torch.arange(L)[None]  # (B, L)
    return {
        "states": torch.randn(B, L, state_dim, generator=g),
        "actions": torch.randn(B, L, action_dim, generator=g),
        "t": t,
        "mask": t < length[:, None],
        "length": length,
    }


def _rss_kib() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // 1024


def _peak_rss_kib() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux


def _cpu_matmul_peak(n: int = 1024, iters: int = 4, dtype: torch.dtype = torch.float32) -> float:
    """FLOP per CPU-second of an (n x n) @ (n x n) matmul in `dtype`, best of 3."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    best = 0.0
    for _ in range(3):
        c0 = time.process_time()
        for _ in range(iters):
            a @ b
        best = max(best, 2 * n**3 * iters / max(time.process_time() - c0, 1e-9))
    return best


def _our_step(cfg: InfoConConfig, batch: dict[str, torch.Tensor], state_dim: int, action_dim: int):  # type: ignore[no-untyped-def]
    from bench.optim import decay_groups  # noqa: PLC0415
    from methods.infocon.model import InfoCon  # noqa: PLC0415

    torch.manual_seed(0)
    model = InfoCon(cfg, state_dim, action_dim).train()
    opt = torch.optim.AdamW(
        decay_groups(model, cfg.weight_decay), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2)
    )

    def step(i: int) -> None:
        terms = model.losses(batch, 0.6, "main", step=i)
        loss = model.total(terms, 0.6, "main")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step, retained_freed_memory()  # as InfoConLabeller.fit runs its steps


def _public_step(
    cfg: InfoConConfig, batch: dict[str, torch.Tensor], state_dim: int, action_dim: int
):  # type: ignore[no-untyped-def]
    from methods.infocon.baseline import PublicInfoCon, public_batch  # noqa: PLC0415

    torch.manual_seed(0)
    # the public table is as long as the longest demo (train_dataset.max_steps)
    model = PublicInfoCon(state_dim, action_dim, cfg.context, int(batch["length"].max())).train()
    opt = model.optimizer()
    pb = public_batch(batch)

    def step(i: int) -> None:
        b = dict(pb, s=pb["s"].detach().clone())  # a fresh leaf, as a new batch would be
        loss = model.losses(b, 0.6)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step, contextlib.nullcontext()  # the public code runs under the default allocator


STEPS = {"ours": _our_step, "public": _public_step}


def _worker(kind: str, job: dict[str, Any], conn: Any) -> None:
    """One side of the comparison: build, then answer ("step", i) with (cpu s, wall s) until
    ("stop",), answered with the memory and FLOP counts."""
    from torch.utils.flop_counter import FlopCounterMode  # noqa: PLC0415

    torch.set_num_threads(job["threads"])
    cfg = dataclasses.replace(InfoConConfig(), batch_size=job["batch_size"], **job["overrides"])
    batch = synthetic_batch(cfg, job["batch_size"], job["state_dim"], job["action_dim"])
    step, allocator = STEPS[kind](cfg, batch, job["state_dim"], job["action_dim"])
    built = _rss_kib()
    extra: dict[str, float] = {}
    conn.send("ready")
    with allocator:
        while True:
            msg = conn.recv()
            if msg[0] == "stop":
                break
            c0, w0 = time.process_time(), time.perf_counter()
            if msg[0] == "flops":  # a warm-up step, counted
                with FlopCounterMode(display=False) as fc:
                    step(msg[1])
                extra["flops_per_step"] = float(fc.get_total_flops())
            else:
                step(msg[1])
            conn.send((time.process_time() - c0, time.perf_counter() - w0))
    if "flops_per_step" in extra:
        # the rate of the step's own matmul dtype
        extra["matmul_flops_per_cpu_s"] = _cpu_matmul_peak(dtype=getattr(torch, cfg.matmul_dtype))
    conn.send(
        {"peak_rss_mib": _peak_rss_kib() / 1024, "step_rss_mib": (_peak_rss_kib() - built) / 1024}
        | extra
    )


def infocon_throughput(
    batch_size: int = 256,
    repeats: int = 3,
    warmup: int = 1,
    state_dim: int = 42,
    action_dim: int = 8,
    threads: int = 1,
    verbose: bool = True,
    **overrides: Any,
) -> dict[str, Any]:
    """Samples/s of our InfoCon step and of the public step, side by side (see the module doc).

    `warmup` steps of each (ours the first of them under FlopCounterMode), then `repeats` rounds
    of one step of each, alternating which goes first. Returns medians over the rounds:
    samples per CPU-second and per wall-second of each, their ratios (ours / public), peak RSS,
    FLOPs and the fraction of the matmul rate.
    """
    cfg = dataclasses.replace(InfoConConfig(), batch_size=batch_size, **overrides)  # checked here
    ctx = mp.get_context("spawn")
    job = dict(
        batch_size=batch_size,
        state_dim=state_dim,
        action_dim=action_dim,
        threads=threads,
        overrides=overrides,
    )
    conns: dict[str, Any] = {}
    procs: list[Any] = []
    for kind in STEPS:
        parent, child = ctx.Pipe()
        p = ctx.Process(target=_worker, args=(kind, job, child), daemon=True)
        p.start()
        conns[kind], procs = parent, [*procs, p]
    try:
        for c in conns.values():
            if c.recv() != "ready":
                raise RuntimeError("an InfoCon perf worker failed to start")
        for i in range(warmup):
            for kind, c in conns.items():
                c.send(("flops" if kind == "ours" and i == 0 else "step", i))
                c.recv()
        times: dict[str, list[tuple[float, float]]] = {k: [] for k in STEPS}
        for r in range(repeats):
            order = list(STEPS) if r % 2 == 0 else list(STEPS)[::-1]
            for kind in order:
                conns[kind].send(("step", warmup + r))
                times[kind].append(conns[kind].recv())
            if verbose:
                print(
                    f"  batch {batch_size}, round {r + 1}: "
                    + ", ".join(f"{k} {times[k][-1][0]:.2f} CPU-s" for k in STEPS),
                    flush=True,
                )
        mem = {}
        for kind, c in conns.items():
            c.send(("stop",))
            mem[kind] = c.recv()
    finally:
        for p in procs:
            p.join(timeout=60)
            if p.is_alive():
                p.terminate()
    return _summary(batch_size, threads, cfg.matmul_dtype, times, mem, verbose)


def _summary(
    batch_size: int,
    threads: int,
    matmul_dtype: str,
    times: dict[str, list[tuple[float, float]]],
    mem: dict[str, dict[str, float]],
    verbose: bool,
) -> dict[str, Any]:
    ours, pub = times["ours"], times["public"]
    out: dict[str, Any] = {
        "batch_size": float(batch_size),
        "threads": float(threads),
        "matmul_dtype": matmul_dtype,  # ours; the public step's are float32
    }
    for k, col in (("cpu", 0), ("wall", 1)):
        out[f"samples_per_{k}_s"] = batch_size / statistics.median(t[col] for t in ours)
        out[f"public_samples_per_{k}_s"] = batch_size / statistics.median(t[col] for t in pub)
        out[f"ratio_{k}"] = statistics.median(
            p[col] / o[col] for o, p in zip(ours, pub, strict=True)
        )
    out["ratios_cpu"] = [p[0] / o[0] for o, p in zip(ours, pub, strict=True)]
    for k in ("peak_rss_mib", "step_rss_mib"):
        out[k], out[f"public_{k}"] = mem["ours"][k], mem["public"][k]
    out["memory_ratio"] = mem["ours"]["step_rss_mib"] / max(mem["public"]["step_rss_mib"], 1e-9)
    flops = mem["ours"].get("flops_per_step")
    if flops:
        out["flops_per_step"] = flops
        out["fraction_of_matmul_peak"] = (
            flops * out["samples_per_cpu_s"] / batch_size / mem["ours"]["matmul_flops_per_cpu_s"]
        )
    if verbose:
        load = f", load average {os.getloadavg()[0]:.1f}" if hasattr(os, "getloadavg") else ""
        frac = out.get("fraction_of_matmul_peak")
        print(
            f"InfoCon step, batch {batch_size}, {threads} thread(s), {matmul_dtype} matmuls "
            f"(public: float32), {len(ours)} alternated rounds"
            f"{load}: ours {out['samples_per_cpu_s']:.1f} samples per CPU-s, public "
            f"{out['public_samples_per_cpu_s']:.1f} -> {out['ratio_cpu']:.2f}x (wall clock "
            f"{out['samples_per_wall_s']:.1f} vs {out['public_samples_per_wall_s']:.1f}, "
            f"{out['ratio_wall']:.2f}x); step memory (peak RSS growth) {out['step_rss_mib']:.0f} "
            f"vs {out['public_step_rss_mib']:.0f} MiB = {out['memory_ratio']:.2f}x (peak RSS "
            f"{out['peak_rss_mib']:.0f} vs {out['public_peak_rss_mib']:.0f} MiB)"
            + (f"; ours at {100 * frac:.0f}% of the matmul rate" if frac else ""),
            flush=True,
        )
    return out


def matmul_dtype_ratio(
    profile: str = "cpu",
    task: str = "StackCube",
    rounds: int = 12,
    steps: int = 5,
    state_dim: int = 55,
    action_dim: int = 8,
    verbose: bool = True,
) -> dict[str, Any]:
    """Our step at a profile's InfoCon config in bf16 matmuls against float32, in one 1-thread
    process (the two alternated, `steps` steps each per round, the order swapped every round):
    the median over rounds of float32's CPU seconds / bf16's. The step a `cpu` fit runs (its
    batch, its networks), where `infocon_throughput` times the paper's shape.

        python -c "from methods.infocon.perf import matmul_dtype_ratio; matmul_dtype_ratio()"
    """
    from bench.spec import resolve  # noqa: PLC0415

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = resolve("infocon", task, profile).labeller_config
        batch = synthetic_batch(cfg, cfg.batch_size, state_dim, action_dim)
        runs = {
            dt: _our_step(dataclasses.replace(cfg, matmul_dtype=dt), batch, state_dim, action_dim)
            for dt in ("float32", "bfloat16")
        }
        ratios = []
        with retained_freed_memory():
            for step, _ in runs.values():
                step(0)  # warm-up
            for r in range(rounds):
                cpu: dict[str, float] = {}
                for dt in list(runs) if r % 2 == 0 else list(runs)[::-1]:
                    c0 = time.process_time()
                    for k in range(steps):
                        runs[dt][0](1 + r * steps + k)
                    cpu[dt] = time.process_time() - c0
                ratios.append(cpu["float32"] / cpu["bfloat16"])
                if verbose:
                    print(
                        f"  round {r + 1}: float32 {cpu['float32'] / steps:.3f}, bfloat16 "
                        f"{cpu['bfloat16'] / steps:.3f} CPU-s a step -> {ratios[-1]:.2f}x",
                        flush=True,
                    )
    finally:
        torch.set_num_threads(threads)
    out = {"profile": profile, "batch_size": cfg.batch_size, "ratios": ratios,
           "ratio": statistics.median(ratios)}  # fmt: skip
    if verbose:
        print(
            f"InfoCon step at profile {profile} (batch {cfg.batch_size}), one thread, {rounds} "
            f"alternated rounds: bf16 matmuls {out['ratio']:.2f}x float32's "
            f"({min(ratios):.2f}-{max(ratios):.2f})",
            flush=True,
        )
    return out
