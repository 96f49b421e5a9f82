"""InfoCon's curve: HIS, activated concepts and loss terms against the fit's budget (issue 25).

Is InfoCon worse than evenly spaced key states on a CPU because of its budget or because of a
bug? One call fits InfoCon at each point of a grid on one task's demo set and seed, each point
the profile's config with a few fields changed, and appends one JSON line per fit to `--out`:

- the fit's budget: main-phase iterations, batch size, learning rate, pretraining iterations,
  and main-phase samples (iterations × batch);
- HIS under both ground-truth conventions, key states per trajectory, activated concepts;
- the matched-K controls of `bench.metrics.key_state_metrics` on the same demos and labels:
  `uniform` and `random` given, per trajectory, InfoCon's own number of key states (their HIS
  under the default convention), the reference line;
- how many of the used label slots are time-locked (`bench.metrics.slot_timing`: the key state
  at a fixed fraction of the trajectory, as `uniform`'s), and the labels themselves;
- the main phase's loss terms (the mean of the last three logged values of each) and the
  pretraining's last reconstruction loss; the full logged history;
- fit and label seconds, and the torch thread count.

    python scripts/infocon_curve.py --task PickCube --profile cpu --seed 0 \
        --workdir .bench --out reports/infocon_curve.jsonl
    python scripts/infocon_curve.py --page reports/infocon_curve.jsonl   # the markdown tables
    python scripts/infocon_curve.py --summary reports/infocon_curve.jsonl \
        --with-labels reports/example/runs/<run>.json    # each point over its seeds, paired
    python scripts/infocon_curve.py --slots .bench/labels/StackCube/infocon-*.json  # cached fits

Points already in `--out` (same task, profile, seed, demo set and overrides) are skipped, so a
killed call resumes. Points that agree on the pretraining fields share its checkpoint (under
`--ckpt-dir`), so their seconds are the main phase's plus labelling. No MLflow run is made.
`--only a,b` fits a subset of the grid (names: see `GRID`); with `--summary`, shows only those
points (and `--with-labels`' "cpu fit (runs)", if named).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from infocon_alignment import pick  # scripts/, beside this one

from bench.data import data_hash
from bench.errors import BenchError
from bench.labelling import check_labels, config_to_dict
from bench.metrics import his, key_state_metrics, per_traj_means, slot_timing
from bench.pipeline import demos_stage
from bench.spec import resolve
from bench.tasks import DEFAULT_GT_CONVENTION, GT_CONVENTIONS
from bench.types import Trajectory
from methods.infocon.config import PRESETS
from reports import stats
from reports.reference import load_reference
from reports.tables import DASH, N_BOOT, fmt_diff, fmt_mean_ci, fmt_num, paired_difference

# name -> (axis, overrides of the profile's InfoCon config). The `cpu` profile's fit is
# 500 pretraining + 1 500 main iterations at batch 16, lr 5e-4 (methods/infocon/labeller.py).
GRID: dict[str, tuple[str, dict[str, Any]]] = {
    "iters375": ("budget", {"iters": 375}),
    "iters750": ("budget", {"iters": 750}),
    "iters1500": ("budget", {"iters": 1500}),
    "iters3750": ("budget", {"iters": 3750}),
    # 120 000 samples: past item 4's 20 minutes a fit (25-28 at one thread beside another
    # fit), measured only to say whether a budget beyond the axis would reach the goal
    "iters7500": ("budget", {"iters": 7500}),
    "pre0": ("pretraining", {"pretrain_iters": 0}),
    "pre2000": ("pretraining", {"pretrain_iters": 2000}),
    "pre6000": ("pretraining", {"pretrain_iters": 6000}),
    # StackCube's reconstruction is still falling at 6 000 (0.015-0.024; PickCube 0.007-0.010)
    "pre12000": ("pretraining", {"pretrain_iters": 12000}),
    "batch64": ("batch", {"batch_size": 64, "iters": 375}),
    "lr2.5e-4": ("lr", {"lr": 2.5e-4}),
    "lr1e-3": ("lr", {"lr": 1e-3}),
    # the spherical time embedding's amplitude A (paper 0.2): do concepts lock to time less?
    "amp0.05": ("time embedding", {"time_amp": 0.05}),
    # every documented difference from the public code turned to the code's form at once (the
    # `infocon_public` preset, methods/infocon/config.py PUBLIC_CODE): budget or a difference?
    "public": ("public code", dict(PRESETS["infocon_public"])),
    # the `cpu` fit with bf16 matmuls (InfoConConfig.matmul_dtype): does the fit move? Beside
    # it the `cpu` fit itself (float32, the default) refitted by the same code, pretraining
    # included (`--ckpt-dir` of its own), as the precision axis's own baseline
    "bf16": ("precision", {"matmul_dtype": "bfloat16"}),
    "fp32": ("precision", {"matmul_dtype": "float32"}),
}
_BUDGET_FIELDS = ("pretrain_iters", "iters", "batch_size", "lr")


def final_terms(history: Sequence[dict[str, float]], last: int = 3) -> dict[str, float]:
    """Each logged loss term's mean over its `last` logged values (main phase: `infocon/<t>`,
    pretraining: `infocon/pretrain_<t>`); lr, throughput and checkpoint metrics left out."""
    skip = ("infocon/lr", "infocon/samples_per_s", "infocon/his", "infocon/pretrain_reused")
    seen: dict[str, list[float]] = {}
    for h in history:
        for k, v in h.items():
            if k.startswith("infocon/") and k not in skip and not k.startswith("infocon/concepts"):
                seen.setdefault(k, []).append(float(v))
    return {k: float(np.mean(v[-last:])) for k, v in seen.items()}


def measure(
    labeller: Any, trajs: list[Trajectory], seed: int, task: Any
) -> tuple[dict[str, float], float]:
    """Label `trajs`; HIS (both conventions), key-state counts, matched-K controls, concepts."""
    t0 = time.perf_counter()
    labels = [check_labels(labeller.label(t), labeller.num_slots, t) for t in trajs]
    label_s = time.perf_counter() - t0
    lasts = [t.num_obs - 1 for t in trajs]
    row: dict[str, float] = {}
    for conv in GT_CONVENTIONS:
        gts = [task.ground_truth_keys(t.flags, conv) for t in trajs]
        row[f"his/{conv}"] = his(labels, gts, lasts).mean
        if conv == DEFAULT_GT_CONVENTION:
            keys = per_traj_means(
                key_state_metrics(labels, gts, lasts, [t.seed for t in trajs], seed)
            )
            row |= {k: v for k, v in keys.items() if k.endswith("/his") or k == "keys/count"}
            row |= {k: v for k, v in keys.items() if k.startswith("keys/f1")}
    row |= {f"infocon/{k}": v for k, v in labeller.diagnostics(labels).items()}
    row |= slot_summary(labels, lasts)
    row["labels"] = {str(t.seed): lb.tolist() for t, lb in zip(trajs, labels, strict=True)}
    row["lasts"] = {str(t.seed): n for t, n in zip(trajs, lasts, strict=True)}
    row["ground_truth"] = ground_truth(trajs, task)
    return row, label_s


def ground_truth(trajs: Sequence[Trajectory], task: Any) -> dict[str, list[int]]:
    """Trajectory seed -> its ground-truth key states (default convention), stored beside the
    labels so that `summary` recomputes every per-trajectory score from the row alone."""
    return {
        str(t.seed): np.asarray(task.ground_truth_keys(t.flags, DEFAULT_GT_CONVENTION)).tolist()
        for t in trajs
    }


def slot_summary(labels: Sequence[np.ndarray], lasts: Sequence[int]) -> dict[str, Any]:
    """Used slots (set in half the trajectories or more), how many are time-locked, and each
    used slot's median fraction of the trajectory (L = locked)."""
    found = slot_timing(labels, lasts)
    return {
        "slots/used": len(found),
        "slots/locked": sum(s.is_locked() for s in found),
        "slots/where": " ".join(
            f"{s.fraction:.2f}{'L' if s.is_locked() else ''}"
            for s in sorted(found, key=lambda s: s.fraction)
        ),
    }


