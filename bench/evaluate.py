"""Policy evaluation in ManiSkill: seen and unseen seeds, parallel simulator processes.

`evaluate(policy, task, seeds, num_workers)` runs every episode for exactly the task's horizon
(terminations ignored), records `success_once` (success at any step: the paper's metric) and
`success_at_end`, and, per key-state predicate of the task, whether it held at some step
(`reached`: which sub-goals a failing policy still reaches, e.g. grasped but never aligned), and
returns per-episode records. It logs nothing itself.

Simulators run in `num_workers` processes holding several environments each (`spawn` context —
fork hangs with SAPIEN); the policy runs once per step for all environments in the parent
(batched inference).
"""

from __future__ import annotations

import contextlib
import copy
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from bench.metrics import wilson
from bench.tasks import Task, get_task


class BatchPolicy(Protocol):
    def reset(self, num_envs: int) -> None: ...
    def act(self, obs: np.ndarray) -> np.ndarray: ...  # (B, S) -> (B, A)


class RandomPolicy:
    """Uniform random actions in [-1, 1] (the throughput baseline)."""

    def __init__(self, action_dim: int, seed: int = 0):
        self.action_dim, self.rng = action_dim, np.random.default_rng(seed)

    def reset(self, num_envs: int) -> None:
        self.n = num_envs

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1, 1, size=(len(obs), self.action_dim)).astype(np.float32)


@dataclass
class SplitResult:
    split: str
    seeds: list[int]
    success_once: np.ndarray  # (N,) bool
    success_at_end: np.ndarray  # (N,) bool
    first_success_step: np.ndarray  # (N,) int, -1 if never
    # per key-state predicate (Task.predicates): (N,) bool, held at some step of the episode;
    # which sub-goals a policy reaches, where success alone says only that it failed somewhere
    reached: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n(self) -> int:
        return len(self.seeds)

    @property
    def rate(self) -> float:
        return float(self.success_once.mean()) if self.n else float("nan")

    @property
    def ci(self) -> tuple[float, float]:
        return wilson(int(self.success_once.sum()), self.n)


@dataclass
class EvalResult:
    task: str
    horizon: int
    splits: dict[str, SplitResult] = field(default_factory=dict)
    env_steps: int = 0
    seconds: float = 0.0  # wall time, worker start-up included
    loop_seconds: float = 0.0  # resetting and stepping only (what throughput is measured on)

    @property
    def steps_per_s(self) -> float:
        """Env-steps per second of the rollout loops (policy + simulation, start-up excluded)."""
        return self.env_steps / self.loop_seconds if self.loop_seconds else float("nan")

    def metrics(self) -> dict[str, float]:
        """Flat metrics in the tracking module's naming contract."""
        m: dict[str, float] = {}
        for s, r in self.splits.items():
            lo, hi = r.ci
            m |= {
                f"success_once/{s}": r.rate,
                f"success_once/{s}_ci_low": lo,
                f"success_once/{s}_ci_high": hi,
                f"success_at_end/{s}": float(r.success_at_end.mean()) if r.n else float("nan"),
                f"episodes/{s}": r.n,
            }
            m |= {f"reached/{k}/{s}": float(v.mean()) for k, v in r.reached.items() if r.n}
        m["eval/env_steps_per_s"] = self.steps_per_s
        return m

    def episodes_csv(self) -> str:
        """One row per episode; `reached_<predicate>` columns after `steps` (0/1)."""
        flags = list(dict.fromkeys(k for r in self.splits.values() for k in r.reached))
        head = "split,seed,success_once,success_at_end,first_success_step,steps"
        rows = [head + "".join(f",reached_{k}" for k in flags)]
        for s, r in self.splits.items():
            for i, seed in enumerate(r.seeds):
                rows.append(
                    f"{s},{seed},{int(r.success_once[i])},{int(r.success_at_end[i])},{int(r.first_success_step[i])},{self.horizon}"
                    + "".join(f",{int(r.reached[k][i])}" if k in r.reached else "," for k in flags)
                )
        return "\n".join(rows) + "\n"


