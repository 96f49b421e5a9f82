"""Grouped CoTPC training: M fits of one model shape in lockstep, as one batched computation.

    policies = train_group([Member(trajs, keys_a, TrainConfig(seed=0)),
                            Member(trajs, keys_b, TrainConfig(seed=1))], CoTPCConfig(...))

Each member is the fit `bench.policies.cotpc.train.train` would run alone (`setup`: the same
seeded initialisation, batcher, data fingerprint and loop spec): its own window sampling, history
cuts and input noise (its own numpy and torch generators), its own AdamW moments, its own
global grad-norm clipping, its own tracker run, checkpoint file and `on_checkpoint`. The
weights of the M models are stacked (leading axis M) and one `torch.func.vmap` of the model's
functional call computes every member's loss on its own batch; the sum's backward gives each
member exactly its own gradient (the members share no parameter). AdamW is elementwise, so
one optimiser over the stacked weights is M optimisers.

Equal to training alone up to floating-point rounding (batched matmuls sum in another order):
tests/test_cotpc_group.py bounds the difference. Members must share the model config and the
train config except `seed` (one learning-rate schedule); their data may differ (e.g. key
states of several labellers with the same number of slots).

Checkpoints are the solo trainer's files (`<ckpt_dir>/cotpc_last.pt`, bench.policies.training
.save_checkpoint), so a member resumes alone or in a group; members whose checkpoints stand at
different iterations are run as separate lockstep groups, one after another.

Not used by `bench reproduce`: on this project's 2-core CPU a group is no faster than its
members one after another in the same 1-thread process (`bench perf group --iters 10
--repeats 2`, shared machine: grouped / split = 0.95, 0.92, 0.71, 0.93 policies per wall-second
for M = 1, 3, 7, 21; one thread, `cpu` shape, near-idle machine: 742 windows/s for a group of 3
and 662 for 7 against 931 for one model at batch 64). Even one model at batch 64 x M gains
nothing at one thread (713 windows/s at batch 192, 935 at 448), so no batched arrangement can
beat two 1-thread processes here; a GPU, or CPUs with more cores per process, may differ.
"""

from __future__ import annotations

import copy
import dataclasses
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.func import functional_call, vmap

from bench.errors import BenchError
from bench.optim import decay_groups
from bench.policies.cotpc.config import CoTPCConfig, TrainConfig
from bench.policies.cotpc.inference import Policy
from bench.policies.cotpc.train import Setup, batch_loss, setup
from bench.policies.training import (
    LoopState,
    OnCheckpoint,
    load_checkpoint,
    lr_at,
    make_optimizer,
    save_checkpoint,
)
from bench.progress import loss_postfix, progress_bar
from bench.types import Trajectory

# vmap runs scaled_dot_product_attention member by member (no batching rule on CPU in torch 2.x)
# and says so on every process's first step; the cost is in the measurements of bench/perf.py.
warnings.filterwarnings("ignore", message="There is a performance drop because we have not yet")


@dataclass
class Member:
    """One fit of a group: what `bench.policies.cotpc.train.train` takes besides the model
    config."""

    trajs: Sequence[Trajectory]
    keys: Sequence[np.ndarray]
    train: TrainConfig
    tracker: Any = None
    run_id: str | None = None
    ckpt_dir: str | Path | None = None
    obs_index: np.ndarray | None = None
    on_checkpoint: OnCheckpoint | None = None

    @property
    def ckpt(self) -> Path | None:
        return Path(self.ckpt_dir) / "cotpc_last.pt" if self.ckpt_dir else None


def clip_grad_norms_(grads: Sequence[torch.Tensor], max_norm: float) -> torch.Tensor:
    """torch.nn.utils.clip_grad_norm_ for each member (axis 0 of every (M, ...) gradient):
    member m's gradients are scaled by min(1, max_norm / (norm_m + 1e-6)), norm_m the global
    norm of its gradients. Returns the (M,) norms before clipping."""
    M = grads[0].shape[0]
    per = torch.stack([torch.linalg.vector_norm(g.reshape(M, -1), dim=1) for g in grads])  # (P, M)
    norms = torch.linalg.vector_norm(per, dim=0)  # (M,)
    coef = (max_norm / (norms + 1e-6)).clamp(max=1.0)  # (M,)
    for g in grads:
        g.mul_(coef.view(M, *[1] * (g.dim() - 1)))
    return norms


