"""A recording copied with the Foxglove-viewable channels added (`efrs export-foxglove`).

Every record of the input is copied as it is, bytes and times unchanged, except its own viewable
channels (made again at the given decimation) and its message counts (written anew). The viewable
messages come from the decoded depth frames and IMU samples in file order, which is the order the
recording's writer saw them, so they are those a recording made with the same settings holds.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType, Writer

from drivers.types import DepthFrame
from efrs_service import __version__
from efrs_service.recording import codec, schemas
from efrs_service.recording.viewable import ViewableChannels
from efrs_service.recording.writer import DEFAULT_CHUNK_BYTES

log = logging.getLogger(__name__)

_READ_ERRORS = (McapError, CRCValidationError, EOFError, struct.error, zstandard.ZstdError, ValueError, KeyError,
                OSError, OverflowError, MemoryError)  # fmt: skip


@dataclass
class ExportResult:
    frames: int = 0
    viewable_frames: int = 0  # frames that got viewable messages
    undecodable: int = 0  # depth frames or IMU samples that did not decode: copied, but no view of them
    replaced: int = 0  # viewable messages the input held already, left out for the new ones
    damage: str | None = None  # what stopped the read of a cut-off input
    counts: dict[str, int] = field(default_factory=dict)


class _Copy:
    """The output's writer, and the input's schema and channel ids mapped to the output's."""

    def __init__(self, out: Writer, viewable: ViewableChannels, result: ExportResult) -> None:
        self.out, self.viewable, self.result = out, viewable, result
        self.schemas: dict[int, Schema] = {}
        self.schema_ids: dict[int, int] = {}
        self.channels: dict[int, tuple[int, str] | None] = {}  # input id -> (output id, topic); None: dropped
        self.viewable_ids: dict[str, int] = {}
        self.rays: dict[int, np.ndarray] = {}

    def start(self, header: Header) -> None:
        suffix = f"efrs export-foxglove {__version__}"
        library = header.library if header.library.endswith(suffix) else f"{header.library}; {suffix}".lstrip("; ")
        self.out.start(profile=header.profile, library=library)
        by_name: dict[str, int] = {}
        for topic, schema in self.viewable.channels():
            if schema.name not in by_name:
                by_name[schema.name] = self.out.register_schema(schema.name, schema.encoding, schema.data)
            self.viewable_ids[topic] = self.out.register_channel(topic, schemas.VIEWABLE_ENCODING, by_name[schema.name])

    def channel(self, record: Channel) -> None:
        if record.id in self.channels:
            return  # the summary section repeats what the data section had
        if record.topic.startswith(schemas.TOPIC_VIEWABLE_PREFIX):
            self.channels[record.id] = None
            return
        schema_id = 0
        if record.schema_id != 0:
            if record.schema_id not in self.schema_ids:
                schema = self.schemas[record.schema_id]
                self.schema_ids[record.schema_id] = self.out.register_schema(schema.name, schema.encoding, schema.data)
            schema_id = self.schema_ids[record.schema_id]
        out_id = self.out.register_channel(record.topic, record.message_encoding, schema_id, dict(record.metadata))
        self.channels[record.id] = (out_id, record.topic)

    def message(self, record: Message) -> None:
        if record.channel_id not in self.channels:
            self.result.undecodable += 1  # no channel record before it: nothing to copy it to
            return
        target = self.channels[record.channel_id]
        if target is None:
            self.result.replaced += 1
            return
        out_id, topic = target
        self._add(out_id, topic, record.log_time, record.data, record.publish_time, record.sequence)
        try:
            if topic == schemas.TOPIC_RAYS:
                rays_id, rays = codec.decode_rays(record.data)
                self.rays[rays_id] = rays
            elif topic == schemas.TOPIC_IMU:
                self.viewable.add_imu(codec.decode_imu(record.data))
            elif topic == schemas.TOPIC_DEPTH:
                self.result.frames += 1
                rays = self.rays.get(codec.depth_rays_id(record.data))
                if rays is None:
                    raise codec.CodecError("depth frame refers to a ray table not seen before it")
                self._view(codec.decode_depth(record.data, rays), record)
        except (codec.CodecError, ValueError, KeyError, TypeError, MemoryError) as exc:
            self.result.undecodable += 1
            log.debug("%s message at %d: no view of it: %s", topic, record.log_time, exc)

    def _view(self, frame: DepthFrame, record: Message) -> None:
        messages = self.viewable.frame_messages(frame, record.log_time)
        if messages:
            self.result.viewable_frames += 1
        for topic, payload in messages:
            self._add(self.viewable_ids[topic], topic, record.log_time, payload, record.log_time, record.sequence)

    def _add(self, channel_id: int, topic: str, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        self.out.add_message(channel_id, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence)
        self.result.counts[topic] = self.result.counts.get(topic, 0) + 1


def export_viewable(source: BinaryIO, target: BinaryIO, viewable: ViewableChannels) -> ExportResult:
    """Copies the MCAP recording `source` to `target` with `viewable`'s channels added. A cut-off
    source is copied up to its damage (`damage` says what stopped it)."""
    result = ExportResult()
    copy = _Copy(Writer(target, chunk_size=DEFAULT_CHUNK_BYTES, compression=CompressionType.ZSTD), viewable, result)
    started = False
    records = StreamReader(source, validate_crcs=True).records
    while True:
        # Only reading counts as damage: a failing write (a full disk) must not pass for a cut-off input.
        try:
            record = next(records)
        except StopIteration:
            break
        except _READ_ERRORS as exc:
            result.damage = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            break
        if isinstance(record, Header):
            copy.start(record)
            started = True
        elif not started:
            continue
        elif isinstance(record, Schema):
            copy.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            copy.channel(record)
        elif isinstance(record, Message):
            copy.message(record)
        elif isinstance(record, Metadata) and record.name != schemas.META_SUMMARY:
            copy.out.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            copy.out.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
    if not started:
        raise ValueError(f"no readable MCAP header ({result.damage or 'none in the file'})")
    counts = dict(sorted(result.counts.items()))
    copy.out.add_metadata(schemas.META_SUMMARY, {k: codec.dumps(v).decode() for k, v in counts.items()})
    copy.out.finish()
    return result


def export_file(source: Path, target: Path, viewable: ViewableChannels) -> ExportResult:
    """`export_viewable` from file to file; `target` appears only once it is complete."""
    partial = target.with_name(target.name + ".partial")
    try:
        with open(source, "rb") as src, open(partial, "wb") as dst:
            result = export_viewable(src, dst, viewable)
        partial.replace(target)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return result
