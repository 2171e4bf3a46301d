"""Feature errors on the walk simulator, true class given (issue 2's feature targets).

Frames whose window is one class only; the pipeline runs for real, with an oracle in place of
the classifier so that the figures are those of the geometry stages alone.
"""

from __future__ import annotations

import numpy as np

from efrs_service.benchmarks.timing import BenchResult
from efrs_service.config import PipelineConfig, load_config
from efrs_service.offline.inputs import merge_by_host_time
from efrs_service.offline.stream import run_stream
from efrs_service.perception.classes import NUM_CLASSES, Terrain
from efrs_service.perception.filters import RawArgmax

SCENARIOS = ("level_stairs_up_level_ramp_down", "ramp_up_level_stairs_down", "random", "random")


class _Oracle:
    def __init__(self) -> None:
        self.label = Terrain.LEVEL_GROUND

    def __call__(self, image: np.ndarray) -> np.ndarray:
        p = np.zeros(NUM_CLASSES, dtype=np.float32)
        p[self.label] = 1.0
        return p


def feature_errors(walks, config: PipelineConfig) -> dict[str, np.ndarray | int]:
    from efrs_service.offline.inputs import SensorStream
    from efrs_service.perception.pipeline import Pipeline

    slope_abs, width_rel, height_rel = [], [], []
    stair_frames = width_known = 0
    for walk in walks:
        oracle = _Oracle()
        pipeline = Pipeline(config, classifier=oracle, decision_filter=RawArgmax())
        truths = iter(walk.truths)

        def items(walk=walk, truths=truths, oracle=oracle):
            for item in merge_by_host_time(walk.frames, walk.imu):
                if hasattr(item, "points"):
                    oracle.label = Terrain(next(truths).label)
                yield item

        stream = SensorStream(None, items())
        for estimate, truth in zip(run_stream(stream, config, pipeline), walk.truths, strict=True):
            if not (truth.pure and estimate.valid):
                continue
            if Terrain(truth.label).is_stairs:
                stair_frames += 1
                if estimate.stair_height_m is not None:
                    height_rel.append(abs(estimate.stair_height_m - truth.stair_height_m) / truth.stair_height_m)
                if estimate.stair_width_m is not None:
                    width_known += 1
                    width_rel.append(abs(estimate.stair_width_m - truth.stair_width_m) / truth.stair_width_m)
            elif estimate.slope_deg is not None:
                slope_abs.append(abs(estimate.slope_deg - truth.slope_deg))
    return {
        "slope_abs_deg": np.asarray(slope_abs),
        "width_rel": np.asarray(width_rel),
        "height_rel": np.asarray(height_rel),
        "stair_frames": stair_frames,
        "width_known": width_known,
    }


def simulated_walks(quick: bool):
    from efrs_service.simulation.walk import scenario, simulate_walk

    names = SCENARIOS[:2] if quick else SCENARIOS
    for seed, name in enumerate(names, start=100):
        yield simulate_walk(scenario(name, np.random.default_rng(seed)), seed, duration_s=8.0 if quick else None)


def run(quick: bool) -> list[BenchResult]:
    config = load_config().pipeline
    e = feature_errors(simulated_walks(quick), config)
    out = []

    def add(name, values, unit, median_max, p90_max=None):
        if values.size == 0:
            out.append(BenchResult(name, unit, float("nan"), float("nan"), 0, "no frames", False))
            return
        median, p90 = float(np.median(values)), float(np.percentile(values, 90))
        passed = median <= median_max and (p90_max is None or p90 <= p90_max)
        target = f"median <= {median_max:g}" + (f", p90 <= {p90_max:g}" if p90_max is not None else "")
        out.append(BenchResult(name, unit, median, float(np.percentile(values, 99)), int(values.size), target, passed,
                               {"p90": round(p90, 4)}))  # fmt: skip

    add("features: slope abs error (walk sim)", e["slope_abs_deg"], "deg", 0.5)
    add("features: stair width rel error", e["width_rel"] * 100, "%", 3.0, 8.0)
    add("features: stair height rel error", e["height_rel"] * 100, "%", 3.0, 8.0)
    if out and e["stair_frames"]:
        out[1].extra["width_known_fraction"] = round(e["width_known"] / e["stair_frames"], 3)
    return out
