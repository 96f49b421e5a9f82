"""`make test-slow`: `bench perf group` runs every arrangement end to end (spawned processes)."""

from __future__ import annotations

import pytest

from bench.perf import DEFAULT_ARRANGEMENTS, group_throughput

pytestmark = pytest.mark.slow


def test_group_throughput_reports_every_arrangement_against_the_first(capsys):
    rows = group_throughput(sizes=(1, 3), iters=2, repeats=1, profile="smoke")
    assert [(r["M"], r["arrangement"]) for r in rows] == [
        (m, a) for m in (1, 3) for a in DEFAULT_ARRANGEMENTS
    ]
    for r in rows:
        assert r["policies_per_s"] > 0 and r["peak_rss_mib"] > 50
        if r["arrangement"] == "one":
            assert r["ratio"] == 1.0
    assert "ratio = policies/s over 'one'" in capsys.readouterr().out
