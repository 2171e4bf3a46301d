"""Timing helpers shared by the benchmarks."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np


@dataclass
class BenchResult:
    name: str
    unit: str
    median: float
    p99: float
    count: int
    target: str | None = None
    passed: bool | None = None
    extra: dict[str, float | str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def time_calls(fn: Callable[[], object], repeat: int, warmup: int = 5) -> np.ndarray:
    """Wall time of each call in milliseconds, after a warm-up."""
    for _ in range(warmup):
        fn()
    out = np.empty(repeat)
    for i in range(repeat):
        t0 = time.perf_counter_ns()
        fn()
        out[i] = (time.perf_counter_ns() - t0) / 1e6
    return out


def summarize_ms(
    name: str, samples_ms: np.ndarray, median_max: float | None = None, p99_max: float | None = None
) -> BenchResult:
    median = float(np.median(samples_ms))
    p99 = float(np.percentile(samples_ms, 99))
    target_parts = []
    passed = None
    if median_max is not None:
        target_parts.append(f"median <= {median_max:g} ms")
        passed = median <= median_max
    if p99_max is not None:
        target_parts.append(f"p99 <= {p99_max:g} ms")
        passed = (passed is not False) and p99 <= p99_max
    return BenchResult(name, "ms", median, p99, len(samples_ms), ", ".join(target_parts) or None, passed)