def _worker(conn: Any, task_name: str, split: str, num_envs: int) -> None:
    """A simulator process: `num_envs` CPU envs stepped one after another, numpy in and out.

    Commands on `conn`: ("reset", seeds) resets the first len(seeds) envs -> obs (k, S);
    ("step", (i, actions (k, A))) steps envs i..i+k-1 -> (obs (k, S), success (k,), flags (k, F):
    the task's predicates after the step, in `Task.predicates` order);
    ("close", None).
    """
    import gc
    import signal
    import warnings

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides (a Ctrl-C reaches the group)
    warnings.filterwarnings("ignore")
    import torch

    torch.set_num_threads(1)
    from mani_skill.utils.wrappers.gymnasium import CPUGymWrapper

    from bench.sim import make_env

    task = get_task(task_name)
    envs = [
        CPUGymWrapper(make_env(task, split=split), ignore_terminations=True)
        for _ in range(num_envs)
    ]
    gc.freeze()  # each reset's gc.collect then skips the import-time heap (bench.demos._envs)
    conn.send("ready")
    try:
        while True:
            cmd, data = conn.recv()
            if cmd == "reset":
                # Rebuild the scene on every reset (~0.15 s): a reused PhysX scene keeps contact
                # and solver caches, so the same seed and actions gave a different first-success
                # step after an earlier episode (tested); outcomes then depended on the batching.
                opts = dict(reconfigure=True)
                conn.send(
                    np.stack(
                        [envs[i].reset(seed=int(s), options=opts)[0] for i, s in enumerate(data)]
                    )
                )
            elif cmd == "step":
                first, actions = data
                out = [envs[first + i].step(a) for i, a in enumerate(actions)]
                obs = np.stack([o[0] for o in out])
                flags = np.array(
                    [
                        list(task.flags(envs[first + i].unwrapped, o[4]).values())
                        for i, o in enumerate(out)
                    ],
                    bool,
                ).reshape(len(out), len(task.predicates))
                conn.send((obs, np.array([bool(o[4]["success"]) for o in out]), flags))
            else:
                break
    except (EOFError, OSError):  # the parent is gone (interrupted): end quietly
        pass
    finally:
        for e in envs:
            e.close()


@dataclass
class _Group:
    """Some of a wave's episodes: per worker (conn, first local env, count); their wave indices."""

    parts: list[tuple[Any, int, int]]
    index: np.ndarray  # (k,) positions in the wave, in the order the group's batch holds them


class _Simulators:
    """`num_workers` processes holding `envs_per_worker` envs each (spawn: fork hangs with SAPIEN).

    A wave of n <= capacity episodes is spread evenly over the workers. `groups(overlap)` cuts it
    into batches for the policy: one (every step sends every worker its envs' actions, then
    gathers, and the policy runs once for the whole batch while the workers wait), or two halves
    (each worker's first and second envs; with one env per worker, alternate workers) so that
    the workers step one half while the parent runs the policy on the other. Several envs per
    worker make the batch larger, which is what makes policy inference cheap per env-step (its
    cost is mostly per call).
    """

    def __init__(self, task: Task, split: str, num_workers: int, envs_per_worker: int):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.capacity = num_workers * envs_per_worker
        self.conns, self.procs = [], []
        for _ in range(num_workers):
            parent, child = ctx.Pipe()
            p = ctx.Process(
                target=_worker, args=(child, task.name, split, envs_per_worker), daemon=True
            )
            p.start()
            self.conns.append(parent)
            self.procs.append(p)
        for c in self.conns:
            if c.recv() != "ready":
                raise RuntimeError("evaluation worker failed to start")
        self._active: list[tuple[Any, slice]] = []  # (worker, its slice of the wave) this wave

    def reset(self, seeds: Sequence[int]) -> np.ndarray:
        n, w = len(seeds), len(self.conns)
        bounds = [round(i * n / w) for i in range(w + 1)]  # even split, order kept
        parts = [slice(bounds[i], bounds[i + 1]) for i in range(w)]
        self._active = [(c, p) for c, p in zip(self.conns, parts, strict=True) if p.stop > p.start]
        for c, p in self._active:
            c.send(("reset", list(seeds[p])))
        return np.concatenate([c.recv() for c, _ in self._active])

    def groups(self, overlap: bool) -> list[_Group]:
        """This wave's policy batches: all of it, or (overlap) two halves; none empty."""
        if not overlap:
            return [
                _Group(
                    [(c, 0, p.stop - p.start) for c, p in self._active],
                    np.arange(self._active[0][1].start, self._active[-1][1].stop),
                )
            ]
        halves: list[list[tuple[Any, int, int]]] = [[], []]
        index: list[list[int]] = [[], []]
        for j, (c, p) in enumerate(self._active):
            k = p.stop - p.start
            cut = (k + 1) // 2 if k > 1 else (1 if j % 2 == 0 else 0)  # local envs [0, cut): half 0
            for h, (lo, hi) in enumerate(((0, cut), (cut, k))):
                if hi > lo:
                    halves[h].append((c, lo, hi - lo))
                    index[h].extend(range(p.start + lo, p.start + hi))
        return [_Group(g, np.array(i)) for g, i in zip(halves, index, strict=True) if g]

    def send(self, group: _Group, actions: np.ndarray) -> None:
        """Start one step of the group's envs with `actions` (k, A) (returns at once)."""
        i = 0
        for c, first, k in group.parts:
            c.send(("step", (first, actions[i : i + k])))
            i += k

    def recv(self, group: _Group) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The group's (obs (k, S), success (k,), flags (k, F)) after the step `send` started."""
        out = [c.recv() for c, _, _ in group.parts]
        return tuple(np.concatenate([o[j] for o in out]) for j in range(3))  # type: ignore[return-value]

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(("close", None))
            except (BrokenPipeError, OSError):
                pass
        for p in self.procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()


