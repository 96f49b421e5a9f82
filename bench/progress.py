"""Progress bars of long stages (one look for policy training and labeller fits) and the
run-bound logger of a labeller's fit.

    log = labeller.fit_log(tracker, run_id)          # bench.labelling.Labeller.fit_log
    with log.phase("pretrain", iters):
        for it in range(iters):
            ...
            log.step(losses={"loss": 0.12} if it % 50 == 0 else None)
            log.metrics({"infocon/loss": 0.12}, step=it + 1)
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from typing import Any

from tqdm import tqdm


def progress_bar(total: int, desc: str, show: bool = True, initial: int = 0) -> tqdm:
    """The iteration bar of a training loop: `desc`, iterations done of `total`, rate."""
    return tqdm(
        total=total, initial=initial, disable=not show, desc=desc, unit="it", dynamic_ncols=True
    )


def loss_postfix(losses: Mapping[str, float]) -> dict[str, str]:
    """Loss values as a bar's postfix shows them: {"loss": "0.1234"}."""
    return {n: f"{v:.4f}" for n, v in losses.items()}


class FitLog:
    """A labeller fit's logger: metrics go to the tracker run (when one is given) and to
    `history`; `phase` opens a progress bar (phase, iterations, latest losses) on stderr."""

    def __init__(self, tracker: Any, run_id: str | None, label: str, show: bool = True):
        self.tracker, self.run_id, self.label, self.show = tracker, run_id, label, show
        self.history: list[dict[str, float]] = []
        self._bar: tqdm | None = None

    @contextlib.contextmanager
    def phase(self, name: str, total: int) -> Iterator[None]:
        """A bar `<label> <name>` over `total` iterations while the block runs."""
        self._bar = progress_bar(total, f"{self.label} {name}", self.show)
        try:
            yield
        finally:
            self._bar.close()
            self._bar = None

    def step(self, losses: Mapping[str, float] | None = None) -> None:
        """One iteration done; `losses` (when given) replace the bar's loss values."""
        if self._bar is not None:
            self._bar.update(1)
            if losses:
                self._bar.set_postfix(loss_postfix(losses))

    def metrics(self, m: Mapping[str, float], step: int) -> None:
        self.history.append({"step": float(step), **m})
        if self.tracker is not None and self.run_id is not None:
            self.tracker.log_metrics(self.run_id, dict(m), step=step)

    def tag(self, key: str, value: float) -> None:
        """A one-off value (e.g. `infocon/pretrain_reused`), logged at step 0."""
        self.metrics({key: value}, 0)
