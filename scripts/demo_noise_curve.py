"""Success of demo attempts per DART noise level: how much noise a task's motion planner survives.

    python scripts/demo_noise_curve.py --task PegInsertion --noise 0 0.02 0.05 0.1 --seeds 25

Seeds 0, 1, ... are each planned once and converted at every level (bench.demos.noise_attempts,
in this one process): the plan does not depend on the noise, so the levels are paired and differ
only by it. Stops after `--seeds` seeds or `--max-seconds`. Prints one markdown row per level
(attempts, kept, rate, why seeds failed) and the wall time; with `--out`, writes the rows as
JSON after every seed. The level chosen goes beside the task in bench/tasks.py
(`Task.profile_demo_noise`) with the curve in a comment.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from bench.demos import noise_attempts
from bench.io import atomic_write_text
from bench.tasks import get_task


def curve_rows(statuses: list[dict[float, str]], seconds: float) -> list[dict]:
    """Per level: attempts, kept ("ok"), rate and the failure counts, over seeds' statuses."""
    rows = []
    for x in statuses[0]:
        count: dict[str, int] = {}
        for st in statuses:
            count[st[x]] = count.get(st[x], 0) + 1
        kept = count.pop("ok", 0)
        n = len(statuses)
        rows.append({"noise": x, "attempts": n, "kept": kept, "rate": kept / n, "failed": count})
    return [r | {"seconds_all_levels": round(seconds, 1)} for r in rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.02, 0.05, 0.1])
    ap.add_argument("--seeds", type=int, default=25, help="seeds attempted (at every level)")
    ap.add_argument("--max-seconds", type=float, default=1200.0, help="stop after this long")
    ap.add_argument("--out", type=Path, help="JSON file for the rows")
    args = ap.parse_args()
    task = get_task(args.task).name
    t0, statuses = time.perf_counter(), []
    for seed in range(args.seeds):
        statuses.append(noise_attempts(task, seed, args.noise))
        secs = time.perf_counter() - t0
        print(f"seed {seed}: {statuses[-1]} ({secs:.0f} s)", flush=True)
        if args.out:
            doc = {"task": task, "seeds": list(range(seed + 1)), "levels": statuses}
            atomic_write_text(args.out, json.dumps(doc | {"rows": curve_rows(statuses, secs)}))
        if secs > args.max_seconds:
            break
    print(f"\n{task}: seeds 0-{len(statuses) - 1}, {secs:.0f} s for all levels")
    print("| noise | attempts | kept | rate | failures |\n| --- | --- | --- | --- | --- |")
    for r in curve_rows(statuses, secs):
        fails = ", ".join(f"{k} {v}" for k, v in sorted(r["failed"].items())) or "-"
        print(
            f"| {r['noise']:g} | {r['attempts']} | {r['kept']} | {100 * r['rate']:.0f} % | {fails} |"
        )


if __name__ == "__main__":
    main()
