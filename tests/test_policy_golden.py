"""CoTPC behind the policy registry trains bit-identical weights to CoTPC before it (issue 13).

tests/data/cotpc_golden.json was recorded on main before the registry existed, by this file's
record mode as first committed (`BENCH_RECORD_GOLDEN=1 pytest tests/test_policy_golden.py`; the
fit then read `bench.profiles.Profile.model/.train` and called `bench.cotpc.train.train`; here
it goes through the registry's `cotpc` entry): at 9ffd50b, and again at f4fe16a, whose `cpu`
budget is 12000 iterations with checkpoints every 2000 (the weight hashes of both recordings
are identical: the short fit sets both fields itself); its `cpu` entry alone was re-recorded
when `cpu` took CoTPC's action chunks of 4 (issue 11; a deliberate change of that recipe), its
`quick` entry when `quick` took them at 6000 iterations (issue 25, item 5; deliberate too). For
every profile it holds the profile's CoTPC model and trainer configs and the sha256 of the
weights after a short seeded fit on synthetic data: the profile's recipe (shape, lr schedule,
noise, clipping) with only `iters` and `batch_size` shortened, the model config resolved for
the data as `bench run` resolves it.

Float results are bit-reproducible on one machine and torch build (float32, one CPU thread);
another CPU may legitimately give other bits, so where the hash differs the weights must match
a per-tensor fingerprint within float noise (tests/golden.py; recorded on 2026-12-17 on an AMD
EPYC whose bits differ from the recording's, every config equal).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.types import Trajectory
from tests.golden import check_weights

GOLDEN = Path(__file__).parent / "data" / "cotpc_golden.json"
S, A, K = 7, 3, 2
SHORT = {"iters": 6, "log_every": 2, "ckpt_every": 1000}
MAX_BATCH = 16


def synthetic(n: int = 6, seed: int = 0) -> tuple[list[Trajectory], list[np.ndarray]]:
    """Trajectories whose action is a fixed function of the state; two key slots, one absent."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(S, A)) * 0.3
    trajs, keys = [], []
    for i in range(n):
        T = int(rng.integers(25, 45))
        obs = np.cumsum(rng.normal(size=(T + 1, S)) * 0.2, 0).astype(np.float32)
        act = np.tanh(obs[:-1] @ w).astype(np.float32)
        trajs.append(Trajectory(obs=obs, actions=act, seed=i, task="Synthetic"))
        keys.append(np.array([T // 2, T] if i % 2 else [-1, T], dtype=np.int64))
    return trajs, keys


def short(train_cfg):
    return dataclasses.replace(
        train_cfg, **SHORT, batch_size=min(train_cfg.batch_size, MAX_BATCH), seed=0
    )


def fit_profile(profile: str) -> dict:
    """The profile's CoTPC configs and the weight hash after a short fit (registry path)."""
    from bench.policies import get_policy

    trajs, keys = synthetic()
    spec = get_policy("cotpc")
    model_cfg, train_cfg = spec.make_configs(profile)
    configs = {"model": dataclasses.asdict(model_cfg), "train": dataclasses.asdict(train_cfg)}
    model_for_data = spec.for_data(model_cfg, trajs, K)
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        policy = spec.fit(
            trajs, keys, model_for_data, short(train_cfg), progress=False, device="cpu"
        )
    finally:
        torch.set_num_threads(n)
    return configs | {"model_obj": policy.model}


PROFILE_NAMES = ("smoke", "quick", "cpu", "paper")


def new_field_defaults(group: str, added: dict) -> dict:
    """The dataclass defaults of config fields added after the recording (each an option that
    is off by default, e.g. CoTPC's action_chunk = 1): every profile must leave them off."""
    from bench.policies import get_policy

    cls = getattr(get_policy("cotpc").cls, group.capitalize())
    return {f.name: f.default for f in dataclasses.fields(cls) if f.name in added}


@pytest.mark.parametrize("profile", PROFILE_NAMES)
def test_cotpc_weights_match_the_pre_registry_golden(profile):
    golden = json.loads(GOLDEN.read_text())
    want = golden["profiles"][profile]
    got = fit_profile(profile)
    for group in ("model", "train"):
        assert {k: got[group].get(k) for k in want[group]} == want[group], "profile configs moved"
        added = {k: v for k, v in got[group].items() if k not in want[group]}
        assert added == new_field_defaults(group, added), f"{group} fields added since are on"
    # the recording's bits, or its fingerprint within float noise on another CPU (tests/golden.py)
    check_weights(got["model_obj"], want, GOLDEN, ("profiles", profile))
