"""The one factory from the configured source to sensor objects: live drivers, replay or simulator.

Runtime code reaches `fakes/` only through here, so what runs is always what config says. Every
kind returns the same typed pair: a `drivers.sensor.Camera` and a `drivers.sensor.Imu`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from drivers.sensor import Camera, Imu
from efrs_service.config import LiveSource, ReplaySource, RrfSource, SimulatedSource


class SensorSetupError(RuntimeError):
    """The configured sensors cannot be built (a driver package missing, a file unreadable)."""


@dataclass
class SensorPair:
    camera: Camera
    imu: Imu
    kind: str = "replay"  # the source.kind that built them
    description: dict[str, Any] = field(default_factory=dict)
    # The replay clock both fakes share (replay and simulated sources): pause, resume, finished.
    clock: Any = None

    def close(self) -> None:
        for device in (self.camera, self.imu):
            device.close()


def open_live(source: LiveSource) -> SensorPair:
    try:
        from drivers.royale import PicoFlexxCamera
        from drivers.xsens import XsensImu
    except ImportError as exc:
        raise SensorSetupError(f"the live sensor drivers cannot be imported: {exc}") from exc
    try:
        camera = PicoFlexxCamera(
            camera_id=source.camera_id,
            use_case=source.camera_use_case,
            exposure=source.camera_exposure,
            watchdog_s=source.camera_watchdog_s,
            reconnect_backoff_s=source.camera_reconnect_backoff_s[0],
            max_reconnect_backoff_s=source.camera_reconnect_backoff_s[1],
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
            stale_after_s=source.imu_stale_after_s,
            reconnect_backoff_s=source.imu_reconnect_backoff_s,
        )
    except ValueError as exc:
        raise SensorSetupError(f"live sensors: {exc}") from exc
    description = {
        "camera": {"driver": "royale", "id": source.camera_id, "use_case": source.camera_use_case},
        "imu": {"driver": "xsens", "port": source.imu_port, "rate_hz": source.imu_rate_hz},
    }
    return SensorPair(camera, imu, "live", description)


def open_replay(path: Path, timing: str, loop: bool = False) -> SensorPair:
    from efrs_service.recording import RecordingError
    from fakes.replay import open_replay as open_replay_fakes

    if not path.is_file():
        raise SensorSetupError(f"replay: {path}: no such file")
    try:
        camera, imu = open_replay_fakes(path, timing=timing, loop=loop)  # type: ignore[arg-type]
    except (RecordingError, OSError, ValueError) as exc:
        raise SensorSetupError(f"replay: {path}: {exc}") from exc
    description = {"camera": {"driver": "replay", "file": str(path)}, "imu": {"driver": "replay", "file": str(path)}}
    return SensorPair(camera, imu, "replay", description, camera.clock)


def open_rrf(source: RrfSource, timing: str | None = None) -> SensorPair:
    """A Royale recording through pmd's SDK: opened here, so a missing SDK or a bad file stops the start."""
    from drivers.royale import RoyaleUnavailableError, RrfError
    from efrs_service.sensing.rrf_sensors import RrfPlayback
    from efrs_service.sensing.rrf_stream import RrfStreamError

    path = source.resolved_path
    try:
        playback = RrfPlayback(source, timing=timing)
        playback.check()
    except (RrfError, RrfStreamError, ValueError) as exc:
        raise SensorSetupError(f"rrf source: {exc}") from exc
    except RoyaleUnavailableError as exc:
        raise SensorSetupError(f"rrf source: {path}: a Royale recording can only be played by pmd's Royale SDK, "
                               f"whose Python wrapper is not available here.\n{exc}") from exc  # fmt: skip
    imu = {"companion": {"driver": "rrf-companion", "file": str(source.resolved_imu)},
           "assumed level": {"driver": "assumed-level"}, "none": {"driver": "none"}}[playback.imu_kind]  # fmt: skip
    description = {"camera": {"driver": "rrf", "file": str(path), **playback.info}, "imu": imu}
    return SensorPair(playback.camera, playback.imu, "rrf", description, playback)


def open_simulated(source: SimulatedSource, timing: str | None = None) -> SensorPair:
    from fakes.simulated import open_simulated as open_simulated_fakes

    try:
        camera, imu = open_simulated_fakes(
            source.seed, source.duration_s, source.environment, timing or source.timing,  # type: ignore[arg-type]
            source.loop, source.scenario,
        )
    except (KeyError, ValueError) as exc:
        raise SensorSetupError(f"simulated source: {exc}") from exc
    what = {"driver": "simulated", "scenario": source.scenario, "seed": source.seed}
    return SensorPair(camera, imu, "simulated", {"camera": what, "imu": what}, camera.clock)


def open_sensors(
    source: LiveSource | ReplaySource | RrfSource | SimulatedSource, timing: str | None = None
) -> SensorPair:
    """The sensors `source` configures, built but not connected. `timing` overrides a fake's pacing."""
    if isinstance(source, LiveSource):
        return open_live(source)
    if isinstance(source, ReplaySource):
        return open_replay(source.resolved_path, timing or source.timing, source.loop)
    if isinstance(source, RrfSource):
        return open_rrf(source, timing)
    if isinstance(source, SimulatedSource):
        return open_simulated(source, timing)
    raise SensorSetupError(f"unknown source kind {getattr(source, 'kind', source)!r}")


def driver_benchmarks() -> dict[str, ModuleType]:
    """The driver benchmarks that run against the hardware stand-ins, by name (for `efrs bench`)."""
    from fakes.benchmarks import faults, royale, xsens

    return {"faults": faults, "royale": royale, "xsens": xsens}