def fit_point(
    name: str, args: argparse.Namespace, trajs: list[Trajectory], ckpt_dir: Path
) -> dict[str, Any]:
    axis, overrides = GRID[name]
    spec = resolve(
        "infocon",
        args.task,
        args.profile,
        overrides=overrides | {"num_threads": args.threads},
        seed=args.seed,
    )
    assert spec.labeller is not None
    cfg = spec.labeller_config
    torch.manual_seed(spec.seed)
    np.random.seed(spec.seed)
    labeller = spec.labeller.instantiate(spec.task, cfg)
    labeller.cache_dir = ckpt_dir
    labeller.progress = not args.quiet
    t0 = time.perf_counter()
    labeller.fit(trajs)
    fit_s = time.perf_counter() - t0
    row, label_s = measure(labeller, trajs, spec.seed, spec.task)
    labeller.close()
    budget = {f: getattr(cfg, f) for f in _BUDGET_FIELDS}
    return {
        "name": name,
        "axis": axis,
        "overrides": overrides,
        **budget,
        "samples": cfg.iters * cfg.batch_size,
        "pretrain_samples": cfg.pretrain_iters * cfg.batch_size,
        "pretrain_reused": any("infocon/pretrain_reused" in h for h in labeller.history),
        **row,
        "terms": final_terms(labeller.history),
        "fit_s": fit_s,
        "label_s": label_s,
        "threads": cfg.num_threads,  # the fit's (the labeller sets and restores them)
        "history": labeller.history,
        "config": config_to_dict(cfg),
    }


