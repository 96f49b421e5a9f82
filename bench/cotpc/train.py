"""The shared CoTPC trainer: demonstrations + key states -> Policy.

    policy = train(trajs, keys, CoTPCConfig(), TrainConfig(), tracker=t, run_id=rid, ckpt_dir=d)

Random 60-step windows (bench.windows.WindowDataset), AdamW (0.9, 0.95), linear warm-up from
0.1 x lr, cosine to `min_lr_ratio` x lr, global grad-norm clipping. Each window's query tokens
see the history up to a random valid state (the hybrid mask). Checkpoints are written atomically
every `ckpt_every` iterations (and on Ctrl-C / SIGTERM) with everything needed to continue to the
same final weights: `train(..., resume=True)` picks the latest one up.

Choices beside the public CoTPC code (each a TrainConfig field where it could matter):
  - states and key-state targets are z-scored with training-set statistics (saved in the
    Policy; `normalize_states=False` gives the code's raw states);
  - the action loss covers steps with a real action only (not padding, not the final
    observation, whose "action" is the zero fill);
  - gradients are clipped to norm `grad_clip` (1.0; the code does not clip; 0 turns it off);
  - weight decay (default 0, as the code) applies to Linear weights only.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from bench.cotpc.config import CoTPCConfig, TrainConfig
from bench.cotpc.model import CoTPC, cotpc_loss
from bench.cotpc.policy import Policy
from bench.errors import BenchError
from bench.types import Trajectory
from bench.windows import WindowDataset

CKPT_NAME = "cotpc_last.pt"
STD_FLOOR = 1e-2  # smallest per-dimension scale used for state normalisation


def lr_at(it: int, cfg: TrainConfig) -> float:
    """Learning rate of iteration `it` (0-based): linear warm-up from 0.1 x lr, then cosine."""
    if it < cfg.warmup_iters:
        return cfg.lr * (0.1 + 0.9 * it / cfg.warmup_iters)
    span = max(1, cfg.iters - cfg.warmup_iters)
    p = min(1.0, (it - cfg.warmup_iters) / span)
    lo = cfg.min_lr_ratio * cfg.lr
    return lo + 0.5 * (cfg.lr - lo) * (1.0 + math.cos(math.pi * p))


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW with weight decay on Linear weights only (not biases, LayerNorms, embeddings)."""
    decay = {id(m.weight) for m in model.modules() if isinstance(m, torch.nn.Linear)}
    params = list(model.parameters())
    groups = [
        {"params": [p for p in params if id(p) in decay], "weight_decay": cfg.weight_decay},
        {"params": [p for p in params if id(p) not in decay], "weight_decay": 0.0},
    ]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.95), fused=True)


