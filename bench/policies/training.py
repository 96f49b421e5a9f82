"""The training loop every policy shares: batches of windows -> loss -> AdamW, resumable.

    key_arr = check_data(trajs, keys, max_timestep)
    batcher = Batcher(WindowDataset(trajs, context, list(key_arr)), *state_stats(trajs, True), dev)
    torch.manual_seed(cfg.seed); model = MyNet(...).to(dev)      # the caller builds the model
    policy = fit_loop(model, loss, batcher, cfg, spec)           # spec: names, configs, policy

Random windows (bench.windows.WindowDataset; a one-step window for policies without history),
AdamW (0.9, 0.95) with weight decay on Linear weights only, linear warm-up from 0.1 x lr,
cosine to `min_lr_ratio` x lr, global grad-norm clipping. Checkpoints are written atomically
every `ckpt_every` iterations (and on Ctrl-C / SIGTERM) with everything needed to continue to
the same final weights (model, optimiser, both random generators, the loss accumulators):
`resume=True` picks the latest one up, and refuses one whose configs or data differ.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.errors import BenchError
from bench.io import atomic_path
from bench.optim import decay_groups, warmup_cosine
from bench.policies.config import FitConfig
from bench.progress import loss_postfix, progress_bar
from bench.types import Trajectory
from bench.windows import WindowDataset

STD_FLOOR = 1e-2  # smallest per-dimension scale used for state normalisation
OnCheckpoint = Callable[[int, Any], dict[str, float] | None]


def lr_at(it: int, cfg: FitConfig) -> float:
    """Learning rate of iteration `it` (0-based): bench.optim.warmup_cosine over `cfg.iters`."""
    return warmup_cosine(it, cfg.iters, cfg.lr, cfg.warmup_iters, cfg.min_lr_ratio)


def make_optimizer(
    model: torch.nn.Module, cfg: FitConfig, groups: list[dict[str, Any]] | None = None
) -> torch.optim.AdamW:
    """AdamW (0.9, 0.95) with weight decay on Linear weights only (bench.optim.decay_groups);
    `groups`: other parameters in the same groups (grouped training's stacked weights)."""
    groups = groups if groups is not None else decay_groups(model, cfg.weight_decay)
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


def check_data(
    trajs: Sequence[Trajectory], keys: Sequence[np.ndarray] | None, max_timestep: int | None
) -> np.ndarray:
    """Validated training data -> the (N, K) key-state index array (K = 0 without key states).

    `max_timestep`: the size of a policy's global position table (None: no positions).
    """
    if not trajs:
        raise BenchError("policy training needs at least one trajectory")
    if keys is not None and len(keys) != len(trajs):
        raise BenchError(f"{len(keys)} key-state arrays for {len(trajs)} trajectories")
    longest = max(t.num_obs for t in trajs)
    if max_timestep is not None and longest > max_timestep:
        raise BenchError(
            f"trajectory of {longest} observations exceeds max_timestep={max_timestep}"
        )
    if keys is None:
        return np.zeros((len(trajs), 0), np.int64)
    return np.stack([np.asarray(k, dtype=np.int64) for k in keys])  # (N, K)


def pick_device(device: str | None) -> torch.device:
    return torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))


class Batcher:
    """Random windows -> normalised tensors on the device, with a random history cut r.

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
        self.mean_np, self.std_np = mean, std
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
            "action_chunks": b["action_chunks"],  # (B, L, k, A) targets of chunking policies
            "chunk_mask": b["chunk_mask"],  # (B, L, k) entries with a real action
            "action_inputs": _noisy(b["actions"], self.action_noise, gen),  # (B, L, A) history
            "start": b["t"][:, 0],  # (B,) absolute step of the window's first state
            "t": b["t"],  # (B, L) absolute step of every state
            "r": r,
            "action_mask": b["chunk_mask"][:, :, 0],  # (B, L) steps with a real action
            "key_states": (b["key_states"] - self.mean) / self.std,  # (B, K, S)
            "key_index": b["key_index"],  # (B, K) observation index of each slot, -1 = absent
            "key_mask": b["key_mask"],  # (B, K)
        }
        return {k: v.to(self.device, non_blocking=True) for k, v in out.items()}


def _noisy(x: torch.Tensor, std: float, gen: torch.Generator) -> torch.Tensor:
    """x + N(0, std^2) noise drawn from `gen` (x itself when std is 0: no draw, same stream)."""
    if std <= 0:
        return x
    return x + std * torch.randn(x.shape, generator=gen, dtype=x.dtype)


def fingerprint(trajs: Sequence[Trajectory], key_arr: np.ndarray) -> str:
    """Hash of the training data (observations, actions, key states) a checkpoint belongs to."""
    h = hashlib.sha1(key_arr.tobytes())
    for t in trajs:
        h.update(np.ascontiguousarray(t.obs).tobytes())
        h.update(np.ascontiguousarray(t.actions).tobytes())
    return h.hexdigest()


@dataclass
class LoopSpec:
    """What `fit_loop` needs to know about the policy it trains.

    name: checkpoint file `<name>_last.pt`; label: the progress bar's; configs: everything a
    checkpoint must match to be resumed (model and train configs, the data fingerprint);
    loss_names: the metric names (`train/<name>`) of the loss function's outputs, total first;
    make_policy: the current model wrapped for rollouts (for `on_checkpoint` and the result).
    """

    name: str
    label: str
    configs: dict[str, Any]
    loss_names: tuple[str, ...]
    make_policy: Callable[[], Any]


@dataclass
class LoopState:
    """Everything a checkpoint must hold to continue a fit to the same final weights."""

    opt: torch.optim.Optimizer
    rng: np.random.Generator  # windows
    gen: torch.Generator  # history cut r, input noise
    acc: torch.Tensor  # (n_losses,) float64 running sums of the losses since the last log
    acc_n: int = 0
    it: int = 0


def save_checkpoint(
    path: Path,
    model: torch.nn.Module,
    st: LoopState,
    spec: LoopSpec,
    batcher: Batcher,
    rng_state: tuple[Any, torch.Tensor] | None = None,
) -> None:
    """Write the fit's state atomically; `rng_state` replaces the generators' current state
    (a checkpoint taken mid-iteration stores the state from before it)."""
    np_state, g_state = rng_state or (st.rng.bit_generator.state, st.gen.get_state())
    payload = {
        **spec.configs,
        "model": model.state_dict(),
        "optimizer": st.opt.state_dict(),
        "iter": st.it,
        "np_rng": np_state,
        "torch_gen": g_state,
        "acc": st.acc.cpu(),
        "acc_n": st.acc_n,
        "state_mean": batcher.mean_np,
        "state_std": batcher.std_np,
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: Path, model: torch.nn.Module, st: LoopState, spec: LoopSpec) -> None:
    """Restore `model` and `st` from `save_checkpoint`'s file; refuses one whose configs or
    data (spec.configs) differ from this fit's."""
    state = torch.load(path, map_location="cpu", weights_only=False)
    for k, v in spec.configs.items():
        if state.get(k) != v:
            raise BenchError(f"cannot resume from {path}: its {k} differs from this run's")
    model.load_state_dict(state["model"])
    st.opt.load_state_dict(state["optimizer"])
    st.rng.bit_generator.state = state["np_rng"]
    st.gen.set_state(state["torch_gen"])
    st.acc, st.acc_n, st.it = state["acc"].double(), state["acc_n"], state["iter"]


