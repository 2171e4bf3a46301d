"""`RecordingWriter`: depth frames, IMU samples, estimates and truths into one MCAP file."""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np
import zstandard
from mcap.writer import CompressionType, Writer

from drivers.types import DepthFrame, ImuSample
from efrs_service import __version__
from efrs_service.recording import codec, schemas

if TYPE_CHECKING:  # the viewable channels lean on perception; plain recordings never import it
    from efrs_service.recording.viewable import ViewableChannels

log = logging.getLogger(__name__)

# About 6 depth frames: a chunk is at most ~0.15 s of a 45 fps stream.
DEFAULT_CHUNK_BYTES = 256 * 1024
# Whatever the data rate, close a chunk after this much recorded time.
DEFAULT_FLUSH_INTERVAL_S = 0.5


class RecordingWriter:
    """Writes one recording; a context manager. Thread-safe: the camera and IMU threads may
    write at once.

    Log times are Unix ns (the MCAP convention): host monotonic receipt time plus
    `unix_offset_ns`, measured at construction unless given (give it for reproducible files).
    Chunks close every `flush_interval_s` of recorded time and go to the OS at once; the file
    is fsynced every `fsync_interval_s` of wall time (None: never), so power loss or kill -9
    costs at most about a second.

    `viewable`: Foxglove-viewable channels to write beside the lossless ones (None: none). They
    are a view only: one that fails to encode is logged and left out, never the frame.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        sensors: dict[str, Any] | None = None,
        config: dict[str, Any] | None = None,
        walk: dict[str, Any] | None = None,
        source: str = "unknown",
        rays: np.ndarray | None = None,
        unix_offset_ns: int | None = None,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
        fsync_interval_s: float | None = 1.0,
        zstd_level: int = codec.ZSTD_LEVEL,
        viewable: ViewableChannels | None = None,
    ) -> None:
        self.path = Path(path)
        self._sensors = sensors or {}
        self._config = config or {}
        self._walk = walk
        self._source = source
        self._rays = None if rays is None else np.ascontiguousarray(rays, dtype=np.float32)
        self._rays_id = -1
        self._unix_offset_ns = (
            unix_offset_ns if unix_offset_ns is not None else time.time_ns() - time.monotonic_ns()
        )
        self._chunk_bytes = chunk_bytes
        self._flush_interval_ns = int(flush_interval_s * 1e9)
        self._fsync_interval_s = fsync_interval_s
        self._compressor = zstandard.ZstdCompressor(level=zstd_level)
        self._lock = threading.Lock()
        self._file: Any = None
        self._mcap: Writer | None = None
        self._channels: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._last_flush_log_ns: int | None = None
        self._last_fsync = 0.0
        self._closed = False
        self._viewable = viewable
        self.viewable_failures = 0

    # -- lifecycle ---------------------------------------------------------------------

    def open(self) -> RecordingWriter:
        if self._mcap is not None:
            return self
        if self._closed:
            raise RuntimeError(f"recording {self.path} is already closed")
        self._file = open(self.path, "wb")  # noqa: SIM115 - held until close()
        try:
            self._mcap = Writer(self._file, chunk_size=self._chunk_bytes, compression=CompressionType.ZSTD)
            self._mcap.start(profile=schemas.PROFILE, library=f"efrs-service {__version__}")
            self._register()
            self._mcap.add_metadata(
                schemas.META_RECORDING,
                _json_values({
                    "format_version": codec.FORMAT_VERSION,
                    "monotonic_to_unix_ns": self._unix_offset_ns,
                    "source": self._source,
                    "writer": f"efrs-service {__version__}",
                }),
            )
            self._mcap.add_metadata(schemas.META_SENSORS, _json_values(self._sensors))
            self._mcap.add_metadata(schemas.META_CONFIG, _json_values(self._config))
            if self._walk is not None:
                self._mcap.add_metadata(schemas.META_WALK, _json_values(self._walk))
            if self._rays is not None:
                self._write_rays(self._rays, 0)
            self._mcap.flush()
        except BaseException:
            self._file.close()
            self._mcap = None
            raise
        return self

    def close(self) -> None:
        with self._lock:
            if self._mcap is None:
                self._closed = True
                return
            try:
                self._mcap.add_metadata(schemas.META_SUMMARY, _json_values(dict(sorted(self._counts.items()))))
                self._mcap.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                self._file.close()
                self._mcap = None
                self._closed = True

    def __enter__(self) -> RecordingWriter:
        return self.open()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def bytes_written(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    # -- writing -----------------------------------------------------------------------

    def write_depth(self, frame: DepthFrame) -> None:
        h, w = frame.points.shape[:2]
        with self._lock:
            mcap = self._require_open()
            if self._rays is None or self._rays.shape != (2, h, w):
                self._rays = codec.estimate_rays(frame)
                self._write_rays(self._rays, frame.host_time_ns)
            payload = codec.encode_depth(frame, self._rays, self._rays_id, self._compressor)
            self._add(mcap, schemas.TOPIC_DEPTH, frame.host_time_ns, payload, frame.sequence)
            if self._viewable is not None:
                self._write_viewable(mcap, self._viewable, frame)

    def write_imu(self, sample: ImuSample) -> None:
        payload = codec.encode_imu(sample)
        with self._lock:
            self._add(self._require_open(), schemas.TOPIC_IMU, sample.host_time_ns, payload,
                      sample.packet_counter or 0)
            if self._viewable is not None:
                self._viewable.add_imu(sample)

    def write_estimate(self, estimate: Any) -> None:
        """An Estimate (anything with `to_dict()`) or its dict; logged at the frame's receipt."""
        data = estimate.to_dict() if hasattr(estimate, "to_dict") else dict(estimate)
        host = data.get("frame_host_time_ns")
        if not isinstance(host, int):
            raise ValueError("estimate has no integer frame_host_time_ns to log it at")
        payload = codec.dumps(data)
        with self._lock:
            self._add(self._require_open(), schemas.TOPIC_ESTIMATE, host, payload, int(data.get("sequence") or 0))

    def write_truth(self, truth: dict[str, Any], host_time_ns: int) -> None:
        """Simulator ground truth for the frame received at `host_time_ns`."""
        payload = codec.dumps({"host_time_ns": int(host_time_ns), "truth": truth})
        with self._lock:
            self._add(self._require_open(), schemas.TOPIC_TRUTH, host_time_ns, payload, 0)

    # -- internals ---------------------------------------------------------------------

    def _require_open(self) -> Writer:
        if self._mcap is None:
            raise RuntimeError(f"recording {self.path} is not open (use it as a context manager)")
        return self._mcap

    def _register(self) -> None:
        assert self._mcap is not None
        binary = schemas.BINARY_SCHEMA_ENCODING
        depth_schema = self._mcap.register_schema("efrs.DepthFrame", binary, schemas.DEPTH_LAYOUT.encode())
        rays_schema = self._mcap.register_schema("efrs.RayTable", binary, schemas.RAYS_LAYOUT.encode())
        imu_schema = self._mcap.register_schema("efrs.ImuSample", "jsonschema",
                                                schemas.schema_bytes(schemas.IMU_SCHEMA))
        est_schema = self._mcap.register_schema("efrs.Estimate", "jsonschema",
                                                schemas.schema_bytes(schemas.ESTIMATE_SCHEMA))
        truth_schema = self._mcap.register_schema("efrs.Truth", "jsonschema",
                                                  schemas.schema_bytes(schemas.TRUTH_SCHEMA))
        for topic, encoding, schema_id in (
            (schemas.TOPIC_RAYS, schemas.RAYS_ENCODING, rays_schema),
            (schemas.TOPIC_DEPTH, schemas.DEPTH_ENCODING, depth_schema),
            (schemas.TOPIC_IMU, "json", imu_schema),
            (schemas.TOPIC_ESTIMATE, "json", est_schema),
            (schemas.TOPIC_TRUTH, "json", truth_schema),
        ):
            self._channels[topic] = self._mcap.register_channel(topic, encoding, schema_id)
        if self._viewable is not None:
            registered: dict[str, int] = {}
            for topic, schema in self._viewable.channels():
                if schema.name not in registered:
                    registered[schema.name] = self._mcap.register_schema(schema.name, schema.encoding, schema.data)
                self._channels[topic] = self._mcap.register_channel(topic, schemas.VIEWABLE_ENCODING,
                                                                   registered[schema.name])

    def _write_viewable(self, mcap: Writer, viewable: ViewableChannels, frame: DepthFrame) -> None:
        try:
            messages = viewable.frame_messages(frame, frame.host_time_ns + self._unix_offset_ns)
        except Exception as exc:  # a view of the frame, which is already written: never worth losing it for
            self.viewable_failures += 1
            level = logging.WARNING if self.viewable_failures == 1 else logging.DEBUG
            log.log(level, "%s: frame %d has no viewable channels (%d so far): %s", self.path, frame.sequence,
                    self.viewable_failures, exc)  # fmt: skip
            return
        for topic, payload in messages:
            self._add(mcap, topic, frame.host_time_ns, payload, frame.sequence)

    def _write_rays(self, rays: np.ndarray, host_time_ns: int) -> None:
        assert self._mcap is not None
        self._rays_id += 1
        payload = codec.encode_rays(rays, self._rays_id)
        self._add(self._mcap, schemas.TOPIC_RAYS, host_time_ns, payload, self._rays_id)
        # Frames are useless without their ray table: get it to disk before them.
        self._mcap.flush()

    def _add(self, mcap: Writer, topic: str, host_time_ns: int, payload: bytes, sequence: int) -> None:
        log_time = int(host_time_ns) + self._unix_offset_ns
        if log_time < 0:
            raise ValueError(f"{topic}: host time {host_time_ns} maps before the Unix epoch")
        mcap.add_message(self._channels[topic], log_time=log_time, data=payload, publish_time=log_time,
                         sequence=sequence & 0xFFFFFFFF)
        self._counts[topic] = self._counts.get(topic, 0) + 1
        if self._last_flush_log_ns is None:
            self._last_flush_log_ns = log_time
        elif abs(log_time - self._last_flush_log_ns) >= self._flush_interval_ns:
            mcap.flush()
            self._last_flush_log_ns = log_time
            if self._fsync_interval_s is not None:
                now = time.monotonic()
                if now - self._last_fsync >= self._fsync_interval_s:
                    os.fsync(self._file.fileno())
                    self._last_fsync = now


def _json_values(data: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata holds strings: every value is stored as JSON."""
    return {str(k): codec.dumps(v).decode() for k, v in data.items()}
