"""InfoCon as a labeller: fit (pretrain + main phase), label, diagnostics, save/load.

One class, five registered names: the ablations, and `infocon_public` (the public code's
choices where ours differ, methods/infocon/config.py), are presets of `InfoConConfig`.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bench.data import content_hash
from bench.errors import BenchError
from bench.io import atomic_path
from bench.labelling import Labeller, config_hash, config_to_dict, register
from bench.metrics import his
from bench.nn import retained_freed_memory
from bench.optim import decay_groups, warmup_cosine
from bench.progress import FitLog
from bench.search_space import int_range, log_range, scale_range, uniform_range
from bench.types import Trajectory
from bench.windows import WindowDataset
from methods.infocon.config import BABY_NETWORKS, PRESETS, PRETRAIN_FIELDS, InfoConConfig
from methods.infocon.model import InfoCon


def data_fingerprint(trajs: Sequence[Trajectory]) -> str:
    """Content hash of the observations and actions (as float32) of a trajectory set: the
    pretraining cache key's data part (no seeds or shapes, so it differs from data_hash)."""
    return content_hash(*(np.asarray(a, np.float32) for tr in trajs for a in (tr.obs, tr.actions)))


def keys_from_concepts(concepts: np.ndarray, num_concepts: int) -> np.ndarray:
    """(N,) concept id per observation -> (K,) key state per concept id, -1 where unused.

    The key state of concept k is the last state of its last contiguous run (= its last
    occurrence); the final run therefore ends at the last observation.
    """
    keys = np.full(num_concepts, -1, dtype=np.int64)
    np.maximum.at(keys, np.asarray(concepts, dtype=np.int64), np.arange(len(concepts)))
    return keys


def _atomic_save(obj: Any, path: Path) -> None:
    with atomic_path(path) as tmp:
        torch.save(obj, tmp)


_SMALL = dict(n_embd=64, n_head=4, mlp_hidden=128, code_dim=128)


