"""Write seed manifests (reports/reference/demos/<Task>-n<N>[-dart<std>].json) from a demo file.

    python scripts/demo_manifest.py /path/to/n300-ms3.0.1-mp-2.h5 --num 100 --num 300
    python scripts/demo_manifest.py /path/to/n100-ms3.0.1-mp-2-dart0.1.h5 --num 100   # cpu set
    python scripts/demo_manifest.py --eval-seeds \
        $BENCH_HOME/demos/StackCube/eval_seeds/unseen-solvable-n200-ms3.0.1-mp-2.json

A manifest holds the first N episodes' seeds and per-trajectory hashes (bench.manifest); the
file's own `.json` names the task and the recipe (solver version, DART noise). Run it only to pin a new reference set: `bench demos` then
uses the pinned seeds on every machine. `--eval-seeds` pins an evaluation seed list instead
(reports/reference/eval_seeds/, bench.manifest) from a workdir's cached list
(`<workdir>/demos/<Task>/eval_seeds/<split>-<filter>-n<N>-<solver version>.json`).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.data import data_hash, load_demos, select_obs, traj_hashes
from bench.manifest import EVAL_SEEDS_DIR, MANIFEST_DIR, Manifest, write_eval_pin, write_manifest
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


def pin_eval_list(cache: Path, directory: Path) -> Path:
    """Pin a workdir's cached evaluation seed list (named by bench.demos.eval_seed_list)."""
    task = get_task(cache.parent.parent.name)
    split, seed_filter, rest = cache.stem.split("-", 2)
    version = rest.split("-", 1)[1]
    if version != task.solver_version:
        raise SystemExit(f"{cache}: solver {version}, the task's is {task.solver_version}")
    doc = json.loads(cache.read_text())
    source = f"bench.demos.eval_seed_list ({cache.name}), pinned by scripts/demo_manifest.py"
    return write_eval_pin(task, split, seed_filter, doc["seeds"], doc["status"], source, directory)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path, nargs="?", help="reference demo file (.h5 with its .json)")
    ap.add_argument("--num", type=int, action="append", help="set size (repeat)")
    ap.add_argument("--dir", type=Path, default=None, help="where manifests (or pins) go")
    ap.add_argument("--eval-seeds", type=Path, action="append", help="a cached eval seed list")
    args = ap.parse_args()
    for cache in args.eval_seeds or []:
        print(pin_eval_list(cache, args.dir or EVAL_SEEDS_DIR))
    if args.src is None and not args.eval_seeds:
        ap.error("give a demo file (with --num) or --eval-seeds")
    if args.src is not None:
        if not args.num:
            ap.error("--num is required with a demo file")
        for n in args.num:
            print(write_manifest(manifest_from_file(args.src, n), args.dir or MANIFEST_DIR))


if __name__ == "__main__":
    main()
