"""seqnmf: the convolutional NMF against direct loops, run ends, and the labeller on two repeated
patterns (the registry contract test covers shapes, determinism and save -> load)."""

import sys

import numpy as np
import pytest

from bench.labelling import get_spec
from bench.tasks import get_task
from bench.types import Trajectory
from methods.seqnmf import CNMF, Penalties, box, factor_power, fit_cnmf, pad, run_ends


def _problem(seed: int = 0):
    rng = np.random.default_rng(seed)
    n, k, lags = 3, 2, 4
    xs = [rng.random((7, n)), rng.random((5, n))]
    prob = CNMF(pad(xs, lags), lags)
    return prob, rng.random((n, k, lags)), rng.random((k, 2, prob.p))


def test_padding_puts_each_sequence_between_lag_zeros():
    x = pad([np.ones((3, 2)), 2 * np.ones((1, 2))], lags=2)
    assert x.shape == (2, 2, 7)  # (N, B, P = max T + 2L)
    assert x[0, 0].tolist() == [0, 0, 1, 1, 1, 0, 0] and x[0, 1].tolist() == [0, 0, 2, 0, 0, 0, 0]


def test_spectral_products_equal_shifted_sums():
    """X̂ = Σ_l W_l H shifted by l, WᵀX = Σ_l W_lᵀ X shifted back by l, X H_lᵀ: as circshift loops."""
    prob, w, h = _problem()
    x, lags = prob.x, prob.lags
    wf, hf = prob.w_spec(w), prob.spec(h)
    xhat = sum(np.einsum("nk,kbt->nbt", w[:, :, lag], np.roll(h, lag, -1)) for lag in range(lags))
    np.testing.assert_allclose(prob.time(wf @ hf), xhat, atol=1e-10)
    wtx = sum(np.einsum("nk,nbt->kbt", w[:, :, lag], np.roll(x, -lag, -1)) for lag in range(lags))
    np.testing.assert_allclose(prob.time(wf.conj().transpose(0, 2, 1) @ prob.xf), wtx, atol=1e-10)
    xht = np.stack([np.einsum("nbt,kbt->nk", x, np.roll(h, lag, -1)) for lag in range(lags)], -1)
    np.testing.assert_allclose(prob.lag_corr(prob.xf, hf), xht, atol=1e-10)


def test_box_is_seqnmf_smoothing_kernel():
    a = np.random.default_rng(1).random((2, 11))
    ref = np.stack([np.convolve(r, np.ones(5), "same") for r in a])  # 2L - 1 = 5
    np.testing.assert_allclose(box(a, 3), ref)


def test_factor_power_counts_each_onsets_footprint():
    w = np.zeros((2, 2, 3))
    w[0, 0] = [1, 1, 1]  # factor 0: power 1 for 3 steps after an onset
    w[1, 1] = [2, 0, 0]  # factor 1: power 2 at its onset only
    h = np.zeros((2, 8))
    h[0, 1] = h[1, 5] = 1
    np.testing.assert_allclose(
        factor_power(w, h), [[0, 1, 1, 1, 0, 0, 0, 0], [0, 0, 0, 0, 0, 2, 0, 0]]
    )


def test_run_ends():
    assert run_ends(np.array([0, 0, 1, 1, 1, 0])).tolist() == [1, 4, 5]
    # gaps (-1) continue the run before them; leading gaps join the first run
    assert run_ends(np.array([-1, -1, 0, 0, -1, 1, 1, 0])).tolist() == [4, 6, 7]
    assert run_ends(np.array([-1, -1, -1])).tolist() == [2]  # nothing active: the end only
    assert run_ends(np.array([3])).tolist() == [0]


def test_fit_lowers_the_reconstruction_error():
    rng = np.random.default_rng(0)
    xs = [rng.random((30, 4)) for _ in range(3)]
    pen = Penalties(1e-4, 0.01, 0.01)
    prob = CNMF(pad(xs, 5), 5)
    first = []
    fit_cnmf(
        xs, 3, 5, pen, 1, 30, np.random.default_rng(0), lambda i, p, w, h: first.append(p.rms(w, h))
    )
    rms, w, h = fit_cnmf(xs, 3, 5, pen, 100, 30, np.random.default_rng(0))
    assert rms < 0.8 * first[0] and rms == pytest.approx(prob.rms(w, h))
    assert (w >= 0).all() and (h >= 0).all() and h.max(axis=(1, 2)) == pytest.approx(1.0)


# ---- the labeller on two repeated patterns ---------------------------------------------------

PERIOD = 10


