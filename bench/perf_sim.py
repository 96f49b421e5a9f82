"""Simulator-side benchmarks (not run in tests): evaluator overhead and the demo pipeline.

Both print ratios measured in one run on the same machine, never absolute-seconds claims:
  * evaluator: policy-in-the-loop env-steps/s ÷ random-action env-steps/s, same worker count;
  * demos: our plan+convert pipeline vs ManiSkill's own `motionplanning.panda.run` followed by
    `replay_trajectory -c pd_joint_delta_pos` (plus the flag pass it would still need).
"""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.tasks import Task


def eval_overhead(
    task: Task,
    episodes: int = 16,
    workers: int = 2,
    envs_per_worker: int = 8,
    profile: str = "quick",
    repeats: int = 1,
) -> dict[str, Any]:
    """Env-steps/s with the profile's CoTPC policy shape vs random actions (same seeds, workers).

    The two are measured alternately `repeats` times (random, policy, random, policy, ..): a
    background load that comes and goes then hits both sides, and the median of the per-pair
    ratios is the figure reported (on a 2-core machine single pairs ranged 0.56-0.91)."""
    from bench.evaluate import RandomPolicy, evaluate
    from bench.policies import get_policy
    from bench.policies.cotpc.inference import Policy
    from bench.policies.cotpc.model import CoTPC
    from bench.sim import make_env

    env = make_env(task)
    obs, _ = env.reset(seed=0)
    s_dim, a_dim = obs.shape[-1], env.action_space.shape[-1]
    env.close()
    seeds = {"unseen": task.unseen_seeds(episodes)}
    cfg = dataclasses.replace(
        get_policy("cotpc").make_configs(profile)[0],
        state_dim=s_dim,
        action_dim=a_dim,
        num_slots=10,
        max_timestep=task.horizon + 64,
    )
    policy = Policy(CoTPC(cfg), np.zeros(s_dim, np.float32), np.ones(s_dim, np.float32))
    kw: dict[str, Any] = dict(num_workers=workers, envs_per_worker=envs_per_worker, progress=False)
    pairs = []
    for i in range(repeats):
        rnd = evaluate(RandomPolicy(a_dim), task, seeds, **kw).steps_per_s
        pol = evaluate(policy, task, seeds, **kw).steps_per_s
        pairs.append((rnd, pol))
        if repeats > 1:
            print(
                f"  pair {i + 1}/{repeats}: policy {pol:.0f} vs random {rnd:.0f} ({pol / rnd:.2f})"
            )
    ratios = [p / r for r, p in pairs]
    out = {
        "random_steps_per_s": float(np.median([r for r, _ in pairs])),
        "policy_steps_per_s": float(np.median([p for _, p in pairs])),
        "ratio": float(np.median(ratios)),
        "ratios": ratios,
        "episodes": episodes,
        "workers": workers,
        "envs_per_worker": envs_per_worker,
        "profile": profile,
    }
    spread = (
        f", median of {repeats} pairs, range {min(ratios):.2f}-{max(ratios):.2f}"
        if repeats > 1
        else ""
    )
    print(
        f"evaluator on {task.name} ({profile} policy shape): policy {out['policy_steps_per_s']:.0f} env-steps/s vs random "
        f"{out['random_steps_per_s']:.0f} (ratio {out['ratio']:.2f}{spread}; {episodes} episodes x {task.horizon} steps, "
        f"{workers} workers x {envs_per_worker} envs; start-up excluded)"
    )
    return out


def demo_pipeline(task: Task, num: int = 8, workers: int = 1) -> dict[str, float]:
    """Seconds for `num` demos: ours vs ManiSkill's run + replay_trajectory, in one session."""
    from bench.demos import ensure_demos

    tmp = Path(tempfile.mkdtemp(prefix="bench-perf-"))
    try:
        t0 = time.perf_counter()
        info = ensure_demos(task, num, tmp / "ours", workers=workers, progress=False, force=True)
        ours = time.perf_counter() - t0

        rec = tmp / "theirs"
        t0 = time.perf_counter()
        run = [
            sys.executable,
            "-m",
            "mani_skill.examples.motionplanning.panda.run",
            "-e",
            task.env_id,
            "-n",
            str(num),
            "--only-count-success",
            "--record-dir",
            str(rec),
            "--traj-name",
            "mp",
            "-b",
            "cpu",
            "--num-procs",
            str(workers),
        ]
        subprocess.run(run, check=True, capture_output=True, timeout=3600)
        h5 = next(rec.rglob("*.h5"))
        t_plan = time.perf_counter() - t0
        rep = [
            sys.executable,
            "-m",
            "mani_skill.trajectory.replay_trajectory",
            "--traj-path",
            str(h5),
            "-c",
            task.control_mode,
            "-o",
            task.obs_mode,
            "--save-traj",
            "-b",
            "physx_cpu",
            "--num-envs",
            str(workers),
        ]
        subprocess.run(rep, check=True, capture_output=True, timeout=3600)
        theirs = time.perf_counter() - t0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    out = {
        "ours_s": ours,
        "ours_attempted": info.attempted,
        "theirs_s": theirs,
        "theirs_plan_s": t_plan,
        "ours_per_min": 60 * num / ours,
        "theirs_per_min": 60 * num / theirs,
        "ratio_ours_over_theirs": theirs / ours,
    }
    print(
        f"demos {task.name} x{num}, workers {workers}: ours {out['ours_per_min']:.1f}/min (with flags) vs ManiSkill "
        f"run+replay {out['theirs_per_min']:.1f}/min (no flags) -> speed ratio ours/theirs {out['ratio_ours_over_theirs']:.2f}"
    )
    return out
