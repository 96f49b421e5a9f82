"""Shared by tests/test_sweeps*.py: smoke demos generated once per test session, copied per test."""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
from pathlib import Path


@functools.cache
def _demo_root(task: str = "PickCube") -> Path:
    """Demo cache shared by test sessions (BENCH_TEST_DEMOS, default <tmp>/keystate-bench-test-demos):
    ensure_demos checks the stored set's metadata and regenerates it when the format changes."""
    from bench.pipeline import demos_stage
    from bench.profiles import get_profile
    from bench.spec import DemoSetRef
    from bench.tasks import get_task

    root = Path(
        os.environ.get("BENCH_TEST_DEMOS")
        or Path(tempfile.gettempdir()) / "keystate-bench-test-demos"
    )
    ref = DemoSetRef.of(get_task(task), get_profile("smoke"))
    demos_stage(ref, root, workers=1, progress=False)
    return root


def workdir_with_demos(dst: Path, task: str = "PickCube") -> Path:
    """`dst` holding the session's smoke demos (generated on first use, ~20 s)."""
    dst.mkdir(parents=True, exist_ok=True)
    shutil.copytree(_demo_root(task) / "demos", dst / "demos", dirs_exist_ok=True)
    return dst


def mlflow_runs(workdir: Path, uri: str | None = None):
    """All runs of the workdir's MLflow store as a DataFrame (mlflow.search_runs column names).

    Uses an explicit client: mlflow.set_tracking_uri would also set MLFLOW_TRACKING_URI in
    os.environ, which `--tracking-uri` reads, leaking one test's store into the next.
    """
    import pandas as pd
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri or f"sqlite:///{Path(workdir).resolve() / 'mlflow.db'}")
    rows = []
    for exp in client.search_experiments():
        for r in client.search_runs([exp.experiment_id], max_results=10_000):
            row = {"run_id": r.info.run_id, "status": r.info.status}
            row |= {f"tags.{k}": v for k, v in r.data.tags.items()}
            row |= {f"params.{k}": v for k, v in r.data.params.items()}
            row |= {f"metrics.{k}": v for k, v in r.data.metrics.items()}
            rows.append(row)
    return pd.DataFrame(rows)


def interruptible_worker(mark: str, mode: str = "normal", window_s: float = 10.0) -> None:
    """A spawned stand-in for a sweep worker (tests/test_sweeps.py): routes signals as
    sweeps.worker.worker_main does, writes `ready`, waits, and on an interrupt writes
    `interrupted`, spends a second cleaning up, then writes `clean`. `mode` "stuck": ignores
    both signals (a worker hung in native code); "swallow": the first KeyboardInterrupt is lost,
    as one raised inside a finaliser is ("Exception ignored in ...")."""
    import signal
    import time

    from bench import interrupts

    if mode == "stuck":
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
    else:
        interrupts.install_worker(window_s)
    with open(mark, "a") as f:
        f.write("ready\n")
    lost = mode != "swallow"
    while True:
        try:
            while True:
                time.sleep(0.05)
        except KeyboardInterrupt:
            if not lost:
                lost = True
                continue
            break
    with open(mark, "a") as f:
        f.write("interrupted\n")
    time.sleep(1.0)  # a second signal arriving now must not cut this short
    with open(mark, "a") as f:
        f.write("clean\n")
