"""Progress bars of long stages (one look for demo generation, policy training, labeller fits,
evaluation and grid studies) and the run-bound logger of a labeller's fit.

    bar = progress_bar(total, "demos PickCube", show, unit="demo", kept="...")   # any stage
    log = labeller.fit_log(tracker, run_id)          # bench.labelling.Labeller.fit_log
    with log.phase("pretrain", iters):
        for it in range(iters):
            ...
            log.step(losses={"loss": 0.12} if it % 50 == 0 else None)
            log.metrics({"infocon/loss": 0.12}, step=it + 1)

On a terminal the bar is tqdm's, redrawn in place. When stderr is not a terminal (a `nohup` log,
CI, a pipe) it is a `LineBar`: one whole line every `LINE_EVERY_PERCENT` % of the total or every
`LINE_EVERY_S` seconds, whichever comes first, and one at the end, so a log holds a few dozen
readable lines instead of one carriage-return-joined line. An open bar is the command's current
stage (bench.interrupts): an interrupt names it.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator, Mapping
from typing import Any, TextIO

from tqdm import tqdm

from bench import interrupts

LINE_EVERY_PERCENT = 5
LINE_EVERY_S = 30.0


def is_terminal(stream: TextIO | None = None) -> bool:
    s = stream or sys.stderr
    try:
        return bool(s.isatty())
    except (AttributeError, ValueError):
        return False


class LineBar:
    """tqdm's update/set_postfix/close for logs: whole lines at intervals, never a carriage
    return. `desc  n/total (pct %)  rate unit/s  elapsed s  postfix`."""

    def __init__(
        self,
        total: int,
        desc: str,
        show: bool = True,
        initial: int = 0,
        unit: str = "it",
        stream: TextIO | None = None,
        every_percent: float = LINE_EVERY_PERCENT,
        every_s: float = LINE_EVERY_S,
    ):
        self.total, self.desc, self.unit, self.disable = total, desc, unit, not show
        self.n = self._start = self._last_n = initial
        self._stream = stream
        self._step = max(1, round(total * every_percent / 100)) if total else 1
        self._every_s = every_s
        self._t0 = self._last_t = time.monotonic()
        self._postfix = ""
        self._closed = False

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if self.n - self._last_n >= self._step or now - self._last_t >= self._every_s:
            self._write(now)

    def set_postfix(
        self, ordered_dict: Mapping[str, Any] | None = None, refresh: bool = True, **kw: Any
    ) -> None:
        items = {**(ordered_dict or {}), **kw}
        self._postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def line(self, now: float | None = None) -> str:
        secs = (now if now is not None else time.monotonic()) - self._t0
        rate = (self.n - self._start) / secs if secs > 0 else 0.0
        pct = f" ({100 * self.n / self.total:.0f} %)" if self.total else ""
        text = f"{self.desc}: {self.n}/{self.total}{pct}  {rate:.3g} {self.unit}/s  {secs:.0f} s"
        return text + (f"  {self._postfix}" if self._postfix else "")

    def _write(self, now: float) -> None:
        self._last_n, self._last_t = self.n, now
        if not self.disable:
            print(self.line(now), file=self._stream or sys.stderr, flush=True)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self.n != self._last_n:
                self._write(time.monotonic())

    def __enter__(self) -> LineBar:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class _StageMixin:
    """A bar that closes its stage (bench.interrupts) with itself."""

    _stage: interrupts.Stage | None = None

    def close(self) -> None:
        super().close()  # type: ignore[misc]
        if self._stage is not None:
            interrupts.pop(self._stage)
            self._stage = None


class _TermBar(_StageMixin, tqdm):
    pass


class _StageLineBar(_StageMixin, LineBar):
    pass


def progress_bar(
    total: int,
    desc: str,
    show: bool = True,
    initial: int = 0,
    unit: str = "it",
    kept: interrupts.Kept = "",
) -> Any:
    """The bar of a long stage: `desc`, `unit`s done of `total`, rate; tqdm on a terminal, a
    `LineBar` otherwise. Open, it is the current stage (`kept`: what an interrupt keeps)."""
    bar: Any
    if is_terminal():
        bar = _TermBar(
            total=total, initial=initial, disable=not show, desc=desc, unit=unit, dynamic_ncols=True
        )
    else:
        bar = _StageLineBar(total, desc, show, initial, unit)
    bar._stage = interrupts.push(desc, kept)
    return bar


def loss_postfix(losses: Mapping[str, float]) -> dict[str, str]:
    """Loss values as a bar's postfix shows them: {"loss": "0.1234"}."""
    return {n: f"{v:.4f}" for n, v in losses.items()}


class FitLog:
    """A labeller fit's logger: metrics go to the tracker run (when one is given) and to
    `history`; `phase` opens a progress bar (phase, iterations, latest losses) on stderr."""

    def __init__(self, tracker: Any, run_id: str | None, label: str, show: bool = True):
        self.tracker, self.run_id, self.label, self.show = tracker, run_id, label, show
        self.history: list[dict[str, float]] = []
        self._bar: Any = None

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
            if losses:  # before the update: a log line written by it shows them
                self._bar.set_postfix(loss_postfix(losses))
            self._bar.update(1)

    def metrics(self, m: Mapping[str, float], step: int) -> None:
        self.history.append({"step": float(step), **m})
        if self.tracker is not None and self.run_id is not None:
            self.tracker.log_metrics(self.run_id, dict(m), step=step)

    def tag(self, key: str, value: float) -> None:
        """A one-off value (e.g. `infocon/pretrain_reused`), logged at step 0."""
        self.metrics({key: value}, 0)
