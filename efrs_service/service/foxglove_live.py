"""The live Foxglove view (`efrs serve --foxglove`): the recordings' viewable channels and the
published estimates over the Foxglove WebSocket protocol, served by foxglove-sdk on 127.0.0.1.

The loop only hands over: `offer()` keeps the newest due frame (at `cloud_rate_hz`) and the newest
message in one slot each and wakes the worker thread, which encodes and logs them; an item the
worker had not taken yet is replaced (conflated), never queued. Nothing is encoded for a channel no
viewer subscribes to. A viewer that falls behind loses its oldest messages in the SDK's queue
(`message_backlog_size`); one whose control queue fills is disconnected by the SDK.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

import foxglove

from drivers.threads import join_bounded
from drivers.types import DepthFrame, ImuSample
from efrs_service.config import PipelineConfig, ViewableChannelsConfig
from efrs_service.recording import schemas
from efrs_service.recording.viewable import LatestImu, RateGate, ViewableEncoder, channel_schemas
from efrs_service.service.message import EstimateMessage

log = logging.getLogger(__name__)

HOST = "127.0.0.1"  # a viewer sees the wearer's surroundings: this machine only
DEFAULT_PORT = 8765  # Foxglove's own default
_BACKLOG = 16  # messages per viewer (a depth image is ~80 kB): older ones are dropped first
_JOIN_S = 2.0


@dataclass(frozen=True)
class _Frame:
    frame: DepthFrame
    imu: ImuSample | None
    pitch_correction_deg: float
    pipeline: PipelineConfig


class FoxgloveLive:
    """Start with `start()`, stop with `stop()`; `offer()` is the loop thread's, and never blocks."""

    def __init__(self, viewable: ViewableChannelsConfig, pipeline: PipelineConfig, port: int) -> None:
        self._encoder = ViewableEncoder(viewable, pipeline)
        self._gate = RateGate(viewable.cloud_rate_hz)
        self._imu = LatestImu(int(pipeline.sync.imu_max_age_ms * 1e6))
        self._wanted_port = port
        self._context = foxglove.Context()
        self._channels: dict[str, foxglove.Channel] = {}
        self._estimate: foxglove.Channel | None = None
        self._server: Any = None
        self._lock = threading.Lock()
        self._frame: _Frame | None = None
        self._message: tuple[int, EstimateMessage] | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._unix_offset_ns = time.time_ns() - time.monotonic_ns()
        self.published = 0  # frames whose viewable messages went out
        self.conflated = 0  # due frames replaced by a newer one before the worker took them
        self.errors = 0

    @property
    def port(self) -> int | None:
        """The port it listens on (the real one when started on port 0); None when not running."""
        return self._server.port if self._server is not None else None

    def start(self) -> None:
        """Listens (raises RuntimeError when the port cannot be bound) and starts the worker."""
        for topic, schema in channel_schemas():
            self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding=schemas.VIEWABLE_ENCODING,
                                                     context=self._context)  # fmt: skip
        self._estimate = foxglove.Channel(
            schemas.TOPIC_ESTIMATE, message_encoding="json", context=self._context,
            schema=foxglove.Schema(name="efrs.Estimate", encoding="jsonschema",
                                   data=schemas.schema_bytes(schemas.ESTIMATE_SCHEMA)),
        )  # fmt: skip
        self._server = foxglove.start_server(name="efrs", host=HOST, port=self._wanted_port, context=self._context,
                                             message_backlog_size=_BACKLOG)  # fmt: skip
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="efrs-foxglove", daemon=True)
        self._thread.start()
        log.info("Foxglove WebSocket server on ws://%s:%d (Foxglove: Open connection, Foxglove WebSocket)",
                 HOST, self._server.port)  # fmt: skip

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            join_bounded(thread, _JOIN_S, "Foxglove publisher")
        server, self._server = self._server, None
        if server is not None:
            server.stop()
        for channel in [*self._channels.values(), *([self._estimate] if self._estimate is not None else [])]:
            channel.close()
        self._channels, self._estimate = {}, None

    def offer(self, frame: DepthFrame, imu: tuple[ImuSample, ...], message: EstimateMessage,
              pitch_correction_deg: float = 0.0, pipeline: PipelineConfig | None = None) -> None:  # fmt: skip
        """The loop's processed frame, the IMU samples drained with it and the message published."""
        for sample in imu:
            self._imu.add(sample)
        due = self._gate.take(frame.host_time_ns)
        paired = self._imu.at(frame.host_time_ns) if due else None
        with self._lock:
            self._message = (frame.host_time_ns, message)
            if due:
                if self._frame is not None:
                    self.conflated += 1
                self._frame = _Frame(frame, paired, pitch_correction_deg, pipeline or self._encoder.pipeline)
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait()
            self._wake.clear()
            if self._stop.is_set():
                return
            with self._lock:
                item, message = self._frame, self._message
                self._frame = self._message = None
            try:
                self._publish(item, message)
            except Exception as exc:  # a viewer's view: never worth the service
                self.errors += 1
                log.log(logging.WARNING if self.errors == 1 else logging.DEBUG,
                        "Foxglove view: publishing failed (%d so far): %s", self.errors, exc)  # fmt: skip

    def _publish(self, item: _Frame | None, message: tuple[int, EstimateMessage] | None) -> None:
        estimate = self._estimate
        if message is not None and estimate is not None and estimate.has_sinks():
            host_ns, published = message
            # As a recording's /efrs/estimate holds it, so that one layout plots both.
            body = {**published.model_dump(mode="json", by_alias=True), "frame_host_time_ns": host_ns,
                    "sequence": published.seq}  # fmt: skip
            estimate.log(body, log_time=host_ns + self._unix_offset_ns)
        if item is None or not any(channel.has_sinks() for channel in self._channels.values()):
            return
        unix_ns = item.frame.host_time_ns + self._unix_offset_ns
        for topic, payload in self._encoder.encode(item.frame, item.imu, unix_ns, item.pitch_correction_deg,
                                                   item.pipeline):  # fmt: skip
            channel = self._channels.get(topic)
            if channel is not None and channel.has_sinks():
                channel.log(payload, log_time=unix_ns)
        self.published += 1
