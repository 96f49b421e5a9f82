"""Learning curves of the CoTPC policy: held-out action loss and closed-loop success vs samples.

The diagnosis behind `reports/policy_diagnosis.md` (issue 11). One call trains one policy on the
first `--demos` trajectories of an existing demo set and, at every `--every` iterations,
measures (a) the teacher-forced action MSE on `--heldout` demonstrations the policy never saw
(the last ones of the set) and (b) closed-loop success on `--seen` of its own training seeds;
at the end it also evaluates `--unseen` unseen seeds, drawn by `--seed-filter` as the tables'
cells draw theirs ("solvable", the profiles' filter: seeds the scripted solver plans, cached
under `--workdir`). One JSON line per checkpoint goes to
`--out` (appended), so remedies measured one at a time on the same seeds sit side by side.

    python scripts/policy_curve.py --demo-file .bench/demos/PickCube/pd_joint_delta_pos/n300-…h5 \
        --task PickCube --method ground_truth --demos 100 --iters 6000 --every 1500 \
        --model n_layer=2 --model n_embd=64 --model n_head=4 --model context=20 \
        --train state_noise=0.2 --name noise0.2 --out curves.jsonl
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np
import torch

from bench.data import load_demos, select_obs
from bench.demos import SEED_FILTERS, eval_seed_list, read_meta
from bench.evaluate import evaluate
from bench.labelling import get_spec
from bench.policies.cotpc.config import CoTPCConfig, TrainConfig
from bench.policies.cotpc.inference import Policy
from bench.policies.cotpc.model import cotpc_loss
from bench.policies.cotpc.train import train
from bench.tasks import get_task
from bench.windows import WindowDataset


def _kv(items: list[str]) -> dict:
    out = {}
    for it in items:
        k, v = it.split("=", 1)
        out[k] = json.loads(v)
    return out


@torch.no_grad()
def heldout_loss(policy: Policy, trajs, keys, n: int = 512, seed: int = 0) -> float:
    """Teacher-forced action MSE on random windows of held-out demos (the training loss form)."""
    ds = WindowDataset(trajs, policy.config.context, keys, chunk=policy.config.action_chunk)
    b = ds.batch(n, np.random.default_rng(seed))
    states = (b["states"] - torch.from_numpy(policy.state_mean)) / torch.from_numpy(
        policy.state_std
    )
    r = b["mask"].sum(1) - 1
    act, key = policy.model(states, b["actions"], b["t"][:, 0], r)  # (B, L, k, A)
    ks = (b["key_states"] - torch.from_numpy(policy.state_mean)) / torch.from_numpy(
        policy.state_std
    )
    _, a_loss, _ = cotpc_loss(act, key, b["action_chunks"], b["chunk_mask"], ks, b["key_mask"], 0.0)
    return float(a_loss)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--demo-file", required=True)
    ap.add_argument("--task", required=True)
    ap.add_argument("--method", default="ground_truth")
    ap.add_argument("--demos", type=int, default=100)
    ap.add_argument("--heldout", type=int, default=20)
    ap.add_argument("--iters", type=int, default=6000)
    ap.add_argument("--every", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seen", type=int, default=50)
    ap.add_argument("--unseen", type=int, default=50)
    ap.add_argument("--seed-filter", choices=list(SEED_FILTERS), default="solvable")
    ap.add_argument("--workdir", default=os.environ.get("BENCH_HOME", ".bench"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--privileged-obs", action="store_true")
    ap.add_argument("--model", action="append", default=[])
    ap.add_argument("--train", action="append", default=[])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--name", required=True)
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)

    torch.set_num_threads(a.threads)
    task = get_task(a.task)
    full = load_demos(a.demo_file)
    meta = read_meta(Path(a.demo_file)) or {}
    trajs = select_obs(full, task.obs_index(a.privileged_obs), task.obs_dim)
    if len(trajs) < a.demos + a.heldout:
        sys.exit(f"{a.demo_file}: {len(trajs)} demos < {a.demos} + {a.heldout} held out")
    train_set, held = trajs[: a.demos], trajs[-a.heldout :]
    spec = get_spec(a.method)
    labeller = spec.build(task, "quick", {})
    labeller.fit(train_set)
    keys = [labeller.label(t) for t in train_set]
    held_keys = [labeller.label(t) for t in held]
    mcfg = CoTPCConfig(**_kv(a.model))
    tcfg = TrainConfig(
        iters=a.iters,
        batch_size=a.batch,
        warmup_iters=min(500, a.iters // 10),
        log_every=100,
        ckpt_every=a.every,
        seed=a.seed,
        **_kv(a.train),
    )
    seen = [t.seed for t in train_set][: a.seen]
    unseen, _ = eval_seed_list(task, "unseen", a.unseen, a.seed_filter, Path(a.workdir), workers=2)
    t_train = [0.0]
    t_last = [time.perf_counter()]
    rows: list[dict] = []

    def record(it: int, policy: Policy, final: bool = False) -> dict[str, float]:
        t_train[0] += time.perf_counter() - t_last[0]
        seeds = {"seen": seen} | ({"unseen": unseen} if final else {})
        ev = evaluate(policy, task, seeds, num_workers=2, progress=False)
        row = {
            "name": a.name,
            "task": task.name,
            "method": a.method,
            "demos": a.demos,
            "iters": it,
            "samples": it * a.batch,
            "train_s": round(t_train[0], 1),
            "heldout_action_mse": heldout_loss(policy, held, held_keys),
            **{f"success/{s}": r.rate for s, r in ev.splits.items()},
            **{f"n/{s}": r.n for s, r in ev.splits.items()},
            **{
                f"reached/{k}/{s}": float(v.mean())
                for s, r in ev.splits.items()
                for k, v in r.reached.items()
            },
            "model": dataclasses.asdict(policy.config),
            "train": dataclasses.asdict(tcfg),
            "privileged_obs": a.privileged_obs,
            "demo_file": Path(a.demo_file).name,
            "demo_noise": meta.get("demo_noise", 0.0),
            # how scripts/phase_demos.py made the set: the noisy phase's end, the expert
            **{k: meta[k] for k in ("demo_noise_until", "demo_expert") if meta.get(k)},
            "seed_filter": a.seed_filter,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
        rows.append(row)
        with open(a.out, "a") as f:
            f.write(json.dumps(row) + "\n")
        print(
            f"[{a.name}] it {it} train {row['train_s']} s held-out mse "
            f"{row['heldout_action_mse']:.4f} "
            + " ".join(f"{s} {r.rate:.2f}" for s, r in ev.splits.items())
            + " reached "
            + " ".join(f"{k} {v.mean():.2f}" for k, v in ev.splits["seen"].reached.items()),
            flush=True,
        )
        t_last[0] = time.perf_counter()
        return {}

    def hook(it: int, policy: Policy) -> None:
        if it < a.iters:
            record(it, policy)

    policy = train(
        train_set,
        keys,
        mcfg,
        tcfg,
        progress=False,
        obs_index=task.obs_index(a.privileged_obs),
        on_checkpoint=hook,
        device="cpu",
    )
    record(a.iters, policy, final=True)


def summarize(paths: list[str]) -> str:
    """Markdown: one learning-curve table per task (rows = runs, columns = checkpoints) and
    the final remedy table with Wilson intervals."""
    from bench.metrics import wilson

    rows = [json.loads(line) for p in paths for line in open(p) if line.strip()]
    out = []
    for task in dict.fromkeys(r["task"] for r in rows):
        rs = [r for r in rows if r["task"] == task]
        names = list(dict.fromkeys(r["name"] for r in rs))
        out += [f"### {task}: learning curves (seen success / held-out action MSE)", ""]
        out += ["| run | " + " | ".join(["checkpoints (samples: seen %, held-out MSE)"]) + " |"]
        out += ["| --- | --- |"]
        for n in names:
            pts = [r for r in rs if r["name"] == n]
            cells = ", ".join(
                f"{r['samples'] // 1000}k: {100 * r['success/seen']:.0f} % / {r['heldout_action_mse']:.4f}"
                for r in pts
            )
            out.append(f"| {n} | {cells} |")
        out += ["", f"### {task}: final checkpoint", ""]
        flags = list(
            dict.fromkeys(k.split("/")[1] for r in rs for k in r if k.startswith("reached/"))
        )
        head = "| run | demos | DART noise | state noise | samples | train s | seen % [95% CI] | unseen % [95% CI] |"
        head += "".join(f" {f}: seen / unseen % |" for f in flags)
        out += [head, "|" + " --- |" * (8 + len(flags))]
        for n in names:
            r = [r for r in rs if r["name"] == n][-1]
            cells = []
            for split in ("seen", "unseen"):
                if f"success/{split}" not in r:
                    cells.append("—")
                    continue
                k, m = round(r[f"success/{split}"] * r[f"n/{split}"]), r[f"n/{split}"]
                lo, hi = wilson(k, m)
                # rows written before the filter existed drew unfiltered unseen seeds
                how = "" if split == "seen" else f", {r.get('seed_filter', 'none')}"
                cells.append(f"{100 * k / m:.0f} [{100 * lo:.0f}, {100 * hi:.0f}] (n={m}{how})")
            for f in flags:  # the sub-goals the policy reached (bench.evaluate `reached`)
                v = [r.get(f"reached/{f}/{split}") for split in ("seen", "unseen")]
                cells.append(" / ".join("—" if x is None else f"{100 * x:.0f}" for x in v))
            noise = r["train"].get("state_noise", 0.0)
            dart = (
                f"{r.get('demo_noise', 0.0):g}"
                + (f" until {r['demo_noise_until']}" if r.get("demo_noise_until") else "")
                + (", closed loop" if r.get("demo_expert") == "closed_loop" else "")
            )
            out.append(
                f"| {n} | {r['demos']} | {dart} | {noise:g} | {r['samples']} | {r['train_s']:.0f} | "
                + " | ".join(cells)
                + " |"
            )
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    if sys.argv[1:2] == ["summarize"]:
        print(summarize(sys.argv[2:]))
    else:
        main()
