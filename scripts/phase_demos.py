"""A demo set made with DART noise in one phase only, or under a closed-loop (re-planning) expert.

    python scripts/phase_demos.py --task PegInsertion --noise 0.1 --until is_peg_grasped \
        --num 120 --workers 2 --out peg-until-is_peg_grasped.h5
    python scripts/phase_demos.py --task PegInsertion --noise 0.1 --until is_peg_aligned \
        --closed-loop --num 120 --workers 1 --out peg-closed-aligned.h5

The experiment behind issue 27's PegInsertion remedy: DART noise (bench.demos.run_seed) gives
corrective labels where the policy drifts, but on PegInsertion it breaks the insertion (28 % of
attempts kept at 0.1). Noise only until the peg is grasped, clean after it, keeps the labels of
the approach (where the `cpu` policy fails: it grasps in 32-46 % of unseen episodes) and the
plan's insertion. `--closed-loop`: noise throughout (or until `--until`), but the solver runs in
the noisy episode itself and plans each segment from where the noise left the arm and the peg
(bench.demos.run_seed `closed_loop`), so its re-alignment to the peg's pose corrects what the
noise moved. Seeds 0, 1, ... are attempted in order until `--num` are kept; prints the
success of attempts and writes the set (ManiSkill's format, bench.demos.write_demos) for
`scripts/policy_curve.py --demo-file`. Not a registry recipe: the set's
metadata records `demo_noise_until`, its identity is its file.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time
from pathlib import Path

from bench.demos import _worker_init, check_phase, demo_meta, run_seed, write_demos
from bench.errors import BenchError
from bench.tasks import get_task


def _attempt(args: tuple[str, int, float, str | None, bool]) -> object:
    task, seed, noise, until, closed_loop = args
    return run_seed(task, seed, "seen", False, noise, until, closed_loop)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--noise", type=float, required=True, help="DART noise std in the phase")
    ap.add_argument(
        "--until",
        default=None,
        help="the predicate that ends the noisy phase, or 'gripper': the plan's first gripper "
        "command (noise during the approach only); default: noise throughout",
    )
    ap.add_argument(
        "--closed-loop",
        action="store_true",
        help="run the solver in the noisy episode (each segment planned from the state the "
        "noise left) instead of replaying its noise-free plan",
    )
    ap.add_argument("--num", type=int, default=100, help="demos to keep")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, required=True, help=".h5 to write (+ .json beside it)")
    args = ap.parse_args()
    try:
        task = get_task(args.task).with_demo_noise(args.noise)
        check_phase(task, args.until)
    except BenchError as e:
        ap.error(str(e))
    if args.until is None and not args.closed_loop:
        ap.error(
            "nothing to vary: give --until, --closed-loop or both (noise throughout under "
            "a replayed plan is the registry's recipe: bench demos --demo-noise)"
        )
    t0, kept, statuses = time.perf_counter(), [], {}
    seeds = iter(task.seed_range("seen"))
    with mp.get_context("spawn").Pool(args.workers, initializer=_worker_init) as pool:
        while len(kept) < args.num:
            batch = [
                (task.name, next(seeds), args.noise, args.until, args.closed_loop) for _ in range(8)
            ]
            for a in pool.imap(_attempt, batch):
                statuses[a.status] = statuses.get(a.status, 0) + 1
                if a.episode is not None:
                    kept.append(a.episode)
                if len(kept) == args.num:
                    break  # the attempts after the last kept one are not counted
            n = sum(statuses.values())
            print(f"{len(kept)} kept / {n} attempted {statuses} ({time.perf_counter() - t0:.0f} s)")
    meta = demo_meta(task, len(kept)) | {"demo_noise_until": args.until}
    meta |= {"demo_expert": "closed_loop"} if args.closed_loop else {}
    write_demos(args.out, task, kept, meta)
    n = sum(statuses.values())
    how = f"until {args.until}" if args.until else "throughout"
    how += ", closed-loop expert" if args.closed_loop else ""
    print(
        f"{task.name} noise {args.noise:g} {how}: {len(kept)} of {n} attempts kept "
        f"({100 * len(kept) / n:.0f} %), {statuses}, {time.perf_counter() - t0:.0f} s: {args.out}"
    )


if __name__ == "__main__":
    try:
        main()
    except KeyboardInterrupt:  # the workers ignore SIGINT; the pool terminates them
        raise SystemExit("interrupted: nothing written") from None
