"""Everything the running service owns, started and stopped in one place (the app's lifespan).

Sensors connect on their own threads with backoff: a live source whose camera or IMU is missing
still serves the page and reports that sensor as failed, and picks it up once it appears.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Any

from drivers.sensor import Sensor
from drivers.threads import join_bounded
from drivers.types import DepthFrame, ImuSample
from efrs_service import __version__
from efrs_service.config import Config
from efrs_service.perception.pipeline import Pipeline
from efrs_service.perception.step import PerceptionStep
from efrs_service.recording.viewable import ViewableChannels
from efrs_service.sensing.factory import SensorPair, open_sensors
from efrs_service.service.calibration import LiveCalibration
from efrs_service.service.foxglove_live import HOST as FOXGLOVE_HOST
from efrs_service.service.foxglove_live import FoxgloveLive
from efrs_service.service.hub import Hub
from efrs_service.service.loop import Clock, ProcessingLoop
from efrs_service.service.message import EstimateMessage
from efrs_service.service.metrics import build_registry
from efrs_service.service.recorder import Recorder

log = logging.getLogger(__name__)

TOKEN_ENV = "EFRS_API_TOKEN"
# A sensor absent at start-up fails to connect cheaply (no port, no camera listed): keep trying
# often enough that one plugged in later streams within 2 s, as after any replug.
_BACKOFF_S = (0.1, 0.5)


class SensorConnector:
    """Calls `sensor.connect()` until it succeeds, doubling the wait between tries up to a cap."""

    def __init__(self, name: str, sensor: Sensor, stop: threading.Event) -> None:
        self.name, self.sensor, self._stop = name, sensor, stop
        self.attempts = 0
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"efrs-connect-{name}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def join(self, timeout_s: float) -> None:
        join_bounded(self._thread, timeout_s, f"{self.name} connector")

    def _run(self) -> None:
        delay = _BACKOFF_S[0]
        while not self._stop.is_set():
            self.attempts += 1
            try:
                self.sensor.connect()
            except Exception as exc:  # each driver raises its own; all mean "not yet"
                self.last_error = str(exc)
                level = logging.WARNING if self.attempts == 1 else logging.DEBUG
                log.log(level, "%s: cannot connect (%s); retrying every %.1f-%.1f s", self.name, exc, *_BACKOFF_S)
                if self._stop.wait(delay):
                    return
                delay = min(delay * 2, _BACKOFF_S[1])
                continue
            self.last_error = None
            if self.attempts > 1:
                log.info("%s: connected after %d attempts", self.name, self.attempts)
            return


class ServiceRuntime:
    def __init__(self, config: Config, *, sensors: SensorPair | None = None, pipeline: Pipeline | None = None,
                 clock: Clock = time.monotonic_ns) -> None:  # fmt: skip
        self.config = config
        self.clock = clock
        self.started_unix = time.time()
        self.token = os.environ.get(TOKEN_ENV) or config.service.api_token
        # The model first: a service that cannot classify must not pretend to start.
        self.step = PerceptionStep(config.pipeline, pipeline if pipeline is not None else Pipeline(config.pipeline))
        self.sensors = sensors if sensors is not None else open_sensors(config.source)
        self.hub = Hub()
        self.recorder = Recorder(
            config.service.recordings_dir, config.service.max_recording_s, self.sensors.description,
            # a recording carries the config it was made with, never the API token
            config.model_dump(mode="json", exclude={"service": {"api_token"}}), f"efrs serve ({self.sensors.kind})",
            viewable=self._recording_viewable,
        )  # fmt: skip
        viewable = config.service.viewable
        self.foxglove = (FoxgloveLive(viewable, config.pipeline, viewable.live_port)
                         if viewable.live_port is not None else None)  # fmt: skip
        self.loop = ProcessingLoop(self.sensors, self.step, config.service, self.hub.publish, clock=clock,
                                   on_frame=self._on_frame)  # fmt: skip
        self.calibration = LiveCalibration(config, self.loop.set_mount, clock)
        self.registry, histogram = build_registry(self.loop, self.hub, clock)
        self.loop.observe_duration = histogram.observe
        self._stop = threading.Event()
        self.connectors: dict[str, SensorConnector] = {}

    def _on_frame(self, frame: DepthFrame, imu: tuple[ImuSample, ...], message: EstimateMessage) -> None:
        self.recorder.offer(frame, imu, message)
        self.calibration.offer(frame, imu, message)
        if self.foxglove is not None:
            # The mount and the pitch refined now, read on the loop thread that changes them.
            self.foxglove.offer(frame, imu, message, self.step.pipeline.refiner.correction_deg, self.step.config)

    def _recording_viewable(self, wanted: bool | None) -> ViewableChannels | None:
        """A recording's Foxglove-viewable channels: as the request asks, else as config says."""
        viewable = self.config.service.viewable
        enabled = viewable.enabled if wanted is None else wanted
        return ViewableChannels(viewable, self.step.config) if enabled else None

    def start(self) -> None:
        for name, sensor in (("camera", self.sensors.camera), ("imu", self.sensors.imu)):
            connector = SensorConnector(name, sensor, self._stop)
            self.connectors[name] = connector
            connector.start()
        if self.foxglove is not None:
            try:
                self.foxglove.start()
            except RuntimeError as exc:  # the port was taken meanwhile: the prosthesis is served all the same
                log.error("Foxglove WebSocket server not started on %s:%d: %s", FOXGLOVE_HOST,
                          self.config.service.viewable.live_port, exc)  # fmt: skip
                self.foxglove.stop()
                self.foxglove = None
        self.loop.start()
        log.info("processing %s source at up to %.0f Hz", self.sensors.kind, self.config.service.max_rate_hz)

    def stop(self) -> None:
        self._stop.set()
        self.loop.stop()
        if self.foxglove is not None:
            self.foxglove.stop()
        for connector in self.connectors.values():
            connector.join(5.0)
        self.recorder.close()
        self.sensors.close()
        log.info("service stopped: %d frames processed, %d messages published", self.loop.stats.processed,
                 self.loop.stats.published)  # fmt: skip

    # -- what the API reports ----------------------------------------------------------------

    def model_info(self) -> dict[str, Any]:
        classifier = self.step.pipeline.classifier
        metadata = getattr(classifier, "metadata", {}) or {}
        path = getattr(classifier, "model_path", None)
        return {
            "file": path.name if path is not None else None,
            "sha256": metadata.get("sha256"),
            "classes": metadata.get("class_names"),
            "loaded": True,
        }

    def filter_info(self) -> dict[str, Any]:
        cfg = self.config.pipeline.filter
        decision = self.step.pipeline.filter
        info: dict[str, Any] = {"kind": cfg.kind, "name": getattr(decision, "name", cfg.kind)}
        if cfg.kind == "hmm":
            info.update(switch_probability=cfg.hmm_switch_probability, min_likelihood=cfg.hmm_min_likelihood,
                        weighting=cfg.hmm_weighting)  # fmt: skip
            if cfg.hmm_weighting == "reach":
                info.update(blind_reach_m=cfg.hmm_blind_reach_m, full_reach_m=cfg.hmm_full_reach_m)
            elif cfg.hmm_weighting == "pitch":
                info.update(full_pitch_deg=cfg.hmm_full_pitch_deg, blind_pitch_deg=cfg.hmm_blind_pitch_deg)
        elif cfg.kind == "median_causal":
            info["window"] = cfg.median_window
        delay = getattr(decision, "delay_frames", None)
        if isinstance(delay, int | float):
            info["delay_frames"] = round(float(delay), 2)
        return info

    def version(self) -> str:
        return __version__
