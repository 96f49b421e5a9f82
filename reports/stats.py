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
- `bootstrap_trend(x, values)`: the least-squares slope of run means against a level (a fit's
  budget), runs resampled within each level and items shared, and where the line reaches a
  target (`Trend.reach`): the curve's "what budget would".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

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


# -- paired comparisons -----------------------------------------------------------------------
#
# A comparison of method X with a reference Y (the `uniform` control, ground truth) on one task
# and split is a test of the difference, not two marginal intervals compared by eye. Both
# methods ran on the same training seeds and were scored on the same items (evaluation episodes
# on the same environment seeds; HIS on the same demonstrations), so the bootstrap keeps those
# pairings: each replicate draws the runs' slots (seed indices, shared between X and Y where
# their seeds coincide) and, within every slot, the items (shared between X's and Y's run of
# that slot where both were scored on the same item keys). The difference of the two means of
# run means over the replicates gives the interval; its standard deviation gives the smallest
# difference the design could detect.

Z_POWER_80 = 0.8416212335729143  # one-sided normal quantile for 80 % power


@dataclass(frozen=True)
class Runs:
    """One method's runs in one cell: per-run item values, aligned for pairing.

    values: (R, N) per-run, per-item values (episode successes 0/1, per-trajectory HIS), NaN
            where a run lacks an item
    seeds:  (R,) the runs' training seeds (pairs runs of two methods)
    items:  (N,) the item keys (environment seeds of episodes, demo seeds of trajectories);
            None where the items are unnamed (then never paired)
    """

    values: np.ndarray
    seeds: tuple[str, ...]
    items: tuple[str, ...] | None = None

    @classmethod
    def from_runs(
        cls,
        per_run: Sequence[npt.ArrayLike],
        seeds: Sequence[object],
        items: Sequence[Sequence[object]] | None = None,
    ) -> Runs:
        """Runs from per-run item arrays; `items[i]` names run i's items (aligned across runs on
        their union, sorted, NaN where a run lacks one)."""
        arrays = [np.asarray(v, dtype=float) for v in per_run]
        if items is None:
            n = max((len(a) for a in arrays), default=0)
            vals = np.full((len(arrays), n), np.nan)
            for i, a in enumerate(arrays):
                vals[i, : len(a)] = a
            return cls(vals, tuple(map(str, seeds)), None)
        keys = sorted({str(k) for ks in items for k in ks}, key=_natural)
        pos = {k: j for j, k in enumerate(keys)}
        vals = np.full((len(arrays), len(keys)), np.nan)
        for i, (a, ks) in enumerate(zip(arrays, items, strict=True)):
            vals[i, [pos[str(k)] for k in ks]] = a
        return cls(vals, tuple(map(str, seeds)), tuple(keys))

    @classmethod
    def from_counts(cls, k: npt.ArrayLike, n: npt.ArrayLike, seeds: Sequence[object]) -> Runs:
        """Runs known only by (successes, episodes): unnamed 0/1 items, never paired by item."""
        kk, nn = np.asarray(k, dtype=int), np.asarray(n, dtype=int)
        per_run = [np.r_[np.ones(a), np.zeros(b - a)] for a, b in zip(kk, nn, strict=True)]
        return cls.from_runs(per_run, seeds)

    @property
    def run_means(self) -> np.ndarray:
        return np.nanmean(self.values, axis=1) if self.values.size else np.zeros(0)

    @property
    def mean(self) -> float:
        m = self.run_means
        return float(m.mean()) if len(m) else float("nan")


def _natural(s: str) -> tuple[int, int | str]:
    return (0, int(s)) if s.lstrip("-").isdigit() else (1, s)


@dataclass(frozen=True)
class Comparison:
    """X − Y with its bootstrap interval, and rliable's probability of improvement.

    diff, lo, hi, se: the difference of the means of run means (X − Y), its percentile interval
    at the requested level and the bootstrap standard deviation. p_improve (lo, hi): P(X > Y)
    over pairs of runs (P(X < Y) when lower is better), ties counted half, as rliable's
    `probability_of_improvement`; its interval from the same replicates. paired_runs /
    paired_items: whether the bootstrap kept the seed / item pairing. p_value: the two-sided
    bootstrap p-value of "no difference" (twice the share of replicates on the far side of 0,
    at least 1 / (B + 1)), below 1 − level where the interval excludes 0; what
    `benjamini_hochberg` takes to control the false-discovery rate over a table's comparisons.
    """

    diff: float
    lo: float
    hi: float
    se: float
    p_improve: float
    p_lo: float
    p_hi: float
    n_x: int
    n_y: int
    paired_runs: bool
    paired_items: bool
    p_value: float = float("nan")

    @property
    def marked(self) -> bool:
        """The interval excludes 0."""
        return bool(self.lo > 0 or self.hi < 0)

    def detectable(self, level: float = 0.95) -> float:
        """The smallest |X − Y| this design detects with 80 % power at `level` (two-sided):
        (z_{1-α/2} + z_{0.8}) × the bootstrap standard deviation of the difference."""
        return float((_sps.norm.ppf(0.5 + level / 2) + Z_POWER_80) * self.se)


