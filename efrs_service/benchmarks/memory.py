"""What one frame allocates on its way through the pipeline (issue 13: no full-frame array
allocated per frame in the loop's steady state), by tracemalloc.

Per frame, after a warm-up, `Pipeline.process` with the real CNN as the loop's step runs it:
- every C call (numpy, OpenCV) is watched through `sys.setprofile`: the traced memory it leaves
  allocated when it returns is the array it made. One whose size is a whole number of bytes per
  pixel of the frame (1, 2, 4, 8 or 12: a mask, an int16, a float32, a float64 or an xyz image),
  to within its object header, is a full-frame array, unless its size is just as well that of an
  array of the frame's slab or window points (a slab of 19 152 points makes (2, N) float32 rows
  exactly as large as a full-frame float32 image);
- the traced memory's peak above what was held before the call: the frame's whole working set.
numpy reports its buffers to tracemalloc; onnxruntime's own arena does not, so the CNN's working
memory is not in these figures. The watching slows the calls, which is why no time is taken here.
"""

from __future__ import annotations

import sys
import tracemalloc
from collections import Counter
from types import FrameType
from typing import Any

import numpy as np

from efrs_service.benchmarks.pipeline import simulated_frames
from efrs_service.benchmarks.timing import BenchResult
from efrs_service.config import load_config
from efrs_service.perception.pipeline import Pipeline

_WARMUP_FRAMES = 10
_BYTES_PER_PIXEL = (1, 2, 4, 8, 12)
_HEADER_SLACK = 256  # an ndarray object's own allocation, traced with its buffer
_LISTED_KB = 30.0  # call sites leaving at least this much are named in the result


class _AllocationWatch:
    """For each C call: how much traced memory it left allocated, and where it was called from."""

    def __init__(self, pixels: int) -> None:
        self.full_frame_sizes = [pixels * k for k in _BYTES_PER_PIXEL]
        self._starts: list[int] = []
        self.reset()
        self.sites: Counter[str] = Counter()
        self.full_frame_sites: Counter[str] = Counter()

    def reset(self) -> None:
        self.largest = 0
        self.candidates: list[tuple[int, str]] = []

    def full_frame_arrays(self, point_counts: tuple[int, ...]) -> int:
        """The candidates that are not, just as well, arrays of the frame's slab or window points."""
        found = 0
        for grown, site in self.candidates:
            if not any(0 <= grown - n * k <= _HEADER_SLACK for n in point_counts for k in (1, 2, 4, 8, 12, 16)):
                found += 1
                self.full_frame_sites[site] += 1
        return found

    def __call__(self, frame: FrameType, event: str, arg: Any) -> None:
        if event == "c_call":
            self._starts.append(tracemalloc.get_traced_memory()[0])
        elif event in ("c_return", "c_exception") and self._starts:
            grown = tracemalloc.get_traced_memory()[0] - self._starts.pop()
            # A module imported on first use (a lazy import in a rarely taken branch) is no frame's.
            if grown <= 0 or frame.f_code.co_filename.startswith("<frozen"):
                return
            self.largest = max(self.largest, grown)
            name = getattr(arg, "__qualname__", None) or getattr(arg, "__name__", None) or repr(arg)
            site = f"{name} at {frame.f_code.co_filename.rsplit('/', 1)[-1]}:{frame.f_lineno}"
            if any(0 <= grown - size <= _HEADER_SLACK for size in self.full_frame_sizes):
                self.candidates.append((grown, site))
            if grown >= _LISTED_KB * 1024:
                self.sites[site] = max(self.sites[site], grown)


def run(quick: bool) -> list[BenchResult]:
    config = load_config().pipeline
    pairs = simulated_frames(quick)
    height, width = pairs[0][0].points.shape[:2]
    pipeline = Pipeline(config)
    for frame, imu, _ in pairs[:_WARMUP_FRAMES]:
        pipeline.process(frame, imu)
    watch = _AllocationWatch(height * width)
    full_frame, largest_kb, peak_kb = [], [], []
    tracemalloc.start()
    try:
        for frame, imu, _ in pairs[_WARMUP_FRAMES:]:
            watch.reset()
            tracemalloc.reset_peak()
            before = tracemalloc.get_traced_memory()[0]
            sys.setprofile(watch)
            try:
                estimate = pipeline.process(frame, imu)
            finally:
                sys.setprofile(None)
            peak_kb.append((tracemalloc.get_traced_memory()[1] - before) / 1024)
            view = pipeline.last_view
            window_points = view.window.points.shape[0] if view is not None else 0
            full_frame.append(watch.full_frame_arrays((estimate.slab_points or 0, window_points)))
            largest_kb.append(watch.largest / 1024)
    finally:
        tracemalloc.stop()
    frames = len(full_frame)
    sites = "; ".join(f"{kb / 1024:.0f} kB {site}" for site, kb in watch.sites.most_common(6))
    counts = np.asarray(full_frame, dtype=float)
    return [
        BenchResult("memory: full-frame arrays allocated per frame (pipeline, steady state)", "arrays",
                    float(np.median(counts)), float(np.percentile(counts, 99)), frames,
                    target="none in any frame", passed=bool(counts.max() == 0),
                    extra={"frames": frames, "frame": f"{width} x {height}", "frames_with_one": int((counts > 0).sum()),
                           "where": "; ".join(f"{n}x {site}" for site, n in watch.full_frame_sites.most_common(4))}),
        BenchResult("memory: largest single allocation per frame", "kB", round(float(np.median(largest_kb)), 1),
                    round(float(np.percentile(largest_kb, 99)), 1), frames,
                    extra={"full_frame_float32_kB": round(height * width * 4 / 1024, 1), "largest_sites": sites}),
        BenchResult("memory: working set per frame (traced peak above the frame's start)", "kB",
                    round(float(np.median(peak_kb)), 1), round(float(np.percentile(peak_kb, 99)), 1), frames),
    ]  # fmt: skip
