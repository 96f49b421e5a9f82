"""Weight goldens that hold across CPUs: the recorded sha256 (bit-exact on the recording machine
and torch build) or, where the bits differ, a per-tensor fingerprint within a float tolerance.

Float32 training is bit-reproducible on one machine and torch build; another CPU may take other
SIMD paths (seen: an AMD EPYC gives other bits than the machine that recorded the hashes, with
every label and config equal). A per-tensor (sum, sum of |w|) in float64 within a relative
tolerance of 1e-4 still catches a changed recipe: another seed, clipping or data moves the
weights by orders of magnitude more. `BENCH_RECORD_FINGERPRINTS=1 pytest <golden test>` adds the
fingerprints to a recording without touching its hashes.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import torch

RTOL = 1e-4


def weights_sha(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for name, v in model.state_dict().items():
        h.update(name.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def fingerprint(model: torch.nn.Module) -> dict[str, list[float]]:
    """name -> [sum, sum of |w|] of every tensor, in float64."""
    out = {}
    for name, v in model.state_dict().items():
        x = v.detach().cpu().double()
        out[name] = [float(x.sum()), float(x.abs().sum())]
    return out


def check_weights(model: torch.nn.Module, entry: dict, path: Path, keys: tuple[str, ...]) -> None:
    """Assert `model` matches the golden `entry` (sha, else fingerprint); in record mode store the
    fingerprint under `keys` of the JSON file at `path` first."""
    got = fingerprint(model)
    if os.environ.get("BENCH_RECORD_FINGERPRINTS"):
        data = json.loads(path.read_text())
        node = data
        for k in keys:
            node = node[k]
        node["fingerprint"] = got
        path.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        entry = node
    sha = weights_sha(model)
    sha_key = "sha256" if "sha256" in entry else "weights_sha256"
    if sha == entry[sha_key]:
        return
    want = entry.get("fingerprint")
    assert want is not None, f"weights differ from the recording ({sha} vs {entry[sha_key]})"
    assert set(got) == set(want), "the model's tensors changed"
    for name, (s, a) in got.items():
        ws, wa = want[name]
        scale = max(wa, 1e-12)
        assert abs(s - ws) <= RTOL * scale and abs(a - wa) <= RTOL * scale, (
            f"{name}: sum {s:.9g} / |sum| {a:.9g} vs recorded {ws:.9g} / {wa:.9g} "
            f"(beyond float noise: rtol {RTOL} of the tensor's |sum|)"
        )