def _identity(args: argparse.Namespace, demo_hash: str) -> dict[str, Any]:
    return {"task": args.task, "profile": args.profile, "seed": args.seed, "demos": demo_hash}


def done_points(out: Path, ident: dict[str, Any]) -> set[str]:
    if not out.exists():
        return set()
    rows = [json.loads(line) for line in out.read_text().splitlines() if line.strip()]
    return {
        r["name"]
        for r in rows
        if all(r.get(k) == v for k, v in ident.items())
        and GRID.get(r["name"], ("", None))[1] == r["overrides"]
    }


def append_line(out: Path, row: dict[str, Any]) -> None:
    """One whole line per write (a killed call leaves no half row)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("a") as f:
        f.write(json.dumps(row, default=float) + "\n")


# ---- the page -------------------------------------------------------------------------------
_AXES = ("budget", "pretraining", "batch", "lr", "time embedding", "public code", "precision")


def _page_order(r: dict[str, Any]) -> tuple:
    return (_AXES.index(r["axis"]), r["samples"], r["name"], r["demos"], r["seed"])


def page(rows: list[dict[str, Any]]) -> str:
    """Markdown tables, one per task: the points by axis, InfoCon beside its matched-K controls;
    `demos`: the demo set's data hash (bench.data.data_hash), its first 8 characters."""
    convs = list(GT_CONVENTIONS)
    out = []
    for task in sorted({r["task"] for r in rows}):
        rs = [r for r in rows if r["task"] == task]
        seeds = sorted({r["seed"] for r in rs})
        profile = rs[0]["profile"]
        out.append(f"### {task} (profile {profile} otherwise; seed {', '.join(map(str, seeds))})\n")
        terms = sorted({k for r in rs for k in r["terms"] if not k.startswith("infocon/pretrain_")})
        head = [
            "point", "demos", "seed", "pretrain", "iters × batch", "lr", "samples",
            *(f"HIS ({c})" for c in convs), "uniform@K", "random@K", "K", "concepts",
            "locked / used slots",
            *(t.removeprefix("infocon/") for t in terms), "rec (pretrain)", "fit s",
        ]  # fmt: skip
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "---|" * len(head))
        for r in sorted(rs, key=_page_order):
            t = r["terms"]
            cells = [
                f"{r['name']} ({r['axis']})",
                r["demos"][:8],
                f"{r['seed']}",
                f"{r['pretrain_iters']}",
                f"{r['iters']} × {r['batch_size']}",
                f"{r['lr']:g}",
                f"{r['samples']:,}",
                *(f"{r[f'his/{c}']:.2f}" for c in convs),
                f"{r.get('keys/uniform_k/his', float('nan')):.2f}",
                f"{r.get('keys/random_k/his', float('nan')):.2f}",
                f"{r.get('keys/count', float('nan')):.2f}",
                f"{r['infocon/concepts/activated']:.2f}",
                f"{r['slots/locked']} / {r['slots/used']} ({r['slots/where']})"
                if "slots/used" in r
                else "—",
                *(f"{t[k]:.4g}" if k in t else "—" for k in terms),
                f"{t['infocon/pretrain_rec']:.4g}"
                if "infocon/pretrain_rec" in t
                else ("shared" if r["pretrain_reused"] else "—"),
                f"{r['fit_s']:.0f}",
            ]
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    return "\n".join(out)


def fit_arrays(row: dict[str, Any]) -> dict[str, np.ndarray] | None:
    """Per-trajectory HIS of one fit's labels (`his`) and bench.metrics.key_state_metrics'
    arrays (the matched-K controls seeded by the fit's seed), recomputed from the row's labels
    and ground truth (default convention); None for a row that stores neither."""
    if "labels" not in row or "ground_truth" not in row:
        return None
    seeds = [s for s in row["labels"] if s in row["ground_truth"]]
    preds = [np.asarray(row["labels"][s]) for s in seeds]
    gts = [np.asarray(row["ground_truth"][s]) for s in seeds]
    lasts = [int(row["lasts"][s]) for s in seeds]
    out = key_state_metrics(preds, gts, lasts, [int(s) for s in seeds], int(row["seed"]))
    return out | {"his": his(preds, gts, lasts).per_traj, "traj": np.asarray(seeds)}


