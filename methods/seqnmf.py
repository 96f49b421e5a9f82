"""Seq-NMF subtask discovery (Qiu et al., "Identifying Selections for Unsupervised Subtask
Discovery", NeurIPS 2024) as a key-state labeller.

The method. The training demonstrations' state-action sequences, min-max scaled per dimension
to [0, 1] over the training set, are factorised by convolutional NMF with seqNMF's penalties
(Mackevicius et al., eLife 2019): X ≈ Σ_l W_l H shifted right by l, with K factors W_k (an
(N, L) pattern over L lags each) and their activations H (K, time), minimising the squared
reconstruction error plus λ ||(WᵀX) S Hᵀ||_{1, i≠j} (the x-ortho penalty: two factors should not
explain the same data within L steps; S sums over a 2L-1 window), λ_L1 |H|_1 and the paper's
binary penalty λ_bin Σ H²(1-H)²/2 (after `bin_start` iterations), by seqNMF's multiplicative
updates. The rows of H are rescaled to a maximum of 1 over the training set (W takes the inverse
scale), so activations are binarised at an absolute `threshold` (the paper's 0.5). A factor's
power at time t is Σ_l |W_k,l|_1 Hbin_k(t - l) (the paper's `reconstruct_option`); the active
factor at t is the most powerful one, and a subtask boundary is where it changes.

Key states. Per trajectory, the last observation of each run of one active factor, and the
final state (the last run's end): time-ordered, right-aligned into `num_slots` slots by
`bench.labelling.to_slots` like the other labellers. Observations where no factor is active continue
the run before them (the first run starts at obs 0). A training trajectory's activations are the
fit's own (as the paper reads them; its run ends are kept with the factors, keyed by the
trajectory's content); any other trajectory is encoded with the fitted W held fixed (seqNMF's
W-fixed mode: H updates only, from a constant start). Encoding is not the fit: on slowly varying
states many H reconstruct alike, and a training demo encoded afresh agrees with its fitted
binarised H on ~99 % of entries, not all.

Differences from the paper's code (phase_2_seqNMF, on FeeLab's MATLAB toolbox), and why:
- inputs: the learner's state observation and the action taken from it (the last observation
  repeats the last action), not Kitchen's hand-picked dimensions; constant dimensions are
  dropped (min-max has no scale for them);
- each trajectory is padded with L zeros on both sides and convolved on its own (circularly
  over its padded length, as seqNMF's own padding does for the whole data) instead of all
  trajectories concatenated into one sequence, so no pattern spans two demonstrations; hence
  the paper's trajectory-start trick (forcing H to sum to 1 at each start) is not needed;
- W starts from K data segments drawn k-means++-style from the seed (a seeded form of the
  paper's rejection of segments too close to one already drawn) plus uniform noise;
- rows of H are max-normalised every iteration (the paper switches from L2 to max
  normalisation at iteration 30); no factor re-centring (`shift`: it moves a pattern within
  its L lags, not its footprint) and no final λ = 0 iteration (one of 301);
- boundaries become key states directly (the last state of each run) instead of the paper's
  nearest-state option switching for a hierarchical policy, and ties or gaps go to the running
  factor instead of the paper's random tie-breaking noise, so labels are deterministic.

Defaults: K, λ, λ_L1, λ_bin, `bin_start`, the threshold and the iterations are the paper's
Kitchen values (demo_kitchen.m / run_seqNMF.py: K 5, λ 1e-4, λ_L1 0.01, λ_bin 0.01 after
iteration 30, threshold 0.5, 301 iterations). L is the paper's 100 for Kitchen's ~230-step
demonstrations (0.43 of one); here 40, about half of a PickCube demonstration (51-89 steps),
measured against 20 (HIS 11.7 vs 16.9 on 20 PickCube demos at the quick budget, seed 0; K 10
gave 9.1 with ~0.5 more key states per demo). `restarts` (1, as the paper) is this project's.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.data import content_hash
from bench.errors import BenchError
from bench.io import atomic_write_text
from bench.labelling import Labeller, register, to_slots
from bench.search_space import choice, int_range, log_range, uniform_range
from bench.types import Trajectory

INPUTS = ("state_action", "state")
EPS = 1e-12


# ---------------------------------------------------------------------------------------------
# Convolutional NMF on a batch of zero-padded sequences (pure numpy).
# Time-domain arrays are (rows, B, P): rows = N features or K factors, B sequences of padded
# length P. Spectra are frequency-major (F, rows, B), F = P // 2 + 1, so every sum over features
# or factors is one batched matmul over frequencies. Convolutions are circular over P, as
# seqNMF's circshift is over its padded data.


@dataclass(frozen=True)
class Penalties:
    """seqNMF's regularisation weights (see the module docstring)."""

    lam: float  # x-ortho λ
    lam_l1: float  # L1 on H
    lam_bin: float  # the paper's binary penalty on H, once switched on


