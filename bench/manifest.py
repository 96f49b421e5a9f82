"""Pinned demo sets: seed manifests, and how a set on this machine compares with one.

A manifest (`reports/reference/demos/<Task>-n<N>.json`, `<Task>-n<N>-dart<std>.json` for a set
made with DART noise, e.g. the `cpu` profile's) is the seed list and the per-trajectory content
hashes (bench.data.traj_hash) of a reference demo set and its recipe (solver version, noise). Regenerating a set from seeds is
reproducible on one machine but not across CPUs: a float difference can flip a marginal motion
plan, and the "first N seeds that succeed" then become a different set. With a manifest the seeds
are fixed instead: a pinned seed whose plan fails here is reported by seed and left out, never
replaced by the next seed, and the hashes say how many trajectories came out bit for bit equal.

Sets are nested (bench.demos keeps seeds in increasing order), so the manifest for N also pins
every smaller set (its first n seeds); a set larger than every manifest keeps the largest
manifest's seeds and searches the rest after its last seed.

Evaluation seeds are pinned the same way (`reports/reference/eval_seeds/<Task>-<split>-<filter>
-<solver version>.json`): the unseen seeds that pass a seed filter (bench.demos.eval_seed_list,
a motion plan per candidate seed) on the reference machine, in increasing order, so the first n
are the list for n. With a pin, every machine evaluates on the same seeds (a marginal plan or
its conversion can flip between machines or even runs: two StackCube lists of this machine
differ in 2 of 50 seeds) and a first run skips the planner (StackCube's 50 took 44 s,
PegInsertion's 200 6.5 min).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.data import set_hash
from bench.errors import BenchError
from bench.io import atomic_write_text
from bench.tasks import Task, recipe_suffix

MANIFEST_DIR = Path(__file__).resolve().parent.parent / "reports" / "reference" / "demos"
MANIFEST_VERSION = 1
EVAL_SEEDS_DIR = MANIFEST_DIR.parent / "eval_seeds"


@dataclass(frozen=True)
class Manifest:
    """The seed list and per-trajectory hashes of one reference demo set."""

    task: str  # paper name
    num: int
    seeds: list[int]  # increasing
    hashes: dict[int, str]  # seed -> bench.data.traj_hash
    solver_version: str
    source: dict[str, Any] = field(default_factory=dict)  # where the reference set came from
    data_hash: str = ""  # bench.data.data_hash of the learners' view (the runs' data_hash tag)
    demo_noise: float = 0.0  # the set's DART noise (Task.demo_noise; 0 = the paper's clean demos)

    @property
    def name(self) -> str:
        return f"{self.task}-n{self.num}{recipe_suffix(self.demo_noise)}"

    @property
    def set_hash(self) -> str:
        return set_hash(self.hashes)

    def to_json(self) -> dict[str, Any]:
        return {
            "manifest_version": MANIFEST_VERSION,
            "task": self.task,
            "num": self.num,
            "solver_version": self.solver_version,
            "demo_noise": self.demo_noise,
            "set_hash": self.set_hash,
            "data_hash": self.data_hash,
            "source": self.source,
            "seeds": self.seeds,
            "hashes": {str(s): self.hashes[s] for s in self.seeds},
        }


def read_manifest(path: Path) -> Manifest:
    """Parse and check a manifest file; BenchError (one line) when it is not one."""
    try:
        doc = json.loads(Path(path).read_text())
        seeds = [int(s) for s in doc["seeds"]]
        m = Manifest(
            task=str(doc["task"]),
            num=int(doc["num"]),
            seeds=seeds,
            hashes={int(s): str(h) for s, h in doc["hashes"].items()},
            solver_version=str(doc["solver_version"]),
            source=dict(doc.get("source", {})),
            data_hash=str(doc.get("data_hash", "")),
            demo_noise=float(doc.get("demo_noise", 0.0)),
        )
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise BenchError(f"{path}: not a demo seed manifest ({type(e).__name__}: {e})") from None
    if seeds != sorted(set(seeds)) or len(seeds) != m.num or set(m.hashes) != set(seeds):
        raise BenchError(f"{path}: seeds must be {m.num} increasing ints, each with one hash")
    if doc.get("set_hash", m.set_hash) != m.set_hash:
        raise BenchError(f"{path}: set_hash does not match its per-trajectory hashes (edited?)")
    return m


def write_manifest(m: Manifest, directory: Path | None = None) -> Path:
    """Write `<directory>/<Task>-n<N>.json` atomically; returns its path."""
    path = Path(directory or MANIFEST_DIR) / f"{m.name}.json"
    doc = m.to_json() | {"seeds": "@SEEDS@"}
    text = json.dumps(doc, indent=1).replace('"@SEEDS@"', json.dumps(m.seeds))  # one line
    atomic_write_text(path, text + "\n")
    return path


def task_manifests(task: Task, directory: Path | None = None) -> list[Manifest]:
    """The manifests for `task`'s current recipe (solver version and demo noise), smallest first."""
    d = Path(directory or MANIFEST_DIR)
    found = [read_manifest(p) for p in sorted(d.glob(f"{task.name}-n*.json"))]
    found = [
        m
        for m in found
        if m.solver_version == task.solver_version and m.demo_noise == task.demo_noise
    ]
    return sorted(found, key=lambda m: m.num)


