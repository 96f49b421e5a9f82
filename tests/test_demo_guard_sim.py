"""Regression guard for the demo pipeline: 3 PickCube demos regenerated and compared with
committed values (tests/data/pickcube_demo_guard.json).

What is asserted, and why: the seed list (each pinned seed still plans here), every
trajectory's length and the step at which each ground-truth flag first holds (exactly), and
obs/actions at a few fingerprints (from the reference set behind the PickCube manifests) within
`ATOL`. Bit-exactness is not asserted across machines. On one machine a seed's demo no longer
depends on what the process simulated before it (both envs are rebuilt per seed): seeds 0 and 1
equal the reference bit for bit, seed 2 differs by 5e-5 (the reference set was made while the
planning env was only reset, when seed 1 planned after seed 0 differed by 6e-5 in obs and 1e-4
in actions, issue 17); across CPUs, issue 17 reports larger differences. A solver, conversion or
dependency change moves a trajectory far more than that, and fails here. The content hashes
this machine gives for seeds 0, 1, 2 are committed too; a difference is reported as a warning
with the largest fingerprint difference, so it is noticed without failing on a new CPU.

Regenerate the committed fingerprints (only after a deliberate change of the demos, with a
solver_version bump): `python tests/test_demo_guard_sim.py REFERENCE.h5`, then put the hashes
this test warns about into the file's "hashes".
"""

from __future__ import annotations

import json
import re
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

GUARD = Path(__file__).resolve().parent / "data" / "pickcube_demo_guard.json"
ATOL = 1e-3  # metres / radians / normalised actions: far above float noise, far below a new plan
SEEDS = 3


def fingerprint(obs: np.ndarray, actions: np.ndarray, flags: dict[str, np.ndarray]) -> dict:
    """Length, first step of each flag, and obs/actions at a few points (JSON-ready)."""
    pick = lambda a: np.round(np.asarray(a, np.float64), 6).tolist()  # noqa: E731
    return {
        "steps": len(actions),
        "flag_first": {k: int(np.argmax(v)) if v.any() else -1 for k, v in sorted(flags.items())},
        "obs_first": pick(obs[0]),
        "obs_mid": pick(obs[len(obs) // 2]),
        "obs_last": pick(obs[-1]),
        "obs_mean": pick(obs.mean(0)),
        "actions_mean": pick(actions.mean(0)),
    }


def _compare(got: dict, want: dict) -> list[str]:
    errs = [f"{k}: {got[k]} != {want[k]}" for k in ("steps", "flag_first") if got[k] != want[k]]
    for k in set(want) - {"steps", "flag_first"}:
        d = float(np.abs(np.subtract(got[k], want[k])).max())
        if d > ATOL:
            errs.append(f"{k}: max |diff| {d:.2e} > {ATOL}")
    return errs


@pytest.mark.sim
def test_pickcube_demos_match_the_committed_reference():
    from bench.data import traj_hash
    from bench.demos import generate
    from bench.manifest import Pin
    from bench.tasks import get_task

    want = json.loads(GUARD.read_text())
    seeds = want["seeds"]
    pin = Pin("guard", seeds, {int(s): h for s, h in want["hashes"].items()})
    gen = generate(get_task("PickCube"), len(seeds), workers=1, progress=False, pin=pin)
    assert gen.failed == [], f"pinned seeds {gen.failed} no longer plan"
    assert [ep.seed for ep in gen.episodes] == seeds
    errs, differ = [], []
    for ep in gen.episodes:
        got = fingerprint(ep.obs, ep.actions, ep.flags)
        errs += [f"seed {ep.seed} {e}" for e in _compare(got, want["fingerprints"][str(ep.seed)])]
        h = traj_hash(ep.seed, ep.obs, ep.actions, ep.flags)
        if h != pin.hashes[ep.seed]:
            d = _max_diff(got, want["fingerprints"][str(ep.seed)])
            differ.append(f"seed {ep.seed} hash {h} (max fingerprint diff {d:.1e})")
    assert not errs, "demos changed beyond float noise:\n" + "\n".join(errs)
    if differ:
        warnings.warn(
            f"PickCube demos differ from the committed hashes within {ATOL}: {'; '.join(differ)} "
            "(float differences on this CPU, or a small numeric change)",
            stacklevel=1,
        )


def _max_diff(got: dict, want: dict) -> float:
    keys = set(want) - {"steps", "flag_first"}
    return max(float(np.abs(np.subtract(got[k], want[k])).max()) for k in keys)


def _write_guard(ref: Path) -> None:
    from bench.data import load_demos, traj_hashes

    trajs = load_demos(ref)[:SEEDS]
    doc = {
        "source": ref.name,
        "seeds": [t.seed for t in trajs],
        "hashes": {str(s): h for s, h in traj_hashes(trajs).items()},
        "fingerprints": {str(t.seed): fingerprint(t.obs, t.actions, t.flags) for t in trajs},
    }
    GUARD.parent.mkdir(exist_ok=True)
    text = json.dumps(doc, indent=1)
    text = re.sub(r"\[([^\[\]{}]*)\]", lambda m: "[" + " ".join(m[1].split()) + "]", text)
    GUARD.write_text(text + "\n")  # one line per array


if __name__ == "__main__":
    _write_guard(Path(sys.argv[1]))
