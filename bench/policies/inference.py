"""Trained networks wrapped for evaluation: batched over environments, saved with what they need.

    policy = WindowPolicy subclass (model, state_mean, state_std, obs_index=...)   # or .load(path)
    policy.reset(num_envs)
    for t in range(horizon):
        actions = policy.act(obs)      # obs (B, S_env) -> actions (B, A) in [-1, 1]

`StatePolicy` holds what every policy shares: the observation columns the model reads
(`obs_index`: the task's privileged entries are dropped here, so the evaluator hands every
policy the full observation), the training-set state normalisation, the inference device and
precision, and save/load (weights, model config and normalisation in one file, atomically).

`WindowPolicy` adds per-environment history for sequence models (CoTPC, DT): each
environment's last `context` observations and executed actions are kept with the absolute step
of the first one, so the model sees exactly the window layout it was trained on. Its model
implements `act(states, actions, start, r) -> (B, A)`: the action at state r of each window;
a subclass that executes something else (CoTPC's temporal ensemble of action chunks) overrides
the hook `_decide`, which both the lockstep and the general path call.
"""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from bench.errors import BenchError
from bench.io import atomic_path


class StatePolicy:
    """Base of the trained policies: observation selection, normalisation, persistence.

    dtype: inference precision, float32 by default (as trained); "bfloat16" runs a bf16 copy of
    the weights (actions differ by bf16 rounding). Saved weights are always float32.
    Subclasses name their network (`model_cls`, `config_cls`) and `kind` (the policy's registry
    name, saved in the file so that a file is never loaded as another policy).
    """

    kind: ClassVar[str]
    model_cls: ClassVar[type[torch.nn.Module]]
    config_cls: ClassVar[type]

    def __init__(
        self,
        model: torch.nn.Module,
        state_mean: np.ndarray,
        state_std: np.ndarray,
        device: str | None = None,
        dtype: str | torch.dtype | None = None,
        obs_index: np.ndarray | None = None,
    ):
        self.config: Any = model.config
        self.obs_index = None if obs_index is None else np.asarray(obs_index, np.int64)
        self.device = torch.device(device) if device else next(model.parameters()).device
        self.dtype = getattr(torch, dtype) if isinstance(dtype, str) else (dtype or torch.float32)
        if self.dtype != torch.float32:
            model = copy.deepcopy(model).to(self.dtype)
        self.model: Any = model.to(self.device).eval()  # a policy's network: its own methods
        self.state_mean = np.asarray(state_mean, np.float32)  # (S,)
        self.state_std = np.asarray(state_std, np.float32)  # (S,)
        self._mean = torch.as_tensor(self.state_mean, device=self.device)
        self._std = torch.as_tensor(self.state_std, device=self.device)
        self.reset(1)

    # -- persistence ----------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write weights, model config and state normalisation atomically (temp file + rename)."""
        path = Path(path)
        state = {k: v.detach().cpu().float() for k, v in self.model.state_dict().items()}
        blob = {
            "policy": self.kind,
            "model_config": dataclasses.asdict(self.config),
            "model": state,
            "state_mean": self.state_mean,
            "state_std": self.state_std,
            "obs_index": self.obs_index,
        }
        with atomic_path(path) as tmp:
            torch.save(blob, tmp)
        return path

    @classmethod
    def load(
        cls, path: str | Path, device: str | None = None, dtype: str | torch.dtype | None = None
    ) -> Any:
        blob = torch.load(path, map_location="cpu", weights_only=False)
        kind = blob.get("policy", "cotpc")  # files written before the registry hold CoTPC
        if kind != cls.kind:
            raise BenchError(f"{path} holds a {kind!r} policy, not {cls.kind!r}")
        model = cls.model_cls(cls.config_cls(**blob["model_config"]))
        model.load_state_dict(blob["model"])
        return cls(
            model,
            blob["state_mean"],
            blob["state_std"],
            device=device or "cpu",
            dtype=dtype,
            obs_index=blob.get("obs_index"),
        )

    # -- rollout --------------------------------------------------------------------------
    def reset(self, num_envs: int) -> None:
        """Start `num_envs` new episodes."""
        self.num_envs = num_envs

    def reset_envs(self, env_ids: np.ndarray | list[int]) -> None:
        """Start new episodes in some environments only (stateless policies: nothing to do)."""

    def act(self, obs: np.ndarray | torch.Tensor) -> np.ndarray:
        raise NotImplementedError

    def _states(self, obs: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(B, S_env) observations -> (B, S) normalised model states in the inference dtype.

        S_env is the environment's full observation when `obs_index` is set, else the model's.
        """
        if isinstance(obs, torch.Tensor):  # e.g. a GPU-simulated batch of environments
            obs_t = obs.to(self.device, torch.float32)
        else:
            obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        if self.obs_index is not None:
            if obs_t.ndim != 2 or obs_t.shape[1] <= int(self.obs_index.max()):
                raise ValueError(
                    f"obs shape {tuple(obs_t.shape)}: this policy reads columns up to "
                    f"{int(self.obs_index.max())} of the environment's full observation"
                )
            obs_t = obs_t[:, torch.as_tensor(self.obs_index, device=self.device)]
        if obs_t.shape != (self.num_envs, self.config.state_dim):
            raise ValueError(
                f"obs shape {tuple(obs_t.shape)} != (num_envs, state_dim) = {(self.num_envs, self.config.state_dim)}"
            )
        return ((obs_t - self._mean) / self._std).to(self.dtype)


class WindowPolicy(StatePolicy):
    """Batched inference of a windowed sequence model with per-environment history."""

    def reset(self, num_envs: int) -> None:
        """Forget every environment's history; the next `act` sees step 0 of `num_envs` episodes."""
        cfg, dev = self.config, self.device
        self.num_envs = num_envs
        dt = self.dtype
        self._hist_s = torch.zeros(num_envs, cfg.context, cfg.state_dim, device=dev, dtype=dt)
        self._hist_a = torch.zeros(num_envs, cfg.context, cfg.action_dim, device=dev, dtype=dt)
        self._count = torch.zeros(num_envs, dtype=torch.long, device=dev)  # valid steps in window
        self._start = torch.zeros(num_envs, dtype=torch.long, device=dev)  # abs step of slot 0
        self._lockstep: int | None = 0  # the count every env shares, None once they differ
        self._rows = torch.arange(num_envs, device=dev)
        self._r = [
            torch.full((num_envs,), i, dtype=torch.long, device=dev) for i in range(cfg.context)
        ]

    def reset_envs(self, env_ids: np.ndarray | list[int]) -> None:
        """Start new episodes in some environments only (the others keep their history)."""
        ids = torch.as_tensor(np.asarray(env_ids, dtype=np.int64), device=self.device)
        self._hist_s[ids] = 0.0
        self._hist_a[ids] = 0.0
        self._count[ids] = 0
        self._start[ids] = 0
        self._lockstep = None

    def _decide(
        self, states: torch.Tensor, actions: torch.Tensor, start: torch.Tensor, r: torch.Tensor
    ) -> torch.Tensor:
        """The (B, A) action every environment executes now, before clipping: the model's
        action at state r of each window (B, n, S), (B, n, A). Called once per `act`."""
        return self.model.act(states, actions, start, r)

    @torch.inference_mode()
    def act(self, obs: np.ndarray | torch.Tensor) -> np.ndarray:
        """(B, S) current observations -> (B, A) actions clipped to [-1, 1]; one forward pass.

        Environments started together (`reset`, no `reset_envs` since) share one window length
        and take a path with fewer tensor ops (the evaluator's case; same actions, tested).
        """
        states = self._states(obs)  # (B, S)
        if self._lockstep is not None:
            return self._act_lockstep(states)
        full = self._count == self.config.context  # windows that slide by one step
        if bool(full.any()):
            self._hist_s[full] = torch.roll(self._hist_s[full], -1, dims=1)
            self._hist_a[full] = torch.roll(self._hist_a[full], -1, dims=1)
            self._count[full] -= 1
            self._start[full] += 1
        b = self._rows
        r = self._count.clone()  # index of the current state in each window, (B,)
        self._hist_s[b, r] = states
        self._hist_a[b, r] = 0.0  # unknown yet
        n = int(r.max()) + 1  # longest window in the batch; shorter ones are right-padded
        a = self._decide(self._hist_s[:, :n], self._hist_a[:, :n], self._start, r).clamp_(-1.0, 1.0)
        self._hist_a[b, r] = a  # history holds the executed (clipped) action
        self._count += 1
        return a.float().cpu().numpy()

    def _act_lockstep(self, states: torch.Tensor) -> np.ndarray:
        """`act` when every window holds the same number of steps, `self._lockstep`."""
        c = self._lockstep
        assert c is not None
        hs, ha = self._hist_s, self._hist_a
        if c == self.config.context:  # every window slides by one step
            hs[:, :-1] = hs[:, 1:].clone()
            ha[:, :-1] = ha[:, 1:].clone()
            self._start += 1
            c -= 1
        hs[:, c] = states
        ha[:, c] = 0.0  # unknown yet
        a = self._decide(hs[:, : c + 1], ha[:, : c + 1], self._start, self._r[c]).clamp_(-1.0, 1.0)
        ha[:, c] = a  # history holds the executed (clipped) action
        self._count.fill_(c + 1)
        self._lockstep = c + 1
        return a.float().cpu().numpy()