def pad(xs: Sequence[np.ndarray], lags: int) -> np.ndarray:
    """(T_b, N) sequences -> (N, B, P) with each at columns [L, L + T_b), zeros elsewhere.

    P = max T_b + 2L: at least L zeros on both sides of every sequence, so a pattern starting in
    the right padding wraps onto zeros only."""
    p = max(len(x) for x in xs) + 2 * lags
    out = np.zeros((xs[0].shape[1], len(xs), p))
    for b, x in enumerate(xs):
        out[:, b, lags : lags + len(x)] = x.T
    return out


def box(a: np.ndarray, lags: int) -> np.ndarray:
    """Sum over the 2L-1 steps centred on each time step (zeros beyond the ends), along the last
    axis: seqNMF's conv2(·, ones(1, 2L-1), 'same')."""
    p = a.shape[-1]
    c = np.concatenate([np.zeros(a.shape[:-1] + (1,)), np.cumsum(a, axis=-1)], axis=-1)
    t = np.arange(p)
    return c[..., np.minimum(t + lags, p)] - c[..., np.maximum(t - lags + 1, 0)]


def others(a: np.ndarray) -> np.ndarray:
    """Σ_{j≠k} a[j] for every k along axis 0 (seqNMF's (1 - I) factor mixing)."""
    return a.sum(axis=0, keepdims=True) - a


class CNMF:
    """The data side of a convolutional NMF: X (N, B, P), its spectrum and that of X smoothed."""

    def __init__(self, x: np.ndarray, lags: int) -> None:
        self.x, self.lags, self.p = x, lags, x.shape[-1]
        self.xf = self.spec(x)  # (F, N, B)
        self.xsf = self.spec(box(x, lags))  # (F, N, B): X S, for the x-ortho W update

    def spec(self, a: np.ndarray) -> np.ndarray:
        """(R, B, P) -> (F, R, B)."""
        return np.fft.rfft(a, axis=-1).transpose(2, 0, 1)

    def time(self, s: np.ndarray) -> np.ndarray:
        """(F, R, B) -> (R, B, P), clipped at 0 (round-off of sums of non-negative terms)."""
        return np.maximum(np.fft.irfft(s.transpose(1, 2, 0), n=self.p, axis=-1), 0.0)

    def w_spec(self, w: np.ndarray) -> np.ndarray:
        """(N, K, L) factors -> (F, N, K), their lags zero-padded to P."""
        return np.fft.rfft(w, n=self.p, axis=-1).transpose(2, 0, 1)

    def lag_corr(self, af: np.ndarray, hf: np.ndarray) -> np.ndarray:
        """(A H_lᵀ)[n, k, l] = Σ_b Σ_t A[n, b, t] H[k, b, t - l], l < L: (F, N, B), (F, K, B) ->
        (N, K, L)."""
        s = af @ hf.conj().transpose(0, 2, 1)  # (F, N, K)
        return np.maximum(np.fft.irfft(s, n=self.p, axis=0)[: self.lags].transpose(1, 2, 0), 0.0)

    def update_h(self, w: np.ndarray, h: np.ndarray, pen: Penalties, binary: bool) -> np.ndarray:
        """One multiplicative H update (K, B, P): H ⊙ WᵀX / (WᵀX̂ + λ (1-I) WᵀX S + λ_L1 [+ bin])."""
        wf = self.w_spec(w)  # (F, N, K)
        wtf = wf.conj().transpose(0, 2, 1)  # (F, K, N): correlation with W
        wtx = self.time(wtf @ self.xf)  # (K, B, P) Σ_n Σ_l W[n, k, l] X[n, b, t + l]
        wtxh = self.time(wtf @ (wf @ self.spec(h)))  # the same for X̂ = W ⊛ H
        den = wtxh + pen.lam_l1
        if pen.lam > 0:
            den += pen.lam * others(box(wtx, self.lags))
        if binary and pen.lam_bin > 0:  # the gradient of λ_bin Σ H²(1-H)²/2, clipped as the paper
            den += np.minimum(1.0, pen.lam_bin * h * (1 - h) * (1 - 2 * h))
        return h * wtx / np.maximum(den, EPS)

    def update_w(self, w: np.ndarray, h: np.ndarray, pen: Penalties) -> np.ndarray:
        """One multiplicative W update (N, K, L): W ⊙ X Hᵀ / (X̂ Hᵀ + λ X S Hᵀ (1-I)), averaged
        with the old W (the paper's damping)."""
        wf, hf = self.w_spec(w), self.spec(h)
        num = self.lag_corr(self.xf, hf)
        den = self.lag_corr(wf @ hf, hf)
        if pen.lam > 0:
            den += pen.lam * others(self.lag_corr(self.xsf, hf).transpose(1, 0, 2)).transpose(
                1, 0, 2
            )
        return 0.5 * (w + w * num / np.maximum(den, EPS))

    def rms(self, w: np.ndarray, h: np.ndarray) -> float:
        """Root-mean-square reconstruction error over every padded entry."""
        xh = self.time(self.w_spec(w) @ self.spec(h))
        return float(np.sqrt(np.mean((self.x - xh) ** 2)))