def versus_gap(
    fits: Sequence[dict[str, Any]],
    base: Sequence[dict[str, Any]],
    per_traj: dict[str, dict[str, np.ndarray]],
    key: dict[int, str],
    n_boot: int = N_BOOT,
) -> str:
    """One point's matched-K gap (HIS − uniform@K) minus another point's (`base`), fit by fit
    at the same fit seed and demo set, trajectory by trajectory (bootstrap over fit pairs, then
    trajectories): ✓ where the point's key states stand further below (better than) their
    control than the base's do. Each side is scored against its own uniform@K, so the points'
    different numbers of key states do not decide it. DASH unless every fit has its pair."""
    by_seed = {(r["seed"], r.get("demos", DASH)): r for r in base if key[id(r)] in per_traj}
    pairs: dict[str, dict[str, np.ndarray]] = {}
    for r in fits:
        demos = r.get("demos", DASH)
        b = by_seed.get((r["seed"], demos))
        if b is None or demos == DASH or key[id(r)] not in per_traj:
            return DASH
        a_arr, b_arr = per_traj[key[id(r)]], per_traj[key[id(b)]]
        common = sorted(set(a_arr["traj"].tolist()) & set(b_arr["traj"].tolist()))
        gaps = []
        for arr in (a_arr, b_arr):
            at = {s: i for i, s in enumerate(arr["traj"].tolist())}
            idx = np.asarray([at[s] for s in common], dtype=int)
            gaps.append(np.asarray(arr["his"])[idx] - np.asarray(arr["keys/uniform_k/his"])[idx])
        pairs[key[id(r)]] = {"own": gaps[0], "base": gaps[1]}
    return paired_difference(list(pairs), "own", "base", -1, pairs, n_boot)


def run_to_end(row: dict[str, Any], early: int = 5) -> tuple[float, float]:
    """(share of ground-truth key states besides the end whose HIS delay runs to the
    trajectory's end: no predicted key state at or after it before the end; the share of those
    with a predicted key state at most `early` steps before it). What makes a fit's HIS
    bimodal: a key state two steps early costs HIS what missing it does."""
    ends = near = total = 0
    for s, lb in row["labels"].items():
        if s not in row["ground_truth"]:
            continue
        last = int(row["lasts"][s])
        pred = np.asarray([k for k in lb if 0 <= k < last])
        for g in row["ground_truth"][s]:
            if g < 0 or g >= last:
                continue
            total += 1
            if not (pred >= g).any():
                ends += 1
                near += bool(((pred < g) & (pred >= g - early)).any())
    return (ends / total, near / ends if ends else float("nan")) if total else (np.nan, np.nan)


def summary(rows: list[dict[str, Any]], n_boot: int = N_BOOT, versus: str | None = None) -> str:
    """One markdown table per task: each grid point over the seeds it was fitted at, InfoCon's
    HIS beside its matched-K controls, with the paired differences of Table 2c (bootstrap over
    fits, then trajectories; ✓ on the better side of the control, ✗ the worse, ~ holds 0), HIS's
    and those of the two-sided delay and F1@5 (Table 2b's, which also charge a key state that
    comes early), and per fit how many ground-truth key states run HIS to the trajectory's end
    (`run_to_end`); a point's fits on
    different demo sets (`demos`, the data hash; "—" where a stored fit does not say) are
    separate rows. With `versus` (a point's name, or several comma-separated names of one
    config fitted at different seeds, e.g. 'cpu fit (runs),iters1500'): one more column, each
    point's matched-K gap against that point's at the same seeds (`versus_gap`), the test of
    whether a field of the fit moves its key states. Rows without labels and ground truth are
    left out (counted under the table)."""
    out = []
    for task in sorted({r["task"] for r in rows}):
        rs = [r for r in rows if r["task"] == task]
        key = {id(r): f"{r['name']}@{r.get('demos', DASH)}@{r['seed']}" for r in rs}
        arrays = {key[id(r)]: fit_arrays(r) for r in rs}
        per_traj = {k: v for k, v in arrays.items() if v is not None}
        out.append(f"### {task}: seeds of each point (profile {rs[0]['profile']} otherwise)\n")
        head = [
            "point", "demos", "seeds", "samples", "K", "HIS (cotpc)", "uniform@K", "HIS − uniform@K",
            "HIS − random@K", "below uniform@K", "two-sided − uniform@K", "F1@5 − uniform@K",
            "to the end % (early ≤ 5 %)", "locked / used slots",
            *([f"(HIS − uniform@K) − {versus}'s"] if versus else []),
        ]  # fmt: skip
        base_names = point_names(versus)
        base = [r for r in rs if r["name"] in base_names]
        out += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        points = sorted(
            {(r["name"], r.get("demos", DASH)) for r in rs},
            key=lambda p: (_AXES.index(GRID[p[0]][0]) if p[0] in GRID else 99, p),
        )
        for name, demos in points:
            fits = sorted(
                (r for r in rs if (r["name"], r.get("demos", DASH)) == (name, demos)),
                key=lambda r: r["seed"],
            )
            used = [r for r in fits if key[id(r)] in per_traj]
            ids = [key[id(r)] for r in used]
            if not ids:
                continue
            his_ci = stats.bootstrap_nested([per_traj[i]["his"] for i in ids], n_boot=n_boot)
            uni_ci = stats.bootstrap_nested(
                [per_traj[i]["keys/uniform_k/his"] for i in ids], n_boot=n_boot
            )
            below = sum(
                np.nanmean(per_traj[i]["his"]) < np.nanmean(per_traj[i]["keys/uniform_k/his"])
                for i in ids
            )
            cells = [
                name,
                demos[:8],
                ", ".join(str(r["seed"]) for r in used),
                f"{used[0]['samples']:,}",
                fmt_num(float(np.mean([np.nanmean(per_traj[i]["keys/count"]) for i in ids])), 2),
                fmt_mean_ci(*his_ci),
                fmt_mean_ci(*uni_ci),
                paired_difference(ids, "his", "keys/uniform_k/his", -1, per_traj, n_boot),
                paired_difference(ids, "his", "keys/random_k/his", -1, per_traj, n_boot),
                f"{below} of {len(ids)}",
                paired_difference(
                    ids, "keys/two_sided", "keys/uniform_k/two_sided", -1, per_traj, n_boot
                ),
                paired_difference(ids, "keys/f1_5", "keys/uniform_k/f1_5", 1, per_traj, n_boot),
                ", ".join(
                    f"{100 * a:.0f}" + (f" ({100 * b:.0f})" if np.isfinite(b) else "")
                    for a, b in map(run_to_end, used)
                ),
                ", ".join(f"{r['slots/locked']}/{r['slots/used']}" for r in used),
            ]
            if versus:
                cells.append(
                    DASH if name in base_names else versus_gap(used, base, per_traj, key, n_boot)
                )
            out.append("| " + " | ".join(cells) + " |")
        if missing := len(rs) - len(per_traj):
            out.append(f"\n{missing} fit(s) of {task} stored no labels or ground truth: left out.")
        out.append("")
    return "\n".join(out)


