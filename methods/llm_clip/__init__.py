"""LLM+CLIP baseline (InfoCon paper, Table 1): a stub with real seams.

planner (sub-goal texts) -> frames rendered from the demo's env states -> scorer (frame vs text)
-> the paper's rule: per sub-goal, the first frame whose score reaches (min + max) / 2 of that
sub-goal's scores; the last frame is appended.

Slots: one per sub-goal, in the planner's order, then the final observation (so slot order is the
sub-goal order; two sub-goals' frames need not be time-ordered, exactly as the paper's rule).

The default scorer is a STUB (`StubScorer`, not CLIP), so the registry marks `llm_clip` with
stub=True. Each instance says what it really used: `labeller.components` (e.g.
{"planner": "pinned", "scorer": "stub"}) and `labeller.stub`; tag runs and reports with them.
A real CLIP run: overrides {"scorer": "open_clip", "clip_checkpoint": "/path/ViT-B-32.pt"}.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bench.errors import BenchError
from bench.labelling import Labeller, register
from bench.render import StateRenderer
from bench.tasks import Task
from bench.types import Trajectory
from methods.llm_clip.planner import PLANNERS, PinnedPlanner, Planner, make_planner
from methods.llm_clip.scorers import OpenClipScorer, Scorer, StubScorer

SCORERS = ("stub", "open_clip")


def first_reaching_midpoint(scores: np.ndarray) -> np.ndarray:
    """The paper's rule. scores (G, F) -> (G,) frame positions: first f with s_f >= (min + max) / 2.

    A constant row gives position 0 (every frame reaches the midpoint).
    """
    s = np.asarray(scores, dtype=np.float64)  # (G, F)
    mid = (s.min(axis=1) + s.max(axis=1)) / 2  # (G,)
    return np.argmax(s >= mid[:, None], axis=1).astype(np.int64)  # first True per row


def frame_indices(num_obs: int, stride: int) -> np.ndarray:
    """Observation indices to render: every `stride`-th one, always including the last."""
    idx = np.arange(0, num_obs, stride)
    return idx if idx[-1] == num_obs - 1 else np.r_[idx, num_obs - 1]


@dataclass(frozen=True)
class LLMClipConfig:
    planner: str = "pinned"
    """Sub-goal source: 'pinned' = the paper's fixed prompts per task (Task.llm_subgoals)."""
    scorer: str = "stub"
    """'stub' (deterministic placeholder, NOT CLIP) or 'open_clip' (needs clip_checkpoint)."""
    clip_model: str = "ViT-B-32"
    """open_clip architecture name (the paper used ViT-B/32)."""
    clip_checkpoint: str = ""
    """Local open_clip/OpenAI checkpoint file for scorer='open_clip' (nothing is downloaded)."""
    clip_model_config: str = ""
    """Optional open_clip model JSON for a custom architecture (its file stem is the model name)."""
    camera: str = "base_camera"
    """Sensor camera to render (the paper: the base camera)."""
    resolution: int = 128
    """Square render size in pixels (the paper: 512; CLIP resizes to its own input size)."""
    frame_stride: int = 1
    """Render and score every n-th observation (and the last); 1 = every frame, as the paper."""
    stub_seed: int = 0
    """Seed of the stub scorer's fixed projection."""
    device: str = "auto"
    """Torch device for the CLIP scorer ('auto' = cuda when present)."""

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise BenchError(
                f"llm_clip: planner must be one of {', '.join(PLANNERS)}, got {self.planner!r}"
            )
        if self.scorer not in SCORERS:
            raise BenchError(
                f"llm_clip: scorer must be one of {', '.join(SCORERS)}, got {self.scorer!r}"
            )
        if self.resolution < 16 or self.frame_stride < 1:
            raise BenchError("llm_clip: resolution must be >= 16 and frame_stride >= 1")


def make_scorer(config: LLMClipConfig) -> Scorer:
    if config.scorer == "open_clip":
        return OpenClipScorer(
            config.clip_model, config.clip_checkpoint, config.clip_model_config, config.device
        )
    return StubScorer(seed=config.stub_seed)


@register(
    "llm_clip",
    description="LLM+CLIP baseline; default scorer is a STUB (not CLIP): pinned plan, stub frame scores",
    stub=True,
)
class LLMClip(Labeller):
    Config = LLMClipConfig
    # label() renders Trajectory.env_states: load demos with env_states=True
    needs_env_states = True
    # CPU rendering costs ~0.05-0.4 s a frame here; `paper` renders every frame at 512 px as the paper
    profile_defaults = {
        "smoke": {"resolution": 64, "frame_stride": 4},
        "quick": {"resolution": 128, "frame_stride": 2},
        "cpu": {"resolution": 128, "frame_stride": 2},
        "paper": {"resolution": 512, "frame_stride": 1},
    }

    def __init__(self, config: LLMClipConfig, task: Task) -> None:
        super().__init__(config, task)
        self.planner: Planner = make_planner(config.planner)
        self.subgoals = self.planner.subgoals(task)
        self.scorer: Scorer = make_scorer(config)
        self.renderer = StateRenderer(task, config.camera, config.resolution)
        self.components = {"planner": self.planner.name, "scorer": self.scorer.name}
        self.stub = bool(self.scorer.stub or self.planner.stub)
        self.timing: dict[str, float] = {"render_s": 0.0, "score_s": 0.0, "frames": 0}

    @property
    def num_slots(self) -> int:
        """One key state per sub-goal, then the end."""
        return len(self.subgoals) + 1

    def keys_from_scores(
        self, scores: np.ndarray, indices: Sequence[int] | np.ndarray, num_obs: int
    ) -> np.ndarray:
        """(G, F) scores at observation `indices` -> (num_slots,) keys: per sub-goal, then the end."""
        pos = first_reaching_midpoint(scores)
        return np.r_[np.asarray(indices, dtype=np.int64)[pos], num_obs - 1].astype(np.int64)

    def label(self, traj: Trajectory) -> np.ndarray:
        idx = frame_indices(traj.num_obs, self.config.frame_stride)
        t0 = time.perf_counter()
        frames = self.renderer.render(traj, idx)  # (F, H, W, 3)
        t1 = time.perf_counter()
        scores = self.scorer.score(frames, self.subgoals)  # (G, F)
        t2 = time.perf_counter()
        self.timing["render_s"] += t1 - t0
        self.timing["score_s"] += t2 - t1
        self.timing["frames"] += len(idx)
        return self.keys_from_scores(scores, idx, traj.num_obs)

    def close(self) -> None:
        self.renderer.close()


__all__ = [
    "LLMClip",
    "LLMClipConfig",
    "OpenClipScorer",
    "PinnedPlanner",
    "Planner",
    "Scorer",
    "StubScorer",
    "first_reaching_midpoint",
    "frame_indices",
]