def pinned_data_hashes(directory: Path | None = None) -> dict[str, str]:
    """`data_hash` (the runs' tag: the learners' view of a set) -> the name of the manifest that
    pins that set, over every manifest: how a report tells which cells ran on a pinned set,
    runs logged before the manifest existed included."""
    d = Path(directory or MANIFEST_DIR)
    found = (read_manifest(p) for p in sorted(d.glob("*-n*.json")))
    return {m.data_hash: m.name for m in found if m.data_hash}


@dataclass(frozen=True)
class Pin:
    """What a manifest fixes for a set of `num` demos: `seeds` (pinned), then `extra` searched."""

    manifest: str  # name of the manifest the seeds come from
    seeds: list[int]
    hashes: dict[int, str]
    extra: int = 0  # demos beyond the manifest: the first that succeed after its last seed

    @property
    def num(self) -> int:
        return len(self.seeds) + self.extra


def pin_for(task: Task, num: int, directory: Path | None = None) -> Pin | None:
    """The seeds pinned for (task, num): the first `num` of the smallest manifest that has as
    many (a nested set is pinned too), else all of the largest plus `extra`; None without one."""
    found = task_manifests(task, directory)
    if not found:
        return None
    m = next((m for m in found if m.num >= num), found[-1])
    seeds = m.seeds[:num]
    bad = [s for s in seeds if s not in task.seed_range("seen")]
    if bad:
        raise BenchError(f"manifest {m.name}: seeds {bad[:5]} are outside the task's demo seeds")
    return Pin(m.name, seeds, {s: m.hashes[s] for s in seeds}, max(0, num - m.num))


def select_seeds(
    have: list[int], failed: list[int], pin: Pin | None, num: int
) -> tuple[list[int], list[int]] | None:
    """Which seeds of an existing set (`have`, searched in increasing order; `failed`: pinned
    seeds recorded as failed here) make the set for `num` demos: (seeds, pinned seeds missing),
    or None when the set cannot tell (it stops before a pinned seed or has too few after).

    Without a pin this is the first `num` seeds (a prefix); a pinned seed absent below the
    set's last seed failed here (plan or conversion) when the set was made.
    """
    seeds, extra = (pin.seeds, pin.extra) if pin else ([], num)
    top, have_set = max(have, default=-1), set(have)
    missing = [s for s in seeds if s not in have_set]
    if any(s > top and s not in failed for s in missing):
        return None
    last = max(seeds, default=-1)
    tail = [s for s in sorted(have) if s > last][:extra]
    if len(tail) < extra:
        return None
    return [s for s in seeds if s in have_set] + tail, missing


