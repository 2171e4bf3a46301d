"""Walk simulator: time to render one 224 x 171 frame (ray cast, ToF noise, truth)."""

from __future__ import annotations

import time

import numpy as np

from efrs_service.benchmarks.timing import BenchResult, summarize_ms


def run(quick: bool) -> list[BenchResult]:
    from efrs_service.simulation.walk import WalkPlan, scenario

    plan = WalkPlan(scenario("level_stairs_up_level_ramp_down", np.random.default_rng(0)), 0,
                    duration_s=4.0 if quick else 20.0)  # fmt: skip
    samples = []
    for k in range(len(plan.frame_times)):
        t0 = time.perf_counter_ns()
        plan.render(k)
        samples.append((time.perf_counter_ns() - t0) / 1e6)
    return [summarize_ms("walk simulator: render one frame", np.asarray(samples), median_max=20.0)]
