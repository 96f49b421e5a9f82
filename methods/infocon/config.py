"""InfoCon configuration: one frozen dataclass; ablations and budgets are overrides of it.

Defaults follow reports/reference/paper.md §1 (paper + public code). Where the two differ the paper's intent
is the default and the code's variant an option:
  * `gen_schedule="ramp"`  — c_gen = min(1, 2p) as in the code; "half" = off for the first half
    of the main phase, then 1 (the paper's wording).
  * `ent_gate=True`        — the code applies L_ent only where w_max < 0.5 + 0.5·min(1, 2p).
  * `dis_form`             — the paper's class-balanced BCE over every concept ("balanced",
    default; cheap here because the hyper-network is factorised) or the code's form
    ("code": own-concept term weighted 1/(1+count) plus one round-robin concept per step).

Where ours differs from the public code (commit ff9bd04) in a choice the paper does not state,
ours stays the default — the committed results and golden tests were made with it, and no
measurement says the code's form is better — and the code's form is an option. Measured at
`cpu` (reports/infocon_curve.md, point "public": all of them at once, seeds 0-2, 100 demos):
the code's forms activate more concepts (StackCube 6.8 a trajectory against 4.8) and lock
fewer slots to time, but their key states stand no closer to the ground truth than the
`uniform` control given as many (HIS − uniform@K −0.69 [−1.80, 0.41] PickCube, −0.28
[−2.11, 1.95] StackCube), nor than ours do at the same seeds (a difference of the two gaps of
−10.49 [−29.04, 0.92] and +0.01 [−4.72, 5.14]); scripts/infocon_alignment.py fits each
alone. reports/reference/paper.md §1a has the public code's lines. The preset
`infocon_public` (PUBLIC_CODE below) turns all of them, and `dis_form`, to the code's form:
  * `grad_clip=1.0`        — gradient-norm clipping at 1, as our CoTPC trainer (a guard for the
    second-order ∂C/∂s term); the code clips nothing: `grad_clip=0`.
  * `mlp_act="gelu"`, `head_layers=1` — token-embedding and head MLPs in -> H -> out with GELU,
    the blocks' own activation (one fused, memory-lean kernel); the code's are ReLU, with one
    hidden layer in the embeddings and φ's head and two (H, H) in the θg, π and φ⁻¹ heads:
    `mlp_act="relu"`, `head_layers=2`.
  * `hyper_bias=True`      — the hyper-network's layers (code half -> rank, rank -> [W | b],
    code half -> μ) have biases, nn.Linear's default; the code's have none: `hyper_bias=False`.
  * `ent_norm="concept"`   — L_ent = mean over the concepts present of the mean -log w_max over
    their gated tokens, so each concept weighs the same whatever its share of the batch; the
    code sums -log w_max over the gated tokens, each weighted 1 / (1 + its concept's token
    count), and divides by K: `ent_norm="code"`.
  * `gen_norm="masked"`    — L_gen = MSE averaged over the tokens that have a target (a run cut
    by the window end has none, unless the window ends at the trajectory's end), so its scale
    does not depend on how many runs the windows cut; the code averages over every token of the
    batch with the window's last run masked to 0 always: `gen_norm="code"`.
  * `ema_scaled=False`     — the EMA blends the unit prototype α_k with the batch mean, as the
    paper states it; the code blends its radius-scaled table r_k·α_k, so a prototype of radius
    r < 1 moves faster: `ema_scaled=True`.
  * `pretrain_schedule="cosine"` — the pretraining phase has its own warm-up and cosine decay,
    as the main phase; the code's scheduler spans the main phase's 1.6 M iterations, so its
    10 100 pretraining iterations run at the base rate after the warm-up:
    `pretrain_schedule="constant"`.
Convention (tested): a state inside concept k's segment has C_k(s) -> 0, every other state
C_k(s) -> 1 (the code's convention).
Time normaliser: u = t / (N - 1) with N the number of observations, in training and labelling.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from bench.errors import BenchError
from bench.labelling import LATER


@dataclass(frozen=True)
class InfoConConfig:
    # ---- networks ---------------------------------------------------------------------------
    n_embd: int = 128  # transformer width
    n_head: int = 8
    n_layer_enc: int = 4  # state encoder φ (KeyNet)
    n_layer_gen: int = 2  # generative predictor θg (FutureNet)
    n_layer_pol: int = 1  # actionable policy π
    n_layer_rec: int = 4  # reconstructor φ⁻¹ (RecNet), no position embedding
    mlp_hidden: int = 256  # hidden width of token-embedding and head MLPs
    mlp_act: str = "gelu"  # "gelu" | "relu" (public code) activation of those MLPs
    head_layers: int = 1  # hidden layers of the θg, π, φ⁻¹ heads (public code: 2; φ's keeps 1)
    context: int = 60  # window length in steps
    max_timestep: int = 1024  # size of the global (window start) position table
    dropout: float = 0.0
    # recompute each block's MLP pre-activation in backward (not an approximation): 8 % more FLOPs
    # (411 vs 379 G a step at batch 256), less memory. Measured beside the public step on
    # 2026-12-24 (methods.infocon.perf.infocon_throughput, 3 rounds, beside two 1-thread
    # runs): on 4.77x its samples/s at 0.25x its memory, off 4.98x at 0.30x; the rounds
    # spread 4.67-5.03x either way, so the speed gain is within the noise and memory decides.
    # Either value gives bit-identical values and gradients at one thread (tested), yet the
    # field is in label_id: a new default would re-key every archived InfoCon labelling.
    recompute_mlp: bool = True
    # the dtype of the networks' matmuls (φ, θg, π, φ⁻¹: embeddings, blocks, heads; see
    # nets.matmuls): "bfloat16" runs them under CPU autocast with float32 weights, gradients
    # and accumulation, the attention, LayerNorms, codebook, C (and its ∂C/∂s) and every loss
    # in float32. 8.51x the public step's samples/s at batch 256 against float32's 4.89x
    # (`bench perf infocon [--set matmul_dtype=bfloat16]`); the step, the loss terms and the
    # fits over five seeds are measured in reports/infocon_curve.md ("bfloat16 matmuls").
    # float32 stays the default: the archived results were made with it, a bf16 fit is
    # another fit (as another seed is), and the gain needs a CPU with bf16 matmul
    # instructions (only this machine's was measured).
    matmul_dtype: str = field(default="float32", metadata=LATER)  # not in archived ids
    # ---- codebook ---------------------------------------------------------------------------
    num_concepts: int = 10  # K prototypes = K label slots
    time_amp: float = 0.2  # A of the spherical time embedding
    tau: float = 0.1  # softmax temperature of the soft assignment weights
    ema: float = 0.9  # α_k <- normalise(ema·α_k + (1-ema)·mean)
    ema_scaled: bool = False  # blend r_k·α_k instead of α_k (public code: True)
    learn_radius: bool = True  # learnable per-prototype radius in [0.1, 1] scaling the score
    # ---- compatibility function C (hyper-network) -------------------------------------------
    code_dim: int = 256  # concept code p_k, split into two normalised halves
    hyper_rank: int = 2  # low-rank code that generates the per-concept linear layer
    compat_tau: float = 0.1  # C(s) = sigmoid(cos(μ, h) / compat_tau)
    hyper_bias: bool = True  # biases in the hyper-network's layers (public code: False)
    dis_form: str = "balanced"  # "balanced" (paper Eq. 6) | "code" (public code's form)
    # ---- losses -----------------------------------------------------------------------------
    use_gen: bool = True  # L_gen (θg); off = discriminative-only ablation
    use_dis: bool = True  # L_dis and L_a (C, π); off = generative-only ablation
    lam: float = 1e-3  # λ for L_dis and L_ent
    lam_rec: float = 0.1  # λ_rec
    gen_schedule: str = "ramp"  # "ramp": c_gen = min(1, 2p); "half": 0 for p < 0.5 else 1
    ent_gate: bool = True  # code's gate on L_ent (see module docstring)
    ent_norm: str = "concept"  # "concept": mean per concept | "code": / (1 + count) / K
    gen_norm: str = "masked"  # "masked": mean over targets | "code": mean over all tokens
    # ---- optimisation -----------------------------------------------------------------------
    pretrain_iters: int = 10_000  # L_rec + λ·L_ent warm-up (0 = no-pretraining ablation)
    iters: int = 1_600_000  # main-phase iterations
    batch_size: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-3  # on Linear weights only
    beta1: float = 0.9
    beta2: float = 0.95
    warmup_iters: int = 1000  # linear warm-up from 0.1·lr, then cosine to min_lr_ratio·lr
    min_lr_ratio: float = 0.1
    pretrain_schedule: str = "cosine"  # "cosine" | "constant" (base rate after warm-up; code)
    grad_clip: float = 1.0  # 0 = off (public code: off)
    seed: int = 0
    num_threads: int = 0  # torch threads during fit/label (0 = leave torch's default)
    # ---- logging ----------------------------------------------------------------------------
    log_every: int = 100  # iterations between `infocon/<term>` metrics
    his_checkpoints: int = 4  # HIS on the training demos at this many points (0 = off)
    label_batch: int = 512  # windows per forward pass when labelling

    def __post_init__(self) -> None:
        if self.n_embd % self.n_head:
            raise BenchError(f"infocon: n_embd {self.n_embd} not divisible by n_head {self.n_head}")
        if self.code_dim % 2 or self.code_dim // 2 != self.n_embd:
            raise BenchError(
                f"infocon: code_dim must be 2·n_embd ({2 * self.n_embd}), got {self.code_dim}"
            )
        if self.num_concepts < 1:
            raise BenchError("infocon: num_concepts must be >= 1")
        for name, valid in CHOICES.items():
            if getattr(self, name) not in valid:
                raise BenchError(
                    f"infocon: {name} must be one of {', '.join(map(repr, valid))}, "
                    f"got {getattr(self, name)!r}"
                )
        if self.head_layers < 1:
            raise BenchError(f"infocon: head_layers must be >= 1, got {self.head_layers}")
        if self.grad_clip < 0:
            raise BenchError(f"infocon: grad_clip must be >= 0 (0 = off), got {self.grad_clip}")
        if not (self.use_gen or self.use_dis):
            raise BenchError("infocon: at least one of use_gen / use_dis must be on")
        if self.iters < 1 or self.pretrain_iters < 0 or self.batch_size < 1:
            raise BenchError("infocon: iters >= 1, pretrain_iters >= 0, batch_size >= 1 required")
        if not 0.0 <= self.ema < 1.0 or self.time_amp <= 0:
            raise BenchError("infocon: ema in [0, 1) and time_amp > 0 required")

    @classmethod
    def baby(cls, **kw: object) -> InfoConConfig:
        """A tiny model for tests (nanoGPT's 'baby' preset)."""
        base: dict[str, Any] = dict(
            **BABY_NETWORKS,
            context=20,
            max_timestep=512,
            pretrain_iters=5,
            iters=5,
            batch_size=8,
            warmup_iters=2,
            log_every=1,
            his_checkpoints=0,
        )
        base.update(kw)
        return cls(**base)


# The string choices of the config (validated in __post_init__): field -> valid values.
CHOICES: dict[str, tuple[str, ...]] = {
    "dis_form": ("balanced", "code"),
    "gen_schedule": ("ramp", "half"),
    "mlp_act": ("gelu", "relu"),
    "ent_norm": ("concept", "code"),
    "gen_norm": ("masked", "code"),
    "pretrain_schedule": ("cosine", "constant"),
    "matmul_dtype": ("float32", "bfloat16"),
}

# The baby preset's networks, also the `smoke` profile's (methods/infocon/labeller.py).
BABY_NETWORKS: dict[str, int] = dict(
    n_embd=32, n_head=4, mlp_hidden=64, code_dim=64, n_layer_enc=2, n_layer_rec=2, n_layer_gen=1
)

# Ablations (reports/reference/paper.md §1, paper Tables 3-5): presets of the one config above.
PRESETS: dict[str, dict[str, object]] = {
    "infocon": {},
    "infocon_generative_only": {"use_dis": False},  # drops L_dis and L_a
    "infocon_discriminative_only": {"use_gen": False},  # drops L_gen
    "infocon_no_pretrain": {"pretrain_iters": 0},  # skips the L_rec warm-up
}

# Each difference from the public code (module docstring; reports/reference/paper.md §1a) as
# the overrides that give the code's form; `infocon_public` is all of them at once.
PUBLIC_CODE: dict[str, dict[str, object]] = {
    "grad_clip": {"grad_clip": 0.0},
    "mlp": {"mlp_act": "relu", "head_layers": 2},
    "hyper_bias": {"hyper_bias": False},
    "ent_norm": {"ent_norm": "code"},
    "gen_norm": {"gen_norm": "code"},
    "ema_scaled": {"ema_scaled": True},
    "pretrain_schedule": {"pretrain_schedule": "constant"},
    "dis_form": {"dis_form": "code"},  # the paper's Eq. 6 is ours (module docstring, top)
}
PRESETS["infocon_public"] = {k: v for d in PUBLIC_CODE.values() for k, v in d.items()}

# Fields that determine the pretraining phase (its checkpoint is shared by presets that agree).
PRETRAIN_FIELDS = (
    "n_embd",
    "n_head",
    "n_layer_enc",
    "n_layer_gen",
    "n_layer_pol",
    "n_layer_rec",
    "mlp_hidden",
    "mlp_act",
    "head_layers",
    "context",
    "max_timestep",
    "dropout",
    "matmul_dtype",
    "num_concepts",
    "time_amp",
    "tau",
    "ema",
    "ema_scaled",
    "learn_radius",
    "code_dim",
    "hyper_rank",
    "compat_tau",
    "hyper_bias",
    "lam",
    "lam_rec",
    "ent_gate",
    "ent_norm",
    "pretrain_iters",
    "batch_size",
    "lr",
    "weight_decay",
    "beta1",
    "beta2",
    "warmup_iters",
    "min_lr_ratio",
    "pretrain_schedule",
    "grad_clip",
    "seed",
)
