"""Frame-vs-text scorers for LLM+CLIP.

`Scorer.score(frames, texts)` returns a (G, F) array: how well frame f matches text g (higher =
better; only its order within a row matters to the key-state rule).

- `StubScorer` (the default) is a STUB, not CLIP: a fixed random projection of block-averaged
  pixels against a text vector seeded by a hash of the text. Deterministic, reads nothing but the
  pixels and the text (no simulator or ground-truth information), so its key states are
  arbitrary-but-reproducible; every number it produces must be labelled as a stub.
- `OpenClipScorer` is CLIP through `open_clip` from a local checkpoint file (never a download;
  the paper used ViT-B/32). `model_config` optionally names an open_clip model JSON for a custom
  architecture (its file stem becomes the model name).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from bench.errors import BenchError


class Scorer(Protocol):
    name: str  # shown in tags and reports
    stub: bool  # True when the scores are not a real vision-language model's

    def score(self, frames: np.ndarray, texts: Sequence[str]) -> np.ndarray:
        """frames (F, H, W, 3) uint8, texts (G,) -> (G, F) float scores."""


class StubScorer:
    """STUB scorer: random pixel projection vs hashed text. Not CLIP; numbers are placeholders."""

    name = "stub"
    stub = True

    def __init__(self, seed: int = 0, dim: int = 64, side: int = 16) -> None:
        self.seed, self.dim, self.side = seed, dim, side
        rng = np.random.default_rng(seed)
        self.proj = rng.normal(size=(side * side * 3, dim)) / np.sqrt(dim)  # (P, d)

    def image_embed(self, frames: np.ndarray) -> np.ndarray:
        f = np.asarray(frames, dtype=np.float64) / 255.0  # (F, H, W, 3)
        rows = np.linspace(0, f.shape[1], self.side + 1).astype(int)[:-1]
        cols = np.linspace(0, f.shape[2], self.side + 1).astype(int)[:-1]
        # (F, s, s, 3) block sums
        f = np.add.reduceat(np.add.reduceat(f, rows, axis=1), cols, axis=2)
        counts = (
            np.diff(np.r_[rows, frames.shape[1]])[:, None, None]
            * np.diff(np.r_[cols, frames.shape[2]])[None, :, None]
        )
        f = f / counts - 0.5
        z = f.reshape(len(f), -1) @ self.proj  # (F, d)
        return z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)

    def text_embed(self, texts: Sequence[str]) -> np.ndarray:
        out = []
        for text in texts:
            h = int.from_bytes(
                hashlib.sha256(f"{self.seed}:{text}".encode()).digest()[:8], "little"
            )
            v = np.random.default_rng(h).normal(size=self.dim)
            out.append(v / np.linalg.norm(v))
        return np.stack(out)  # (G, d)

    def score(self, frames: np.ndarray, texts: Sequence[str]) -> np.ndarray:
        return self.text_embed(texts) @ self.image_embed(frames).T  # (G, F)


class OpenClipScorer:
    """CLIP via open_clip from a local checkpoint (cosine similarity of normalised embeddings)."""

    stub = False

    def __init__(
        self,
        model: str,
        checkpoint: str,
        model_config: str = "",
        device: str = "auto",
        batch_size: int = 32,
    ) -> None:
        try:
            import open_clip
        except ImportError as e:  # torchvision missing or built for another torch, or no open_clip
            raise BenchError(
                f"llm_clip scorer 'open_clip' needs open_clip_torch and a torchvision that matches torch "
                f"(pip install 'keystate-bench[clip]'): {e}"
            ) from None
        import torch

        if not checkpoint or not Path(checkpoint).is_file():
            raise BenchError(
                f"llm_clip: clip_checkpoint must name a local checkpoint file, got {checkpoint!r}"
            )
        if model_config:
            if not Path(model_config).is_file():
                raise BenchError(f"llm_clip: clip_model_config {model_config!r} is not a file")
            open_clip.add_model_config(model_config)
            model = Path(model_config).stem
        self.device = (
            ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
        )
        self.model, _, self.preprocess = open_clip.create_model_and_transforms(
            model, pretrained=str(checkpoint), device=self.device
        )
        self.model.eval()
        self.tokenizer = open_clip.get_tokenizer(model)
        self.batch_size = batch_size
        self.name = f"open_clip:{model}:{Path(checkpoint).name}"

    def score(self, frames: np.ndarray, texts: Sequence[str]) -> np.ndarray:
        import torch
        from PIL import Image

        with torch.no_grad():
            txt = self.model.encode_text(self.tokenizer(list(texts)).to(self.device))  # (G, d)
            txt = txt / txt.norm(dim=-1, keepdim=True)
            imgs = []
            for i in range(0, len(frames), self.batch_size):
                batch = torch.stack(
                    [self.preprocess(Image.fromarray(f)) for f in frames[i : i + self.batch_size]]
                )
                z = self.model.encode_image(batch.to(self.device))  # (B, d)
                imgs.append(z / z.norm(dim=-1, keepdim=True))
            return (txt @ torch.cat(imgs).T).float().cpu().numpy()  # (G, F)
