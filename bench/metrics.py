"""Metrics: HIS (Human Intuition Similarity, InfoCon paper) and success-rate intervals."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

Z95 = 1.959963984540054  # two-sided 95 % normal quantile


@dataclass(frozen=True)
class HISResult:
    """HIS over a set of trajectories (lower is closer to the human-defined key states).

    per_traj:  (N,) HIS of each trajectory; NaN where `missing` (see below)
    delays:    (N, G) delay of each ground-truth key (NaN where that ground-truth key is absent)
    undefined: (N, G) True where no predicted key was at or after the ground-truth key
    missing:   (N,) True where a ground-truth key's predicate never fired in the trajectory

    **Missing ground truth.** A trajectory in which some predicate never fires (a demo that never
    registers the grasp, say) has no reference for that key: summing only its other keys would
    quietly lower its HIS (the old `nansum` did: such a trajectory scored as if the labeller had
    hit the missing key exactly). Such trajectories are counted (`n_missing`, `missing_frac`,
    logged as `his/missing_gt` and `his/missing_gt_frac`) and left out of `mean`; their per-key
    delays of the keys that did fire still enter `key_stats`.
    """

    per_traj: np.ndarray
    delays: np.ndarray
    undefined: np.ndarray
    missing: np.ndarray

    @property
    def mean(self) -> float:
        """Mean HIS over the trajectories with complete ground truth (NaN when there are none)."""
        kept = self.per_traj[~self.missing]
        return float(kept.mean()) if len(kept) else float("nan")

    @property
    def n_missing(self) -> int:
        return int(self.missing.sum())

    @property
    def missing_frac(self) -> float:
        return float(self.missing.mean()) if len(self.missing) else 0.0

    def key_stats(self) -> list[dict[str, float]]:
        """Per ground-truth key: mean, median and max delay over trajectories."""
        out = []
        for g in range(self.delays.shape[1]):
            d = self.delays[:, g]
            d = d[~np.isnan(d)]
            out.append(
                {
                    "mean": float(d.mean()) if len(d) else float("nan"),
                    "median": float(np.median(d)) if len(d) else float("nan"),
                    "max": float(d.max()) if len(d) else float("nan"),
                }
            )
        return out


def his_one(pred: np.ndarray, gt: np.ndarray, last: int) -> tuple[np.ndarray, np.ndarray]:
    """Delays of one trajectory: for each ground-truth key g, (first predicted key >= g) - g.

    `pred` and `gt` are observation indices; -1 entries are absent: a predicted -1 is ignored, an
    absent ground-truth key gets delay NaN (`his` then leaves the whole trajectory out of the
    mean). `last` is the final observation index T. **Undefined case** (no predicted key at or
    after g; the paper leaves it undefined and the public code adds a negative number): the
    trajectory end counts as a predicted key, so the delay is `last - g` — a labeller is never
    rewarded for missing a key state.
    """
    p = np.sort(np.asarray(pred)[np.asarray(pred) >= 0])
    delays = np.full(len(gt), np.nan)
    undefined = np.zeros(len(gt), dtype=bool)
    for i, g in enumerate(np.asarray(gt)):
        if g < 0:
            continue
        later = p[p >= g]
        if len(later):
            delays[i] = later[0] - g
        else:
            delays[i], undefined[i] = last - g, True
    return delays, undefined


def his(
    pred_keys: Sequence[np.ndarray],
    gt_keys: Sequence[np.ndarray],
    lasts: Sequence[int] | None = None,
) -> HISResult:
    """HIS per trajectory = sum of its ground-truth keys' delays; reported HIS = mean over trajectories.

    `lasts[i]` is trajectory i's final observation index; by default the ground truth's last key
    (which is the end, T, for every task). A trajectory with an absent ground-truth key (-1) gets
    HIS NaN and is left out of the mean (HISResult: "missing ground truth").
    """
    if len(pred_keys) != len(gt_keys):
        raise ValueError("pred_keys and gt_keys must have one entry per trajectory")
    if lasts is None:
        lasts = [int(np.max(g)) for g in gt_keys]
    g_max = max((len(g) for g in gt_keys), default=0)
    delays = np.full((len(gt_keys), g_max), np.nan)
    undef = np.zeros((len(gt_keys), g_max), dtype=bool)
    missing = np.array([bool((np.asarray(g) < 0).any()) for g in gt_keys], dtype=bool)
    for i, (p, g, last) in enumerate(zip(pred_keys, gt_keys, lasts, strict=True)):
        d, u = his_one(p, g, last)
        delays[i, : len(d)], undef[i, : len(u)] = d, u
    per_traj = np.where(missing, np.nan, np.nansum(delays, axis=1))
    return HISResult(per_traj, delays, undef, missing)


def wilson(successes: float, n: float, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval at `level` for `successes` of `n` trials; (nan, nan) when n <= 0.

    The one Wilson implementation: the evaluator (one run's interval) and reports/stats.py
    (bootstrap_runs_episodes with one run) both call it, so the two can never drift apart.
    The bounds are exact at the ends: 0 successes give a lower bound of exactly 0 and n
    successes an upper bound of exactly 1 (floating point leaves ~1e-17 there otherwise,
    which log-scaled error bars turn into nonsense).
    """
    if n <= 0:
        return float("nan"), float("nan")
    z = Z95 if level == 0.95 else NormalDist().inv_cdf(0.5 + level / 2)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    lo = 0.0 if successes <= 0 else max(0.0, centre - half)
    hi = 1.0 if successes >= n else min(1.0, centre + half)
    return float(lo), float(hi)