@dataclass(frozen=True)
class Match:
    """A demo set compared with its pin: counts for the run and the command line."""

    manifest: str
    pinned: int  # seeds the manifest pins for this set
    kept: int  # of those, present in the set
    exact: int  # of those, bit for bit equal to the manifest's trajectory
    missing: list[int]  # pinned seeds not in the set (failed here)
    differ: list[int]  # pinned seeds present whose content differs

    def summary(self) -> str:
        line = (
            f"manifest {self.manifest}: {self.kept}/{self.pinned} pinned seeds kept, "
            f"{self.exact}/{self.pinned} trajectories match its hashes exactly"
        )
        if self.differ:
            line += f" (differ: seeds {_short(self.differ)})"
        return line


def compare(hashes: dict[int, str], pin: Pin) -> Match:
    """Compare a set's per-trajectory hashes (seed -> hash) with the pinned ones."""
    kept = [s for s in pin.seeds if s in hashes]
    exact = [s for s in kept if hashes[s] == pin.hashes[s]]
    missing = [s for s in pin.seeds if s not in hashes]
    differ = [s for s in kept if hashes[s] != pin.hashes[s]]
    return Match(pin.manifest, len(pin.seeds), len(kept), len(exact), missing, differ)


def missing_warning(task: Task, pin: Pin, missing: list[int]) -> str:
    """The warning for pinned seeds that fail here (named; the set keeps fewer demos)."""
    return (
        f"warning: {task.name}: manifest {pin.manifest} seed(s) {_short(missing)} failed here "
        f"(motion plan or conversion); the set keeps {pin.num - len(missing)} of {pin.num} demos "
        "and replaces none"
    )


def eval_pin_path(task: Task, split: str, seed_filter: str, directory: Path | None = None) -> Path:
    """Where the pinned `split` seeds passing `seed_filter` for `task`'s solver version live."""
    name = f"{task.name}-{split}-{seed_filter}-{task.solver_version}.json"
    return Path(directory or EVAL_SEEDS_DIR) / name


def pinned_eval_seeds(
    task: Task, split: str, seed_filter: str, n: int, directory: Path | None = None
) -> list[int] | None:
    """The first `n` pinned seeds of (task, split, filter), or None without a pin of `n` or more
    (then the caller draws them). BenchError (one line) when the pin is not a seed list of the
    split's range."""
    path = eval_pin_path(task, split, seed_filter, directory)
    if not path.exists():
        return None
    try:
        seeds = [int(s) for s in json.loads(path.read_text())["seeds"]]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise BenchError(f"{path}: not an eval seed pin ({type(e).__name__}: {e})") from None
    inside = task.seed_range(split)
    if seeds != sorted(set(seeds)) or any(s not in inside for s in seeds):
        raise BenchError(f"{path}: seeds must be increasing ints of the {split} range")
    return seeds[:n] if len(seeds) >= n else None


def write_eval_pin(
    task: Task,
    split: str,
    seed_filter: str,
    seeds: list[int],
    status: dict[str, int],
    source: str,
    directory: Path | None = None,
) -> Path:
    """Pin `seeds` (the first ones of `split` passing `seed_filter`, increasing) atomically."""
    path = eval_pin_path(task, split, seed_filter, directory)
    doc = {
        "task": task.name,
        "split": split,
        "seed_filter": seed_filter,
        "solver_version": task.solver_version,
        "num": len(seeds),
        "status": status,
        "source": source,
        "seeds": "@SEEDS@",
    }
    text = json.dumps(doc, indent=1).replace('"@SEEDS@"', json.dumps(list(seeds)))
    atomic_write_text(path, text + "\n")
    return path


def warn(msg: str) -> None:
    """A warning the user must see (Python warnings are silenced by the CLI): one stderr line."""
    print(msg, file=sys.stderr, flush=True)


def _short(seeds: list[int], limit: int = 20) -> str:
    text = ", ".join(map(str, seeds[:limit]))
    return text + (f", … ({len(seeds)} in all)" if len(seeds) > limit else "")