def point_names(text: str | None) -> list[str]:
    """Point names of a comma-separated option (`--versus`, `--trend`)."""
    return [n.strip() for n in (text or "").split(",") if n.strip()]


def require_points(rows: list[dict[str, Any]], names: Sequence[str], option: str) -> None:
    """One line naming the first of `names` that no row has, and the points the rows have."""
    have = {r["name"] for r in rows}
    if bad := [n for n in names if n not in have]:
        raise BenchError(f"{option}: no point {bad[0]!r}; valid: {', '.join(sorted(have))}")


def paper_his(main: Any, task: str) -> float:
    """The paper's InfoCon HIS for `task` in its Table 2 (`load_reference().his_for("main")`);
    nan if none."""
    hit = main[(main["method"] == "infocon") & (main["task"] == task)]
    return float(hit["value"].iloc[0]) if len(hit) else float("nan")


def _on_trajs(a: dict[str, np.ndarray], trajs: Sequence[str]) -> dict[str, np.ndarray]:
    """A fit's per-trajectory HIS and matched-K gaps (HIS's, the two-sided delay's) on `trajs`,
    in their order."""
    at = {t: i for i, t in enumerate(a["traj"].tolist())}
    idx = np.asarray([at[t] for t in trajs], dtype=int)
    h = np.asarray(a["his"], dtype=float)[idx]
    two = np.asarray(a["keys/two_sided"], dtype=float)[idx]
    return {
        "HIS": h,
        "HIS − uniform@K": h - np.asarray(a["keys/uniform_k/his"])[idx],
        "two-sided − uniform@K": two - np.asarray(a["keys/uniform_k/two_sided"])[idx],
    }


