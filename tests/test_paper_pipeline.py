"""The paper's pipeline as written (`benchmarks/paper_pipeline.py`), the yardstick of issue 13's
speed-up: it agrees with the production pipeline where both are exact (noise-free static views),
and the CNN bench reports the speed-up over it, measured interleaved."""

from __future__ import annotations

import math

import pytest

from efrs_service.benchmarks.paper_pipeline import PaperPipeline, slope_eq4, stairs_eq5
from efrs_service.config import load_config
from efrs_service.perception.classes import Terrain
from efrs_service.perception.pipeline import Pipeline
from efrs_service.simulation.walk import TerrainSegment, render_static

CONFIG = load_config().pipeline
SCENES = {
    "level": ((TerrainSegment(Terrain.LEVEL_GROUND, 4.0),), 0.5, 40.0),
    "ramp": ((TerrainSegment(Terrain.LEVEL_GROUND, 0.2), TerrainSegment(Terrain.UP_RAMP, 4.0, slope_deg=10.0)), 0.5, 40.0),
    "stairs": ((TerrainSegment(Terrain.LEVEL_GROUND, 0.6), TerrainSegment(Terrain.UP_STAIRS, 2.4, tread_m=0.30, riser_m=0.16)),
               0.5, 35.0),
}  # fmt: skip


@pytest.fixture(scope="module")
def pipelines() -> tuple[Pipeline, PaperPipeline]:
    return Pipeline(CONFIG), PaperPipeline(CONFIG)


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_the_paper_pipeline_agrees_with_production_on_exact_views(scene: str, pipelines) -> None:
    production, paper = pipelines
    segments, height, pitch = SCENES[scene]
    frame, imu = render_static(segments, height, pitch, noise=False, seed=1)
    for _ in range(8):  # both filters settle on the view
        ours, theirs = production.process(frame, imu), paper.process(frame, imu)
    assert ours.valid and theirs.filtered_class == ours.filtered_class == {"level": "level_ground", "ramp": "up_ramp",
                                                                          "stairs": "up_stairs"}[scene]  # fmt: skip
    if scene == "stairs":
        assert theirs.stair_height_m == pytest.approx(0.16, abs=0.01)
        assert theirs.stair_height_m == pytest.approx(ours.stair_height_m, abs=0.01)
    else:
        assert theirs.slope_deg == pytest.approx(ours.slope_deg, abs=0.5)
    production.reset()
    paper.history.clear()


def test_eq4_and_eq5_on_hand_made_points() -> None:
    import numpy as np

    x = np.linspace(0.3, 1.3, 200)
    assert slope_eq4(x, 0.1 * x) == pytest.approx(math.degrees(math.atan(0.1)), abs=1e-9)
    assert slope_eq4(np.full(5, 1.0), np.arange(5.0)) is None
    # Two treads: 120 points at z 0 up to x 0.8, 80 at z 0.17 up to x 1.1.
    x = np.concatenate([np.linspace(0.3, 0.8, 120), np.linspace(0.8, 1.1, 80)])
    z = np.concatenate([np.zeros(120), np.full(80, 0.17)])
    width, height = stairs_eq5(x, z, 0.02, np.random.default_rng(0))
    assert height == pytest.approx(0.17, abs=1e-9) and width == pytest.approx(0.3, abs=1e-9)
    assert stairs_eq5(x[:1], z[:1], 0.02, np.random.default_rng(0)) is None


def test_the_cnn_bench_reports_the_speedup_over_the_paper_pipeline() -> None:
    from efrs_service.benchmarks import cnn

    results = {r.name: r for r in cnn.run(quick=True)}
    row = results["pipeline: whole, with CNN, against the paper's as written (interleaved)"]
    assert row.target == "speed-up >= 4x" and row.count > 50 and 0 < row.median <= row.p99
    assert row.extra["reference_median_ms"] > 0  # the paper's pipeline is this row's reference
    assert math.isclose(row.extra["speedup"], row.extra["reference_median_ms"] / row.median, rel_tol=0.01, abs_tol=0.01)
    assert row.passed is (row.extra["speedup"] >= 4.0)
