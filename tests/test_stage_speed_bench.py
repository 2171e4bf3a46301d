"""`efrs bench --only pipeline` times every stage against its frozen reference and reports the speed-up.

Well-formed figures only: the timing targets are the bench's to judge, shared machines are too noisy.
"""

from __future__ import annotations

import math

from efrs_service.benchmarks import pipeline


def test_pipeline_bench_reports_each_stage_against_the_reference() -> None:
    results = pipeline.run(quick=True)
    names = [r.name for r in results]
    assert names == [
        "pipeline: align + slab (stages 1-2)",
        "pipeline: window + image (stage 3)",
        "pipeline: slope (stage 5)",
        "pipeline: stairs (stage 6)",
        "pipeline: whole, without CNN",
    ]
    for r in results:
        assert r.unit == "ms" and r.count > 0 and 0 < r.median <= r.p99, r
        assert r.extra["reference_median_ms"] > 0 and r.extra["reference_p99_ms"] > 0, r
        assert math.isclose(r.extra["speedup"], r.extra["reference_median_ms"] / r.median, rel_tol=0.01, abs_tol=0.01)
    targets = {r.name: r.target for r in results}
    assert targets["pipeline: align + slab (stages 1-2)"] == "median <= 0.15 ms"
    assert targets["pipeline: whole, without CNN"] == "median <= 0.35 ms, p99 <= 3 ms"
