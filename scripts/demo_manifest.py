"""Write seed manifests (reports/reference/demos/<Task>-n<N>[-dart<std>].json) from a demo file.

    python scripts/demo_manifest.py /path/to/n300-ms3.0.1-mp-2.h5 --num 100 --num 300
    python scripts/demo_manifest.py /path/to/n100-ms3.0.1-mp-2-dart0.1.h5 --num 100   # cpu set

A manifest holds the first N episodes' seeds and per-trajectory hashes (bench.manifest); the
file's own `.json` names the task and the recipe (solver version, DART noise). Run it only to pin a new reference set: `bench demos` then
uses the pinned seeds on every machine.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.data import data_hash, load_demos, select_obs, traj_hashes
from bench.manifest import MANIFEST_DIR, Manifest, write_manifest
from bench.tasks import get_task


def manifest_from_file(src: Path, num: int) -> Manifest:
    """The manifest of the first `num` episodes (by seed) of the demo file `src`."""
    doc = json.loads(src.with_suffix(".json").read_text())
    meta = doc.get("bench") or {}
    task = get_task(meta.get("task") or doc["env_info"]["env_id"])
    task = task.with_demo_noise(meta.get("demo_noise", 0.0))
    trajs = load_demos(src)[:num]
    if len(trajs) < num:
        raise SystemExit(f"{src} has {len(trajs)} episodes, fewer than {num}")
    learners = select_obs(trajs, task.obs_index(False), task.obs_dim)
    hashes = traj_hashes(trajs)
    ident = doc.get("bench_identity") or {}
    source = {
        "file": src.name,
        "episodes": f"the first {num} of {len(doc['episodes'])} (by seed)",
        "generator": ident.get("generator", "not recorded in the file"),
    }
    return Manifest(
        task.name,
        num,
        sorted(hashes),
        hashes,
        meta.get("solver_version", task.solver_version),
        source,
        data_hash(learners),
        task.demo_noise,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path, help="reference demo file (.h5 with its .json)")
    ap.add_argument("--num", type=int, action="append", required=True, help="set size (repeat)")
    ap.add_argument("--dir", type=Path, default=MANIFEST_DIR, help="where manifests go")
    args = ap.parse_args()
    for n in args.num:
        print(write_manifest(manifest_from_file(args.src, n), args.dir))


if __name__ == "__main__":
    main()
