"""InfoCon behind the labeller base class fits bit-identical weights and labels to InfoCon
before it (issue 15).

tests/data/infocon_golden.json was recorded at 251ce68 (before the base class, the shared
bench.optim schedule and bench.progress) with the fit below: the `smoke` profile's InfoCon and
its no-pretraining ablation on four synthetic trajectories of PickCube's learner width, one CPU
thread. As for CoTPC's golden test, float results are bit-reproducible on one machine and
torch build; another CPU may give other bits, so where the hash differs the weights must match
a per-tensor fingerprint within float noise (tests/golden.py; recorded 2026-12-17 on an AMD
EPYC, whose labels equal the recording's and whose bits do not).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.labelling import get_spec
from bench.tasks import get_task
from tests.conftest import synthetic_traj
from tests.golden import check_weights

GOLDEN = Path(__file__).parent / "data" / "infocon_golden.json"


@pytest.mark.parametrize("name", ["infocon", "infocon_no_pretrain"])
def test_infocon_smoke_fit_matches_the_recorded_one(name):
    golden = json.loads(GOLDEN.read_text())
    task = get_task("PickCube")
    trajs = [synthetic_traj(seed=s, T=70 + 10 * s, S=len(task.obs_index())) for s in range(4)]
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        lab = get_spec(name).build(task, "smoke")
        lab.progress = False
        torch.manual_seed(0)
        np.random.seed(0)
        lab.fit(trajs)
    finally:
        torch.set_num_threads(n)
    want = golden["labellers"][name]
    assert [lab.label(t).tolist() for t in trajs] == want["labels"]
    # the recording's bits, or its fingerprint within float noise on another CPU (tests/golden.py)
    check_weights(lab.model, want, GOLDEN, ("labellers", name))
