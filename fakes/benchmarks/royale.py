"""The Royale driver's onNewData: copying one 224x171 DepthData into a DepthFrame, through the fake roypy.

Timed as the SDK calls it: the driver's registered listener, so npoints() (the wrapper's own copy
into a float64 array), the float32/uint8 conversion, the invalid-pixel masking and the latest-slot
store are all in the figure. The per-point fallback (Royale 3.x, or a build without numpy) is timed
for information; it has no target because it cannot keep up with 45 fps in pure Python.
"""

from __future__ import annotations

import functools

from drivers.royale import PicoFlexxCamera
from drivers.royale.session import make_depth_listener
from drivers.types import PICO_FLEXX_HEIGHT, PICO_FLEXX_WIDTH
from efrs_service.benchmarks.timing import BenchResult, summarize_ms, time_calls
from fakes.roypy_fake import depth_data, make_roypy, tilted_plane

# One frame at 45 fps is 22 ms; the callback blocks Royale's processing thread, so it must be a small share.
MEDIAN_MAX_MS = 2.0
P99_MAX_MS = 5.0


def _callback(flavour: str):
    roypy = make_roypy(flavour)
    cam = PicoFlexxCamera(roypy_module=roypy)
    listener = make_depth_listener(roypy, functools.partial(cam._on_data, cam._generation))
    points, confidence = tilted_plane(PICO_FLEXX_WIDTH, PICO_FLEXX_HEIGHT)
    data = depth_data(flavour, points, confidence)
    return cam, listener, data


def run(quick: bool) -> list[BenchResult]:
    results = []
    for flavour in ("4.11", "5.12"):
        cam, listener, data = _callback(flavour)
        samples = time_calls(lambda listener=listener, data=data: listener.onNewData(data), 50 if quick else 500)
        npoints = time_calls(data.npoints, 20 if quick else 200)
        result = summarize_ms(
            f"royale.callback_copy[{flavour} npoints]", samples, median_max=MEDIAN_MAX_MS, p99_max=P99_MAX_MS
        )
        result.extra["sdk_npoints_median_ms"] = round(float(sorted(npoints)[len(npoints) // 2]), 3)
        result.extra["frames"] = cam.status.frames
        cam.close()
        results.append(result)
    cam, listener, data = _callback("3.21")
    samples = time_calls(lambda: listener.onNewData(data), 3 if quick else 20, warmup=1)
    results.append(summarize_ms("royale.callback_copy[3.21 per-point]", samples))
    cam.close()
    return results
