"""`efrs bench --only service` end to end on a short walk: well-formed figures, no server left behind.

The timing targets are the bench's to judge, not this test's: shared machines are too noisy."""

from __future__ import annotations

import math
import os

import pytest

from efrs_service.benchmarks import service
from efrs_service.benchmarks.clients import CLIENT_NICE, raised_priority
from efrs_service.benchmarks.timing import BenchResult

NAMES = ["service.capture_to_ws_ms", "service.rest_estimate_ms", "service.loop_rate_hz",
         "service.cpu_percent_of_one_core", "service.rss_mb"]  # fmt: skip


@pytest.mark.timeout(90)
def test_service_bench_measures_and_leaves_no_server() -> None:
    run = service.measure(walk_s=3.0, load_s=2.0, warmup_s=0.5, clients=4, poll_hz=50.0)

    assert [r.name for r in run.results] == NAMES
    for result in run.results:
        assert isinstance(result, BenchResult)
        assert math.isfinite(result.median) and math.isfinite(result.p99), result
        assert result.count > 0, result
        assert isinstance(result.passed, bool), result
    assert run.messages > 0
    ws, rest, loop, cpu, rss = run.results
    assert ws.extra["clients"] == 4 and ws.extra["messages"] == run.messages
    # A Python process with numpy, OpenCV and onnxruntime loaded holds tens of MB at least.
    assert 30 < rss.median <= rss.p99, rss
    assert 0 < ws.median <= ws.p99
    assert rest.extra["errors"] == 0
    assert loop.median > 0 and cpu.median > 0

    assert run.server_returncode is not None
    with pytest.raises(ProcessLookupError):
        os.kill(run.server_pid, 0)
    # The clients' priority is said with the figures, and the server does not inherit it.
    assert ws.extra["client_priority"] in (f"nice {CLIENT_NICE}", "normal (not root)")


def test_raised_priority_is_the_blocks_and_only_where_permitted() -> None:
    before = os.getpriority(os.PRIO_PROCESS, 0)
    with raised_priority(before - 1) as took:
        inside = os.getpriority(os.PRIO_PROCESS, 0)
    assert os.getpriority(os.PRIO_PROCESS, 0) == before
    if os.geteuid() == 0:
        assert took and inside == before - 1
    else:
        assert not took and inside == before