def probability_of_improvement(x: npt.ArrayLike, y: npt.ArrayLike) -> float:
    """rliable's P(X > Y) for one task: the fraction of (run of X, run of Y) pairs with X's
    score above Y's, ties counted half."""
    a, b = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if not len(a) or not len(b):
        return float("nan")
    gt = (a[:, None] > b[None, :]).mean()
    eq = (a[:, None] == b[None, :]).mean()
    return float(gt + 0.5 * eq)


def _slot_means(vals: np.ndarray, runs: np.ndarray, items: np.ndarray) -> np.ndarray:
    """(B, S) means over items of run `runs[b, s]` at item indices `items[b, s, :]`."""
    picked = vals[runs[:, :, None], items]  # (B, S, N)
    return picked.mean(axis=2) if not np.isnan(vals).any() else np.nanmean(picked, axis=2)


def compare(
    x: Runs,
    y: Runs,
    higher_is_better: bool = True,
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> Comparison:
    """X − Y by a stratified bootstrap over seeds, then items, keeping the pairings.

    Runs pair when X and Y have the same seeds (one slot per seed, the same draw for both);
    items pair when both were scored on the same item keys (the same draw of items for X's and
    Y's run in a slot). Otherwise each side is resampled on its own: two methods with different
    seeds, or unnamed items, get an unpaired (wider) interval.
    """
    if not len(x.values) or not len(y.values):
        nan = float("nan")
        return Comparison(
            nan, nan, nan, nan, nan, nan, nan, len(x.values), len(y.values), False, False
        )
    rng = np.random.default_rng(seed)
    paired_runs = sorted(x.seeds) == sorted(y.seeds) and len(set(x.seeds)) == len(x.seeds)
    paired_items = x.items is not None and x.items == y.items
    rx, ry = len(x.values), len(y.values)
    draw_x = rng.integers(0, rx, size=(n_boot, rx))
    if paired_runs:
        order = {s: i for i, s in enumerate(y.seeds)}
        draw_y = np.array([order[s] for s in x.seeds])[draw_x]  # Y's run of the same seed
    else:
        draw_y = rng.integers(0, ry, size=(n_boot, ry))
    nx, ny = x.values.shape[1], y.values.shape[1]
    items_x = rng.integers(0, nx, size=(n_boot, rx, nx))
    if paired_items and paired_runs:
        items_y = items_x
    elif paired_items:  # the same demos or episodes, unrelated seeds: share the item draw by slot
        s = max(rx, ry)
        shared = rng.integers(0, nx, size=(n_boot, s, nx))
        items_x, items_y = shared[:, :rx], shared[:, :ry]
    else:
        items_y = rng.integers(0, ny, size=(n_boot, ry, ny))
    mx = _slot_means(x.values, draw_x, items_x)  # (B, Rx)
    my = _slot_means(y.values, draw_y, items_y)  # (B, Ry)
    reps = mx.mean(axis=1) - my.mean(axis=1)
    sign = 1.0 if higher_is_better else -1.0
    a, b = sign * mx[:, :, None], sign * my[:, None, :]  # (B, Rx, 1), (B, 1, Ry)
    pi_reps = (a > b).mean(axis=(1, 2)) + 0.5 * (a == b).mean(axis=(1, 2))
    lo, hi = _percentiles(reps, level)
    p_lo, p_hi = _percentiles(pi_reps, level)
    return Comparison(
        diff=x.mean - y.mean,
        lo=lo,
        hi=hi,
        se=float(reps.std(ddof=1)),
        p_improve=probability_of_improvement(sign * x.run_means, sign * y.run_means),
        p_lo=p_lo,
        p_hi=p_hi,
        n_x=rx,
        n_y=ry,
        paired_runs=paired_runs,
        paired_items=paired_items,
        p_value=bootstrap_p_value(reps),
    )


def bootstrap_p_value(reps: npt.ArrayLike) -> float:
    """Two-sided p-value of "the difference is 0" from bootstrap replicates of the difference:
    twice the smaller share of replicates at or beyond 0 on either side, within [1 / (B + 1), 1]
    (the percentile interval at level 1 − α excludes 0 exactly when this is below α, up to the
    replicates that equal 0)."""
    r = np.asarray(reps, dtype=float)
    r = r[~np.isnan(r)]
    if not len(r):
        return float("nan")
    tail = min((r <= 0).mean(), (r >= 0).mean())
    return float(min(1.0, max(2 * tail, 1 / (len(r) + 1))))


def benjamini_hochberg(p_values: npt.ArrayLike, q: float = 0.05) -> np.ndarray:
    """Which hypotheses Benjamini and Hochberg's step-up procedure rejects at false-discovery
    rate `q`: sort the m p-values, find the largest k with p_(k) <= k q / m, reject the k
    smallest. NaN p-values (comparisons that could not be made) are not counted in m and never
    rejected. The guarantee holds for independent or positively dependent (PRDS) tests;
    comparisons that share a reference are correlated, and two-sided tests need not be PRDS,
    so the 5 % is nominal there (Benjamini-Yekutieli would hold under any dependence, at a
    loss of power)."""
    p = np.asarray(p_values, dtype=float)
    out = np.zeros(p.shape, dtype=bool)
    ok = np.flatnonzero(~np.isnan(p))
    if not len(ok):
        return out
    order = ok[np.argsort(p[ok], kind="stable")]
    m = len(order)
    below = p[order] <= q * np.arange(1, m + 1) / m
    if below.any():
        k = int(np.flatnonzero(below).max()) + 1
        out[order[:k]] = True
    return out


@dataclass(frozen=True)
class Trend:
    """The least-squares line of run means against a level x (e.g. log10 of a fit's samples):
    its slope with the slope's bootstrap interval (lo, hi), its intercept, the two-sided
    p-value of "slope 0", the replicates, and `reach(y)`, where the line meets a target value
    (None where the slope's interval holds 0: then no level follows from the line)."""

    slope: float
    lo: float
    hi: float
    intercept: float
    p_value: float
    slopes: np.ndarray  # (B,) replicates
    intercepts: np.ndarray  # (B,)
    n_runs: int
    n_levels: int

    def at(self, x: float) -> float:
        return float(self.intercept + self.slope * x)

    def reach(self, y: float, level: float = 0.95) -> tuple[float, float, float] | None:
        """(x, lo, hi): where the line reaches y, and the interval of that crossing over the
        replicates; a replicate whose slope has the other sign counts as +inf (no larger level
        gets there along it), so `hi` may be inf. None where the slope's interval holds 0."""
        if not (self.lo > 0 or self.hi < 0):
            return None
        with np.errstate(divide="ignore", invalid="ignore"):
            xs = (y - self.intercepts) / self.slopes
        xs = np.where(np.sign(self.slopes) != np.sign(self.slope), np.inf, xs)
        # order statistics, not interpolated between them: inf stays inf, never nan
        lo, hi = np.percentile(xs, [50 * (1 - level), 50 * (1 + level)], method="inverted_cdf")
        return (float((y - self.intercept) / self.slope), float(lo), float(hi))


def bootstrap_trend(
    x: npt.ArrayLike,
    values: npt.ArrayLike,
    n_boot: int = 2000,
    level: float = 0.95,
    seed: int = 0,
) -> Trend:
    """The slope of run means against levels x, by a bootstrap stratified by level.

    `x[i]` is run i's level (at least two distinct), `values[i]` its per-item values, every run
    scored on the same items (columns: e.g. the same demonstrations, NaN where a run has none).
    Each replicate redraws the runs within each level with replacement and one draw of the
    items for all runs (the items pair across runs, as `compare`'s), then fits the line to the
    run means.
    """
    xs = np.asarray(x, dtype=float)
    vals = np.atleast_2d(np.asarray(values, dtype=float))
    levels = np.unique(xs)
    if len(levels) < 2 or vals.shape[0] != len(xs):
        raise ValueError("a trend needs runs at two levels or more, one row of values per run")
    rng = np.random.default_rng(seed)
    n_items = vals.shape[1]
    draw = np.concatenate(
        [
            rng.choice(np.flatnonzero(xs == lv), size=(n_boot, int((xs == lv).sum())))
            for lv in levels
        ],
        axis=1,
    )  # (B, R) runs redrawn within their level, level by level
    x_rep = np.concatenate([np.full(int((xs == lv).sum()), lv) for lv in levels])  # (R,)
    items = rng.integers(0, n_items, size=(n_boot, n_items))  # (B, N) one item draw a replicate
    means = np.nanmean(vals[draw[:, :, None], items[:, None, :]], axis=2)  # (B, R)

    def fit(xv: np.ndarray, yv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        xc = xv - xv.mean()
        slope = ((yv - yv.mean(-1, keepdims=True)) * xc).sum(-1) / (xc**2).sum()
        return slope, yv.mean(-1) - slope * xv.mean()

    slopes, intercepts = fit(x_rep, means)
    slope, intercept = fit(xs, np.nanmean(vals, axis=1))
    lo, hi = _percentiles(slopes, level)
    return Trend(
        float(slope), lo, hi, float(intercept), bootstrap_p_value(slopes), slopes, intercepts,
        len(xs), len(levels),
    )  # fmt: skip
