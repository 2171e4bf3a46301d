"""`RecordingReader`: typed messages of a recording in time order, by time range, and its
metadata; recovers a file cut off mid-write (power loss, kill -9) with a warning."""

from __future__ import annotations

import bisect
import json
import logging
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Header, Message, Metadata
from mcap.stream_reader import CRCValidationError, StreamReader

from drivers.types import DepthFrame, ImuSample
from efrs_service.recording import codec, schemas

log = logging.getLogger(__name__)

MCAP_MAGIC = b"\x89MCAP0\r\n"
# OverflowError: a damaged length field that no longer fits a seek or a read. MemoryError: a damaged
# zstd frame header that declares terabytes, which zstandard tries to allocate before it decodes.
_READ_ERRORS = (McapError, CRCValidationError, EOFError, struct.error, zstandard.ZstdError, ValueError,
                KeyError, OSError, OverflowError, MemoryError)


class RecordingError(Exception):
    """A file that is not an EFRS recording, or a recording damaged beyond recovery."""


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    """One message: `kind` is depth | imu | estimate | truth; `value` a DepthFrame, an
    ImuSample, or a dict (Estimate.to_dict() / simulator truth). A truth belongs to the frame
    received at `host_time_ns`."""

    kind: str
    topic: str
    host_time_ns: int  # monotonic host time at receipt, as the writer got it
    log_time_ns: int  # Unix ns, as stored
    value: Any


_KINDS = {
    schemas.TOPIC_DEPTH: "depth",
    schemas.TOPIC_IMU: "imu",
    schemas.TOPIC_ESTIMATE: "estimate",
    schemas.TOPIC_TRUTH: "truth",
}
KIND_TOPICS = {kind: topic for topic, kind in _KINDS.items()}


def _checked_imu(sample: ImuSample) -> ImuSample:
    """The sample if its vectors have the lengths IMU_SCHEMA demands: the synchroniser and the
    pipeline unpack them, so a three-component quaternion would fail there, far from the file."""
    vectors = (("quaternion", sample.quaternion, 4), ("acceleration", sample.acceleration, 3),
               ("rate_of_turn", sample.rate_of_turn, 3))  # fmt: skip
    for name, value, size in vectors:
        if value is None and name != "quaternion":
            continue
        numbers = value is not None and all(isinstance(c, int | float) and not isinstance(c, bool) for c in value)
        if not numbers or len(value) != size:  # type: ignore[arg-type]
            raise codec.CodecError(f"IMU {name} must be {size} numbers, got {value!r}")
    return sample