def _run_split(
    policy: BatchPolicy,
    task: Task,
    sims: _Simulators,
    split: str,
    seeds: Sequence[int],
    progress: Any,
    overlap: bool = False,
) -> tuple[SplitResult, int, float]:
    """Every episode of a split in waves of up to `sims.capacity`; also env-steps and loop seconds.

    With `overlap` each wave runs as two halves, each with its own shallow copy of `policy`
    (`reset` gives a copy its own per-episode state), a step of one half simulated while the
    policy acts on the other.
    """
    once = np.zeros(len(seeds), bool)
    at_end = np.zeros(len(seeds), bool)
    first = np.full(len(seeds), -1)
    reached = np.zeros((len(seeds), len(task.predicates)), bool)
    steps = 0
    t0 = time.perf_counter()
    n_waves = -(-len(seeds) // sims.capacity)
    size = -(-len(seeds) // n_waves)  # balanced waves: 50 episodes on 16 slots -> 13+13+12+12
    for w0 in range(0, len(seeds), size):
        wave = list(seeds[w0 : w0 + size])
        n = len(wave)
        obs = sims.reset(wave)
        groups = sims.groups(overlap)
        pols = [policy] if len(groups) == 1 else [copy.copy(policy) for _ in groups]
        for p, g in zip(pols, groups, strict=True):
            p.reset(len(g.index))
            sims.send(g, np.asarray(p.act(np.asarray(obs[g.index], np.float32)), np.float32))
        succ = np.zeros(n, bool)
        fst = np.full(n, -1)
        s = np.zeros(n, bool)
        held = np.zeros((n, len(task.predicates)), bool)
        for t in range(task.horizon):
            for p, g in zip(pols, groups, strict=True):
                o, s[g.index], f = sims.recv(g)
                held[g.index] |= f
                if t + 1 < task.horizon:
                    sims.send(g, np.asarray(p.act(np.asarray(o, np.float32)), np.float32))
            fst[(fst < 0) & s] = t + 1
            succ |= s
            steps += n
        once[w0 : w0 + n] = succ
        at_end[w0 : w0 + n] = s
        first[w0 : w0 + n] = fst
        reached[w0 : w0 + n] = held
        if progress is not None:
            progress.update(n)
    per_flag = {k: reached[:, j] for j, k in enumerate(task.predicates)}
    result = SplitResult(split, list(seeds), once, at_end, first, per_flag)
    return result, steps, time.perf_counter() - t0


def policy_threads(num_workers: int) -> int:
    """Torch threads for the parent's policy while `num_workers` simulator processes run.

    The cores the workers do not use, at least 1. With torch's default (one thread per core) on
    a machine the workers fill, the OpenMP team's second thread waits for a core at every op and
    spins after it, taking time from the simulators: on this project's 2-core CPU, with another
    job running, one CoTPC `cpu`-shape call for 16 envs took 290 ms with 2 threads vs 5 ms with 1,
    and the evaluator ran 55 vs 313 env-steps/s (2026-12-20, `bench perf eval --profile cpu`).
    """
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, cores - num_workers)


@contextlib.contextmanager
def _torch_threads(n: int) -> Iterator[None]:
    """At most `n` torch intra-op threads in this process inside the block (restored after)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(min(before, n))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def evaluate(
    policy: BatchPolicy,
    task: Task,
    seeds: Mapping[str, Sequence[int]],
    num_workers: int = 2,
    progress: bool = True,
    envs_per_worker: int = 8,
    overlap: bool = False,
) -> EvalResult:
    """Roll `policy` out on every seed of every split; returns per-episode records.

    Each episode depends only on its seed and the policy's actions, not on how episodes are
    batched (tested with a replay policy); `envs_per_worker` trades memory (~0.1 GB per env) for
    cheaper batched inference. A CoTPC's actions are not bitwise batch-invariant (small batches
    take other matmul kernels: ~1e-5), so changing `envs_per_worker` or `overlap` can move a
    closed-loop episode by rounding; torch's thread count (set here, see `policy_threads`) changes
    them by float rounding at most (bit-identical on one machine, up to 4e-6 on an AMD EPYC;
    tested).

    overlap: two half-waves, the workers stepping one while the policy acts on the other. On this
    project's 2-core CPU, where the workers already fill the cores, it gained nothing (StackCube,
    cpu shape, 2 x 8: ratio to random 0.79 vs 0.84 without, medians of 4; 2026-12-16); it is for
    machines with cores (or a GPU) to spare, and off by default.
    """
    from bench.progress import progress_bar

    res = EvalResult(task=task.name, horizon=task.horizon)
    total = sum(len(v) for v in seeds.values())
    bar = progress_bar(total, f"eval {task.name}", progress, unit="ep")
    longest = max((len(v) for v in seeds.values()), default=1)
    workers = max(1, min(num_workers, longest))
    per_worker = max(1, min(envs_per_worker, -(-longest // workers)))
    sims: dict[str, _Simulators] = {}  # one set of worker processes per distinct env configuration
    t0 = time.perf_counter()
    with _torch_threads(policy_threads(workers)):
        try:
            for split, split_seeds in seeds.items():
                if not split_seeds:
                    continue
                key = repr(sorted(task.split_env_kwargs.get(split, {}).items()))
                if key not in sims:
                    sims[key] = _Simulators(task, split, workers, per_worker)
                bar.set_postfix(split=split)
                res.splits[split], steps, secs = _run_split(
                    policy, task, sims[key], split, split_seeds, bar, overlap
                )
                res.env_steps += steps
                res.loop_seconds += secs
        finally:
            for v in sims.values():
                v.close()
    res.seconds = time.perf_counter() - t0
    bar.close()
    return res


def eval_seeds(
    task: Task,
    demo_seeds: Sequence[int],
    episodes_seen: int,
    episodes_unseen: int,
    *,
    seed_filter: str = "none",
    workdir: Any = None,
    splits: Sequence[str] | None = None,
    workers: int = 1,
    progress: bool = False,
) -> dict[str, list[int]]:
    """Seen = the training demos' own seeds (cycled if fewer); others from their disjoint ranges.

    `splits` defaults to the task's report splits (seen, unseen, e.g. TurnFaucet's unseen
    object types, which use unseen seeds in their own env); sweeps ask for ("val",). Non-seen
    seeds pass `seed_filter` (bench.demos.SEED_FILTERS; "none" = the range's first seeds).
    """
    from bench.demos import eval_seed_list

    out: dict[str, list[int]] = {}
    for split in splits or task.splits:
        if split == "seen":
            n = len(demo_seeds)
            out["seen"] = [int(demo_seeds[i % n]) for i in range(episodes_seen)] if n else []
        else:
            out[split], _ = eval_seed_list(
                task, split, episodes_unseen, seed_filter, workdir, workers, progress
            )
    return out
