"""Report statistics: small pure functions over arrays, tested on matrices small enough to check by hand.

Conventions (rliable's): intervals are percentile bootstrap intervals at `level` (0.95), with a
fixed `seed` so a report regenerates identically from the same runs.

- `wilson(k, n)`: score interval for one binomial proportion (one run: k successes of n episodes);
  bench.metrics.wilson re-exported (one implementation, exact 0 / 1 at the ends).
- `bootstrap_runs_episodes(k, n)`: two-stage bootstrap for a cell of several runs (seeds): resample
  runs with replacement, then episodes within each resampled run. Episodes are binary, so
  resampling run i's n_i episodes is exactly a Binomial(n_i, k_i / n_i) draw — the same
  distribution as resampling the rows of its episodes.csv, without materialising them.
- `bootstrap_mean(x)`: percentile bootstrap of a mean over runs (HIS, concept counts).
- `iqm(x)` and `iqm_stratified_bootstrap(scores)`: interquartile mean across tasks and runs with
  a stratified bootstrap (runs resampled within each task), as in rliable (Agarwal et al. 2021).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from scipy import stats as _sps

from bench.metrics import wilson  # the one Wilson interval (re-exported: stats.wilson)


def episode_counts(successes: Sequence[Sequence[float]]) -> tuple[np.ndarray, np.ndarray]:
    """Per-run episode outcomes (0/1 arrays) -> (k, n): successes and episodes per run."""
    k = np.array([float(np.sum(s)) for s in successes])
    n = np.array([float(len(s)) for s in successes])
    return k, n


def _percentiles(samples: np.ndarray, level: float) -> tuple[float, float]:
    lo, hi = np.percentile(samples, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)


def bootstrap_runs_episodes(
    successes: npt.ArrayLike,
    episodes: npt.ArrayLike,
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Mean success over runs and its interval: (mean, lo, hi), all fractions in [0, 1].

    `successes[i]` successes in `episodes[i]` episodes for run i. The mean is the mean of the
    per-run rates (each seed weighs the same). One run: Wilson interval. Several: bootstrap over
    runs, then episodes.
    """
    k, n = np.asarray(successes, dtype=float), np.asarray(episodes, dtype=float)
    keep = n > 0
    k, n = k[keep], n[keep]
    if len(n) == 0:
        return (float("nan"),) * 3
    p = k / n  # (R,)
    mean = float(p.mean())
    if len(n) == 1:
        return (mean, *wilson(k[0], n[0], level))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(n), size=(n_boot, len(n)))  # (B, R) runs drawn with replacement
    nn = n[idx].astype(np.int64)  # (B, R)
    rates = rng.binomial(nn, p[idx]) / nn  # (B, R) episodes redrawn within each run
    return (mean, *_percentiles(rates.mean(axis=1), level))


def bootstrap_mean(
    values: npt.ArrayLike, n_boot: int = 2000, level: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """(mean, lo, hi) of the values over runs; the interval is (nan, nan) for fewer than two."""
    x = np.asarray(values, dtype=float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return (float("nan"),) * 3
    if len(x) == 1:
        return (float(x[0]), float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(n_boot, len(x)))].mean(axis=1)  # (B,)
    return (float(x.mean()), *_percentiles(means, level))


def bootstrap_nested(
    items: Sequence[npt.ArrayLike], n_boot: int = 2000, level: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """Two-stage bootstrap of a mean of group means (runs, then trajectories within each run).

    `items[i]` holds run i's per-item values (e.g. per-trajectory HIS). Returns (mean of the run
    means, lo, hi). One run: an ordinary bootstrap over its items.
    """
    arrays = [np.asarray(g, dtype=float) for g in items]
    groups = [g[np.isfinite(g)] for g in arrays if np.isfinite(g).any()]
    if not groups:
        return (float("nan"),) * 3
    rng = np.random.default_rng(seed)
    n_runs = len(groups)
    runs = rng.integers(0, n_runs, size=(n_boot, n_runs))  # (B, R) runs drawn per slot
    # item-resampled means of every run for every (replicate, slot): (R, B, R)
    item_means = np.stack(
        [g[rng.integers(0, len(g), size=(n_boot, n_runs, len(g)))].mean(axis=2) for g in groups]
    )
    reps = item_means[runs, np.arange(n_boot)[:, None], np.arange(n_runs)[None, :]].mean(axis=1)
    mean = float(np.mean([g.mean() for g in groups]))
    return (mean, *_percentiles(reps, level))


def iqm(x: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """Interquartile mean: the mean of the middle 50 % (25 % trimmed from each end)."""
    return _sps.trim_mean(np.asarray(x, dtype=float), 0.25, axis=axis)


def iqm_stratified_bootstrap(
    scores: Sequence[npt.ArrayLike], n_boot: int = 2000, level: float = 0.95, seed: int = 0
) -> tuple[float, float, float]:
    """IQM over all (task, run) scores and its stratified-bootstrap interval: (iqm, lo, hi).

    `scores[j]` holds the per-run scores of task j (tasks may have different numbers of runs).
    Each replicate resamples runs with replacement within every task, keeping each task's run
    count, pools them and takes the IQM (rliable's StratifiedBootstrap + percentile interval).
    """
    arrays = [np.asarray(s, dtype=float) for s in scores]
    per_task = [s[np.isfinite(s)] for s in arrays if np.isfinite(s).any()]
    if not per_task:
        return (float("nan"),) * 3
    point = float(iqm(np.concatenate(per_task)))
    rng = np.random.default_rng(seed)
    draws = [s[rng.integers(0, len(s), size=(n_boot, len(s)))] for s in per_task]  # [(B, R_j)]
    reps = iqm(np.concatenate(draws, axis=1), axis=1)  # (B,)
    return (point, *_percentiles(np.asarray(reps), level))
