"""Sensor faults through the whole service (`efrs bench --only faults`): how long until a client
sees each fault, and until it sees valid data again after the repair.

The real app, loop and live drivers on the roypy fake and the MTi emulator (fakes/service_rig.py);
times are from the fault (or the repair) to the first WebSocket message that shows it, and to
/readyz answering 503 (or 200 again).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from efrs_service.benchmarks.timing import BenchResult

DETECT_TARGET_MS = 100.0
RECOVER_TARGET_MS = 2000.0


def _ms_since(t0: int) -> float:
    return (time.monotonic_ns() - t0) / 1e6


def _readyz(rig: Any, status: int, t0: int, timeout_s: float) -> float:
    while rig.get("/readyz").status_code != status:
        if _ms_since(t0) > timeout_s * 1000:
            return float("nan")
        time.sleep(0.005)
    return _ms_since(t0)


def _measure(rig: Any, fault: Callable[[], None], repair: Callable[[], None], outage_s: float,
             invalid: Callable[[dict], bool]) -> dict[str, Any]:  # fmt: skip
    rig.wait_ready(15)
    rig.watcher.first_after(time.monotonic_ns(), lambda m: m.get("valid") is True, 5)
    t0 = time.monotonic_ns()
    fault()
    seen_ms, message = rig.watcher.first_after(t0, lambda m: not m.get("valid"), 5)
    not_ready_ms = _readyz(rig, 503, t0, 5)
    time.sleep(max(0.0, outage_s - _ms_since(t0) / 1000))
    t1 = time.monotonic_ns()
    repair()
    valid_ms, _ = rig.watcher.first_after(t1, lambda m: m.get("valid") is True, 10)
    ready_ms = _readyz(rig, 200, t1, 10)
    return {"detect_ms": seen_ms, "reason_ok": float(invalid(message)), "reason": message.get("reason"),
            "not_ready_ms": not_ready_ms, "recover_ms": valid_ms, "ready_ms": ready_ms}  # fmt: skip


def _faults(rig: Any) -> dict[str, tuple[Callable[[], None], Callable[[], None], float, set[str]]]:
    from fakes.service_rig import INVALID, LEVEL

    def frames(source: object) -> Callable[[], None]:
        return lambda: rig.camera_hw.frames.__setitem__("source", source)

    imu, camera = {"imu_stale", "imu_disconnected"}, {"camera_stale", "camera_disconnected"}
    return {
        "imu_unplug_1s": (rig.emulator.unplug, rig.emulator.replug, 1.0, imu),
        "imu_stall_0.5s": (lambda: rig.emulator.stall(0.5), lambda: None, 0.5, imu),
        "camera_unplug_1s": (rig.camera_hw.unplug, rig.camera_hw.replug, 1.0, camera),
        "camera_frames_stop": (rig.camera_hw.stall, lambda: None, 0.0, camera),  # the watchdog reopens it
        "camera_all_pixels_invalid": (frames(INVALID), frames(LEVEL), 0.5, {"no_points"}),
        "both_unplug_1s": (lambda: (rig.camera_hw.unplug(), rig.emulator.unplug()),
                           lambda: (rig.camera_hw.replug(), rig.emulator.replug()), 1.0, camera),
    }  # fmt: skip


def run(quick: bool) -> list[BenchResult]:
    from fakes.service_rig import live_service

    repeats = 1 if quick else 5
    rows: dict[str, list[dict[str, Any]]] = {}
    with live_service() as rig:
        for _ in range(repeats):
            for name, (fault, repair, outage_s, reasons) in _faults(rig).items():
                rows.setdefault(name, []).append(
                    _measure(rig, fault, repair, outage_s, lambda m, r=reasons: m.get("reason") in r))
    results = []
    for name, runs in rows.items():
        detect = np.array([r["detect_ms"] for r in runs])
        recover = np.array([r["recover_ms"] for r in runs])
        ok = all(r["reason_ok"] for r in runs)
        extra: dict[str, float | str] = {
            "runs": len(runs), "reason_right": "yes" if ok else "NO",
            "first_reasons": "/".join(sorted({str(r["reason"]) for r in runs})),
            "not_ready_ms_max": round(float(np.nanmax([r["not_ready_ms"] for r in runs])), 1),
            "recover_ms_median": round(float(np.median(recover)), 1), "recover_ms_max": round(float(recover.max()), 1),
            "ready_again_ms_max": round(float(np.nanmax([r["ready_ms"] for r in runs])), 1),
        }  # fmt: skip
        passed = bool(ok and detect.max() <= DETECT_TARGET_MS and recover.max() <= RECOVER_TARGET_MS)
        results.append(BenchResult(
            f"faults.{name}", "ms", float(np.median(detect)), float(detect.max()), len(runs),
            f"seen <= {DETECT_TARGET_MS:g} ms (p99 column: worst), valid again <= {RECOVER_TARGET_MS:g} ms", passed,
            extra,
        ))  # fmt: skip
    return results