def trend(rows: list[dict[str, Any]], points: Sequence[str], n_boot: int = N_BOOT) -> str:
    """Item 4's "what budget would": per task, the least-squares line of HIS and of the matched-K
    gaps (HIS − uniform@K; the two-sided delay's, which does not charge a key state that comes
    early what a missed one costs) against log10 of the main phase's samples, over the fits of
    `points` on one demo set (the set most of them share), trajectories paired across fits
    (`reports.stats.bootstrap_trend`: fits redrawn within each budget, one draw of trajectories
    for all). Where a slope's interval excludes 0 the line's crossing of the goal (HIS 2× the
    paper's; a gap of 0) is given in samples; elsewhere no budget follows from the line. A
    task whose fits of `points` share one budget is an error (BenchError)."""
    out, paper = [], load_reference().his_for("main")
    for task in sorted({r["task"] for r in rows if r["name"] in points}):
        rs = [r for r in rows if r["task"] == task and r["name"] in points]
        arrays = {id(r): fit_arrays(r) for r in rs}
        rs = [r for r in rs if arrays[id(r)] is not None]
        if not rs:
            continue
        sets = [r.get("demos", DASH) for r in rs]
        demos = max(sorted(set(sets)), key=sets.count)  # the most fits; ties: the first name
        rs = sorted((r for r in rs if r.get("demos", DASH) == demos), key=lambda r: r["samples"])
        trajs = sorted(set.intersection(*(set(arrays[id(r)]["traj"].tolist()) for r in rs)))
        x = np.log10([r["samples"] for r in rs])
        budgets = sorted({r["samples"] for r in rs})
        if len(budgets) < 2:
            raise BenchError(
                f"--trend: {task}'s fits of {', '.join(points)} are all at {budgets[0]:,} "
                "samples; a line needs two budgets or more"
            )
        fits = [_on_trajs(arrays[id(r)], trajs) for r in rs]
        goal = 2 * paper_his(paper, task)
        out += [
            f"### {task}: the line through the budget axis (demos {demos[:8]}, "
            f"{len(rs)} fits at {len(budgets)} budgets: "
            + ", ".join(f"{b:,} ×{sum(r['samples'] == b for r in rs)}" for b in budgets)
            + f"; {len(trajs)} trajectories)\n",
            "| quantity | mean per budget | slope per 10× samples | p | goal | the line reaches the goal at |",
            "|---|---|---|---|---|---|",
        ]  # fmt: skip
        for q, target in (("HIS", goal), ("HIS − uniform@K", 0.0), ("two-sided − uniform@K", 0.0)):
            t = stats.bootstrap_trend(x, np.stack([f[q] for f in fits]), n_boot=n_boot)
            means = [
                np.mean(
                    [np.nanmean(f[q]) for f, r in zip(fits, rs, strict=True) if r["samples"] == b]
                )
                for b in budgets
            ]
            hit = t.reach(target)
            if hit is None:
                where = "— (the slope's interval holds 0: no budget follows)"
            elif t.slope > 0:  # the line is under the goal below the crossing only
                where = f"below {10 ** hit[0]:,.0f} samples only (more move away from it)"
            else:
                lo, hi = (f"{10**v:.2g}" if np.isfinite(v) else "never" for v in hit[1:])
                inside = ", inside the measured range" if hit[0] <= x.max() else ""
                where = f"above {10 ** hit[0]:.2g} samples [{lo}, {hi}]{inside}"
            fmt = fmt_num if q == "HIS" else fmt_diff
            out.append(
                f"| {q} | " + ", ".join(fmt(m, 2) for m in means)
                + f" | {fmt_diff(t.slope, 2)} [{fmt_diff(t.lo, 2)}, {fmt_diff(t.hi, 2)}] | "
                + f"{t.p_value:.2g} | {'≤ ' if q == 'HIS' else '< '}{fmt_num(target, 2)} | {where} |"
            )  # fmt: skip
        out.append("")
    return "\n".join(out)


def labels_row(path: Path, name: str = "cpu fit (runs)") -> dict[str, Any]:
    """A stored InfoCon labelling as a curve row for `summary`: a label cache
    (<workdir>/labels/<task>/infocon-<key>.json) or an archived run (reports/example/runs/*.json,
    its labels.json). Its fit's seed and budget come from the stored config."""
    doc = json.loads(path.read_text())
    demos, terms = DASH, {}
    if "artifacts" in doc:  # an archived run
        demos = doc.get("tags", {}).get("data_hash", DASH)
        if "labels.json" not in doc["artifacts"]:
            raise BenchError(f"{path}: an archived run without labels.json")
        terms = final_terms(run_history(doc.get("metrics", {})))
        doc = json.loads(doc["artifacts"]["labels.json"])
    if not {"labels", "lengths", "ground_truth", "config", "task"} <= doc.keys():
        raise BenchError(f"{path}: not a labels.json (labels, lengths, ground_truth, config, task)")
    cfg = doc["config"]
    if "iters" not in cfg:
        raise BenchError(f"{path}: not an InfoCon labelling (its config has no iters)")
    seeds = [s for s in doc["labels"] if s in doc["lengths"] and s in doc["ground_truth"]]
    lasts = [int(doc["lengths"][s]) - 1 for s in seeds]
    labels = [np.asarray(doc["labels"][s]) for s in seeds]
    return {
        "task": doc["task"], "profile": "cpu", "seed": int(cfg["seed"]), "name": name,
        "demos": demos,
        "samples": int(cfg["iters"]) * int(cfg["batch_size"]),
        "labels": {s: doc["labels"][s] for s in seeds},
        "ground_truth": {s: doc["ground_truth"][s] for s in seeds},
        "lasts": dict(zip(seeds, lasts, strict=True)),
        **slot_summary(labels, lasts),
        **({"terms": terms} if terms else {}),
    }  # fmt: skip


def run_history(metrics: dict[str, list[list[float]]]) -> list[dict[str, float]]:
    """An archived run's metrics ({key: [[step, timestamp, value], ...]}) as a fit's logged
    history: one dict per step, as `InfoConLabeller.history` (for `final_terms`)."""
    at: dict[float, dict[str, float]] = {}
    for k, points in metrics.items():
        for step, _, value in points:
            at.setdefault(float(step), {"step": float(step)})[k] = float(value)
    return [at[s] for s in sorted(at)]


