"""Shared by the fuzz tests (tests/test_fuzz_*.py): small recordings, ways to damage them, a
well-behaved WebSocket watcher, and the switch for the long budgets."""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer
from websockets.asyncio.client import connect

from drivers.types import ImuSample
from efrs_service.benchmarks.recording import synthetic_frame
from efrs_service.recording import RecordingWriter, schemas

LONG = os.environ.get("EFRS_LONG_TESTS") == "1"
UNIX_OFFSET_NS = 1_700_000_000 * 10**9
SMALL_FRAMES = 8
SMALL_IMU = 30


def budget(default: int, long: int) -> int:
    """Examples or cases to run: the default run stays fast, EFRS_LONG_TESTS=1 digs deeper."""
    return long if LONG else default


def long_only() -> None:
    """Skip, saying why, unless the long budgets were asked for."""
    if not LONG:
        pytest.skip("long fuzz budget: set EFRS_LONG_TESTS=1 to run it")


def small_recording(path: Path, frames: int = SMALL_FRAMES, imu: int = SMALL_IMU, chunk_bytes: int = 32 * 1024) -> Path:
    """A real EFRS recording of a few frames and IMU samples, in several chunks (so damage can
    land in the middle of the data, not only in its first chunk)."""
    rng = np.random.default_rng(0)
    depth = [synthetic_frame(i, rng) for i in range(frames)]
    t0 = depth[0].host_time_ns - 20_000_000
    with RecordingWriter(path, unix_offset_ns=UNIX_OFFSET_NS, source="fuzz", chunk_bytes=chunk_bytes) as w:
        for i in range(imu):
            w.write_imu(ImuSample(i * 10_000_000, t0 + i * 10_000_000 + 1_000_000, (1.0, 0.0, 0.0, 0.0),
                                  packet_counter=i))  # fmt: skip
        for frame in depth:
            w.write_depth(frame)
    return path