@register(
    "infocon",
    description="InfoCon: generative + discriminative concept discovery (ICLR 2024)",
    preset=PRESETS["infocon"],
)
@register(
    "infocon_generative_only",
    description="InfoCon ablation: no L_dis / L_a (generative side only)",
    preset=PRESETS["infocon_generative_only"],
    ablation_of="infocon",
)
@register(
    "infocon_discriminative_only",
    description="InfoCon ablation: no L_gen (discriminative side only)",
    preset=PRESETS["infocon_discriminative_only"],
    ablation_of="infocon",
)
@register(
    "infocon_no_pretrain",
    description="InfoCon ablation: no reconstruction pretraining",
    preset=PRESETS["infocon_no_pretrain"],
    ablation_of="infocon",
)
@register(
    "infocon_public",
    description="InfoCon with the public code's choices (ReLU 256-256 heads, no clipping, ...)",
    preset=PRESETS["infocon_public"],
    ablation_of="infocon",
    paper_row=False,  # not one of the paper's ablations: `bench reproduce` does not queue it
)
class InfoConLabeller(Labeller):
    """Key states = last state of each concept's last run; slot k = concept k (-1 if unused)."""

    Config = InfoConConfig
    profile_defaults = {
        "smoke": dict(
            **BABY_NETWORKS,
            pretrain_iters=20,
            iters=30,
            batch_size=16,
            warmup_iters=5,
            log_every=10,
            his_checkpoints=1,
            num_threads=1,
        ),
        # quick: ~6.3 TFLOP per fit (FlopCounterMode: 3.8 GFLOP/pretrain step, 7.1 GFLOP/main step
        # at batch 16): minutes on a CPU (the CHANGELOG has a measured wall time). Threads: torch's
        # (the machine's cores, or a sweep/reproduce worker's share of them); on PickCube's fit
        # two threads took 142 s where one took 204 s (CHANGELOG), with other floating-point
        # results, hence other labels.
        "quick": dict(
            **_SMALL,
            pretrain_iters=250,
            iters=750,
            batch_size=16,
            lr=5e-4,
            warmup_iters=50,
            log_every=50,
            his_checkpoints=3,
            num_threads=0,
        ),
        # cpu: twice the quick fit's samples (iterations; same batch), torch's thread count
        # (OMP_NUM_THREADS), since cpu runs may share the machine.
        "cpu": dict(
            **_SMALL,
            pretrain_iters=500,
            iters=1500,
            batch_size=16,
            lr=5e-4,
            warmup_iters=100,
            log_every=50,
            his_checkpoints=3,
            num_threads=0,
        ),
        "paper": dict(
            pretrain_iters=10_000, iters=1_600_000, batch_size=256, lr=1e-4, warmup_iters=1000
        ),
    }
    # What sweeps tune: λ, λ_rec, τ, K, A, c_ema, lr and the pretraining length, each range
    # centred on the paper's value (reports/reference/paper.md §1); a preset's fields are fixed.
    search_space = {
        "lam": log_range(1e-4, 1e-2, "λ (L_dis + L_ent weight): paper 1e-3"),
        "lam_rec": log_range(1e-2, 1.0, "λ_rec: paper 0.1"),
        "tau": log_range(0.03, 0.3, "τ (soft-assignment temperature): paper 0.1"),
        "num_concepts": int_range(4, 16, "K: paper 10 (5-8 activated, Table 5); GT has 2-3"),
        "time_amp": log_range(0.05, 0.5, "A of the spherical time embedding: paper 0.2"),
        "ema": uniform_range(0.8, 0.99, "c_ema (prototype EMA decay): paper 0.9"),
        "lr": log_range(3e-5, 1e-3, "paper 1e-4 at batch 256; the quick profile's model: 5e-4"),
        "pretrain_iters": scale_range(
            0.25, 4.0, "paper 10^4 L_rec warm-up steps; x the profile's own", key="pretrain_scale"
        ),
    }

    def __init__(self, config: InfoConConfig, task: Any = None):
        super().__init__(config, task)
        self.name = "infocon"
        self.model: InfoCon | None = None
        self.history: list[dict[str, float]] = []  # the last fit's logged metrics (FitLog's)

    @property
    def num_slots(self) -> int:
        """Slot k = concept k."""
        return int(self.config.num_concepts)

    # ---- training ---------------------------------------------------------------------------
    def fit(
        self, train: Sequence[Trajectory], tracker: Any = None, run_id: str | None = None
    ) -> None:
        cfg = self.config
        if not train:
            raise BenchError("infocon: fit needs at least one training trajectory")
        with _threads(cfg.num_threads), retained_freed_memory():
            torch.manual_seed(cfg.seed)
            ds = WindowDataset(train, context=cfg.context)
            self.model = InfoCon(cfg, ds.state_dim, ds.action_dim)
            log = self.fit_log(tracker, run_id)
            self.history = log.history
            if cfg.pretrain_iters:
                self._pretrain(ds, train, log)
            self._train_phase(
                ds, "main", cfg.iters, np.random.default_rng(cfg.seed + 1), log, train
            )

    def _pretrain(self, ds: WindowDataset, train: Sequence[Trajectory], log: FitLog) -> None:
        assert self.model is not None
        cfg = self.config
        key = config_hash(
            {f: v for f, v in config_to_dict(cfg).items() if f in PRETRAIN_FIELDS},
            data_fingerprint(train),
            ds.state_dim,
            ds.action_dim,
        )
        path = Path(self.cache_dir) / f"infocon_pretrain_{key}.pt" if self.cache_dir else None
        if path is not None and path.exists():
            self.model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
            log.tag("infocon/pretrain_reused", 1.0)
            return
        self._train_phase(
            ds, "pretrain", cfg.pretrain_iters, np.random.default_rng(cfg.seed), log, train
        )
        if path is not None:
            _atomic_save(self.model.state_dict(), path)

    def _train_phase(
        self,
        ds: WindowDataset,
        phase: str,
        iters: int,
        rng: np.random.Generator,
        log: FitLog,
        train: Sequence[Trajectory],
    ) -> None:
        """`iters` AdamW steps of phase "pretrain" or "main" (HIS checkpoints in the main one)."""
        assert self.model is not None
        cfg, model = self.config, self.model
        opt = torch.optim.AdamW(
            decay_groups(model, cfg.weight_decay), lr=cfg.lr, betas=(cfg.beta1, cfg.beta2)
        )
        his_at = (
            set(np.linspace(0, iters, cfg.his_checkpoints + 1, dtype=int)[1:].tolist())
            if phase == "main" and cfg.his_checkpoints
            else set()
        )
        offset = 0 if phase == "pretrain" else cfg.pretrain_iters
        model.train()
        t0 = time.perf_counter()
        with log.phase(phase, iters):
            for it in range(iters):
                progress = it / iters
                for g in opt.param_groups:
                    g["lr"] = phase_lr(cfg, phase, it, iters)
                batch = ds.batch(cfg.batch_size, rng)
                terms = model.losses(batch, progress, phase, step=it)
                loss = model.total(terms, progress, phase)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.grad_clip:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                opt.step()
                shown = None
                if (it + 1) % cfg.log_every == 0 or it + 1 == iters:
                    shown = {"loss": float(loss.detach())} | {
                        k: float(v.detach()) for k, v in terms.items()
                    }
                    rate = (it + 1) * cfg.batch_size / (time.perf_counter() - t0)
                    log.metrics(self._step_metrics(phase, shown, opt, rate), offset + it + 1)
                log.step(shown)
                if it + 1 in his_at:
                    log.metrics(self._checkpoint_metrics(train), offset + it + 1)
                    model.train()
        model.eval()

    @staticmethod
    def _step_metrics(
        phase: str, losses: dict[str, float], opt: torch.optim.Optimizer, samples_per_s: float
    ) -> dict[str, float]:
        """`infocon/<term>` (main) or `infocon/pretrain_<term>` losses, lr and throughput."""
        pre = "infocon/" if phase == "main" else "infocon/pretrain_"
        m = {f"{pre}{k}": v for k, v in losses.items() if k != "loss"}
        m[f"{pre}loss"] = losses["loss"]
        m["infocon/lr"] = opt.param_groups[0]["lr"]
        m["infocon/samples_per_s"] = samples_per_s
        return m

    def _checkpoint_metrics(
        self, train: Sequence[Trajectory], max_trajs: int = 50
    ) -> dict[str, float]:
        """HIS on (up to `max_trajs`) training demos and concept usage, at a training checkpoint."""
        trajs = list(train)[:max_trajs]
        labels = [self.label(tr) for tr in trajs]
        out = {f"infocon/{k}": v for k, v in self.diagnostics(labels).items()}
        if self.task is not None and all(tr.flags for tr in trajs):
            gt = [self.task.ground_truth_keys(tr.flags) for tr in trajs]
            out["infocon/his"] = his(labels, gt).mean
        return out

    # ---- labelling --------------------------------------------------------------------------
    @torch.no_grad()
    def concepts(self, traj: Trajectory) -> np.ndarray:
        """(N,) concept id of every observation: a sliding window labels its newest state.

        All windows of the trajectory go through φ in a few batched passes; the first window
        (start 0) labels states 0..L-1 at once (causal attention: state t sees only s_<=t, a_<t).
        """
        if self.model is None:
            raise BenchError("infocon: label() before fit() or load()")
        cfg, model = self.config, self.model
        model.eval()
        N, L = traj.num_obs, cfg.context
        starts = np.arange(max(N - L, 0) + 1)  # window w labels state w+L-1 (w >= 1)
        states = np.zeros((N + L, traj.obs.shape[1]), np.float32)
        actions = np.zeros((N + L, traj.actions.shape[1]), np.float32)
        states[:N], actions[: N - 1] = traj.obs, traj.actions
        ids = []
        for i in range(0, len(starts), cfg.label_batch):
            steps = starts[i : i + cfg.label_batch, None] + np.arange(L)[None]  # (W, L)
            b = {
                "states": torch.from_numpy(states[steps]),
                "actions": torch.from_numpy(actions[steps]),
                "t": torch.from_numpy(steps),
                "mask": torch.from_numpy(steps < N),
                "length": torch.full((len(steps),), N, dtype=torch.int64),
            }
            ids.append(model.assign(b).numpy())
        idx = np.concatenate(ids)  # (W, L)
        return np.concatenate([idx[0, : min(L, N)], idx[1:, L - 1]]).astype(np.int64)

    def label(self, traj: Trajectory) -> np.ndarray:
        with _threads(self.config.num_threads):
            return keys_from_concepts(self.concepts(traj), self.num_slots)

    def diagnostics(self, labels: Sequence[np.ndarray]) -> dict[str, float]:
        """Activated concepts per trajectory (mean; paper Table 5) and per-concept activation
        rate over trajectories (paper Table 9), as `concepts/activated`, `concepts/rate/<k>`."""
        used = (
            np.stack([np.asarray(lb) >= 0 for lb in labels])
            if labels
            else np.zeros((0, self.num_slots), bool)
        )
        out = {"concepts/activated": float(used.sum(1).mean()) if len(used) else float("nan")}
        for k in range(self.num_slots):
            out[f"concepts/rate/{k}"] = float(used[:, k].mean()) if len(used) else float("nan")
        return out

    # ---- checkpoints ------------------------------------------------------------------------
    def save(self, path: str | Path) -> None:
        if self.model is None:
            raise BenchError("infocon: save() before fit()")
        _atomic_save(
            {
                "config": json.dumps(config_to_dict(self.config), sort_keys=True),
                "state_dim": self.model.state_dim,
                "action_dim": self.model.action_dim,
                "state_dict": self.model.state_dict(),
            },
            Path(path),
        )

    def load(self, path: str | Path) -> None:
        blob = torch.load(Path(path), map_location="cpu", weights_only=True)
        saved = json.loads(blob["config"])
        if saved != config_to_dict(self.config):
            diff = sorted(k for k in saved if saved[k] != config_to_dict(self.config).get(k))
            raise BenchError(
                f"infocon: checkpoint {path} has a different config ({', '.join(diff)})"
            )
        self.model = InfoCon(self.config, blob["state_dim"], blob["action_dim"])
        self.model.load_state_dict(blob["state_dict"])
        self.model.eval()

    @classmethod
    def throughput(cls, **kw: Any) -> dict[str, float]:
        """Training throughput at the paper's shape beside the public step's, measured in the same
        run (methods/infocon/perf.py)."""
        from methods.infocon.perf import infocon_throughput

        return infocon_throughput(**kw)


def phase_warmup(iters: int, warmup_iters: int) -> int:
    """The warm-up of a phase of `iters` iterations: `warmup_iters`, but at most a tenth of the
    phase (at least one iteration), so short phases (smoke, pretraining) are not all warm-up."""
    return min(warmup_iters, max(iters // 10, 1))


def phase_lr(cfg: InfoConConfig, phase: str, it: int, iters: int) -> float:
    """Learning rate of iteration `it` of a phase of `iters`: warm-up (`phase_warmup`), then a
    cosine to min_lr_ratio·lr; with `pretrain_schedule="constant"` the pretraining phase stays
    at lr after its warm-up (the public code's, whose scheduler spans the main phase)."""
    flat = phase == "pretrain" and cfg.pretrain_schedule == "constant"
    ratio = 1.0 if flat else cfg.min_lr_ratio
    return warmup_cosine(it, iters, cfg.lr, phase_warmup(iters, cfg.warmup_iters), ratio)


@contextlib.contextmanager
def _threads(n: int) -> Iterator[None]:
    """Run with n torch threads (0 = unchanged), restoring the previous count."""
    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
