"""Per-stage and whole-pipeline timings on simulated 224 x 171 frames, single thread.

Each stage is timed interleaved with its frozen pre-rewrite implementation (`reference`) on the
same frames, call by call (see `interleaved_ms`), so both see the same machine load; the
result's extra fields give the reference's median and p99 and the speed-up.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import numpy as np

from efrs_service.benchmarks import reference, reference_edges, reference_shape, reference_stairs
from efrs_service.benchmarks.timing import BenchResult, summarize_ms
from efrs_service.config import PipelineConfig, load_config
from efrs_service.perception.alignment import ground_rotation, ground_slab, slab_columns
from efrs_service.perception.change_point import find_edges_in_rows
from efrs_service.perception.classes import NUM_CLASSES, Terrain
from efrs_service.perception.pipeline import Pipeline
from efrs_service.perception.projection import window_image
from efrs_service.perception.slope import slope_deg
from efrs_service.perception.stairs import estimate_stairs
from efrs_service.perception.unknown import beyond_window, slab_window_shape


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


def interleaved_ms(
    items: Sequence, new: Callable[[object], object], old: Callable[[object], object], repeat: int
) -> tuple[np.ndarray, np.ndarray]:
    """Wall time in ms of `new` and of `old` on every item, `repeat` times, call by call.

    At each step `new` takes item i and `old` item i + n/2 (which goes first alternates): both
    then meet an item neither touched for half a pass, as cold in cache as in a stage-by-stage
    run, and over a pass both see every item.
    """
    clock = time.perf_counter_ns
    new_ns, old_ns = [], []
    n = len(items)
    for r in range(repeat):
        for i in range(n):
            calls = ((new, items[i], new_ns), (old, items[(i + n // 2) % n], old_ns))
            for fn, item, out in calls if (r + i) % 2 == 0 else calls[::-1]:
                t0 = clock()
                fn(item)
                out.append(clock() - t0)
    return np.asarray(new_ns) / 1e6, np.asarray(old_ns) / 1e6


def versus_reference(
    name: str, samples: tuple[np.ndarray, np.ndarray], median_max: float | None = None, p99_max: float | None = None
) -> BenchResult:
    new, old = samples
    result = summarize_ms(name, new, median_max=median_max, p99_max=p99_max)
    reference_median = float(np.median(old))
    result.extra["reference_median_ms"] = round(reference_median, 4)
    result.extra["reference_p99_ms"] = round(float(np.percentile(old, 99)), 4)
    result.extra["speedup"] = round(reference_median / result.median, 2) if result.median > 0 else float("nan")
    return result


def _countdown_cost(config: PipelineConfig, pairs: Sequence, repeat: int) -> BenchResult:
    """Issue 14's edge search and tracker as the pipeline runs them, frame after frame in walk order
    (the tracker's state depends on it), from the pipeline's own per-stage timing. With the real
    CNN: the search runs only on frames whose terrain is decided, not unknown."""
    pipeline = Pipeline(config)
    samples = []
    for _ in range(repeat):
        pipeline.reset()
        for frame, imu, _ in pairs:
            cost = pipeline.process(frame, imu).timings_ms.get("countdown")
            if cost is not None:
                samples.append(cost)
    return summarize_ms("pipeline: next change (edges + tracker)", np.asarray(samples), median_max=0.1)


def run(quick: bool) -> list[BenchResult]:
    config = load_config().pipeline
    geometry = config.geometry
    pairs = simulated_frames(quick)
    mount = config.mount.camera_to_imu  # as the pipeline passes it
    repeat = 1 if quick else 3
    slab_args = (geometry.slab_half_width_m, geometry.max_range_m, geometry.flying_pixel_jump)
    image_args = (geometry.window_m, geometry.pixel_m, geometry.image_size)

    # Warm caches and code paths once.
    pipeline = Pipeline(config, classifier=_constant_classifier)
    old_pipeline = reference.ReferencePipeline(config, classifier=_constant_classifier)
    for frame, imu, _ in pairs[:10]:
        pipeline.process(frame, imu)
        old_pipeline.process(frame, imu)

    def align(item):
        frame, imu, _ = item
        return ground_slab(frame.points, frame.confidence, ground_rotation(imu.quaternion, mount), *slab_args)[0]

    def old_align(item):
        frame, imu, _ = item
        return reference.ground_slab(frame.points, frame.confidence, reference.ground_rotation(imu.quaternion, mount),
                                     *slab_args)[0]  # fmt: skip

    # The window stage as each pipeline runs it: the new one from the slab's (2, N) x and z rows,
    # the reference from the (N, 2) slab.
    columns = []
    for frame, imu, _ in pairs:
        xz, _ = slab_columns(frame.points, frame.confidence, ground_rotation(imu.quaternion, mount), *slab_args)
        columns.append((xz, np.ascontiguousarray(xz.T)))
    slabs = [slab for _, slab in columns]
    windows = [reference.crop_window(s, geometry.window_m) for s in slabs]
    stair_windows = [w for w, (_, _, t) in zip(windows, pairs, strict=True) if Terrain(t.label).is_stairs] or windows
    d, min_points = config.stairs.inlier_distance_m, config.stairs.min_line_points

    results = [
        versus_reference("pipeline: align + slab (stages 1-2)", interleaved_ms(pairs, align, old_align, repeat),
                          median_max=0.15),
        versus_reference("pipeline: window + image (stage 3)", interleaved_ms(
            columns, lambda c: window_image(c[0], *image_args),
            lambda c: reference.binary_image(reference.crop_window(c[1], geometry.window_m), *image_args[1:]), repeat,
        ), median_max=0.05),
        versus_reference("pipeline: slope (stage 5)", interleaved_ms(
            windows, lambda w: slope_deg(w.points), lambda w: reference.slope_deg(w.points), repeat)),
        versus_reference("pipeline: stairs (stage 6)", interleaved_ms(
            stair_windows, lambda w: estimate_stairs(w.points, d, min_points),
            lambda w: reference.estimate_stairs(w.points, d, min_points), repeat,
        ), median_max=0.1),
        versus_reference("pipeline: stairs (C vs numpy)", interleaved_ms(
            stair_windows, lambda w: estimate_stairs(w.points, d, min_points),
            lambda w: reference_stairs.estimate_stairs(w.points, d, min_points), repeat,
        )),
        # The unknown answer's window shape as every frame runs it (the window, and the slab's points
        # past its far end), compiled against its numpy form.
        versus_reference("pipeline: unknown checks (window shape, C vs numpy)", interleaved_ms(
            [(w.points, s, c) for w, s, (c, _) in zip(windows, slabs, columns, strict=True) if w.points.shape[0]],
            lambda ws: slab_window_shape(ws[0], ws[2], float(ws[0][:, 0].max())),
            lambda ws: reference_shape.window_shape(ws[0], beyond_window(ws[1], float(ws[0][:, 0].max()))), repeat,
        )),
        _countdown_cost(config, pairs, repeat),
        # The search alone, compiled against its numpy form, on each frame's slab from its nearest point.
        versus_reference("pipeline: next change's edge search (C vs numpy)", interleaved_ms(
            [c for c, _ in columns if c.shape[1]],
            lambda c: find_edges_in_rows(c[0], c[1], float(c[0].min()), float(c[0].min()) + config.countdown.search_m),
            lambda c: reference_edges.find_edges_in_rows(c[0], c[1], float(c[0].min()),
                                                         float(c[0].min()) + config.countdown.search_m), repeat,
        )),
        versus_reference("pipeline: whole, without CNN", interleaved_ms(
            pairs, lambda p: pipeline.process(p[0], p[1]), lambda p: old_pipeline.process(p[0], p[1]), repeat,
        ), median_max=0.35, p99_max=3.0),
    ]  # fmt: skip
    for r in results:
        r.extra["frames"] = len(pairs)
    return results
