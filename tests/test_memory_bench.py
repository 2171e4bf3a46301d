"""`efrs bench --only memory`: the allocation watch finds full-frame arrays, stage 1 with the
pipeline's scratch buffers allocates none and gives the same slab, and the bench reports its
figures (the figures themselves are the bench's to judge)."""

from __future__ import annotations

import sys
import tracemalloc

import numpy as np

from efrs_service.benchmarks import memory
from efrs_service.benchmarks.pipeline import simulated_frames
from efrs_service.config import load_config
from efrs_service.perception.alignment import SlabScratch, ground_rotation, slab_columns

CONFIG = load_config().pipeline
GEOMETRY = CONFIG.geometry
SLAB_ARGS = (GEOMETRY.slab_half_width_m, GEOMETRY.max_range_m, GEOMETRY.flying_pixel_jump)


def watched(call, pixels: int) -> memory._AllocationWatch:
    watch = memory._AllocationWatch(pixels)
    tracemalloc.start()
    try:
        sys.setprofile(watch)
        try:
            call()
        finally:
            sys.setprofile(None)
    finally:
        tracemalloc.stop()
    return watch


def test_the_watch_counts_a_full_frame_array_and_not_a_point_array() -> None:
    h, w = 171, 224
    kept = []
    watch = watched(lambda: kept.extend([np.empty((h, w), np.float32), np.empty((2, 5000), np.float32)]), h * w)
    assert watch.full_frame_arrays((5000,)) == 1
    assert watch.largest >= h * w * 4
    # An array of points that happens to be a full frame's size is the points' (2 x 19152 x 4 = 224 x 171 x 4).
    watch = watched(lambda: kept.append(np.empty((2, h * w // 2), np.float32)), h * w)
    assert watch.full_frame_arrays((h * w // 2,)) == 0


def test_stage_one_with_scratch_allocates_no_full_frame_array_and_gives_the_same_slab() -> None:
    frame, imu, _ = simulated_frames(quick=True)[20]
    h, w = frame.points.shape[:2]
    rotation = ground_rotation(imu.quaternion, CONFIG.mount.camera_to_imu)
    scratch = SlabScratch()
    with_scratch = slab_columns(frame.points, frame.confidence, rotation, *SLAB_ARGS, scratch)  # sizes the scratch
    without = slab_columns(frame.points, frame.confidence, rotation, *SLAB_ARGS)
    assert with_scratch[1] == without[1] and np.array_equal(with_scratch[0], without[0])
    n = without[0].shape[1]
    assert 0 < n < h * w  # a slab, not the whole frame

    def stage(use: SlabScratch | None) -> memory._AllocationWatch:
        return watched(lambda: slab_columns(frame.points, frame.confidence, rotation, *SLAB_ARGS, use), h * w)

    assert stage(None).full_frame_arrays((n,)) >= 1  # the per-pixel distance from the slab's plane
    assert stage(scratch).full_frame_arrays((n,)) == 0


def test_the_bench_reports_the_full_frame_count_the_largest_allocation_and_the_working_set() -> None:
    results = memory.run(quick=True)
    assert [r.name for r in results] == [
        "memory: full-frame arrays allocated per frame (pipeline, steady state)",
        "memory: largest single allocation per frame",
        "memory: working set per frame (traced peak above the frame's start)",
    ]
    count, largest, working = results
    assert count.unit == "arrays" and count.target == "none in any frame" and count.count > 50
    assert count.passed is (count.extra["frames_with_one"] == 0)
    assert largest.unit == "kB" and 0 < largest.median <= largest.p99
    assert working.unit == "kB" and 0 < working.median <= working.p99
