"""Per-stage and whole-pipeline timings on simulated 224 x 171 frames, single thread."""

from __future__ import annotations

import numpy as np

from efrs_service.benchmarks.timing import BenchResult, summarize_ms, time_calls
from efrs_service.config import load_config
from efrs_service.perception.alignment import ground_rotation, ground_slab
from efrs_service.perception.classes import NUM_CLASSES, Terrain
from efrs_service.perception.pipeline import Pipeline
from efrs_service.perception.projection import binary_image, crop_window
from efrs_service.perception.slope import slope_deg
from efrs_service.perception.stairs import estimate_stairs


def _constant_classifier(image: np.ndarray) -> np.ndarray:
    """Stands for "no CNN" so the whole-pipeline figure is the geometry's own cost."""
    return np.full(NUM_CLASSES, 1.0 / NUM_CLASSES, dtype=np.float32)


def simulated_frames(quick: bool):
    from efrs_service.simulation.walk import scenario, simulate_walk

    walk = simulate_walk(
        scenario("level_stairs_up_level_ramp_down", np.random.default_rng(1)), seed=1, duration_s=4.0 if quick else 20.0
    )
    imu_times = np.array([s.host_time_ns for s in walk.imu])
    pairs = []
    for frame, truth in zip(walk.frames, walk.truths, strict=True):
        i = int(np.searchsorted(imu_times, frame.host_time_ns, side="right")) - 1
        if i >= 0:
            pairs.append((frame, walk.imu[i], truth))
    return pairs


def run(quick: bool) -> list[BenchResult]:
    config = load_config().pipeline
    geometry = config.geometry
    pairs = simulated_frames(quick)
    mount = np.asarray(config.mount.camera_to_imu)
    repeat = 1 if quick else 3

    def cycle(fn):
        samples = []
        for _ in range(repeat):
            for item in pairs:
                samples.extend(time_calls(lambda item=item: fn(item), 1, warmup=0))
        return np.asarray(samples)

    # Warm caches and code paths once.
    pipeline = Pipeline(config, classifier=_constant_classifier)
    for frame, imu, _ in pairs[:10]:
        pipeline.process(frame, imu)

    def whole(item):
        return pipeline.process(item[0], item[1])

    def align(item):
        frame, imu, _ = item
        rotation = ground_rotation(imu.quaternion, mount)
        return ground_slab(frame.points, frame.confidence, rotation, geometry.slab_half_width_m,
                           geometry.max_range_m, geometry.flying_pixel_jump)[0]  # fmt: skip

    slabs = [align(item) for item in pairs]
    windows = [crop_window(s, geometry.window_m) for s in slabs]
    stair_windows = [w for w, (_, _, t) in zip(windows, pairs, strict=True) if Terrain(t.label).is_stairs] or windows
    d, min_points = config.stairs.inlier_distance_m, config.stairs.min_line_points

    def per_item(values, fn):
        out = []
        for _ in range(repeat):
            for v in values:
                out.extend(time_calls(lambda v=v: fn(v), 1, warmup=0))
        return np.asarray(out)

    results = [
        summarize_ms("pipeline: align + slab (stages 1-2)", cycle(align)),
        summarize_ms("pipeline: window + image (stage 3)", per_item(slabs, lambda s: binary_image(
            crop_window(s, geometry.window_m), geometry.pixel_m, geometry.image_size))),
        summarize_ms("pipeline: slope (stage 5)", per_item(windows, lambda w: slope_deg(w.points))),
        summarize_ms("pipeline: stairs (stage 6)", per_item(stair_windows, lambda w: estimate_stairs(
            w.points, d, min_points)), median_max=0.2),
        summarize_ms("pipeline: whole, without CNN", cycle(whole), median_max=1.0, p99_max=3.0),
    ]  # fmt: skip
    for r in results:
        r.extra["frames"] = len(pairs)
    return results
