"""What a stopped command says: SIGINT and SIGTERM end it with one line and exit 130 / 143.

    interrupted during demos PickCube; 16 finished demos kept in .bench/demos/...; the next call reuses them

The CLI (`bench.cli.main`) calls `install()`: both signals then raise KeyboardInterrupt in the
main thread, so every `finally` and `with` runs (MLflow runs are marked KILLED by
`bench.tracking.tracked_run`, worker pools are terminated, temporary files removed). Long stages
announce themselves with `stage(name, kept)`; progress bars do it for their own stage
(bench.progress). The innermost open stage at the moment the signal arrives names the line;
`kept` (a string, or a callable evaluated after unwinding, so it can count what was saved) comes
from the innermost stage that has one.
"""

from __future__ import annotations

import _thread
import contextlib
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

Kept = str | Callable[[], str]


@dataclass(frozen=True)
class Stage:
    name: str
    kept: Kept = ""


_stack: list[Stage] = []
_caught: list[tuple[int, tuple[Stage, ...]]] = []  # (signal, the stages open when it arrived)
_held: list[int] = []  # one entry per open `deferred` block
_pending: list[int] = []  # signals that arrived inside one


def push(name: str, kept: Kept = "") -> Stage:
    s = Stage(name, kept)
    _stack.append(s)
    return s


def pop(s: Stage) -> None:
    """Close stage `s` (a bar may close from another thread: only `s` is removed)."""
    for i in range(len(_stack) - 1, -1, -1):
        if _stack[i] is s:
            del _stack[i]
            return


@contextlib.contextmanager
def stage(name: str, kept: Kept = "") -> Iterator[None]:
    s = push(name, kept)
    try:
        yield
    finally:
        pop(s)


def raise_interrupt(signum: int, frame: Any = None) -> None:
    """Signal handler: note the signal and the open stages, then raise KeyboardInterrupt (at
    the end of the outermost `deferred` block, if one is open)."""
    if _held:
        _pending.append(signum)
        return
    if not _caught:
        _caught.append((signum, tuple(_stack)))
    raise KeyboardInterrupt


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold a signal's KeyboardInterrupt until the block ends: for a step that must not stop
    half-way, e.g. creating a tracked run and remembering its id (a run created but never
    named to anyone would stay RUNNING for good). The interrupt is raised as the outermost
    block exits, in place of anything the block raised."""
    _held.append(1)
    try:
        yield
    finally:
        _held.pop()
        if not _held and _pending:
            signum = _pending[0]
            _pending.clear()
            raise_interrupt(signum)


def install() -> None:
    """Route SIGINT and SIGTERM through `raise_interrupt` (main thread only)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, raise_interrupt)
    sys.unraisablehook = _redeliver


# When the worker handler (install_worker) last raised; cleared when that interrupt was lost.
_worker_raised: list[float] = []


def _redeliver(unraisable: Any) -> None:
    """sys.unraisablehook: a KeyboardInterrupt that a signal handler raised inside a finaliser
    (a weakref callback, a __del__, run by the garbage collector wherever the main thread was) is
    not an interrupt of anything: Python prints "Exception ignored in ..." with a traceback and
    drops it. Deliver it to the main thread again instead, silently, so the signal still stops
    the command. Every other unraisable exception goes to Python's own hook."""
    if isinstance(unraisable.exc_value, KeyboardInterrupt):
        # not from here: a handler run inside this hook would be swallowed the same way. A
        # thread re-raises it in the main thread once the finaliser is over (again, if the
        # main thread is in another one by then)
        _worker_raised.clear()
        signum = caught() or signal.SIGINT
        timer = threading.Timer(0.05, _thread.interrupt_main, (signum,))
        timer.daemon = True
        timer.start()
        return
    sys.__unraisablehook__(unraisable)


def install_worker(window_s: float = 10.0) -> None:
    """`install` for a worker process: SIGINT and SIGTERM raise KeyboardInterrupt, but a signal
    within `window_s` of the one that last did is ignored, so a worker stopped both by a
    terminal's Ctrl-C (sent to the whole process group) and by its parent's SIGTERM
    (sweeps.worker.stop_workers) cleans up once instead of being interrupted again while it
    marks its run KILLED. A later signal raises again, as does one whose interrupt a finaliser
    swallowed (`_redeliver`); the parent also sends a second SIGTERM after 20 s."""

    def handler(signum: int, frame: Any = None) -> None:
        now = time.monotonic()
        if _worker_raised and now - _worker_raised[0] < window_s:
            return
        _worker_raised[:] = [now]
        raise_interrupt(signum, frame)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)
    sys.unraisablehook = _redeliver


def caught() -> int | None:
    """The signal that interrupted the command (SIGINT when a KeyboardInterrupt came without one)."""
    return _caught[0][0] if _caught else None


def exit_code(signum: int | None) -> int:
    return 128 + (signum or signal.SIGINT)


def message(stages: tuple[Stage, ...] | None = None) -> str:
    """'interrupted during <stage>; <what was kept>' for the stages open at the signal."""
    if stages is None:
        stages = _caught[0][1] if _caught else tuple(_stack)
    name = stages[-1].name if stages else "startup"
    kept = next((s.kept for s in reversed(stages) if s.kept), "nothing had been written yet")
    try:
        text = kept() if callable(kept) else kept
    except Exception:  # a count that failed must not hide the interrupt
        text = "work finished before it is kept"
    return f"interrupted during {name}; {text}"


def reset() -> None:
    """Forget caught signals and open stages (tests that call the CLI in-process)."""
    _stack.clear()
    _caught.clear()
    _worker_raised.clear()
    _held.clear()
    _pending.clear()
