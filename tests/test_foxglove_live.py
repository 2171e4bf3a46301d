"""`efrs serve --foxglove`: the viewable channels live over the Foxglove WebSocket protocol, checked
with a protocol-level client (serverInfo, advertise, subscribe, a binary message data frame)."""

from __future__ import annotations

import asyncio
import base64
import json
import re
import signal
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets

from drivers.types import SensorStatus
from efrs_service.cli import main
from efrs_service.config import Config, PipelineConfig, ReplaySource, ServiceConfig, ViewableChannelsConfig
from efrs_service.recording import RecordingReader, schemas
from efrs_service.service.foxglove_live import FoxgloveLive
from efrs_service.service.message import Reason, SensorsHealth, sensor_health, without_frame
from efrs_service.service.runtime import ServiceRuntime
from tests.foxglove_support import VIEWABLE_SCHEMAS, message_class

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "fakes" / "recordings" / "indoor_level_stairs_up_level_ramp_down.mcap"
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01  # binary opcode: subscription id u32, log time u64, payload
EXPECTED = {**VIEWABLE_SCHEMAS, schemas.TOPIC_ESTIMATE: "efrs.Estimate"}

pytestmark = pytest.mark.timeout(60)


async def next_json(ws: Any, deadline: float) -> dict[str, Any]:
    while True:
        message = await asyncio.wait_for(ws.recv(), max(0.01, deadline - time.monotonic()))
        if isinstance(message, str):
            return json.loads(message)


async def view(port: int, topics: list[str], timeout_s: float = 15.0) -> tuple[str, dict[str, Any], dict[str, list]]:
    """Connects, reads serverInfo and the advertised channels, subscribes to `topics` and returns the
    subprotocol, the channels by topic and the first (log time, payload) received for each topic."""
    deadline = time.monotonic() + timeout_s
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, max_size=None,
                                  open_timeout=timeout_s) as ws:  # fmt: skip
        info = await next_json(ws, deadline)
        assert info["op"] == "serverInfo" and info["name"] == "efrs"
        channels: dict[str, Any] = {}
        while not set(EXPECTED) <= set(channels):
            advertised = await next_json(ws, deadline)
            if advertised["op"] == "advertise":
                channels.update({c["topic"]: c for c in advertised["channels"]})
        subscriptions = {i: channels[topic] for i, topic in enumerate(topics, start=1)}
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": c["id"]} for i, c in subscriptions.items()]}))  # fmt: skip
        received: dict[str, list] = {}
        while len(received) < len(topics):
            message = await asyncio.wait_for(ws.recv(), max(0.01, deadline - time.monotonic()))
            if isinstance(message, bytes) and message[0] == MESSAGE_DATA:
                subscription, log_time = struct.unpack_from("<IQ", message, 1)
                assert subscription in subscriptions, "data only for what was subscribed to"
                received.setdefault(subscriptions[subscription]["topic"], [log_time, message[13:]])
        return ws.subprotocol, channels, received


def check_channels(channels: dict[str, Any]) -> None:
    for topic, name in EXPECTED.items():
        assert channels[topic]["schemaName"] == name, topic
        expected = ("json", "jsonschema") if topic == schemas.TOPIC_ESTIMATE else ("protobuf", "protobuf")
        assert (channels[topic]["encoding"], channels[topic]["schemaEncoding"]) == expected, topic


def decode(channel: dict[str, Any], payload: bytes) -> Any:
    return message_class(channel["schemaName"], base64.b64decode(channel["schema"])).FromString(payload)


@pytest.fixture
def runtime(tmp_path: Path) -> Any:
    config = Config(source=ReplaySource(path=BUNDLED, timing="realtime", loop=True),
                    service=ServiceConfig(recordings_dir=tmp_path / "recordings",
                                          viewable=ViewableChannelsConfig(live_port=0)))  # fmt: skip
    rt = ServiceRuntime(config)
    rt.start()
    try:
        yield rt
    finally:
        rt.stop()


def test_runtime_streams_every_channel_to_a_subscriber(runtime: ServiceRuntime) -> None:
    assert runtime.foxglove is not None and runtime.foxglove.port
    topics = [schemas.TOPIC_VIEWABLE_CLOUD, schemas.TOPIC_VIEWABLE_TF, schemas.TOPIC_VIEWABLE_DEPTH,
              schemas.TOPIC_VIEWABLE_SLAB, schemas.TOPIC_ESTIMATE]  # fmt: skip
    subprotocol, channels, received = asyncio.run(view(runtime.foxglove.port, topics))
    assert subprotocol in SUBPROTOCOLS
    check_channels(channels)
    now = time.time_ns()
    for topic, (log_time, _payload) in received.items():
        assert abs(log_time - now) < 30 * 10**9, topic  # Unix time of the frame's receipt
    cloud = decode(channels[schemas.TOPIC_VIEWABLE_CLOUD], received[schemas.TOPIC_VIEWABLE_CLOUD][1])
    points = np.frombuffer(cloud.data, "<f4").reshape(-1, 3)
    assert cloud.frame_id == "camera" and points.shape[0] > 500 and (points[:, 2] > 0).all()
    depth = decode(channels[schemas.TOPIC_VIEWABLE_DEPTH], received[schemas.TOPIC_VIEWABLE_DEPTH][1])
    assert (depth.width, depth.height, depth.encoding) == (224, 171, "16UC1")
    tf = decode(channels[schemas.TOPIC_VIEWABLE_TF], received[schemas.TOPIC_VIEWABLE_TF][1])
    assert [(t.parent_frame_id, t.child_frame_id) for t in tf.transforms] == [("ground", "imu"), ("imu", "camera")]
    estimate = json.loads(received[schemas.TOPIC_ESTIMATE][1])
    assert estimate["schema"] == 3 and isinstance(estimate["frame_host_time_ns"], int)
    assert runtime.foxglove.errors == 0 and runtime.loop.stats.errors == 0


