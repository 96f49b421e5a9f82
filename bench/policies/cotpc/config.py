"""CoTPC model and training configuration (reports/reference/paper.md §2)."""

from __future__ import annotations

from dataclasses import dataclass

from bench.errors import BenchError
from bench.policies.config import FitConfig, check_bounds


@dataclass(frozen=True)
class CoTPCConfig:
    """Model shape (and how its action chunks are executed). The paper's model is the default;
    `baby()` is the smoke-test preset.

    Action chunking with temporal ensembling (ACT: Zhao et al. 2023, "Learning Fine-Grained
    Bimanual Manipulation with Low-Cost Hardware", off by default): with `action_chunk` k > 1 the
    action head predicts from state token s_t the k actions a_t .. a_{t+k-1}, trained on the
    trajectory's next k actions (bench.windows.WindowDataset's `action_chunks`); at evaluation
    the executed action of step t is the weighted mean of every prediction for step t made at
    steps t-k+1 .. t (bench.policies.cotpc.inference.temporal_ensemble, weights
    exp(-ensemble_decay x i), i = 0 for the oldest). k = 1 is the paper's CoTPC, bit for bit
    (same weights, same actions). Both fields are `--train` options of the `cotpc` policy
    (`PolicyKind.model_options`).
    """

    state_dim: int = 0  # S, filled from the data
    action_dim: int = 0  # A, filled from the data
    num_slots: int = 10  # K key-state query tokens (from the labeller)
    context: int = 60  # steps per window (120 state/action tokens)
    n_layer: int = 4
    n_head: int = 8
    n_embd: int = 128
    key_layer: int = 0  # block whose query-token output feeds the key-state head
    max_timestep: int = 1024  # global position table size (>= longest episode)
    action_chunk: int = 1  # k actions predicted per state token (1 = off, the paper's CoTPC)
    ensemble_decay: float = 0.01  # m of the temporal ensemble's weights exp(-m i) (ACT: 0.01)

    def __post_init__(self) -> None:
        positive = ("num_slots", "context", "n_layer", "n_head", "n_embd", "max_timestep")
        check_bounds(self, {k: (1, None, False) for k in positive}, "cotpc model")
        if self.action_chunk < 1:
            raise BenchError(f"action_chunk must be >= 1 (1 = off), got {self.action_chunk}")
        if not self.ensemble_decay >= 0.0:
            raise BenchError(f"ensemble_decay must be >= 0, got {self.ensemble_decay}")

    @classmethod
    def baby(cls, **kw: int) -> CoTPCConfig:
        return cls(**{"n_layer": 2, "n_head": 2, "n_embd": 32, **kw})


@dataclass(frozen=True)
class TrainConfig(FitConfig):
    """Optimisation budget of the CoTPC trainer: the shared fields plus CoTPC's own."""

    key_loss_weight: float = 0.1  # action MSE + this x key-state MSE
    action_noise: float = 0.0  # std of Gaussian noise added to the action-history input tokens

    extra_bounds = {"key_loss_weight": (0, None, False), "action_noise": (0, None, False)}