def terms_table(
    rows: list[dict[str, Any]], point: str, base: Sequence[str], n_boot: int = N_BOOT
) -> str:
    """Per task, each loss term (`final_terms`: the main phase's and, where every fit logged
    them, the pretraining's) of `point`'s fits beside the base
    points' (`--versus`'s names) at the same seeds and demo set, and their paired difference
    over seeds (bootstrap over seeds; "~" where its interval holds 0, "≠" where not): does a
    field that should change nothing learnt (a dtype) move the loss?"""
    out = []
    for task in sorted({r["task"] for r in rows}):
        have = [r for r in rows if r["task"] == task and r.get("terms")]
        ours = {(r["seed"], r.get("demos")): r for r in have if r["name"] == point}
        bases = {(r["seed"], r.get("demos")): r for r in have if r["name"] in base}
        pairs = [(ours[k], bases[k]) for k in sorted(ours) if k in bases]
        if not pairs:
            continue
        seeds = ", ".join(str(a["seed"]) for a, _ in pairs)
        out += [
            f"### {task}: {point}'s loss terms beside {', '.join(base)}'s (seeds {seeds})\n",
            f"| term | {', '.join(base)} | {point} | {point} − base (paired over seeds) "
            "| relative |",
            "|---|---|---|---|---|",
        ]
        terms = [t for t in pairs[0][1]["terms"] if all(t in a["terms"] for p in pairs for a in p)]
        for t in sorted(terms):
            a = np.asarray([o["terms"][t] for o, _ in pairs])
            b = np.asarray([x["terms"][t] for _, x in pairs])
            m, lo, hi = stats.bootstrap_mean(a - b, n_boot=n_boot)
            mark = "~" if lo <= 0 <= hi else "≠"
            spread = [f"{x.mean():.4g} ({x.min():.4g}–{x.max():.4g})" for x in (b, a)]
            out.append(
                f"| {t.removeprefix('infocon/')} | {spread[0]} | {spread[1]} | {mark} "
                f"{fmt_diff(m, 4)} [{fmt_diff(lo, 4)}, {fmt_diff(hi, 4)}] | "
                f"{fmt_diff(100 * m / float(b.mean()), 0)} % |"
            )
        out.append("")
    return "\n".join(out)


def add_ground_truth(path: Path, workdir: Path) -> tuple[int, int]:
    """Store the ground truth in each row of `path` that has labels but none (rows fitted
    before it was stored), from the row's demo set in `workdir`; an atomic rewrite. Rows whose
    demo set `workdir` does not hold (another data hash) are left as they are. Returns (rows
    that gained it, rows left without)."""
    rows = [json.loads(x) for x in path.read_text().splitlines() if x.strip()]
    todo = [r for r in rows if "labels" in r and "ground_truth" not in r]
    done = 0
    for task, profile in sorted({(r["task"], r["profile"]) for r in todo}):
        spec = resolve("infocon", task, profile, seed=0)
        trajs = demos_stage(spec.demos, workdir, progress=False).trajs
        digest = data_hash(trajs)
        for r in todo:
            if (r["task"], r["profile"], r["demos"]) == (task, profile, digest):
                r["ground_truth"] = ground_truth(trajs, spec.task)
                done += 1
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text("".join(json.dumps(r, default=float) + "\n" for r in rows))
    tmp.replace(path)
    return done, len(todo) - done


