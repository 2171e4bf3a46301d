"""The one factory from the configured source to sensor objects: live drivers or replay fakes.

Runtime code reaches `fakes/` only through here, so what runs is always what config says.
Both kinds share the drivers' interface: connect(), close(), read_latest(max_age_s),
wait_next(timeout_s), status.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from efrs_service.config import LiveSource, ReplaySource


class SensorSetupError(RuntimeError):
    """The configured sensors cannot be built (a driver package missing, a file unreadable)."""


@dataclass
class SensorPair:
    camera: Any
    imu: Any
    description: dict[str, Any] = field(default_factory=dict)

    def close(self) -> None:
        for device in (self.camera, self.imu):
            device.close()


def open_live(source: LiveSource) -> SensorPair:
    try:
        from drivers.royale import PicoFlexxCamera
        from drivers.xsens import XsensImu
    except ImportError as exc:
        raise SensorSetupError(f"the live sensor drivers cannot be imported: {exc}") from exc
    camera = PicoFlexxCamera(
        camera_id=source.camera_id,
        use_case=source.camera_use_case,
        exposure=source.camera_exposure,
        watchdog_s=source.camera_watchdog_s,
    )
    imu = XsensImu(
        source.imu_port,
        baudrate=source.imu_baudrate,
        rate_hz=source.imu_rate_hz,
        outputs=source.imu_outputs,
        precision=source.imu_precision,
        frame=source.imu_frame,
        history_s=source.imu_history_s,
        request_timeout_s=source.imu_request_timeout_s,
        config_timeout_s=source.imu_config_timeout_s,
        stall_timeout_s=source.imu_stall_timeout_s,
        reconnect_backoff_s=source.imu_reconnect_backoff_s,
    )
    description = {
        "camera": {"driver": "royale", "id": source.camera_id, "use_case": source.camera_use_case},
        "imu": {"driver": "xsens", "port": source.imu_port, "rate_hz": source.imu_rate_hz},
    }
    return SensorPair(camera, imu, description)


def open_replay(path: Path, timing: str) -> SensorPair:
    from fakes.replay import open_replay as open_replay_fakes

    camera, imu = open_replay_fakes(path, timing=timing)
    description = {"camera": {"driver": "replay", "file": str(path)}, "imu": {"driver": "replay", "file": str(path)}}
    return SensorPair(camera, imu, description)


def open_sensors(source: LiveSource | ReplaySource, timing: str | None = None) -> SensorPair:
    if isinstance(source, LiveSource):
        return open_live(source)
    return open_replay(source.resolved_path, timing or source.timing)


def driver_benchmarks() -> dict[str, ModuleType]:
    """The driver benchmarks that run against the hardware stand-ins, by name (for `efrs bench`)."""
    from fakes.benchmarks import royale, xsens

    return {"royale": royale, "xsens": xsens}