def normalise_rows(w: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scale each factor so its activation peaks at 1 over all sequences; W takes the inverse."""
    m = h.max(axis=(1, 2))  # (K,)
    m = np.where(m > EPS, m, 1.0)
    return w * m[None, :, None], h / m[:, None, None]


def segments(xs: Sequence[np.ndarray], lags: int) -> np.ndarray:
    """(M, N, L) candidate patterns: the L-step segments of every sequence starting every L // 2
    steps (as the paper's initialisation draws them), zero-filled past a sequence's end."""
    step = max(1, lags // 2)
    out = []
    for x in xs:
        for s in range(0, max(1, len(x) - step), step):
            seg = np.zeros((x.shape[1], lags))
            part = x[s : s + lags].T  # (N, <= L)
            seg[:, : part.shape[1]] = part
            out.append(seg)
    return np.stack(out)


def init_factors(
    xs: Sequence[np.ndarray], k: int, lags: int, p: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """W (N, K, L): K data segments drawn k-means++-style (each next one with probability
    proportional to its squared distance to the nearest already drawn, so the factors start on
    different parts of the demonstrations, as the paper's rejection of similar segments intends)
    plus 0.1 uniform noise (multiplicative updates never move a 0); H (K, B, P) uniform /
    sqrt(P/3), FeeLab's scale."""
    cand = segments(xs, lags)  # (M, N, L)
    flat = cand.reshape(len(cand), -1)
    chosen = [int(rng.integers(len(cand)))]
    d2 = ((flat - flat[chosen[0]]) ** 2).sum(axis=1)
    for _ in range(1, k):
        pick = (
            int(rng.choice(len(cand), p=d2 / d2.sum()))
            if d2.sum() > 0
            else int(rng.integers(len(cand)))
        )
        chosen.append(pick)
        d2 = np.minimum(d2, ((flat - flat[pick]) ** 2).sum(axis=1))
    w = cand[chosen].transpose(1, 0, 2) + 0.1 * rng.random((cand.shape[1], k, lags))
    h = rng.random((k, len(xs), p)) / np.sqrt(p / 3)
    return w, h


def fit_cnmf(
    xs: Sequence[np.ndarray],
    k: int,
    lags: int,
    pen: Penalties,
    iters: int,
    bin_start: int,
    rng: np.random.Generator,
    on_step: Any = None,
) -> tuple[float, np.ndarray, np.ndarray]:
    """seqNMF on the (T_b, N) non-negative sequences `xs`: (final RMS reconstruction error,
    W (N, K, L), H (K, B, P)), the rows of H peaking at 1. `on_step(it, prob, w, h)` is called
    after every iteration (progress, logging)."""
    prob = CNMF(pad(xs, lags), lags)
    w, h = init_factors(xs, k, lags, prob.p, rng)
    for it in range(iters):
        h = prob.update_h(w, h, pen, binary=it >= bin_start)
        w, h = normalise_rows(w, h)
        w = prob.update_w(w, h, pen)
        if on_step is not None:
            on_step(it, prob, w, h)
    return prob.rms(w, h), w, h


def encode(x: np.ndarray, w: np.ndarray, pen: Penalties, iters: int, bin_start: int) -> np.ndarray:
    """Activations (K, P) of one (T, N) sequence with the factors W fixed, from a constant start
    (deterministic): seqNMF's H updates only. Columns [L, L + T) are the sequence's steps."""
    lags = w.shape[2]
    prob = CNMF(pad([x], lags), lags)
    h = np.full((w.shape[1], 1, prob.p), 0.5)
    for it in range(iters):
        h = prob.update_h(w, h, pen, binary=it >= bin_start)
    return h[:, 0]


# ---------------------------------------------------------------------------------------------
# From activations to key states


def factor_power(w: np.ndarray, h_bin: np.ndarray) -> np.ndarray:
    """C[k, t] = Σ_l |W[:, k, l]|_1 Hbin[k, t - l] (circular over P): each factor's share of the
    reconstruction at t, the paper's `reconstruct_option` without its random tie-break. (K, P)."""
    p = h_bin.shape[-1]
    kern = np.abs(w).sum(axis=0)  # (K, L)
    c = np.fft.irfft(np.fft.rfft(kern, n=p) * np.fft.rfft(h_bin, n=p), n=p)
    return np.where(c > 1e-9, c, 0.0)


def active_factor(power: np.ndarray) -> np.ndarray:
    """(T,) the most powerful factor at each step of (K, T) `power`, -1 where none is active."""
    best = power.argmax(axis=0)
    return np.where(power.max(axis=0) > 0, best, -1)


def run_ends(active: np.ndarray) -> np.ndarray:
    """Last index of every run of one active factor, the end (len - 1) included, time-ordered.

    Steps with no active factor (-1) continue the run before them; leading ones join the first
    run. No active factor anywhere: [len - 1]."""
    a = np.asarray(active, dtype=np.int64)
    n = len(a)
    on = np.flatnonzero(a >= 0)
    if len(on) == 0:
        return np.array([n - 1], dtype=np.int64)
    held = a[on[np.maximum(np.searchsorted(on, np.arange(n), side="right") - 1, 0)]]  # ffill
    change = np.flatnonzero(held[1:] != held[:-1])  # last index of each run but the final one
    return np.append(change, n - 1).astype(np.int64)


def run_end_keys(w: np.ndarray, h: np.ndarray, num_obs: int, threshold: float) -> np.ndarray:
    """Key states of one trajectory from its padded activations (K, P) (steps at [L, L + T+1)):
    binarise, each factor's power, the active factor per step, the end of each of its runs."""
    lag = w.shape[2]
    power = factor_power(w, (h > threshold).astype(np.float64))
    return run_ends(active_factor(power[:, lag : lag + num_obs]))


# ---------------------------------------------------------------------------------------------
# The labeller


@dataclass(frozen=True)
class SeqNMFConfig:
    num_slots: int = 10
    """Trainer slots; with more run ends than slots the last `num_slots` are kept (to_slots)."""
    num_factors: int = 5
    """K: factors (candidate subtasks); the paper's Kitchen value."""
    lag: int = 40
    """L: steps per factor pattern; the paper's 100 is 0.43 of a Kitchen demo, 40 about half of
    a PickCube one (module docstring)."""
    lam: float = 1e-4
    """λ: the x-ortho penalty (factors should not explain the same data within L steps); paper."""
    lam_l1: float = 0.01
    """L1 penalty on the activations H; paper."""
    lam_bin: float = 0.01
    """The paper's binary penalty on H (pushes activations to 0 or 1)."""
    bin_start: int = 30
    """Iteration from which the binary penalty applies; paper."""
    iters: int = 301
    """Multiplicative-update iterations of the fit; paper."""
    encode_iters: int = 100
    """H updates with W fixed when a trajectory is labelled."""
    threshold: float = 0.5
    """Binarisation of H (each factor's activation peaks at 1 over the training set); paper."""
    inputs: str = "state_action"
    """'state_action' (the paper's: the state and the action taken from it) or 'state'."""
    restarts: int = 1
    """Fits from successive draws of the seed's generator; the lowest reconstruction error is
    kept. The paper fits once; on two repeated synthetic patterns (tests/test_seqnmf.py, quick
    budget) 5 of 10 seeds find the boundary within a step with 1 fit, 9 of 10 with 3."""
    seed: int = 0
    """Run seed (set from `--seed` by the pipeline): W's initial segments and H's initial values."""

    def __post_init__(self) -> None:
        for name in ("num_slots", "num_factors", "lag", "iters", "encode_iters", "restarts"):
            if getattr(self, name) < 1:
                raise BenchError(f"seqnmf: {name} must be >= 1, got {getattr(self, name)}")
        for name in ("lam", "lam_l1", "lam_bin", "bin_start", "seed"):
            if getattr(self, name) < 0:
                raise BenchError(f"seqnmf: {name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.threshold < 1:
            raise BenchError(f"seqnmf: threshold must be in (0, 1), got {self.threshold}")
        if self.inputs not in INPUTS:
            raise BenchError(
                f"seqnmf: inputs must be one of {', '.join(INPUTS)}, got {self.inputs!r}"
            )

    @property
    def penalties(self) -> Penalties:
        return Penalties(self.lam, self.lam_l1, self.lam_bin)


def traj_key(traj: Trajectory) -> str:
    """Content key of a trajectory (shapes and the bytes of obs and actions)."""
    return content_hash(f"{traj.obs.shape}:{traj.actions.shape}", traj.obs, traj.actions)


def raw_features(traj: Trajectory, inputs: str) -> np.ndarray:
    """(T+1, D) float64: the observations, with the action taken from each ('state_action'; the
    last observation repeats the last action, zeros for a trajectory without actions)."""
    x = traj.obs.astype(np.float64)
    if inputs == "state":
        return x
    a = traj.actions.astype(np.float64)
    last = a[-1:] if len(a) else np.zeros((1, a.shape[1]))
    return np.concatenate([x, np.concatenate([a, last])], axis=1)


@register(
    "seqnmf",
    description="Seq-NMF subtask discovery (Qiu et al. 2024): ends of convolutional-NMF factor runs",
)
class SeqNMF(Labeller):
    Config = SeqNMFConfig
    # quick: half the paper's iterations (HIS 11.7-12.4 vs 8.8-10.2 at 301 on 20 PickCube demos,
    # seeds 0-2); cpu: the paper's (fit ~30 s for 100 demos on a loaded 2-core machine).
    profile_defaults = {
        "smoke": {"num_factors": 3, "lag": 8, "iters": 10, "encode_iters": 10, "bin_start": 5},
        "quick": {"iters": 150, "encode_iters": 60, "bin_start": 30},
        "cpu": {},
    }
    search_space = {  # K factors, L lags, λ (x-ortho), the L1 weight, the threshold, the inputs
        "num_factors": int_range(2, 12, "K: paper 5 (Kitchen)"),
        "lag": int_range(10, 80, "L: paper 100 for ~230-step demos; 40 for ~100", log=True),
        "lam": log_range(1e-5, 1e-2, "λ: paper 1e-4 (Kitchen), 1e-3 (Color)"),
        "lam_l1": log_range(1e-3, 0.1, "paper 0.01"),
        "threshold": uniform_range(0.2, 0.8, "paper 0.5"),
        "inputs": choice("state_action", "state", note="paper: state and action"),
    }

    _lo: np.ndarray | None = None  # (D,) training minimum of the kept dimensions
    _span: np.ndarray | None = None  # (D,) training max - min of the kept dimensions
    _keep: np.ndarray | None = None  # (D_all,) bool: dimensions that vary in the training set
    _w: np.ndarray | None = None  # (N, K, L) fitted factors, activations peaking at 1
    _fitted: dict[str, list[int]] | None = None  # traj_key -> run ends from the fitted H

    def features(self, traj: Trajectory) -> np.ndarray:
        """(T+1, N) in [0, 1]: the kept dimensions min-max scaled with the training set's range."""
        if self._keep is None or self._lo is None or self._span is None:
            raise BenchError("seqnmf: label() before fit() or load()")
        x = raw_features(traj, self.config.inputs)[:, self._keep]
        return np.clip((x - self._lo) / self._span, 0.0, 1.0)

    def fit(
        self, train: Sequence[Trajectory], tracker: Any = None, run_id: str | None = None
    ) -> None:
        if not len(train):
            raise BenchError("seqnmf: fit needs at least one training trajectory")
        cfg = self.config
        raw = np.concatenate([raw_features(t, cfg.inputs) for t in train])
        lo, hi = raw.min(axis=0), raw.max(axis=0)
        self._keep = hi - lo > 1e-8
        self._lo, self._span = lo[self._keep], (hi - lo)[self._keep]
        xs = [self.features(t) for t in train]
        log = self.fit_log(tracker, run_id)
        every = max(1, cfg.iters // 20)
        rng = np.random.default_rng(cfg.seed)  # restarts draw from it in turn
        t0 = time.perf_counter()
        best: tuple[float, np.ndarray, np.ndarray] | None = None
        with log.phase("fit", cfg.iters * cfg.restarts):
            for r in range(cfg.restarts):

                def step(it: int, prob: CNMF, w: np.ndarray, h: np.ndarray, r: int = r) -> None:
                    shown = None
                    if (it + 1) % every == 0 or it + 1 == cfg.iters:
                        shown = {"rms": prob.rms(w, h)}
                        log.metrics({"seqnmf/rms": shown["rms"]}, r * cfg.iters + it + 1)
                    log.step(shown)

                fitted = fit_cnmf(
                    xs, cfg.num_factors, cfg.lag, cfg.penalties, cfg.iters, cfg.bin_start, rng, step
                )
                if best is None or fitted[0] < best[0]:
                    best = fitted
        assert best is not None
        rms, w, h = best
        log.metrics({"seqnmf/fit_seconds": time.perf_counter() - t0, "seqnmf/best_rms": rms}, 0)
        self._w = w
        self._fitted = {
            traj_key(t): run_end_keys(w, h[:, b], t.num_obs, cfg.threshold).tolist()
            for b, t in enumerate(train)
        }

    def save(self, path: Path) -> None:
        """The scaling, the factors (JSON, exact as float64) and the training run ends."""
        if self._w is None or self._keep is None or self._lo is None or self._span is None:
            raise BenchError("seqnmf: save() before fit()")
        state = {
            "fitted": self._fitted,
            "keep": self._keep.tolist(),
            "lo": self._lo.tolist(),
            "span": self._span.tolist(),
            "w": self._w.tolist(),
        }
        atomic_write_text(path, json.dumps(state))

    def load(self, path: Path) -> None:
        state = json.loads(Path(path).read_text())
        self._keep = np.asarray(state["keep"], dtype=bool)
        self._lo = np.asarray(state["lo"], dtype=np.float64)
        self._span = np.asarray(state["span"], dtype=np.float64)
        self._w = np.asarray(state["w"], dtype=np.float64)
        self._fitted = state["fitted"]

    def activations(self, traj: Trajectory) -> np.ndarray:
        """(K, P) activations over the padded trajectory (its steps at columns [L, L + T + 1)),
        W fixed (see `encode`)."""
        if self._w is None:
            raise BenchError("seqnmf: label() before fit() or load()")
        cfg = self.config
        return encode(self.features(traj), self._w, cfg.penalties, cfg.encode_iters, cfg.bin_start)

    def key_states(self, traj: Trajectory) -> np.ndarray:
        """Every run end (variable count), time-ordered, ending at T: from the fit's activations
        for a training trajectory (as the paper reads them), else from `activations`."""
        known = (self._fitted or {}).get(traj_key(traj))
        if known is not None:
            return np.asarray(known, dtype=np.int64)
        h = self.activations(traj)  # (K, P) padded
        assert self._w is not None  # activations() checked it
        return run_end_keys(self._w, h, traj.num_obs, self.config.threshold)

    def label(self, traj: Trajectory) -> np.ndarray:
        return to_slots(self.key_states(traj), self.num_slots)

    def diagnostics(self, labels: Sequence[np.ndarray]) -> dict[str, float]:
        """Mean number of key states per trajectory (run ends within the slots)."""
        if not len(labels):
            return {}
        return {
            "seqnmf/keys_per_traj": float(np.mean([(np.asarray(x) >= 0).sum() for x in labels]))
        }


__all__ = [
    "CNMF",
    "SeqNMF",
    "active_factor",
    "encode",
    "factor_power",
    "fit_cnmf",
    "run_ends",
]