def state_stats(trajs: Sequence[Trajectory], normalize: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and std of all training observations (identity when not normalising)."""
    s = trajs[0].obs.shape[1]
    if not normalize:
        return np.zeros(s, np.float32), np.ones(s, np.float32)
    obs = np.concatenate([t.obs for t in trajs]).astype(np.float64)  # (sum T+1, S)
    # A floor on the scale: near-constant dimensions are not blown up (an unseen seed may move
    # them by far more than their tiny training spread).
    std = np.maximum(obs.std(0), STD_FLOOR)
    return obs.mean(0).astype(np.float32), std.astype(np.float32)


class _Batcher:
    """Random windows -> normalised tensors on the device, with the random history cut r.

    `state_noise` / `action_noise` (stds, 0 = off) perturb the model's *inputs* only: the
    states and the action history it conditions on. Targets (the actions to predict, the
    key states) stay clean, so the model learns to map a perturbed state back onto the
    demonstration's action: a cheap stand-in for the states a closed-loop rollout drifts into.
    """

    def __init__(
        self,
        ds: WindowDataset,
        mean: np.ndarray,
        std: np.ndarray,
        device: torch.device,
        state_noise: float = 0.0,
        action_noise: float = 0.0,
    ):
        self.ds, self.device = ds, device
        self.mean, self.std = torch.from_numpy(mean), torch.from_numpy(std)
        self.state_noise, self.action_noise = state_noise, action_noise

    def __call__(
        self, batch_size: int, rng: np.random.Generator, gen: torch.Generator
    ) -> dict[str, torch.Tensor]:
        b = self.ds.batch(batch_size, rng)
        n_valid = b["mask"].sum(1)  # (B,) real steps in each window (>= 1)
        r = (torch.rand(batch_size, generator=gen) * n_valid).long()  # (B,) in [0, n_valid)
        states = (b["states"] - self.mean) / self.std  # (B, L, S) clean: key-state targets
        out = {
            "states": _noisy(states, self.state_noise, gen),  # (B, L, S) model input
            "actions": b["actions"],  # (B, L, A) targets
            "action_inputs": _noisy(b["actions"], self.action_noise, gen),  # (B, L, A) history
            "start": b["t"][:, 0],  # (B,) absolute step of the window's first state
            "r": r,
            "action_mask": b["t"] < (b["length"] - 1)[:, None],  # (B, L) steps with a real action
            "key_states": (b["key_states"] - self.mean) / self.std,  # (B, K, S)
            "key_mask": b["key_mask"],  # (B, K)
        }
        return {k: v.to(self.device, non_blocking=True) for k, v in out.items()}


def _noisy(x: torch.Tensor, std: float, gen: torch.Generator) -> torch.Tensor:
    """x + N(0, std^2) noise drawn from `gen` (x itself when std is 0: no draw, same stream)."""
    if std <= 0:
        return x
    return x + std * torch.randn(x.shape, generator=gen, dtype=x.dtype)


def _fingerprint(trajs: Sequence[Trajectory], key_arr: np.ndarray) -> str:
    """Hash of the training data (observations, actions, key states) a checkpoint belongs to."""
    h = hashlib.sha1(key_arr.tobytes())
    for t in trajs:
        h.update(np.ascontiguousarray(t.obs).tobytes())
        h.update(np.ascontiguousarray(t.actions).tobytes())
    return h.hexdigest()


def _save_ckpt(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def train(
    trajs: Sequence[Trajectory],
    keys: Sequence[np.ndarray],
    model_cfg: CoTPCConfig,
    train_cfg: TrainConfig,
    *,
    tracker: Any = None,
    run_id: str | None = None,
    ckpt_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    device: str | None = None,
    obs_index: np.ndarray | None = None,
    on_checkpoint: Callable[[int, Policy], dict[str, float] | None] | None = None,
) -> Policy:
    """Train CoTPC on `trajs` with one (K,) key-state index array per trajectory (-1 = absent).

    `model_cfg`'s state_dim, action_dim and num_slots are filled from the data. Losses go to
    `tracker.log_metrics(run_id, {"train/loss", "train/action_loss", "train/key_loss",
    "train/lr"}, step)` every `log_every` iterations (mean over the interval). `obs_index`:
    the environment-observation columns `trajs` hold (None = all), kept in the Policy.
    `on_checkpoint(it, policy)` is called at every checkpoint iteration (learning curves:
    e.g. closed-loop success of the weights so far); metrics it returns are logged at `it`.
    """
    if not trajs:
        raise BenchError("CoTPC training needs at least one trajectory")
    if len(keys) != len(trajs):
        raise BenchError(f"{len(keys)} key-state arrays for {len(trajs)} trajectories")
    key_arr = np.stack([np.asarray(k, dtype=np.int64) for k in keys])  # (N, K)
    longest = max(t.num_obs for t in trajs)
    if longest > model_cfg.max_timestep:
        raise BenchError(
            f"trajectory of {longest} observations exceeds max_timestep={model_cfg.max_timestep}"
        )
    mcfg = dataclasses.replace(
        model_cfg,
        state_dim=trajs[0].obs.shape[1],
        action_dim=trajs[0].actions.shape[1],
        num_slots=key_arr.shape[1],
    )
    tcfg = train_cfg
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    mean, std = state_stats(trajs, tcfg.normalize_states)
    batcher = _Batcher(
        WindowDataset(trajs, mcfg.context, list(key_arr)),
        mean,
        std,
        dev,
        tcfg.state_noise,
        tcfg.action_noise,
    )

    torch.manual_seed(tcfg.seed)
    model = CoTPC(mcfg).to(dev)
    opt = make_optimizer(model, tcfg)
    rng = np.random.default_rng(tcfg.seed)  # windows
    gen = torch.Generator().manual_seed(tcfg.seed)  # history cut r
    acc = torch.zeros(3, dtype=torch.float64)  # running sums of loss, action loss, key loss
    acc_n, it = 0, 0

    ckpt = Path(ckpt_dir) / CKPT_NAME if ckpt_dir else None
    configs = {
        "model_config": dataclasses.asdict(mcfg),
        "train_config": dataclasses.asdict(tcfg),
        "data": _fingerprint(trajs, key_arr),
    }
    if resume and ckpt is not None and ckpt.exists():
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        for k, v in configs.items():
            if state.get(k) != v:
                raise BenchError(f"cannot resume from {ckpt}: its {k} differs from this run's")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        rng.bit_generator.state = state["np_rng"]
        gen.set_state(state["torch_gen"])
        acc, acc_n, it = state["acc"].double(), state["acc_n"], state["iter"]
        mean, std = state["state_mean"], state["state_std"]

    def checkpoint(rng_state: tuple[Any, torch.Tensor] | None = None) -> None:
        if ckpt is None:
            return
        np_state, g_state = rng_state or (rng.bit_generator.state, gen.get_state())
        payload = {
            **configs,
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "iter": it,
            "np_rng": np_state,
            "torch_gen": g_state,
            "acc": acc.cpu(),
            "acc_n": acc_n,
            "state_mean": mean,
            "state_std": std,
        }
        _save_ckpt(ckpt, payload)

    acc = acc.to(dev)
    bar = tqdm(
        total=tcfg.iters,
        initial=it,
        disable=not progress,
        desc="CoTPC",
        unit="it",
        dynamic_ncols=True,
    )
    t0, it0 = time.perf_counter(), it
    model.train()
    snap = None
    try:
        while it < tcfg.iters:
            snap = (rng.bit_generator.state, gen.get_state())  # for a checkpoint mid-iteration
            lr = lr_at(it, tcfg)
            for g in opt.param_groups:
                g["lr"] = lr
            b = batcher(tcfg.batch_size, rng, gen)
            act, key = model(b["states"], b["action_inputs"], b["start"], b["r"])
            loss, a_loss, k_loss = cotpc_loss(
                act,
                key,
                b["actions"],
                b["action_mask"],
                b["key_states"],
                b["key_mask"],
                tcfg.key_loss_weight,
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if tcfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.grad_clip)
            opt.step()
            it += 1
            snap = None
            acc += torch.stack([loss, a_loss, k_loss]).detach().double()
            acc_n += 1
            bar.update(1)
            if it % tcfg.log_every == 0 or it == tcfg.iters:
                m = (acc / acc_n).tolist()
                acc, acc_n = torch.zeros(3, dtype=torch.float64, device=dev), 0
                bar.set_postfix(loss=f"{m[0]:.4f}", act=f"{m[1]:.4f}", key=f"{m[2]:.4f}")
                metrics = {
                    "train/loss": m[0],
                    "train/action_loss": m[1],
                    "train/key_loss": m[2],
                    "train/lr": lr,
                }
                if tracker is not None and run_id is not None:
                    tracker.log_metrics(run_id, metrics, step=it)
            if it % tcfg.ckpt_every == 0 or it == tcfg.iters:
                checkpoint()
                if on_checkpoint is not None:
                    extra = on_checkpoint(it, Policy(model, mean, std, obs_index=obs_index))
                    model.train()
                    if extra and tracker is not None and run_id is not None:
                        tracker.log_metrics(run_id, extra, step=it)
    except KeyboardInterrupt:
        # The state after the last completed iteration (an interrupted one is redone on resume).
        checkpoint(snap)
        raise
    finally:
        bar.close()
    dt = time.perf_counter() - t0
    if tracker is not None and run_id is not None and it > it0:
        tracker.log_metrics(
            run_id, {"train/samples_per_s": (it - it0) * tcfg.batch_size / dt}, step=it
        )
    return Policy(model, mean, std, obs_index=obs_index)