def flipped(data: bytes, bit: int) -> bytes:
    damaged = bytearray(data)
    damaged[bit // 8] ^= 1 << (bit % 8)
    return bytes(damaged)


def _recording_metadata(offset: object = UNIX_OFFSET_NS) -> dict[str, str]:
    return {"format_version": "1", "monotonic_to_unix_ns": json.dumps(offset), "source": '"fuzz"'}


def foreign_mcap(path: Path, kind: str) -> Path:
    """An MCAP file that is not what an EFRS reader expects, built with the mcap writer.

    - ros: another profile, other topics and schemas (a ROS 2 bag)
    - other_topics: the efrs profile and metadata, but none of its topics
    - wrong_payloads: the efrs topics, carrying JSON where binary is due and the reverse
    - short_quaternion: IMU JSON with three quaternion components
    - no_offset / null_offset / text_offset: efrs.recording metadata without a usable clock offset
    """
    with path.open("wb") as f:
        writer = Writer(f, compression=CompressionType.ZSTD)
        writer.start(profile="ros2" if kind == "ros" else schemas.PROFILE, library="fuzz")
        if kind == "ros":
            schema = writer.register_schema("sensor_msgs/msg/PointCloud2", "ros2msg", b"uint32 height\nuint32 width")
            channel = writer.register_channel("/camera/depth/points", "cdr", schema)
            for i in range(5):
                writer.add_message(channel, log_time=UNIX_OFFSET_NS + i, data=b"\x00\x01\x00\x00" + bytes(8),
                                   publish_time=UNIX_OFFSET_NS + i)  # fmt: skip
            writer.finish()
            return path
        offsets = {"no_offset": None, "null_offset": None, "text_offset": "soon"}
        metadata = _recording_metadata(offsets.get(kind, UNIX_OFFSET_NS))
        if kind == "no_offset":
            del metadata["monotonic_to_unix_ns"]
        writer.add_metadata(schemas.META_RECORDING, metadata)
        schema = writer.register_schema("other.Thing", "jsonschema", b"{}")
        if kind == "other_topics":
            topics = {"/other/thing": "json"}
        else:
            topics = {schemas.TOPIC_DEPTH: schemas.DEPTH_ENCODING, schemas.TOPIC_IMU: "json",
                      schemas.TOPIC_RAYS: schemas.RAYS_ENCODING}  # fmt: skip
        channels = {topic: writer.register_channel(topic, encoding, schema) for topic, encoding in topics.items()}
        imu = {"device_time_ns": 1, "host_time_ns": 2, "quaternion": [1.0, 0.0, 0.0, 0.0]}
        if kind == "short_quaternion":
            imu["quaternion"] = [1.0, 0.0, 0.0]
        payloads = {
            "/other/thing": b'{"x": 1}',
            schemas.TOPIC_DEPTH: json.dumps({"points": [1, 2, 3]}).encode(),
            schemas.TOPIC_IMU: json.dumps(imu).encode() if kind != "wrong_payloads" else b"EFD1\x00\x01" + bytes(40),
        }
        for i, (topic, channel) in itertools.product(range(5), channels.items()):
            if topic == schemas.TOPIC_RAYS or (kind == "short_quaternion" and topic != schemas.TOPIC_IMU):
                continue
            t = UNIX_OFFSET_NS + 1_000_000_000 + i * 10_000_000
            writer.add_message(channel, log_time=t, data=payloads[topic], publish_time=t)
        writer.finish()
    return path


FOREIGN_KINDS = ("ros", "other_topics", "wrong_payloads", "short_quaternion", "no_offset", "null_offset", "text_offset")


@dataclass
class Watcher:
    """A well-behaved WebSocket client on a thread and event loop of its own: every message's
    receipt time, so a test can show that another client's misbehaviour slowed it down or not."""

    url: str
    arrivals: list[float] = field(default_factory=list)
    seqs: list[int] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _ready: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def __enter__(self) -> Watcher:
        # "asyncio-" prefix: the leak guard in conftest.py lets event-loop helpers wind down
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), name="asyncio-fuzz-watcher")
        self._thread.start()
        if not self._ready.wait(10):
            self.__exit__()
            raise AssertionError(f"the watcher got no first message: {self.errors}")
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
            assert not self._thread.is_alive(), "the watcher did not stop"

    async def _run(self) -> None:
        try:
            async with connect(self.url, open_timeout=5, max_size=2**20) as ws:
                while not self._stop.is_set():
                    try:
                        text = await asyncio.wait_for(ws.recv(), 0.2)
                    except TimeoutError:
                        continue
                    self.arrivals.append(time.monotonic())
                    message = json.loads(text)
                    if "seq" in message:
                        self.seqs.append(message["seq"])
                    self._ready.set()
        except Exception as exc:  # the test reads it: a watcher that was cut off is a finding
            self.errors.append(f"{type(exc).__name__}: {exc}")

    def since(self, t0: float) -> list[float]:
        return [t for t in self.arrivals if t >= t0]

    def max_gap(self, t0: float, t1: float) -> float:
        """The longest wait between messages within [t0, t1], its ends included."""
        inside = [t0, *[t for t in self.arrivals if t0 <= t <= t1], t1]
        return max(b - a for a, b in itertools.pairwise(inside))


def bounded(call: Callable[[], object], timeout_s: float, what: str) -> object:
    """`call()` on a worker thread, failing the test if it has not returned within `timeout_s`:
    a hang is a finding, not a stuck suite. Exceptions are re-raised here."""
    result: list[object] = []
    error: list[BaseException] = []

    def run() -> None:
        try:
            result.append(call())
        except BaseException as exc:
            error.append(exc)

    worker = threading.Thread(target=run, name=f"fuzz-bounded-{what}", daemon=True)
    t0 = time.monotonic()
    worker.start()
    worker.join(timeout_s)
    if worker.is_alive():
        raise AssertionError(f"{what}: still running after {timeout_s} s (a hang)")
    if error:
        raise error[0]
    assert time.monotonic() - t0 <= timeout_s
    return result[0]


def start_configured(tmp_path: Path, service: dict, *extra: str):
    """`efrs serve` on the bundled replay with the given service section (no token unless given)."""
    from tests.test_service_server import start_server

    return start_server(tmp_path, *extra, service={"host": "127.0.0.1", "ws_ping_s": 60.0, **service})
