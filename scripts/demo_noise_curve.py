"""Success of demo attempts per DART noise level: how much noise a task's motion planner survives.

    python scripts/demo_noise_curve.py --task PegInsertion --noise 0 0.02 0.05 0.1 --seeds 25
    python scripts/demo_noise_curve.py --task PegInsertion --noise 0 0.1 --first-seed 10 \
        --seeds 40 --also closed:0.1 closed:0.1:is_peg_aligned replay:0.1:is_peg_aligned

Seeds 0, 1, ... (from `--first-seed`) are each planned once and converted at every level
(bench.demos.noise_attempts, in this one process): the plan does not depend on the noise, so
the levels are paired and differ only by it. `--also` adds conditions EXPERT:NOISE[:UNTIL] on
the same seeds (bench.demos.run_seed: `replay` the plan open loop or run the solver `closed`
loop, noise until the predicate UNTIL first holds or throughout), paired with the levels. Stops
after `--seeds` seeds or `--max-seconds`. Prints one markdown row per condition (attempts, kept,
rate, why seeds failed) and the wall time; with `--out`, writes the rows (keyed by `condition`:
the level, or the `--also` text) as JSON after every seed. The level chosen goes beside the task
in bench/tasks.py (`Task.profile_demo_noise`) with the curve in a comment.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from bench.demos import check_phase, noise_attempts, run_seed
from bench.errors import BenchError
from bench.io import atomic_write_text
from bench.tasks import Task, get_task

EXPERTS = ("replay", "closed")


def parse_condition(text: str, task: Task) -> tuple[str, float, str | None]:
    """'closed:0.1:is_peg_aligned' -> ("closed", 0.1, "is_peg_aligned"); a BenchError naming
    the valid forms otherwise."""
    parts = text.split(":")
    if len(parts) not in (2, 3) or parts[0] not in EXPERTS:
        raise BenchError(
            f"--also {text!r}: not EXPERT:NOISE[:UNTIL] (EXPERT: {', '.join(EXPERTS)})"
        )
    try:
        noise = float(parts[1])
    except ValueError:
        raise BenchError(f"--also {text!r}: noise {parts[1]!r} is not a number") from None
    until = parts[2] if len(parts) == 3 else None
    check_phase(task, until)
    return parts[0], noise, until


def attempts(
    task: str, seed: int, levels: list[float], also: list[tuple[str, float, str | None]]
) -> dict:
    """Condition label -> the attempt status of `seed`: the noise levels from one plan, then each
    `--also` condition (its own run_seed)."""
    out: dict[str, str] = {f"{x:g}": st for x, st in noise_attempts(task, seed, levels).items()}
    for expert, noise, until in also:
        label = f"{expert}:{noise:g}" + (f":{until}" if until else "")
        out[label] = run_seed(task, seed, "seen", False, noise, until, expert == "closed").status
    return out


def curve_rows(statuses: list[dict[str, str]], seconds: float) -> list[dict]:
    """Per condition: attempts, kept ("ok"), rate and the failure counts, over seeds' statuses."""
    rows = []
    for x in statuses[0]:
        count: dict[str, int] = {}
        for st in statuses:
            count[st[x]] = count.get(st[x], 0) + 1
        kept = count.pop("ok", 0)
        n = len(statuses)
        rows.append(
            {"condition": x, "attempts": n, "kept": kept, "rate": kept / n, "failed": count}
        )
    return [r | {"seconds_all_levels": round(seconds, 1)} for r in rows]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.02, 0.05, 0.1])
    ap.add_argument("--seeds", type=int, default=25, help="seeds attempted (at every level)")
    ap.add_argument("--first-seed", type=int, default=0, help="the first seed attempted")
    ap.add_argument("--also", nargs="*", default=[], help="more conditions on the same seeds, "
                    "EXPERT:NOISE[:UNTIL] (EXPERT replay or closed; UNTIL a predicate of the task)")  # fmt: skip
    ap.add_argument("--max-seconds", type=float, default=1200.0, help="stop after this long")
    ap.add_argument("--out", type=Path, help="JSON file for the rows")
    args = ap.parse_args()
    try:
        spec = get_task(args.task)
        also = [parse_condition(c, spec) for c in args.also]
    except BenchError as e:
        ap.error(str(e))
    task = spec.name
    t0, statuses = time.perf_counter(), []
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    for seed in seeds:
        statuses.append(attempts(task, seed, args.noise, also))
        secs = time.perf_counter() - t0
        print(f"seed {seed}: {statuses[-1]} ({secs:.0f} s)", flush=True)
        if args.out:
            doc = {"task": task, "seeds": list(range(seeds[0], seed + 1)), "levels": statuses}
            atomic_write_text(args.out, json.dumps(doc | {"rows": curve_rows(statuses, secs)}))
        if secs > args.max_seconds:
            break
    print(f"\n{task}: seeds {seeds[0]}-{seeds[0] + len(statuses) - 1}, {secs:.0f} s for all")
    print("| condition | attempts | kept | rate | failures |\n| --- | --- | --- | --- | --- |")
    for r in curve_rows(statuses, secs):
        fails = ", ".join(f"{k} {v}" for k, v in sorted(r["failed"].items())) or "-"
        print(
            f"| {r['condition']} | {r['attempts']} | {r['kept']} | {100 * r['rate']:.0f} % | {fails} |"
        )


if __name__ == "__main__":
    main()