def _stack_opt_state(sds: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """M solo AdamW state dicts (same parameter layout, same step) -> the stacked one's."""
    state = {
        k: {
            n: v if n == "step" else torch.stack([sd["state"][k][n] for sd in sds])
            for n, v in s.items()
        }
        for k, s in sds[0]["state"].items()
    }
    return {"state": state, "param_groups": sds[0]["param_groups"]}


def _member_opt_state(sd: dict[str, Any], i: int) -> dict[str, Any]:
    """The stacked AdamW state dict -> member i's solo one."""
    state = {
        k: {n: v if n == "step" else v[i].clone() for n, v in s.items()}
        for k, s in sd["state"].items()
    }
    return {"state": state, "param_groups": sd["param_groups"]}


def _for_each(n: int, fn: Callable[[int], None]) -> None:
    """fn(0) .. fn(n - 1); a KeyboardInterrupt in one is raised again after all the others ran
    (an interrupted member does not cost the others their log line or checkpoint)."""
    interrupted: KeyboardInterrupt | None = None
    for i in range(n):
        try:
            fn(i)
        except KeyboardInterrupt as e:
            interrupted = interrupted or e
    if interrupted is not None:
        raise interrupted


class _Lockstep:
    """Members at the same iteration, their weights stacked and stepped together."""

    def __init__(self, setups: list[Setup], states: list[LoopState], members: list[Member]):
        self.setups, self.states, self.members = setups, states, members
        ref, self.cfg = setups[0].model, setups[0].cfg
        self.params = {
            n: torch.stack([s.model.get_parameter(n).detach() for s in setups]).requires_grad_()
            for n, _ in ref.named_parameters()
        }  # name -> (M, ...)
        name = {id(p): n for n, p in ref.named_parameters()}
        groups = [
            {**g, "params": [self.params[name[id(p)]] for p in g["params"]]}
            for g in decay_groups(ref, self.cfg.weight_decay)
        ]
        self.opt = make_optimizer(ref, self.cfg, groups)
        if states[0].it > 0:
            self.opt.load_state_dict(_stack_opt_state([st.opt.state_dict() for st in states]))
        self.base = copy.deepcopy(ref).to("meta")  # the module structure, weights from params
        self.loss = vmap(self._loss)

    def _loss(self, params: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> Any:
        def net(*args: torch.Tensor) -> Any:
            return functional_call(self.base, params, args)

        return batch_loss(net, b, self.cfg.key_loss_weight)

    def step(self) -> float:
        """One iteration for every member (train_step's, batched); the learning rate."""
        cfg = self.cfg
        lr = lr_at(self.states[0].it, cfg)
        for g in self.opt.param_groups:
            g["lr"] = lr
        bs = [
            s.batcher(cfg.batch_size, st.rng, st.gen)
            for s, st in zip(self.setups, self.states, strict=True)
        ]
        batch = {k: torch.stack([b[k] for b in bs]) for k in bs[0]}  # (M, B, ...)
        losses = torch.stack(self.loss(self.params, batch), dim=1)  # (M, n_losses)
        self.opt.zero_grad(set_to_none=True)
        losses[:, 0].sum().backward()  # member m's gradient is its own loss's
        if cfg.grad_clip > 0:
            clip_grad_norms_([p.grad for p in self.params.values()], cfg.grad_clip)  # type: ignore[misc]
        self.opt.step()
        for st, row in zip(self.states, losses.detach().double(), strict=True):
            st.it += 1
            st.acc += row
            st.acc_n += 1
        return lr

    def sync(self, i: int) -> None:
        """Copy member i's weights and AdamW state into its own model and optimiser."""
        with torch.no_grad():
            for n, p in self.setups[i].model.named_parameters():
                p.copy_(self.params[n][i])
        self.states[i].opt.load_state_dict(_member_opt_state(self.opt.state_dict(), i))

    def checkpoint(self, i: int, rng_state: Any = None) -> None:
        self.sync(i)
        path, s = self.members[i].ckpt, self.setups[i]
        if path is not None:
            save_checkpoint(path, s.model, self.states[i], s.spec, s.batcher, rng_state)

    def log(self, i: int, metrics: dict[str, float], step: int) -> None:
        m = self.members[i]
        if m.tracker is not None and m.run_id is not None:
            m.tracker.log_metrics(m.run_id, metrics, step=step)

    def run(self, progress: bool) -> None:
        cfg, states, M = self.cfg, self.states, len(self.states)
        bar = progress_bar(cfg.iters, f"CoTPC x{M}", progress, initial=states[0].it)
        t0, it0 = time.perf_counter(), states[0].it
        snaps = None
        try:
            while states[0].it < cfg.iters:
                snaps = [(st.rng.bit_generator.state, st.gen.get_state()) for st in states]
                lr = self.step()
                snaps = None
                bar.update(1)
                it = states[0].it
                if it % cfg.log_every == 0 or it == cfg.iters:
                    bar.set_postfix(loss_postfix(self._log_interval(lr)))
                if it % cfg.ckpt_every == 0 or it == cfg.iters:
                    _for_each(M, lambda i: self._checkpoint_hook(i, states[i].it))
        except KeyboardInterrupt:
            # The state after the last completed iteration (an interrupted one is redone on resume).
            for i in range(M):
                self.checkpoint(i, snaps[i] if snaps else None)
            raise
        finally:
            bar.close()
        for i in range(M):
            self.sync(i)
        if states[0].it > it0:
            rate = (states[0].it - it0) * cfg.batch_size / (time.perf_counter() - t0)
            for i in range(M):
                self.log(i, {"train/samples_per_s": rate}, states[0].it)

    def _log_interval(self, lr: float) -> dict[str, float]:
        """Log every member's mean losses since the last log (fit_loop's line); member 0's."""
        names, states = self.setups[0].spec.loss_names, self.states
        ms = [dict(zip(names, (st.acc / st.acc_n).tolist(), strict=True)) for st in states]
        for st in states:
            st.acc, st.acc_n = torch.zeros_like(st.acc), 0
        metrics = [{f"train/{n}": v for n, v in m.items()} | {"train/lr": lr} for m in ms]
        _for_each(len(states), lambda i: self.log(i, metrics[i], states[i].it))
        return ms[0]

    def _checkpoint_hook(self, i: int, it: int) -> None:
        self.checkpoint(i)
        hook = self.members[i].on_checkpoint
        if hook is not None:
            extra = hook(it, self.setups[i].spec.make_policy())
            self.setups[i].model.train()
            if extra:
                self.log(i, extra, it)


def _shared_recipe(s: Setup) -> tuple[Any, ...]:
    """What lockstep members must share: the model config and the train config but its seed."""
    return (s.spec.configs["model_config"], dataclasses.replace(s.cfg, seed=0))


def train_group(
    members: Sequence[Member],
    model_cfg: CoTPCConfig,
    *,
    resume: bool = False,
    progress: bool = True,
    device: str | None = None,
) -> list[Policy]:
    """Train every member as `bench.policies.cotpc.train.train(m.trajs, m.keys, model_cfg,
    m.train, ...)` would alone, in lockstep; one Policy per member, in order. `resume=True`
    continues each member from its checkpoint (members at different iterations run as separate
    lockstep groups, one after another)."""
    if not members:
        raise BenchError("a training group needs at least one member")
    setups = [
        setup(m.trajs, m.keys, model_cfg, m.train, device=device, obs_index=m.obs_index)
        for m in members
    ]
    recipes = {repr(_shared_recipe(s)) for s in setups}
    if len(recipes) > 1:
        raise BenchError(
            "grouped CoTPC members must share the model shape (e.g. the number of key-state "
            "slots) and every train setting but the seed"
        )
    if any(True for _ in setups[0].model.buffers()):
        raise BenchError("grouped training stacks parameters only; this model has buffers")
    states = []
    for m, s in zip(members, setups, strict=True):
        seed = s.cfg.seed
        st = LoopState(
            make_optimizer(s.model, s.cfg),
            np.random.default_rng(seed),
            torch.Generator().manual_seed(seed),
            torch.zeros(len(s.spec.loss_names), dtype=torch.float64),
        )
        if resume and m.ckpt is not None and m.ckpt.exists():
            load_checkpoint(m.ckpt, s.model, st, s.spec)
        dev = next(s.model.parameters()).device
        st.acc = st.acc.to(dev)
        s.model.train()
        states.append(st)
    for it in sorted({st.it for st in states}):
        idx = [i for i, st in enumerate(states) if st.it == it]
        _Lockstep(
            [setups[i] for i in idx], [states[i] for i in idx], [members[i] for i in idx]
        ).run(progress)
    return [s.spec.make_policy() for s in setups]