class RecordingReader:
    """Opens `path` at once; raises RecordingError when it is not an EFRS recording.

    `recovered` is True when the file had no intact summary (cut off while recording) and
    was read up to the damage; `damage` then says what stopped the read.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.recovered = False
        self.damage: str | None = None
        self._file: Any = None
        self._healthy = False  # summary intact: read through the index, a file handle per iteration
        self._stats: tuple[int, int, int] | None = None  # (count, first, last log time)
        self._stream: list[tuple[int, int, str, bytes]] = []  # recovered: (log_time, order, topic, data)
        self._rays: dict[int, np.ndarray] = {}
        self._metadata: dict[str, dict[str, Any]] = {}
        self.profile = ""
        self.library = ""
        try:
            self._file = open(self.path, "rb")  # noqa: SIM115 - closed below
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot open recording ({exc.strerror})") from None
        try:
            self._open()
        finally:
            self._file.close()
            self._file = None
        for message in self._raw(topics=[schemas.TOPIC_RAYS]):
            try:
                rays_id, rays = codec.decode_rays(message[2])
            except codec.CodecError as exc:
                raise RecordingError(f"{self.path}: bad ray table: {exc}") from None
            self._rays[rays_id] = rays

    # -- opening -----------------------------------------------------------------------

    def _reject(self, why: str) -> RecordingError:
        return RecordingError(f"{self.path} is not an EFRS recording: {why}")

    def _open(self) -> None:
        start = self._file.read(len(MCAP_MAGIC))
        if len(start) == 0:
            raise self._reject("the file is empty")
        if start != MCAP_MAGIC:
            raise self._reject(f"not an MCAP file (starts with {start[:8]!r})")
        self._file.seek(0)
        try:
            seeking = SeekingReader(self._file, validate_crcs=True)
            summary = seeking.get_summary()
            header = seeking.get_header()
            metadata = list(seeking.iter_metadata()) if summary is not None else []
        except _READ_ERRORS as exc:
            summary, header, metadata = None, None, []
            self.damage = f"{type(exc).__name__}: {exc}"
        if summary is not None and header is not None:
            self._healthy = True
            self._set_header(header)
            channels = summary.channels.values()
            if summary.statistics is not None:
                st = summary.statistics
                self._stats = (st.message_count, st.message_start_time, st.message_end_time)
            for record in metadata:
                self._add_metadata(record)
        else:
            channels = self._recover()
        topics = {c.topic for c in channels}
        if schemas.TOPIC_DEPTH not in topics and schemas.TOPIC_IMU not in topics:
            raise self._reject(f"MCAP file (profile {self.profile!r}) without EFRS channels")
        if schemas.META_RECORDING not in self._metadata:
            raise self._reject(f"MCAP file has no {schemas.META_RECORDING} metadata")
        offset = self._metadata[schemas.META_RECORDING].get("monotonic_to_unix_ns")
        try:
            self.unix_offset_ns = int(offset)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise self._reject(f"its {schemas.META_RECORDING} metadata has no integer monotonic_to_unix_ns "
                               f"(got {offset!r})") from None

    def _set_header(self, header: Header) -> None:
        self.profile, self.library = header.profile, header.library
        if header.profile != schemas.PROFILE:
            raise self._reject(f"MCAP profile is {header.profile!r}, expected {schemas.PROFILE!r}")

    def _add_metadata(self, record: Metadata) -> None:
        values: dict[str, Any] = {}
        for key, text in record.metadata.items():
            try:
                values[key] = json.loads(text)
            except ValueError:
                values[key] = text
        self._metadata[record.name] = values

    def _recover(self) -> list[Channel]:
        """Read record by record until the damage; keep everything before it."""
        self._file.seek(0)
        channels: dict[int, Channel] = {}
        order = 0
        header_seen = False
        try:
            for record in StreamReader(self._file, validate_crcs=True).records:
                if isinstance(record, Header):
                    self._set_header(record)
                    header_seen = True
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Metadata):
                    self._add_metadata(record)
                elif isinstance(record, Message) and record.channel_id in channels:
                    self._stream.append((record.log_time, order, channels[record.channel_id].topic, record.data))
                    order += 1
        except RecordingError:
            raise
        except _READ_ERRORS as exc:
            where = self._file.tell()
            self.damage = f"{type(exc).__name__} near byte {where}" + (f": {exc}" if str(exc) else "")
        if not header_seen:
            raise self._reject(f"no readable MCAP header ({self.damage})")
        self._stream.sort()
        self.recovered = True
        span = (self._stream[-1][0] - self._stream[0][0]) / 1e9 if self._stream else 0.0
        log.warning("%s was not closed properly (%s); recovered %d messages, %.2f s",
                    self.path, self.damage or "no summary", len(self._stream), span)
        return list(channels.values())

    # -- reading -----------------------------------------------------------------------

    def _raw(
        self, topics: Iterable[str] | None = None, start_log: int | None = None, end_log: int | None = None
    ) -> Iterator[tuple[int, str, bytes]]:
        """(log_time, topic, data) in log-time order, start inclusive, end exclusive."""
        wanted = None if topics is None else set(topics)
        if self._healthy:
            try:
                with open(self.path, "rb") as f:
                    # CRCs checked: a flipped bit in a chunk would otherwise decode as a wrong frame
                    for _schema, channel, message in SeekingReader(f, validate_crcs=True).iter_messages(
                        topics=None if wanted is None else sorted(wanted),
                        starting_at=start_log, ending_before=end_log, log_time_order=True,
                    ):
                        yield message.log_time, channel.topic, message.data
            except _READ_ERRORS as exc:
                raise RecordingError(f"{self.path}: damaged recording ({type(exc).__name__}: {exc})") from None
            return
        lo = 0 if start_log is None else bisect.bisect_left(self._stream, (start_log,))
        for log_time, _order, topic, data in self._stream[lo:]:
            if end_log is not None and log_time >= end_log:
                break
            if wanted is None or topic in wanted:
                yield log_time, topic, data

    def _decode(self, topic: str, data: bytes) -> Any:
        try:
            if topic == schemas.TOPIC_DEPTH:
                rays_id = codec.depth_rays_id(data)
                if rays_id not in self._rays:
                    raise codec.CodecError(f"depth frame refers to missing ray table {rays_id}")
                return codec.decode_depth(data, self._rays[rays_id])
            if topic == schemas.TOPIC_IMU:
                return _checked_imu(codec.decode_imu(data))
            value = json.loads(data)
            if topic == schemas.TOPIC_TRUTH:
                return value["truth"]
            return value
        except (codec.CodecError, ValueError, KeyError, TypeError, MemoryError) as exc:
            raise RecordingError(f"{self.path}: bad {topic} message: {exc!r}") from None

    def messages(
        self,
        kinds: Iterable[str] | None = None,
        start_ns: int | None = None,
        end_ns: int | None = None,
    ) -> Iterator[RecordedMessage]:
        """Messages in receipt (log-time) order, decoded. `kinds` filters (depth, imu,
        estimate, truth); `start_ns`/`end_ns` are host monotonic ns, [start, end)."""
        if kinds is None:
            topics = list(KIND_TOPICS.values())
        else:
            unknown = set(kinds) - set(KIND_TOPICS)
            if unknown:
                raise ValueError(f"unknown message kinds {sorted(unknown)}; known: {sorted(KIND_TOPICS)}")
            topics = [KIND_TOPICS[k] for k in kinds]
        start_log = None if start_ns is None else start_ns + self.unix_offset_ns
        end_log = None if end_ns is None else end_ns + self.unix_offset_ns
        for log_time, topic, data in self._raw(topics, start_log, end_log):
            yield RecordedMessage(_KINDS[topic], topic, log_time - self.unix_offset_ns, log_time,
                                  self._decode(topic, data))

    def frames(self, start_ns: int | None = None, end_ns: int | None = None) -> Iterator[DepthFrame]:
        for m in self.messages(["depth"], start_ns, end_ns):
            yield m.value

    def imu_samples(self, start_ns: int | None = None, end_ns: int | None = None) -> Iterator[ImuSample]:
        for m in self.messages(["imu"], start_ns, end_ns):
            yield m.value

    def sensor_stream(self) -> Iterator[DepthFrame | ImuSample]:
        """Depth frames and IMU samples in receipt order, as the live service saw them; on
        equal receipt times the IMU sample first (it was available to the frame)."""
        pending: list[DepthFrame] = []
        pending_time: int | None = None
        for m in self.messages(["depth", "imu"]):
            if pending and m.log_time_ns != pending_time:
                yield from pending
                pending = []
            if m.kind == "imu":
                yield m.value
            else:
                pending.append(m.value)
                pending_time = m.log_time_ns
        yield from pending

    def estimates(self) -> list[dict[str, Any]]:
        """Estimate.to_dict() of each recorded estimate, in frame order."""
        return [m.value for m in self.messages(["estimate"])]

    def truths(self) -> list[dict[str, Any]]:
        """The simulator's truth per frame as written (FrameTruth.to_dict()), in frame order;
        `messages(["truth"])` gives each with its frame's host_time_ns."""
        return [m.value for m in self.messages(["truth"])]

    def metadata(self) -> dict[str, dict[str, Any]]:
        """Every metadata record by name (efrs.recording, efrs.sensors, efrs.config, efrs.walk,
        efrs.summary when closed properly), values JSON-decoded."""
        return {name: dict(values) for name, values in self._metadata.items()}

    def transitions(self) -> list[Any]:
        """The simulated walk's terrain transitions (efrs.walk metadata), [] if none."""
        return list(self._metadata.get(schemas.META_WALK, {}).get("transitions") or [])

    def timeline(self, kinds: Iterable[str] = ("depth", "imu")) -> list[tuple[int, str]]:
        """(host_time_ns, kind) of every message of `kinds` in order, without decoding them."""
        topics = [KIND_TOPICS[k] for k in kinds]
        return [(t - self.unix_offset_ns, _KINDS[topic]) for t, topic, _ in self._raw(topics)]

    def frame_at(self, host_time_ns: int, window_s: float = 1.0) -> DepthFrame | None:
        """The last depth frame received at or before `host_time_ns` (within `window_s`)."""
        found = None
        start = host_time_ns - int(window_s * 1e9)
        for m in self.messages(["depth"], start, host_time_ns + 1):
            found = m.value
        return found

    def time_range_ns(self) -> tuple[int, int] | None:
        """(first, last) host receipt time of any message, or None for an empty recording."""
        if self._healthy:
            if self._stats is None or self._stats[0] == 0:
                return None
            return self._stats[1] - self.unix_offset_ns, self._stats[2] - self.unix_offset_ns
        if not self._stream:
            return None
        return self._stream[0][0] - self.unix_offset_ns, self._stream[-1][0] - self.unix_offset_ns

    # -- lifecycle ---------------------------------------------------------------------

    def close(self) -> None:
        """Nothing stays open between iterations; this drops a recovered file's messages."""
        self._stream = []

    def __enter__(self) -> RecordingReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