def test_a_viewer_that_stops_reading_slows_neither_the_loop_nor_other_viewers(runtime: ServiceRuntime) -> None:
    assert runtime.foxglove is not None and runtime.foxglove.port
    port = runtime.foxglove.port

    async def scenario() -> tuple[int, float]:
        # A receive buffer of a few kB and no reads: within a second the server cannot send to it.
        stuck_sock = socket.socket()
        stuck_sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stuck_sock.connect(("127.0.0.1", port))
        async with websockets.connect(f"ws://127.0.0.1:{port}", sock=stuck_sock, subprotocols=SUBPROTOCOLS,
                                      max_size=None, max_queue=1, open_timeout=10,
                                      close_timeout=1) as stuck:  # fmt: skip
            deadline = time.monotonic() + 10
            await next_json(stuck, deadline)
            channels: dict[str, Any] = {}
            while schemas.TOPIC_VIEWABLE_DEPTH not in channels:
                advertised = await next_json(stuck, deadline)
                channels.update({c["topic"]: c for c in advertised.get("channels", [])})
            await stuck.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": channels[schemas.TOPIC_VIEWABLE_DEPTH]["id"]}]}))  # fmt: skip
            processed = runtime.loop.stats.processed
            await asyncio.sleep(2.0)  # the stuck viewer backs up
            during = runtime.loop.stats.processed - processed
            _, _, received = await asyncio.to_thread(asyncio.run, view(port, [schemas.TOPIC_VIEWABLE_DEPTH]))
            return during, (time.time_ns() - received[schemas.TOPIC_VIEWABLE_DEPTH][0]) / 1e9

    during, age_s = asyncio.run(scenario())
    assert during >= 30, f"the loop processed {during} frames in 2 s (25 fps replay) beside a stuck viewer"
    assert abs(age_s) < 2.0, f"the other viewer's depth image is {age_s:.1f} s old"
    assert runtime.foxglove.errors == 0


def test_recordings_made_while_serving_carry_the_viewable_channels(runtime: ServiceRuntime) -> None:
    active = runtime.recorder.start("live", None)
    deadline = time.monotonic() + 10
    while active.frames < 20 and time.monotonic() < deadline:
        time.sleep(0.05)
    runtime.recorder.stop()
    assert active.frames >= 20 and active.error is None
    with RecordingReader(active.path) as reader:
        summary = reader.metadata()["efrs.summary"]
    assert summary[schemas.TOPIC_VIEWABLE_CLOUD] >= 3 and summary[schemas.TOPIC_VIEWABLE_TF] >= 3


def test_offer_conflates_instead_of_queueing() -> None:
    """With the worker busy (here: not started), each due frame replaces the one waiting."""
    pipeline = PipelineConfig()
    live = FoxgloveLive(ViewableChannelsConfig(cloud_rate_hz=5.0), pipeline, 0)
    with RecordingReader(BUNDLED) as reader:
        frames = list(reader.frames())[:30]  # 25 fps: 1.2 s, six slots at 5 Hz
    health = SensorsHealth(camera=sensor_health(SensorStatus("test"), None, 0),
                           imu=sensor_health(SensorStatus("test"), None, 0))  # fmt: skip
    for frame in frames:
        live.offer(frame, (), without_frame(frame.sequence, frame.host_time_ns, health, Reason.STARTING))
    assert live.conflated == 5 and live.published == 0
    live.stop()  # never started: nothing to join, nothing left


def test_serve_foxglove_end_to_end(tmp_path: Path) -> None:
    config = tmp_path / "config.yaml"
    config.write_text(json.dumps({"source": {"kind": "replay", "path": str(BUNDLED), "loop": True},
                                  "service": {"recordings_dir": str(tmp_path / "recordings")}}))  # fmt: skip
    log = tmp_path / "server.log"
    with log.open("w") as stderr:
        process = subprocess.Popen(
            [sys.executable, "-m", "efrs_service", "--config", str(config), "serve", "--port", "0", "--foxglove",
             "--foxglove-port", "0"], stdout=subprocess.DEVNULL, stderr=stderr, cwd=tmp_path)  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        port = None
        while port is None and time.monotonic() < deadline and process.poll() is None:
            found = re.search(r"Foxglove WebSocket server on ws://127\.0\.0\.1:(\d+)", log.read_text())
            port = int(found.group(1)) if found else None
            time.sleep(0.05)
        assert port, f"no Foxglove server announced: {log.read_text()}"
        _, channels, received = asyncio.run(view(port, [schemas.TOPIC_VIEWABLE_IMAGE]))
        check_channels(channels)
        image = decode(channels[schemas.TOPIC_VIEWABLE_IMAGE], received[schemas.TOPIC_VIEWABLE_IMAGE][1])
        assert (image.width, image.height, image.encoding) == (100, 100, "mono8") and 255 in image.data
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(5)
            raise AssertionError("server ignored SIGTERM for 15 s") from None
    assert "service stopped" in log.read_text()


def test_serve_refuses_a_taken_foxglove_port(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["serve", "--foxglove-port", str(port)]) == 2
    err = capsys.readouterr().err
    assert f"cannot serve Foxglove on 127.0.0.1:{port}" in err and "--foxglove-port" in err
    assert main(["serve", "--foxglove-port", "70000"]) == 2
    assert "--foxglove-port must be 0-65535" in capsys.readouterr().err
