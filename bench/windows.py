"""Windowed training data for the policies (CoTPC, DT, BC: one-step windows) and InfoCon.

All trajectories are padded once into dense arrays, so a batch of random 60-step windows is a
few fancy-indexing operations (no per-sample Python), which keeps the CPU trainers fed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from bench.types import Trajectory


class WindowDataset(torch.utils.data.Dataset):
    """Random fixed-length windows over a set of trajectories.

    Each item (and each row of `batch`) holds, for a window of L steps starting at `start`:
      states   (L, S) float32   obs[start : start+L]  (zero-padded past the end)
      actions  (L, A) float32   actions[start : start+L] (the action after the last obs is zero)
      t        (L,)   int64     absolute step index of each token
      mask     (L,)   bool      True for real steps, False for padding
      action_chunks (L, k, A) float32  the trajectory's next k actions from each step:
                                       actions[start+i : start+i+k] for step i (past the
                                       window's end; zero past the trajectory's last action)
      chunk_mask    (L, k)    bool     True where that action is real (step + offset < T);
                                       column 0 marks the steps with a real action
      length   ()     int64     number of observations T+1 of the source trajectory
      traj     ()     int64     index of the source trajectory
    and, when `keys` are given (one (K,) int array per trajectory, -1 = absent):
      key_states (K, S) float32 obs at each key index (zeros where absent)
      key_index  (K,)   int64   the key indices themselves (-1 = absent)
      key_mask   (K,)   bool
    """

    def __init__(
        self,
        trajs: Sequence[Trajectory],
        context: int = 60,
        keys: Sequence[np.ndarray] | None = None,
        samples_per_epoch: int | None = None,
        *,
        chunk: int = 1,
    ):
        """`chunk`: k, the future actions per step in `action_chunks` (CoTPC's action_chunk)."""
        if not trajs:
            raise ValueError("WindowDataset needs at least one trajectory")
        self.context, self.chunk = context, chunk
        n = len(trajs)
        self.lengths = np.array([t.num_obs for t in trajs], dtype=np.int64)  # T+1
        tmax = int(self.lengths.max())
        s_dim, a_dim = trajs[0].obs.shape[1], trajs[0].actions.shape[1]
        pad = tmax + context + chunk - 1  # room for the last window's last chunk
        self.states = np.zeros((n, pad, s_dim), np.float32)  # (N, Tmax+L+k-1, S)
        self.actions = np.zeros((n, pad, a_dim), np.float32)  # (N, Tmax+L+k-1, A)
        for i, tr in enumerate(trajs):
            self.states[i, : tr.num_obs] = tr.obs
            self.actions[i, : tr.num_steps] = tr.actions
        self.keys = None
        if keys is not None:
            k = np.stack([np.asarray(x, dtype=np.int64) for x in keys])  # (N, K)
            self.keys = k
            self.key_states = self.states[np.arange(n)[:, None], np.clip(k, 0, None)]  # (N, K, S)
            self.key_states[k < 0] = 0.0
        self.samples_per_epoch = samples_per_epoch or n
        self.state_dim, self.action_dim = s_dim, a_dim

    def __len__(self) -> int:
        return self.samples_per_epoch

    def _gather(self, traj: np.ndarray, start: np.ndarray) -> dict[str, torch.Tensor]:
        steps = start[:, None] + np.arange(self.context)[None, :]  # (B, L)
        ahead = steps[:, :, None] + np.arange(self.chunk)  # (B, L, k) step of each chunk entry
        out = {
            "states": torch.from_numpy(self.states[traj[:, None], steps]),
            "actions": torch.from_numpy(self.actions[traj[:, None], steps]),
            "t": torch.from_numpy(steps),
            "mask": torch.from_numpy(steps < self.lengths[traj][:, None]),
            "action_chunks": torch.from_numpy(self.actions[traj[:, None, None], ahead]),
            "chunk_mask": torch.from_numpy(ahead < self.lengths[traj][:, None, None] - 1),
            "length": torch.from_numpy(self.lengths[traj]),
            "traj": torch.from_numpy(traj),
        }
        if self.keys is not None:
            out["key_states"] = torch.from_numpy(self.key_states[traj])
            out["key_index"] = torch.from_numpy(self.keys[traj])
            out["key_mask"] = torch.from_numpy(self.keys[traj] >= 0)
        return out

    def sample_starts(self, traj: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Uniform window start in [0, max(0, T+1-L)] per trajectory."""
        hi = np.maximum(self.lengths[traj] - self.context, 0) + 1
        return (rng.random(len(traj)) * hi).astype(np.int64)

    def batch(self, batch_size: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        traj = rng.integers(0, len(self.lengths), size=batch_size)
        return self._gather(traj, self.sample_starts(traj, rng))

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng()
        traj = np.array([i % len(self.lengths)])
        return {k: v[0] for k, v in self._gather(traj, self.sample_starts(traj, rng)).items()}