def slots_table(paths: Sequence[Path]) -> str:
    """One row per label cache file: its fit, HIS, and the slot timing of its labels and of the
    task's ground truth (the reference: key states found in the data)."""
    head = "| file | task | seed | iters | HIS (cotpc) | locked / used slots | ground truth |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for p in paths:
        doc = json.loads(p.read_text())
        seeds = [s for s in doc["labels"] if s in doc["lengths"] and s in doc["ground_truth"]]
        lasts = [int(doc["lengths"][s]) - 1 for s in seeds]
        labels = [np.array(doc["labels"][s]) for s in seeds]
        gts = [np.array(doc["ground_truth"][s]) for s in seeds]
        own, gt = slot_summary(labels, lasts), slot_summary(gts, lasts)
        cfg = doc["config"]
        lines.append(
            f"| {p.name} | {doc['task']} | {cfg.get('seed', '—')} | {cfg.get('iters', '—')} | "
            f"{his(labels, gts, lasts).mean:.2f} | "
            f"{own['slots/locked']} / {own['slots/used']} ({own['slots/where']}) | "
            f"{gt['slots/locked']} / {gt['slots/used']} ({gt['slots/where']}) |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", help="the task (PickCube, StackCube, ...)")
    ap.add_argument("--profile", default="cpu", help="the profile whose InfoCon fit is changed")
    ap.add_argument("--seed", type=int, default=0, help="the fit's seed")
    ap.add_argument("--workdir", default=".bench", help="where the profile's demo set is")
    ap.add_argument("--ckpt-dir", default=None, help="shared pretraining checkpoints (default: "
                    "<workdir>/labels/<task>/checkpoints)")  # fmt: skip
    ap.add_argument("--threads", type=int, default=1, help="torch threads per fit")
    ap.add_argument("--only", default=None, help="comma-separated grid points (to fit; with "
                    "--summary: the points shown)")  # fmt: skip
    ap.add_argument("--out", default="infocon_curve.jsonl", help="JSON lines, appended")
    ap.add_argument("--page", default=None, help="print the markdown tables of this JSONL file")
    ap.add_argument("--summary", default=None, help="print each point over its seeds, with "
                    "intervals and the paired matched-K differences, from this JSONL file")  # fmt: skip
    ap.add_argument("--with-labels", nargs="+", default=(), help="with --summary: stored "
                    "InfoCon labellings (label caches or archived runs) as one more point")  # fmt: skip
    ap.add_argument("--versus", default=None, help="with --summary: a point's name (e.g. "
                    "'cpu fit (runs)'), or several of one config at different seeds, comma-"
                    "separated: each point's matched-K gap tested against its, seed by "
                    "seed")  # fmt: skip
    ap.add_argument("--trend", default=None, help="with --summary: comma-separated points "
                    "of one axis (e.g. 'iters375,iters750,cpu fit (runs),iters3750'): the line "
                    "of HIS and of the matched-K gaps against log10 samples, and the budget at "
                    "which it reaches the goal")  # fmt: skip
    ap.add_argument("--terms", default=None, help="with --summary and --versus: a point's "
                    "name: its main-phase loss terms beside the --versus points' at the same "
                    "seeds, paired")  # fmt: skip
    ap.add_argument("--add-ground-truth", default=None, help="store the ground truth (from "
                    "--workdir's demo sets) in the rows of this JSONL file that lack it")  # fmt: skip
    ap.add_argument("--slots", nargs="+", default=None, help="print the slot timing of these "
                    "label cache files (<workdir>/labels/<task>/<method>-<key>.json)")  # fmt: skip
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    args = ap.parse_args(argv)
    try:
        if args.slots:
            print(slots_table([Path(p) for p in args.slots]))
            return
        if args.page or args.summary:
            lines = Path(args.page or args.summary).read_text().splitlines()
            rows = [json.loads(x) for x in lines if x.strip()]
            rows += [labels_row(Path(p)) for p in args.with_labels]
            if args.only and args.summary:
                shown = pick(args.only, sorted({r["name"] for r in rows}))
                rows = [r for r in rows if r["name"] in shown]
            require_points(rows, point_names(args.versus), "--versus")
            if args.trend:
                want = point_names(args.trend)
                require_points(rows, want, "--trend")
                print(trend(rows, want))
                return
            if args.terms:
                if not args.versus:
                    raise BenchError("--terms needs --versus (the base point's names)")
                require_points(rows, [args.terms], "--terms")
                print(terms_table(rows, args.terms, point_names(args.versus)))
                return
            print(page(rows) if args.page else summary(rows, versus=args.versus))
            return
        if args.add_ground_truth:
            n, left = add_ground_truth(Path(args.add_ground_truth), Path(args.workdir))
            print(
                f"{n} row(s) of {args.add_ground_truth} gained their ground truth; {left} "
                f"left without (their demo sets are not in {args.workdir})"
            )
            return
        if not args.task:
            raise BenchError(
                "--task is required unless --page, --summary, --add-ground-truth or --slots "
                "is given"
            )
        names = pick(args.only, list(GRID))
        first = resolve("infocon", args.task, args.profile, seed=args.seed)
    except (BenchError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    workdir = Path(args.workdir)
    demo = demos_stage(first.demos, workdir, progress=not args.quiet)
    trajs = demo.trajs
    ident = _identity(args, data_hash(trajs))
    out = Path(args.out)
    done = done_points(out, ident)
    ckpt_dir = Path(args.ckpt_dir or workdir / "labels" / args.task / "checkpoints")
    for name in names:
        if name in done:
            print(f"{name}: in {out}, skipped", file=sys.stderr)
            continue
        row = ident | fit_point(name, args, trajs, ckpt_dir)
        append_line(out, row)
        print(
            f"{name}: HIS {row['his/' + DEFAULT_GT_CONVENTION]:.2f} (uniform@K "
            f"{row.get('keys/uniform_k/his', float('nan')):.2f}), K {row['keys/count']:.2f}, "
            f"concepts {row['infocon/concepts/activated']:.2f}, fit {row['fit_s']:.0f} s",
            file=sys.stderr,
        )


if __name__ == "__main__":
    main()