def train_step(
    model: torch.nn.Module,
    loss_fn: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, ...]],
    batcher: Batcher,
    cfg: FitConfig,
    st: LoopState,
) -> float:
    """One iteration at the schedule's learning rate (returned): batch, loss, clipped AdamW
    step; the losses are added to the running sums."""
    lr = lr_at(st.it, cfg)
    for g in st.opt.param_groups:
        g["lr"] = lr
    losses = loss_fn(batcher(cfg.batch_size, st.rng, st.gen))
    st.opt.zero_grad(set_to_none=True)
    losses[0].backward()
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    st.opt.step()
    st.it += 1
    st.acc += torch.stack(list(losses)).detach().double()
    st.acc_n += 1
    return lr


def fit_loop(
    model: torch.nn.Module,
    loss_fn: Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, ...]],
    batcher: Batcher,
    cfg: FitConfig,
    spec: LoopSpec,
    *,
    tracker: Any = None,
    run_id: str | None = None,
    ckpt_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
    on_checkpoint: OnCheckpoint | None = None,
) -> Any:
    """Train `model` for `cfg.iters` iterations of `loss_fn(batch) -> (total, *parts)`.

    Losses go to `tracker.log_metrics(run_id, {"train/<loss name>", "train/lr"}, step)` every
    `log_every` iterations (mean over the interval). `on_checkpoint(it, policy)` is called at
    every checkpoint iteration (learning curves: e.g. closed-loop success of the weights so
    far); metrics it returns are logged at `it`. Returns `spec.make_policy()` at the end.
    """
    dev = next(model.parameters()).device
    n_losses = len(spec.loss_names)
    st = LoopState(
        make_optimizer(model, cfg),
        np.random.default_rng(cfg.seed),
        torch.Generator().manual_seed(cfg.seed),
        torch.zeros(n_losses, dtype=torch.float64),
    )
    ckpt = Path(ckpt_dir) / f"{spec.name}_last.pt" if ckpt_dir else None
    if resume and ckpt is not None and ckpt.exists():
        load_checkpoint(ckpt, model, st, spec)

    def log(metrics: dict[str, float], step: int) -> None:
        if tracker is not None and run_id is not None:
            tracker.log_metrics(run_id, metrics, step=step)

    def checkpoint(rng_state: tuple[Any, torch.Tensor] | None = None) -> None:
        if ckpt is not None:
            save_checkpoint(ckpt, model, st, spec, batcher, rng_state)

    st.acc = st.acc.to(dev)
    bar = progress_bar(cfg.iters, spec.label, progress, initial=st.it)
    t0, it0 = time.perf_counter(), st.it
    model.train()
    snap = None
    try:
        while st.it < cfg.iters:
            snap = (st.rng.bit_generator.state, st.gen.get_state())  # for a mid-iteration save
            lr = train_step(model, loss_fn, batcher, cfg, st)
            snap = None
            if st.it % cfg.log_every == 0 or st.it == cfg.iters:
                m = dict(zip(spec.loss_names, (st.acc / st.acc_n).tolist(), strict=True))
                st.acc, st.acc_n = torch.zeros(n_losses, dtype=torch.float64, device=dev), 0
                bar.set_postfix(loss_postfix(m))  # before the update: its log line shows them
                log({f"train/{n}": v for n, v in m.items()} | {"train/lr": lr}, st.it)
            bar.update(1)
            if st.it % cfg.ckpt_every == 0 or st.it == cfg.iters:
                checkpoint()
                if on_checkpoint is not None:
                    extra = on_checkpoint(st.it, spec.make_policy())
                    model.train()
                    if extra:
                        log(extra, st.it)
    except KeyboardInterrupt:
        # The state after the last completed iteration (an interrupted one is redone on resume).
        checkpoint(snap)
        raise
    finally:
        bar.close()
    if st.it > it0:
        log(
            {"train/samples_per_s": (st.it - it0) * cfg.batch_size / (time.perf_counter() - t0)},
            st.it,
        )
    return spec.make_policy()
