"""Loading demonstration sets into `Trajectory` objects (by episode seed, never file index)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import BenchError
from bench.types import Trajectory


def _read_group(g: Any) -> dict[str, Any]:
    import h5py

    return {k: (_read_group(v) if isinstance(v, h5py.Group) else v[()]) for k, v in g.items()}


def load_demos(path: Path | str, *, env_states: bool = False) -> list[Trajectory]:
    """Read a `.h5` + `.json` demo set (ManiSkill format plus `flags/`), ordered by episode seed.

    Raises BenchError (one line) for a missing, unreadable or truncated `.h5`, or a `.json` that
    does not describe its `.h5`.
    """
    import h5py

    path = Path(path)
    jpath = path.with_suffix(".json")
    if not path.exists():
        raise BenchError(f"demo file not found: {path}")
    try:
        doc = json.loads(jpath.read_text())
        episodes = doc["episodes"]
        task = doc.get("bench", {}).get("task") or doc["env_info"]["env_id"]
    except FileNotFoundError:
        raise BenchError(f"{jpath}: missing (every .h5 demo file needs its .json)") from None
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise BenchError(
            f"{jpath}: not a ManiSkill trajectory .json ({type(e).__name__}: {e})"
        ) from None
    trajs: dict[int, Trajectory] = {}
    try:
        with h5py.File(path, "r") as f:
            for ep in episodes:
                key = f"traj_{ep['episode_id']}"
                if key not in f:
                    raise BenchError(
                        f"{jpath} does not match {path.name}: episode {key} is not in the .h5"
                    )
                g = f[key]
                obs, actions = g["obs"][()], g["actions"][()]
                if len(actions) != ep.get("elapsed_steps", len(actions)):
                    raise BenchError(
                        f"{jpath} does not match {path.name}: {key} has {len(actions)} actions, json says {ep['elapsed_steps']}"
                    )
                flags = (
                    {k: v[()].astype(bool) for k, v in g["flags"].items()} if "flags" in g else {}
                )
                seed = int(ep["episode_seed"])
                if seed in trajs:
                    raise BenchError(f"{path}: episode seed {seed} appears twice")
                try:
                    trajs[seed] = Trajectory(
                        obs=np.asarray(obs, np.float32),
                        actions=np.asarray(actions, np.float32),
                        seed=seed,
                        task=task,
                        flags=flags,
                        env_states=_read_group(g["env_states"])
                        if env_states and "env_states" in g
                        else None,
                    )
                except ValueError as e:
                    raise BenchError(f"{path}: {e}") from None
    except OSError as e:
        raise BenchError(f"{path}: unreadable or truncated HDF5 file ({e})") from None
    return [trajs[s] for s in sorted(trajs)]


def content_hash(*parts: str | bytes | np.ndarray) -> str:
    """16 hex digits of SHA-256 over `parts` in order: text as UTF-8, arrays as their C-order
    bytes in their own dtype (cast first where the hash must not depend on it).

    The project's one content hash: demo sets and trajectories here, config keys
    (bench.labelling.config_hash), learned-state cache keys (InfoCon's pretraining).
    """
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, str):
            h.update(p.encode())
        elif isinstance(p, bytes):
            h.update(p)
        else:
            h.update(np.ascontiguousarray(p).tobytes())
    return h.hexdigest()[:16]


def data_hash(trajs: list[Trajectory]) -> str:
    """Fingerprint of a demo set: seeds, shapes and the bytes of obs/actions."""
    parts: list[str | np.ndarray] = []
    for t in trajs:
        parts += [f"{t.task}:{t.seed}:{t.obs.shape}:{t.actions.shape}", t.obs, t.actions]
    return content_hash(*parts)


def select_obs(trajs: list[Trajectory], columns: np.ndarray, full_dim: int) -> list[Trajectory]:
    """The same trajectories with observation columns `columns` only (a view for learners).

    Demos on disk keep the full observation; this is how privileged entries are dropped
    (bench.tasks.Task.obs_index). `full_dim` is the width the task declares for them.
    """
    out = []
    for t in trajs:
        if t.obs.shape[1] != full_dim:
            raise BenchError(
                f"demo {t.seed} of {t.task}: {t.obs.shape[1]} observation dims, the task "
                f"registry declares {full_dim}; regenerate the demos (bench demos --force)"
            )
        out.append(dataclasses.replace(t, obs=np.ascontiguousarray(t.obs[:, columns])))
    return out


def traj_hash(seed: int, obs: np.ndarray, actions: np.ndarray, flags: dict[str, np.ndarray]) -> str:
    """Content hash of one demonstration: its seed, shapes and the bytes of obs, actions, flags.

    Computed on the full observation as stored (privileged columns included), so a file and a
    seed manifest (bench.manifest) can be compared trajectory by trajectory on any machine. The
    task name is left out: a ManiSkill file from elsewhere names it by env id.
    """
    obs, actions = np.asarray(obs, np.float32), np.asarray(actions, np.float32)
    parts: list[str | np.ndarray] = [f"{int(seed)}:{obs.shape}:{actions.shape}", obs, actions]
    for name in sorted(flags):
        parts += [name, np.asarray(flags[name], bool)]
    return content_hash(*parts)


def traj_hashes(trajs: list[Trajectory]) -> dict[int, str]:
    """seed -> traj_hash for every trajectory (load them with the full observation)."""
    return {t.seed: traj_hash(t.seed, t.obs, t.actions, t.flags) for t in trajs}


def set_hash(hashes: dict[int, str]) -> str:
    """Hash of a demo set from its per-trajectory hashes (order-free: sorted by seed)."""
    return content_hash("\n".join(f"{s}:{hashes[s]}" for s in sorted(hashes)))


def seed_ranges(seeds: list[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2,5,7-8': a seed list short enough for an MLflow tag."""
    out: list[str] = []
    for s in sorted(seeds):
        if out and s == int(out[-1].rsplit("-", 1)[-1]) + 1:
            out[-1] = f"{out[-1].split('-')[0]}-{s}"
        else:
            out.append(str(s))
    return ",".join(out)
