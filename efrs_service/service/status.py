"""/api/v1/status and /readyz: what the service says about itself, from the runtime's parts."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from drivers.types import SensorState, SensorStatus
from efrs_service.service.message import EstimateMessage
from efrs_service.service.runtime import ServiceRuntime


def _sensor(status: SensorStatus, newest_ns: int | None, now_ns: int, connector: Any) -> dict[str, Any]:
    extra = {k: v for k, v in status.extra.items() if isinstance(v, str | int | float | bool) or v is None}
    return {
        "source": status.source,
        "state": status.state.value,
        "fps": extra.pop("fps", None),
        "frame_age_ms": None if newest_ns is None else round((now_ns - newest_ns) / 1e6, 1),
        "frames": status.frames,
        "reconnects": status.reconnects,
        "last_error": status.last_error or (connector.last_error if connector is not None else None),
        "connect_attempts": connector.attempts if connector is not None else None,
        "extra": extra,
    }


def _percentiles(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for key in sorted({k for row in rows for k in row}):
        values = np.asarray([row[key] for row in rows if key in row])
        if values.size:
            out[key] = {"p50": round(float(np.median(values)), 4), "p99": round(float(np.percentile(values, 99)), 4)}
    return out


def status_report(rt: ServiceRuntime) -> dict[str, Any]:
    now = rt.clock()
    loop, stats = rt.loop, rt.loop.stats
    health = loop.health(now)
    camera_ns = None if health.camera.age_ms is None else now - int(health.camera.age_ms * 1e6)
    imu_ns = None if health.imu.age_ms is None else now - int(health.imu.age_ms * 1e6)
    loop_ms = np.asarray(stats.loop_ms) if stats.loop_ms else None
    clock = rt.sensors.clock
    recording, last_recording = rt.recorder.current, rt.recorder.last
    return {
        "service": {"version": rt.version(), "source": rt.sensors.kind, "uptime_s": round(time.time() - rt.started_unix, 1),
                    "description": rt.sensors.description, "max_rate_hz": rt.config.service.max_rate_hz,
                    "max_age_ms": rt.config.service.max_age_ms, "token_configured": bool(rt.token)},
        "sensors": {
            "camera": _sensor(rt.sensors.camera.status, camera_ns, now, rt.connectors.get("camera")),
            "imu": _sensor(rt.sensors.imu.status, imu_ns, now, rt.connectors.get("imu")),
        },
        "model": rt.model_info(),
        "filter": rt.filter_info(),
        "loop": {
            "running": loop.running,
            "rate_hz": rt.sensors.camera.status.extra.get("fps"),
            "processed": stats.processed, "skipped": stats.skipped, "rate_limited": stats.rate_limited,
            "seam_frames": stats.seam_frames, "resets": stats.resets, "errors": stats.errors,
            "imu_samples": stats.imu_samples, "imu_missed": stats.imu_missed, "published": stats.published,
            "invalid": dict(stats.invalid),
            "loop_ms": None if loop_ms is None else {"p50": round(float(np.median(loop_ms)), 4),
                                                     "p99": round(float(np.percentile(loop_ms, 99)), 4)},
            "stage_ms": _percentiles(list(stats.timings)),
        },
        "clients": {"websocket": len(rt.hub.clients), "connected_total": rt.hub.connected_total,
                    "conflated": rt.hub.conflated_total, "rejected": rt.hub.rejected_total,
                    "direct_writes": rt.hub.direct_total, "rate_skipped": rt.hub.rate_skipped_total},
        "recording": recording.describe() if recording is not None else None,
        "last_recording": last_recording.describe() if last_recording is not None else None,
        "replay": None if clock is None else {"paused": clock.paused, "loop": clock.loop, "finished": clock.finished},
        # native ids let a profiler or /proc/PID/task tell the threads' CPU apart
        "threads": [{"name": t.name, "native_id": t.native_id, "daemon": t.daemon} for t in threading.enumerate()],
    }  # fmt: skip


NO_ESTIMATE_NS = 500_000_000


def readiness(rt: ServiceRuntime, message: EstimateMessage) -> list[str]:
    """Why the service is not ready, or [] when it is: both sensors stream, data is fresh, the model loaded."""
    problems = []
    if not rt.loop.running:
        problems.append("loop: not running")
    for name, sensor in (("camera", rt.sensors.camera), ("imu", rt.sensors.imu)):
        status = sensor.status
        if status.state is not SensorState.STREAMING:
            problems.append(f"{name}: {status.state.value}" + (f" ({status.last_error})" if status.last_error else ""))
    if message.capture_host_ns is None:
        problems.append(f"data: no frame ({message.reason.value if message.reason else 'none yet'})")
    elif message.age_ms > rt.config.service.max_age_ms:
        problems.append(f"data: stale ({message.age_ms:.0f} ms old)")
    # Fresh frames that give no estimate (every pixel invalid, a bad orientation) are not service
    # either; a moment of them (a glance at the sky) is normal, so only a stretch counts.
    last_valid = rt.loop.last_valid_ns
    if last_valid is None or rt.clock() - last_valid > NO_ESTIMATE_NS:
        why = f", now {message.reason.value}" if message.reason is not None else ""
        problems.append(f"data: no valid estimate for over {NO_ESTIMATE_NS // 1_000_000} ms{why}")
    return problems
