"""`efrs bench --only service_load` on tiny numbers: the harness measures, judges and cleans up.

The targets are the bench's to judge on a quiet machine, not this test's."""

from __future__ import annotations

import math
import os
import threading

import pytest

from efrs_service.benchmarks import service_load
from efrs_service.benchmarks.timing import BenchResult

ROWS = ["capture_to_ws_ms", "ws_max_gap_s", "slow_clients_closed", "rest_estimate_ms", "loop_rate_hz",
        "rss_growth_mb", "rss_slope_mb_per_h", "threads", "counters", "cpu_percent_of_one_core"]  # fmt: skip


@pytest.mark.timeout(90)
def test_load_bench_measures_and_leaves_no_server_or_thread() -> None:
    threads_before = threading.active_count()
    run = service_load.measure(3.0, warmup_s=1.0, clients=10, slow=1, pollers=1, poll_hz=50.0, sample_s=1.0,
                               walk_s=4.0, settle_rss=False)  # fmt: skip

    assert [r.name for r in run.results] == [f"service_load.{name}" for name in ROWS]
    for result in run.results:
        assert isinstance(result, BenchResult)
        assert result.target, result
        reported_only = result.name.endswith(("cpu_percent_of_one_core", "rss_slope_mb_per_h"))  # too short
        assert result.passed is None if reported_only else isinstance(result.passed, bool), result
    by = {r.name.removeprefix("service_load."): r for r in run.results}
    ws, rest = by["capture_to_ws_ms"], by["rest_estimate_ms"]
    assert ws.count > 0 and 0 < ws.median <= ws.p99 and ws.extra["clients"] == 9
    assert rest.count > 0 and math.isfinite(rest.p99) and rest.extra["errors"] == 0
    assert by["loop_rate_hz"].median > 0 and by["cpu_percent_of_one_core"].median > 0
    assert by["slow_clients_closed"].extra["slow_clients"] == 1
    assert by["slow_clients_closed"].extra["connections"] >= 1
    assert by["ws_max_gap_s"].extra["closed"] == 0
    assert by["counters"].passed, by["counters"]

    # Samples: before the clients, 1 + 3 in the window, after the clients left. Threads are compared
    # with the window's start: a native thread Python does not list starts just after /readyz.
    assert len(run.samples) == 6
    before, start, after = run.samples[0], run.samples[1], run.samples[-1]
    assert after["websocket"] == 0 and after["fds"] <= before["fds"]
    assert after["threads"] <= start["threads"], (start["tids"], after["tids"])
    assert run.server_returncode is not None
    with pytest.raises(ProcessLookupError):
        os.kill(run.server_pid, 0)
    assert threading.active_count() == threads_before
