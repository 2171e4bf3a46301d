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
        "pipeline: stairs (C vs numpy)",
        "pipeline: unknown checks (window shape, C vs numpy)",
        "pipeline: next change (edges + tracker)",
        "pipeline: next change's edge search (C vs numpy)",
        "pipeline: whole, without CNN",
    ]
    for r in results:
        assert r.unit == "ms" and r.count > 0 and 0 < r.median <= r.p99, r
        if r.name == "pipeline: next change (edges + tracker)":
            assert "reference_median_ms" not in r.extra  # new since the reference froze: nothing to compare with
            continue
        assert r.extra["reference_median_ms"] > 0 and r.extra["reference_p99_ms"] > 0, r
        assert math.isclose(r.extra["speedup"], r.extra["reference_median_ms"] / r.median, rel_tol=0.01, abs_tol=0.01)
    targets = {r.name: r.target for r in results}
    assert targets["pipeline: align + slab (stages 1-2)"] == "median <= 0.15 ms"
    assert targets["pipeline: stairs (stage 6)"] == "median <= 0.1 ms"
    assert targets["pipeline: whole, without CNN"] == "median <= 0.35 ms, p99 <= 3 ms"
    assert targets["pipeline: next change (edges + tracker)"] == "median <= 0.1 ms"


def test_paced_calls_come_a_camera_period_apart() -> None:
    import time

    from efrs_service.benchmarks.cnn import paced_ms

    starts: list[float] = []
    t0 = time.monotonic()
    samples = paced_ms(lambda _: starts.append(time.monotonic()), range(6), 0.02)
    assert samples.shape == (6,) and (samples >= 0).all()
    # On a schedule: no call early, and a late one does not push the others back.
    early = [i for i, t in enumerate(starts) if t < t0 + (i + 1) * 0.02 - 1e-3]
    assert not early, [round(t - t0, 4) for t in starts]
    assert starts[-1] <= t0 + 6 * 0.02 + 0.1, [round(t - t0, 4) for t in starts]


def test_cnn_bench_reports_the_paced_pipeline_beside_the_back_to_back_one() -> None:
    from efrs_service.benchmarks import cnn

    results = {r.name: r for r in cnn.run(quick=True)}
    hot, cold = results["pipeline: whole, with CNN"], results["pipeline: whole, with CNN, frames 22 ms apart"]
    assert cold.count == 60 and 0 < cold.median <= cold.p99
    assert cold.extra["back_to_back_median_ms"] == round(hot.median, 4)
    assert math.isclose(cold.extra["paced_over_back_to_back"], cold.median / hot.median, rel_tol=0.01, abs_tol=0.01)


def test_profile_writes_where_the_time_goes(tmp_path) -> None:
    """`efrs bench --profile DIR`: the raw cProfile and a summary whose per-file lines count the
    numpy calls a stage makes to that stage's file."""
    import pstats

    import numpy as np

    from efrs_service.benchmarks.profiling import profiled
    from efrs_service.cli import build_parser
    from efrs_service.perception.stairs import estimate_stairs

    rng = np.random.default_rng(0)
    x = rng.uniform(0.3, 1.3, 3000)
    points = np.column_stack((x, -0.5 + 0.15 * np.floor((x - 0.3) / 0.3) + rng.normal(0, 0.002, x.size)))
    result = profiled("stairs", tmp_path, lambda: [estimate_stairs(points, 0.02, 10) for _ in range(20)])
    assert len(result) == 20 and result[0] is not None
    assert pstats.Stats(str(tmp_path / "stairs.prof")).total_tt > 0
    summary = (tmp_path / "stairs.txt").read_text()
    stage = next(line for line in summary.splitlines() if line.endswith("efrs_service/perception/stairs.py"))
    assert float(stage.split()[0]) > 0.0 and "functions by tottime" in summary and "functions by cumulative" in summary
    args = build_parser().parse_args(["bench", "--only", "pipeline", "--profile", str(tmp_path)])
    assert args.profile == tmp_path


def test_scaling_bench_renders_each_sensor_and_fits_cost_to_points() -> None:
    """`efrs bench --only scaling`: the same walk at three resolutions; more pixels, more valid
    points, and figures per 10k points from one linear fit."""
    from efrs_service.benchmarks import scaling

    results = scaling.run(quick=True)
    assert [r.name.split(", ")[-1] for r in results] == list(scaling.SENSORS)
    points = [r.extra["valid_points_median"] for r in results]
    assert points[0] < points[1] < points[2], points
    for r in results:
        assert r.unit == "ms" and r.count > 0 and 0 < r.median <= r.p99, r
        assert r.extra["ms_per_10k_points"] > 0 and r.extra["fit_ms_per_10k_points"] > 0
    assert results[-1].target == "median <= 1 ms" and results[-1].passed is not None
    assert all(r.target is None for r in results[:-1])
