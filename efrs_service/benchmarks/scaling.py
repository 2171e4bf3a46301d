"""Cost against the sensor: the pipeline (without the CNN, whose input is always 100 x 100) on
the same walk rendered at the pico flexx's, the pico monstar's and the Kinect V2's resolution
and field of view. Per frame and per 10k valid points; a fit of ms = a + b * points says whether
the cost grows with the points alone (issue 13: linear, <= 1 ms per frame at 512 x 424)."""

from __future__ import annotations

import time

import numpy as np

from efrs_service.benchmarks.pipeline import _constant_classifier
from efrs_service.benchmarks.timing import BenchResult
from efrs_service.config import load_config
from efrs_service.perception.pipeline import Pipeline
from efrs_service.simulation.raycast import Intrinsics
from efrs_service.simulation.walk import WalkPlan, scenario

# name: (width, height, horizontal FOV deg, vertical FOV deg), from the makers' data sheets.
SENSORS = {
    "pico flexx 224 x 171": (224, 171, 62.0, 45.0),
    "pico monstar 352 x 287": (352, 287, 100.0, 85.0),
    "Kinect V2 512 x 424": (512, 424, 70.6, 60.0),
}
KINECT_MAX_MS = 1.0


def _frames(intrinsics: Intrinsics, plan: WalkPlan, indices: range) -> list[tuple]:
    """The plan's frames `indices` rendered with `intrinsics`, each with the IMU sample before it."""
    out = []
    for k in indices:
        frame, _truth = plan.render(k, intrinsics)
        j = int(np.searchsorted(plan.imu_host_ns, plan.frame_host_ns[k], side="right")) - 1
        out.append((frame, plan.imu_sample(max(j, 0)), int(np.count_nonzero(frame.confidence))))
    return out


def run(quick: bool) -> list[BenchResult]:
    config = load_config().pipeline
    plan = WalkPlan(scenario("level_stairs_up_level_ramp_down", np.random.default_rng(1)), 1,
                    duration_s=4.0 if quick else 16.0)  # fmt: skip
    indices = range(0, len(plan.frame_times), 2)
    rendered = {name: _frames(Intrinsics.from_fov(w, h, fh, fv), plan, indices)
                for name, (w, h, fh, fv) in SENSORS.items()}  # fmt: skip
    pipelines = {name: Pipeline(config, classifier=_constant_classifier) for name in SENSORS}
    for name, frames in rendered.items():  # warm each path once
        for frame, imu, _ in frames[:5]:
            pipelines[name].process(frame, imu)
    repeat = 1 if quick else 3
    samples: dict[str, list[tuple[float, int]]] = {name: [] for name in SENSORS}
    clock = time.perf_counter_ns
    # Frame by frame across the sensors, so a busy spell on this shared machine hits all alike.
    for _ in range(repeat):
        for i in range(len(indices)):
            for name in SENSORS:
                frame, imu, valid = rendered[name][i]
                t0 = clock()
                pipelines[name].process(frame, imu)
                samples[name].append(((clock() - t0) / 1e6, valid))
    ms = np.array([m for name in SENSORS for m, _ in samples[name]])
    points = np.array([p for name in SENSORS for _, p in samples[name]], dtype=float)
    slope, intercept = np.polyfit(points, ms, 1)
    results = []
    for name in SENSORS:
        per_frame = np.array([m for m, _ in samples[name]])
        valid = np.array([p for _, p in samples[name]], dtype=float)
        median, p99 = float(np.median(per_frame)), float(np.percentile(per_frame, 99))
        predicted = intercept + slope * float(np.median(valid))
        kinect = name.startswith("Kinect")
        results.append(BenchResult(
            f"scaling: pipeline without CNN, {name}", "ms", median, p99, len(per_frame),
            target=f"median <= {KINECT_MAX_MS:g} ms" if kinect else None,
            passed=(median <= KINECT_MAX_MS) if kinect else None,
            extra={"valid_points_median": int(np.median(valid)),
                   "ms_per_10k_points": float(np.median(per_frame / np.maximum(valid, 1.0) * 1e4)),
                   "linear_fit_ms": predicted, "fit_ms_per_10k_points": slope * 1e4, "fit_fixed_ms": intercept},
        ))  # fmt: skip
    return results