def _two_patterns(seed: int, reps_a: int, reps_b: int = 3) -> Trajectory:
    """Pattern A (a travelling wave over dims 0-2) repeated `reps_a` times, then pattern B (over
    dims 3-5) `reps_b` times, plus small noise: the boundary is obs PERIOD * reps_a - 1."""
    t = np.arange(PERIOD)
    wave = np.stack([np.sin(2 * np.pi * (t / PERIOD + d / 6)) for d in range(3)], 1)  # (10, 3)
    a = np.concatenate([wave, np.zeros((PERIOD, 3))], 1)
    b = np.concatenate([np.zeros((PERIOD, 3)), np.roll(wave, 3, axis=0)], 1)
    obs = np.concatenate([a] * reps_a + [b] * reps_b)
    obs = obs + 0.02 * np.random.default_rng(seed).normal(size=obs.shape)
    obs = np.concatenate([obs, obs[-1:]]).astype(np.float32)
    return Trajectory(obs, np.zeros((len(obs) - 1, 2), np.float32), seed, "PickCube")


TWO = {"num_factors": 2, "lag": PERIOD, "inputs": "state", "restarts": 3, "num_slots": 4}


def _fitted(seed: int = 0):
    trajs = [_two_patterns(s, 2 + s % 3) for s in range(6)]
    lab = get_spec("seqnmf").build(get_task("PickCube"), "quick", TWO | {"seed": seed})
    lab.progress = False
    lab.fit(trajs)
    return lab, trajs


@pytest.mark.parametrize("seed", [0, 1])
def test_finds_the_boundary_between_two_repeated_patterns(seed):
    lab, trajs = _fitted(seed)
    for t in trajs:
        boundary = PERIOD * (2 + t.seed % 3) - 1
        keys = lab.label(t)
        assert keys[:2].tolist() == [-1, -1] and keys[-1] == t.num_obs - 1, keys
        assert abs(keys[2] - boundary) <= 1, (keys, boundary)


def test_new_trajectory_is_encoded_with_the_fitted_factors():
    lab, _ = _fitted()
    new = _two_patterns(99, 4)  # not a training demo: its H comes from encoding, W fixed
    keys = lab.key_states(new)
    assert keys[-1] == new.num_obs - 1 and abs(keys[0] - (4 * PERIOD - 1)) <= 2, keys


def test_same_seed_same_labels_other_seed_other_fit():
    a, trajs = _fitted(0)
    b, _ = _fitted(0)
    c, _ = _fitted(1)
    for t in trajs:
        np.testing.assert_array_equal(a.label(t), b.label(t))
    np.testing.assert_array_equal(a._w, b._w)
    assert not np.allclose(a._w, c._w)


def test_the_run_seed_reaches_the_fit():
    from bench.spec import resolve

    assert get_spec("seqnmf").cls.uses_seed()
    assert resolve("seqnmf", "PickCube", "quick", seed=7).labeller_config.seed == 7


# ---- bad config: one line, exit 2 ------------------------------------------------------------


@pytest.mark.parametrize(
    "setting,needle",
    [
        ("lag=0", "seqnmf: lag must be >= 1, got 0"),
        ("lam=-0.1", "seqnmf: lam must be >= 0, got -0.1"),
        ("threshold=1.5", "seqnmf: threshold must be in (0, 1), got 1.5"),
        ('inputs="pixels"', "seqnmf: inputs must be one of state_action, state"),
        ("num_factors=abc", "seqnmf: num_factors='abc'"),
    ],
)
def test_bad_config_is_one_line_exit_2(setting, needle, tmp_path, monkeypatch, capsys):
    from bench.cli import main

    argv = ["bench", "label", "--method", "seqnmf", "--task", "PickCube", "--profile", "smoke"]
    monkeypatch.setattr(sys, "argv", [*argv, "--set", setting, "--workdir", str(tmp_path / "w")])
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    with pytest.raises(SystemExit) as e:
        main()
    err = capsys.readouterr().err
    assert e.value.code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "w").exists()  # validated before any demo or store is made


def test_search_space_suggests_valid_configs():
    import optuna

    from sweeps import spaces

    assert spaces.space_for("seqnmf") == get_spec("seqnmf").cls.search_space
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    seen = set()
    for _ in range(10):
        ov = spaces.labeller_overrides(study.ask(), "seqnmf", "quick", {"lag": 20})
        assert ov["lag"] == 20 and 2 <= ov["num_factors"] <= 12
        seen.add(ov["num_factors"])
    assert len(seen) > 1
