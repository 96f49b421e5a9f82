"""Metrics: HIS (Human Intuition Similarity, InfoCon paper), key-state precision beside it, and
success-rate intervals.

HIS answers "how soon after each human-defined key state does the labeller mark one?" and never
charges a key state that matches nothing. Beside it (issue 26): precision / recall / F1 within τ
steps ("are the predicted key states where the human ones are, and only there?"), the mirror of
HIS and the two-sided mean ("how far is a predicted key state from a human one?"), and HIS at
matched K ("is the labeller better than K evenly spaced or random states?").
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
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


# -- key-state precision beside HIS (issue 26) ------------------------------------------------
#
# HIS looks only from each ground-truth key state forward, so a predicted key state that matches
# nothing is never charged and more key states can only lower it. The functions below score the
# same labels from the other side too, and against controls given as many key states.
#
# **The end state does not count** (for precision, recall, F1, the mirror and the two-sided
# mean; HIS keeps it, as the paper's metric). The trajectory's last observation is the last
# ground-truth key state of every task (bench/tasks.py) and is known without looking at the data:
# `uniform`, `random`, `last_state` and `ground_truth` always place it, other labellers may not.
# Counted, it would credit a free match to every labeller that outputs it (half of recall on
# PickCube, whose only other key state is the grasp) and charge a miss to one that does not, for
# a state no method has to discover. So the ground truth's last entry (the end) and every
# predicted index equal to the final observation are removed before matching. HIS is unaffected
# by the end anyway: its delay is 0 whether or not the end is predicted (his_one's undefined case).

TOLERANCES: tuple[int, ...] = (2, 5, 10)
"""τ (steps) of the precision / recall / F1 scores."""
RANDOM_DRAWS = 10
"""Draws of the `random` control at matched K per trajectory; its scores are their mean."""


def key_metric_directions() -> dict[str, str]:
    """Per-trajectory key-state metric -> "maximize" | "minimize" (what a sweep optimises).

    `precision_τ`, `recall_τ`, `f1_τ` for τ in TOLERANCES (higher is better), `mirror` and
    `two_sided` (steps, lower is better). Logged as `keys/<name>` (bench.pipeline), matched-K
    controls as `keys/<control>_k/<name>` and `keys/<control>_k/his`.
    """
    out = {f"{s}_{t}": "maximize" for t in TOLERANCES for s in ("precision", "recall", "f1")}
    return out | {"mirror": "minimize", "two_sided": "minimize"}


def discovered(keys: np.ndarray, last: int) -> np.ndarray:
    """The distinct predicted key states other than the end: sorted indices >= 0 and != `last`.

    Slots of -1 are absent; two slots at one observation (InfoCon's concepts may coincide) are
    one key state."""
    k = np.asarray(keys, dtype=np.int64)
    return np.unique(k[(k >= 0) & (k != last)])


def count_matches(pred: np.ndarray, gt: np.ndarray, tau: int) -> int:
    """Size of the largest one-to-one matching of `pred` to `gt` with |p - g| <= tau.

    Optimal assignment, not greedy by distance (which can lose a match: gt 10, 13, pred 12, 16,
    τ 3: greedy pairs 13-12 first and leaves 10 and 16 unmatched; the optimum pairs 10-12 and
    13-16). Computed exactly by one sweep in time order: every ground-truth key's window
    [g - τ, g + τ] has the same width, so windows sorted by start are sorted by end, and giving
    each window in turn the earliest unmatched prediction inside it is a maximum matching (the
    standard greedy for matching points to intervals; tests check it against brute force).
    Both inputs: distinct indices, any order.
    """
    p, g = np.sort(np.asarray(pred)), np.sort(np.asarray(gt))
    i = matched = 0
    for x in g:
        while i < len(p) and p[i] < x - tau:  # too early for this and every later window
            i += 1
        if i < len(p) and p[i] <= x + tau:
            matched += 1
            i += 1
    return matched


def keys_one(pred: np.ndarray, gt: np.ndarray, last: int) -> dict[str, float]:
    """One trajectory's key-state scores (no end on either side; `gt` complete, no -1).

    - `count`: predicted key states (`discovered`); `precision_τ` = matches / count (NaN when
      there are none), `recall_τ` = matches / ground-truth key states, `f1_τ` = 2 matches /
      (count + ground-truth keys) (= the harmonic mean of the two; 0 when either is 0).
    - `mirror`: the mirror of HIS, mean over predicted key states of the steps to the nearest
      ground-truth key state (NaN when there are none): a key state that matches nothing costs.
    - `two_sided`: mean of the two directions, HIS's per-key delay (mean over the ground-truth
      keys of `his_one`'s delays) and `mirror`; HIS's side alone when nothing is predicted.
    """
    g_all = np.asarray(gt, dtype=np.int64)
    g = g_all[:-1]  # the last entry is the end (Task.ground_truth_keys)
    p = discovered(pred, last)
    out: dict[str, float] = {"count": float(len(p))}
    for t in TOLERANCES:
        m = count_matches(p, g, t)
        out[f"precision_{t}"] = m / len(p) if len(p) else float("nan")
        out[f"recall_{t}"] = m / len(g) if len(g) else float("nan")
        out[f"f1_{t}"] = 2 * m / (len(p) + len(g)) if len(p) + len(g) else float("nan")
    near = np.abs(p[:, None] - g[None, :]).min(axis=1) if len(p) and len(g) else np.zeros(0)
    out["mirror"] = float(near.mean()) if len(near) else float("nan")
    delays, _ = his_one(np.asarray(pred), g_all, last)
    forward = float(delays[:-1].mean()) if len(g) else float("nan")
    sides = [v for v in (forward, out["mirror"]) if math.isfinite(v)]
    out["two_sided"] = float(np.mean(sides)) if sides else float("nan")
    return out


@dataclass(frozen=True)
class KeyScores:
    """Per-trajectory scores of a set of trajectories: `per_traj[name]` is (N,), NaN where the
    trajectory's ground truth is incomplete (`missing`, left out as HIS leaves it out) or the
    score is undefined (precision and mirror with no predicted key state). Names: `count`,
    `key_metric_directions()`'s, and `his` (HIS per trajectory, bench.metrics.his)."""

    per_traj: dict[str, np.ndarray]
    missing: np.ndarray

    def mean(self, name: str) -> float:
        """Mean over the trajectories where `name` is defined (NaN when there are none)."""
        return per_traj_means({name: self.per_traj[name]})[name]


def key_scores(
    pred_keys: Sequence[np.ndarray], gt_keys: Sequence[np.ndarray], lasts: Sequence[int]
) -> KeyScores:
    """`keys_one` and HIS of every trajectory (`lasts[i]`: trajectory i's final observation)."""
    if not len(pred_keys) == len(gt_keys) == len(lasts):
        raise ValueError("pred_keys, gt_keys and lasts must have one entry per trajectory")
    h = his(pred_keys, gt_keys, lasts)
    names = ["count", *key_metric_directions()]
    per = {n: np.full(len(gt_keys), np.nan) for n in names}
    for i, (p, g, last) in enumerate(zip(pred_keys, gt_keys, lasts, strict=True)):
        if h.missing[i]:
            continue
        for n, v in keys_one(p, g, int(last)).items():
            per[n][i] = v
    return KeyScores(per | {"his": h.per_traj}, h.missing)


def uniform_points(num_steps: int, k: int) -> np.ndarray:
    """round(j T / K) for j = 1..K, distinct and time-ordered; 1..T when T < K, [0] when T = 0.

    The `uniform` control's key states (methods/uniform.py) and its matched-K scores here.
    Integer arithmetic rounds halves up (no float drift): with T >= K consecutive points are at
    least one step apart, so they never collide.
    """
    if num_steps <= 0:
        return np.zeros(1, dtype=np.int64)
    if num_steps < k:
        return np.arange(1, num_steps + 1, dtype=np.int64)
    j = np.arange(1, k + 1, dtype=np.int64)
    return (2 * j * num_steps + k) // (2 * k)


def random_points(num_steps: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """T and k - 1 distinct draws from 1..T-1, sorted; 1..T when T < k, [0] when T = 0.

    The `random` control's key states (methods/random_states.py) and its matched-K scores here."""
    if num_steps <= 0:
        return np.zeros(1, dtype=np.int64)
    if num_steps < k:
        return np.arange(1, num_steps + 1, dtype=np.int64)
    inner = rng.choice(np.arange(1, num_steps, dtype=np.int64), size=k - 1, replace=False)
    return np.append(np.sort(inner), num_steps)


@dataclass(frozen=True)
class SlotTiming:
    """Where one label slot's key state falls, over the trajectories that use it."""

    slot: int
    used: float  # share of trajectories with the slot set (not -1, not the end)
    fraction: float  # median key step / final step
    locked: float  # share of those within `tol` steps of fraction x final step

    def is_locked(self, share: float = 0.9) -> bool:
        return self.locked >= share


def slot_timing(
    labels: Sequence[np.ndarray], lasts: Sequence[int], min_used: float = 0.5, tol: int = 1
) -> list[SlotTiming]:
    """Does each slot's key state depend on the trajectory, or only on its length?

    A slot is *time-locked* when its key state sits at a fixed fraction of the trajectory (the
    `uniform` control's every slot is, by construction): then `locked`, the share of
    trajectories whose key step is within `tol` steps of the slot's median fraction times the
    final step, is ~1. A key state found in the data (a grasp, which comes earlier or later
    with the cube's distance) scatters around that line instead. Slots used (set, and not the
    end) in fewer than `min_used` of the trajectories are left out. InfoCon's concepts can lock
    to time: its assignment scores mix φ's embedding with a spherical time embedding.
    """
    arr = np.stack([np.asarray(lb, dtype=np.int64) for lb in labels])  # (N, slots)
    last = np.asarray(lasts, dtype=np.int64)
    out = []
    for k in range(arr.shape[1]):
        m = (arr[:, k] >= 0) & (arr[:, k] != last)
        if m.mean() < min_used or last[m].min() <= 0:
            continue
        frac = float(np.median(arr[m, k] / last[m]))
        near = np.abs(arr[m, k] - frac * last[m]) <= tol + 1e-9
        out.append(SlotTiming(k, float(m.mean()), frac, float(near.mean())))
    return out


def random_rng(seed: int, traj_seed: int) -> np.random.Generator:
    """The `random` control's generator of one trajectory (run seed, trajectory seed)."""
    return np.random.default_rng([seed, traj_seed])


def matched_k_scores(
    pred_keys: Sequence[np.ndarray],
    gt_keys: Sequence[np.ndarray],
    lasts: Sequence[int],
    traj_seeds: Sequence[int],
    seed: int,
    draws: int = RANDOM_DRAWS,
) -> dict[str, KeyScores]:
    """HIS and key-state scores of the controls given a labeller's number of key states.

    Per trajectory, K = the labeller's predicted key states besides the end (`discovered`); each
    control gets K states plus the end, which both always place (so K = 0, `last_state`, gives
    the end alone, and the controls' own rows score what they scored). `uniform`: its K + 1
    evenly spaced states (`uniform_points`, T = `lasts[i]` steps). `random`: the mean over
    `draws` draws; draw r is exactly the `random` control's labels with num_slots K + 1 and
    seed `seed * draws + r` (`random_rng`), so it is reproducible from the run seed and the
    trajectory seeds, and different run seeds never share a draw.
    """
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws}")
    ks = [len(discovered(p, int(last))) for p, last in zip(pred_keys, lasts, strict=True)]
    uni = [uniform_points(int(last), k + 1) for k, last in zip(ks, lasts, strict=True)]
    out = {"uniform": key_scores(uni, gt_keys, lasts)}
    runs = []
    for r in range(draws):
        pts = [
            random_points(int(last), k + 1, random_rng(seed * draws + r, int(s)))
            for k, last, s in zip(ks, lasts, traj_seeds, strict=True)
        ]
        runs.append(key_scores(pts, gt_keys, lasts))
    per = {n: np.mean([s.per_traj[n] for s in runs], axis=0) for n in runs[0].per_traj}
    out["random"] = KeyScores(per, runs[0].missing)
    return out


def key_state_metrics(
    pred_keys: Sequence[np.ndarray],
    gt_keys: Sequence[np.ndarray],
    lasts: Sequence[int],
    traj_seeds: Sequence[int],
    seed: int,
    draws: int = RANDOM_DRAWS,
) -> dict[str, np.ndarray]:
    """Everything a labelling run logs beside HIS: metric name -> (N,) per-trajectory values.

    The run logs each one's mean over the trajectories where it is defined (`per_traj_means`);
    reports recompute the arrays from labels.json for their intervals (reports/build.py).
    Names: `keys/<name>` for `count` and every `key_metric_directions()` name, `keys/none_frac`
    (1 where a scored trajectory has no predicted key state besides the end), and per matched-K
    control c (`matched_k_scores`; `seed` = the run's seed) `keys/<c>_k/his` and
    `keys/<c>_k/<name>`. NaN where the ground truth is incomplete (HISResult: left out).
    """
    own = key_scores(pred_keys, gt_keys, lasts)
    out = {f"keys/{n}": v for n, v in own.per_traj.items() if n != "his"}  # HIS is `his`
    none = (own.per_traj["count"] == 0).astype(float)
    out["keys/none_frac"] = np.where(own.missing, np.nan, none)
    controls = matched_k_scores(pred_keys, gt_keys, lasts, traj_seeds, seed, draws)
    for c, sc in controls.items():
        out |= {f"keys/{c}_k/{n}": v for n, v in sc.per_traj.items() if n != "count"}
    return out


def per_traj_means(per_traj: Mapping[str, np.ndarray]) -> dict[str, float]:
    """name -> mean of its finite per-trajectory values (NaN when none is finite)."""
    out = {}
    for n, x in per_traj.items():
        x = np.asarray(x, dtype=float)
        x = x[np.isfinite(x)]
        out[n] = float(x.mean()) if len(x) else float("nan")
    return out
