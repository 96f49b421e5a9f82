"""Figures (matplotlib, Agg): every function takes table cells or labels and writes one PNG.

- `success_bars`: grouped bars of success (%) per task, one panel per split, 95 % intervals,
  the paper's value as a black diamond beside each bar it has.
- `his_bars`: HIS per task and method with intervals (paper diamonds likewise).
- `keystate_timeline`: for a few trajectories of one task, ground-truth key states vs each
  method's predicted key states over time (from labels.json artifacts).
- `keyframe_strip`: rendered key-state frames of one trajectory, a row per method, frames at a
  ground-truth key state outlined (paper Figure 4 style).
"""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from bench.io import atomic_path  # noqa: E402
from reports.reference import PAPER_LABEL  # noqa: E402


def _save(fig, path: Path, tight: bool = True, palette: bool = False) -> Path:
    """Write the figure as a PNG atomically. `tight`: trimmed to its content at 110 dpi (else
    the figure's own size and dpi); `palette`: 256 colours (rendered frames: ~4x smaller)."""
    from PIL import Image  # noqa: PLC0415  (matplotlib's own dependency)

    path = Path(path)
    with atomic_path(path) as tmp:
        if tight:
            fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
        else:
            fig.savefig(tmp, format="png")
        if palette:
            with Image.open(tmp) as im:
                rgb = im.convert("RGB")
            q = rgb.quantize(256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
            q.save(tmp, format="png", optimize=True)
    plt.close(fig)
    return path


def _legend(methods: Sequence[str]) -> tuple[list, list[str]]:
    """One colour per method (same in every panel) and the paper's marker."""
    from matplotlib.artist import Artist  # noqa: PLC0415
    from matplotlib.lines import Line2D  # noqa: PLC0415
    from matplotlib.patches import Patch  # noqa: PLC0415

    handles: list[Artist] = [Patch(color=f"C{j % 10}") for j in range(len(methods))]
    handles.append(Line2D([], [], marker="D", color="black", ls="", markersize=4))
    return handles, [*methods, PAPER_LABEL]


def _bars(
    ax,
    cells: pd.DataFrame,
    tasks: Sequence[str],
    methods: Sequence[str],
    paper: Mapping[tuple[str, str], float],
    labels: Mapping[str, str],
) -> None:
    width = 0.8 / max(1, len(methods))
    paper_labelled = False
    x = np.arange(len(tasks))
    for j, m in enumerate(methods):
        g = cells[cells["method"] == m].set_index("task")
        mean = np.array([g["mean"].get(t, np.nan) for t in tasks], dtype=float)
        lo = np.array([g["lo"].get(t, np.nan) for t in tasks], dtype=float)
        hi = np.array([g["hi"].get(t, np.nan) for t in tasks], dtype=float)
        ok = np.isfinite(mean)  # absent cells get no bar (not a zero bar)
        lo, hi = np.where(np.isfinite(lo), lo, mean), np.where(np.isfinite(hi), hi, mean)
        xs = x - 0.4 + width * (j + 0.5)
        ax.bar(
            xs[ok],
            mean[ok],
            width,
            # clipped: a 0 % Wilson bound can come out a rounding error above the mean
            yerr=np.clip(np.vstack([mean - lo, hi - mean])[:, ok], 0.0, None),
            capsize=2,
            label=m,
            color=f"C{j % 10}",
        )
        pv = np.array([paper.get((m, t), np.nan) for t in tasks], dtype=float)
        pv[~ok] = np.nan  # the paper's value only beside a bar of ours
        if np.isfinite(pv).any():
            ax.scatter(
                xs,
                pv,
                marker="D",
                s=22,
                color="black",
                zorder=3,
                label=PAPER_LABEL if not paper_labelled else None,
            )
            paper_labelled = True
    ax.set_xticks(x, [labels.get(t, t) for t in tasks], rotation=15, fontsize=8)


def success_bars(
    cells: pd.DataFrame,
    path: Path,
    paper: pd.DataFrame | None = None,
    labels: Mapping[str, str] | None = None,
    methods: Sequence[str] | None = None,
) -> Path:
    """cells: success_cells() output (method, task, split, mean, lo, hi in %). paper: method, task, split, value."""
    labels = labels or {}
    splits = list(dict.fromkeys(cells["split"])) or ["seen"]
    methods = list(methods or dict.fromkeys(cells["method"]))
    fig, axes = plt.subplots(
        1, len(splits), figsize=(4.5 * len(splits), 3.4), squeeze=False, sharey=True
    )
    for ax, s in zip(axes[0], splits, strict=True):
        c = cells[cells["split"] == s]
        tasks = list(dict.fromkeys(c["task"]))
        pv = (
            {}
            if paper is None
            else {
                (r.method, r.task): float(r.value) for r in paper[paper["split"] == s].itertuples()
            }
        )
        _bars(ax, c, tasks, methods, pv, labels)
        ax.set_title(f"success rate — {s}")
        ax.set_ylim(0, 105)
    axes[0][0].set_ylabel("success (%)")
    handles, names = _legend(methods)
    fig.legend(
        handles,
        names,
        loc="upper center",
        ncol=min(4, len(names)),
        fontsize=7,
        bbox_to_anchor=(0.5, 1.12),
    )
    return _save(fig, path)


def his_bars(
    cells: pd.DataFrame,
    path: Path,
    paper: pd.DataFrame | None = None,
    labels: Mapping[str, str] | None = None,
    methods: Sequence[str] | None = None,
) -> Path:
    """cells: mean_cells(runs, 'his') output (method, task, mean, lo, hi). paper: method, task, value."""
    labels = labels or {}
    methods = list(methods or dict.fromkeys(cells["method"]))
    tasks = list(dict.fromkeys(cells["task"]))
    fig, ax = plt.subplots(figsize=(max(4.5, 1.6 * len(tasks)), 3.4))
    pv = {} if paper is None else {(r.method, r.task): float(r.value) for r in paper.itertuples()}
    _bars(ax, cells, tasks, methods, pv, labels)
    ax.set_ylabel("HIS (steps, lower is better)")
    ax.set_title("HIS")
    ax.legend(*_legend(methods), fontsize=7)
    return _save(fig, path)


def keystate_timeline(
    task_label: str, per_method: Mapping[str, Mapping], path: Path, max_traj: int = 3
) -> Path:
    """Ground truth vs predicted key states over time for the first `max_traj` shared trajectories.

    per_method: method -> labels.json content {"labels": {seed: [K]}, "ground_truth": {seed: [..]},
    "lengths": {seed: T+1}}. One panel per method; one row per trajectory (seed). Ground-truth keys
    are black triangles, predicted keys coloured dots (absent slots, -1, are skipped).
    """
    methods = [m for m, d in per_method.items() if d and d.get("labels")]
    fig, axes = plt.subplots(
        len(methods) or 1,
        1,
        figsize=(7, 0.5 + 1.0 * max(1, len(methods)) * 1.2),
        squeeze=False,
        sharex=True,
        constrained_layout=True,
    )
    for ax, m in zip(axes[:, 0], methods, strict=False):
        d = per_method[m]
        seeds = sorted(d["labels"], key=lambda s: (len(str(s)), str(s)))[:max_traj]
        for row, s in enumerate(seeds):
            length = int(d.get("lengths", {}).get(s, 0)) or None
            gt = [int(k) for k in d.get("ground_truth", {}).get(s, []) if int(k) >= 0]
            pred = [int(k) for k in d["labels"][s] if int(k) >= 0]
            end = length - 1 if length else max(gt + pred + [1])
            ax.hlines(row, 0, end, color="0.8", lw=1)
            ax.scatter(
                gt,
                [row + 0.18] * len(gt),
                marker="v",
                color="black",
                s=28,
                label="ground truth" if row == 0 else None,
            )
            ax.scatter(
                pred,
                [row - 0.18] * len(pred),
                marker="o",
                color="tab:orange",
                s=18,
                label="predicted" if row == 0 else None,
            )
        ax.set_yticks(range(len(seeds)), [f"seed {s}" for s in seeds], fontsize=7)
        ax.set_ylim(-0.6, len(seeds) - 0.4)
        ax.set_title(f"{task_label} — {m}", fontsize=8, loc="left")
    if methods:
        axes[0, 0].legend(fontsize=6, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2)
    if not methods:
        axes[0, 0].text(0.5, 0.5, "no labels", ha="center", va="center")
    axes[-1, 0].set_xlabel("observation index (step)")
    return _save(fig, path)


GT_COLOUR = "#1a9850"  # outline of a frame at a ground-truth key state


def keyframe_strip(
    task_label: str,
    seed: int,
    frames: Mapping[str, Sequence[tuple[int, np.ndarray]]],
    path: Path,
    ground_truth: Sequence[int] = (),
) -> Path:
    """Rendered key-state frames of one trajectory, one row per method (paper Figure 4 style).

    frames: row name -> [(observation index, (H, W, 3) uint8 image), ...] in time order. A frame
    whose index is in `ground_truth` is outlined and its title says "GT"; every other title gives
    the distance to the nearest ground-truth key state. Frames are drawn at their own pixel size.
    """
    rows = [m for m, f in frames.items() if len(f)]
    cols = max((len(frames[m]) for m in rows), default=1)
    h, w = next((f[0][1].shape[:2] for f in frames.values() if len(f)), (64, 64))
    dpi, top, bottom, label_w = 100, 0.35, 0.08, 1.5  # dots per inch; margins, names: inches
    cell_w, cell_h = 1.06 * w / dpi, 1.2 * h / dpi  # inches: the frame plus its title and gap
    fig = plt.figure(
        figsize=(label_w + cols * cell_w, top + bottom + max(1, len(rows)) * cell_h), dpi=dpi
    )
    fw, fh = fig.get_size_inches()
    gt = sorted({int(k) for k in ground_truth})
    for i, m in enumerate(rows):
        y = 1 - (top + (i + 1) * cell_h) / fh  # bottom of row i, in figure fractions
        name = textwrap.fill(m, 16)
        fig.text(
            0.95 * label_w / fw, y + 0.5 * h / dpi / fh, name, ha="right", va="center", fontsize=9
        )
        for j, (t, img) in enumerate(frames[m]):
            x = (label_w + j * cell_w) / fw
            ax = fig.add_axes((x, y, w / dpi / fw, h / dpi / fh))
            ax.imshow(img, interpolation="none")
            ax.set_xticks([])
            ax.set_yticks([])
            at_gt = int(t) in gt
            near = min((int(t) - g for g in gt), key=abs, default=None)
            note = (
                " GT" if at_gt else (f" ({near:+d})".replace("-", "−") if near is not None else "")
            )
            ax.set_title(f"t={t}{note}", fontsize=8, pad=2, fontweight="bold" if at_gt else None)
            for side in ax.spines.values():
                side.set_visible(at_gt)
                side.set_color(GT_COLOUR)
                side.set_linewidth(3)
    fig.suptitle(
        f"{task_label} — key-state frames, seed {seed}"
        + (f" (outlined: a ground-truth key state, t = {', '.join(map(str, gt))})" if gt else ""),
        fontsize=10,
        x=0.0,
        ha="left",
        y=1 - 0.08 / fh,
        va="top",
    )
    return _save(fig, path, tight=False, palette=True)
