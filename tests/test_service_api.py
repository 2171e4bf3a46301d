"""The app in-process (Starlette's TestClient runs the real lifespan: replay, loop, hub).

WebSockets are tested against the real server (test_service_server.py): the TestClient cancels
a WebSocket handler that is still cleaning up when the client closes.
"""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from mcap.reader import make_reader

from efrs_service.config import Config, LiveSource, ReplaySource, ServiceConfig
from efrs_service.recording import RecordingReader
from efrs_service.service.app import create_app
from efrs_service.service.hub import Client, Hub
from efrs_service.service.message import EstimateMessage, Reason, as_sent, without_frame

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "fakes" / "recordings" / "indoor_level_stairs_up_level_ramp_down.mcap"
TOKEN = "t0ken-for-the-tests-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def wait_for(predicate, timeout_s: float, what: str, accept=bool):
    """The first value of `predicate()` that `accept` takes, polling for at most `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if accept(value):
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def replay_config(tmp_path: Path, token: str | None = TOKEN) -> Config:
    return Config(
        source=ReplaySource(path=BUNDLED, timing="realtime", loop=True),
        service=ServiceConfig(api_token=token, recordings_dir=tmp_path / "recordings"),
    )


@pytest.fixture
def client(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[TestClient]:
    monkeypatch.delenv("EFRS_API_TOKEN", raising=False)
    app = create_app(replay_config(tmp_path))
    with TestClient(app) as c:
        wait_for(lambda: c.get("/api/v1/estimate").json()["valid"], 10, "a first valid estimate")
        yield c
    assert app.state.leftover_tasks == []  # leaked tasks fail the test, as leaked threads do


def test_estimate_is_a_fresh_valid_schema_2_message(client: TestClient) -> None:
    body = client.get("/api/v1/estimate").json()
    message = EstimateMessage.model_validate(body)
    assert body["schema"] == 3 and message.valid
    # The first frames can be "unknown" (the filter has no belief yet): then a reason and the mode held.
    if message.mode == "unknown":
        assert message.unknown_reason and message.held_mode in body["probabilities"]
    else:
        assert message.mode in body["probabilities"] and message.unknown_reason is None
        assert message.held_mode == message.mode
    assert 0 <= message.age_ms <= 100 and message.sensors.camera.state.value == "streaming"
    assert set(body) == set(client.get("/api/v1/schema/estimate").json()["properties"])


def test_long_poll_wakes_on_the_next_message_and_times_out_without_one(client: TestClient) -> None:
    seq = client.get("/api/v1/estimate").json()["seq"]
    t0 = time.monotonic()
    woke = client.get("/api/v1/estimate", params={"after_seq": seq, "timeout_ms": 2000}).json()
    assert woke["seq"] > seq and time.monotonic() - t0 < 0.5
    t0 = time.monotonic()
    timed_out = client.get("/api/v1/estimate", params={"after_seq": 10**12, "timeout_ms": 300}).json()
    elapsed = time.monotonic() - t0
    assert timed_out["seq"] < 10**12 and 0.28 <= elapsed < 1.5


@pytest.mark.parametrize(("params", "field"), [
    ({"after_seq": "abc"}, "after_seq"), ({"after_seq": -1}, "after_seq"), ({"timeout_ms": 10**9}, "timeout_ms"),
])  # fmt: skip
def test_bad_query_parameters_get_422_naming_the_field(client: TestClient, params: dict, field: str) -> None:
    response = client.get("/api/v1/estimate", params=params)
    assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["query", field]


def test_unknown_routes_get_404_json(client: TestClient) -> None:
    response = client.get("/api/v2/nothing")
    assert response.status_code == 404 and response.json() == {"detail": "Not Found"}


def test_a_paused_replay_turns_invalid_and_readyz_flips_then_recovers(client: TestClient) -> None:
    assert client.get("/readyz").status_code == 200
    assert client.post("/api/v1/replay", json={"paused": True}, headers=AUTH).json() == {"paused": True}
    t0 = time.monotonic()
    first = wait_for(lambda: client.get("/api/v1/estimate").json(), 2, "stale", lambda m: not m["valid"])
    assert time.monotonic() - t0 < 0.4  # 100 ms of max_age, plus the test's own polling
    # the server's own age check ('stale') may answer a poll a moment before the loop names the cause
    assert first["reason"] in (Reason.STALE.value, Reason.CAMERA_STALE.value) and first["mode"] is None
    named = wait_for(lambda: client.get("/api/v1/estimate").json(), 0.2, "the cause",
                     lambda m: m["reason"] == Reason.CAMERA_STALE.value)
    assert named["mode"] is None and not named["valid"]
    ready = client.get("/readyz")
    assert ready.status_code == 503 and any("data" in r for r in ready.json()["reasons"])
    client.post("/api/v1/replay", json={"paused": False}, headers=AUTH)
    wait_for(lambda: client.get("/api/v1/estimate").json()["valid"], 2, "valid again")
    wait_for(lambda: client.get("/readyz").status_code == 200, 2, "ready again")


def test_state_changing_endpoints_need_the_token(client: TestClient) -> None:
    assert client.post("/api/v1/recordings", json={}).status_code == 401
    assert client.post("/api/v1/recordings", json={}, headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert client.post("/api/v1/replay", json={"paused": True}, headers={"Authorization": TOKEN}).status_code == 401
    assert client.delete("/api/v1/recordings/current").status_code == 401
    assert client.get("/api/v1/estimate").json()["valid"]  # nothing changed


def test_with_no_token_configured_state_changes_are_disabled(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv("EFRS_API_TOKEN", raising=False)
    with TestClient(create_app(replay_config(tmp_path, token=None))) as c:
        response = c.post("/api/v1/recordings", json={}, headers=AUTH)
        assert response.status_code == 403 and "disabled" in response.json()["detail"]
        assert c.post("/api/v1/replay", json={"paused": True}, headers=AUTH).status_code == 403
    monkeypatch.setenv("EFRS_API_TOKEN", TOKEN)
    with TestClient(create_app(replay_config(tmp_path, token=None))) as c:
        assert c.post("/api/v1/replay", json={"paused": False}, headers=AUTH).status_code == 200


def test_recordings_start_stop_list_and_hold_what_was_processed(client: TestClient, tmp_path: Path) -> None:
    started = client.post("/api/v1/recordings", json={"name": "fitting-1"}, headers=AUTH)
    assert started.status_code == 201 and started.json()["name"] == "fitting-1"
    assert client.post("/api/v1/recordings", json={"name": "other"}, headers=AUTH).status_code == 409
    assert client.get("/api/v1/recordings").json()["current"]["name"] == "fitting-1"
    time.sleep(0.6)
    stopped = client.delete("/api/v1/recordings/current", headers=AUTH).json()
    assert stopped["frames"] >= 5 and stopped["imu_samples"] >= 3 * stopped["frames"] and stopped["dropped"] == 0
    assert client.delete("/api/v1/recordings/current", headers=AUTH).status_code == 404
    files = client.get("/api/v1/recordings").json()["files"]
    assert [f["name"] for f in files] == ["fitting-1"] and files[0]["bytes"] > 0
    with RecordingReader(tmp_path / "recordings" / "fitting-1.mcap") as reader:
        assert len(list(reader.frames())) == stopped["frames"]
        frames = list(reader.frames())
        imu = list(reader.imu_samples())
        assert len(imu) == stopped["imu_samples"]
        times = [s.host_time_ns for s in imu]
        assert times == sorted(times)
        # every IMU sample of the recorded stretch is there (the replay runs at 100 Hz: no gap of 2 periods)
        assert max(b - a for a, b in itertools.pairwise(times)) < 20_000_000
        assert times[0] <= frames[0].host_time_ns and times[-1] >= frames[-1].host_time_ns - 20_000_000
        assert len(reader.estimates()) == stopped["frames"]


@pytest.mark.parametrize("name", ["../escape", "a/b", "..", "/etc/passwd", "", "x" * 101, "bad name", ".hidden"])
def test_recording_names_that_would_leave_the_directory_get_400(client: TestClient, name: str) -> None:
    response = client.post("/api/v1/recordings", json={"name": name}, headers=AUTH)
    assert response.status_code in (400, 422), response.text
    assert client.get("/api/v1/recordings").json()["current"] is None


def _foxglove_topics(path: Path) -> set[str] | None:
    """The recording's Foxglove-viewable topics, or None while its summary is not written yet."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # the mcap reader's own errors for a file still being closed
        return None
    if summary is None:
        return None
    return {c.topic for c in summary.channels.values() if c.topic.startswith("/efrs/foxglove/")}


def test_each_recording_may_have_the_foxglove_channels_or_not(client: TestClient, tmp_path: Path) -> None:
    topics = {}
    for name, viewable in (("plain", False), ("viewable", True), ("default", None)):
        body = {"name": name, "duration_s": 0.4, **({} if viewable is None else {"viewable": viewable})}
        assert client.post("/api/v1/recordings", json=body, headers=AUTH).status_code == 201
        wait_for(lambda: client.get("/api/v1/recordings").json()["current"] is None, 3, f"recording {name} to end")
        # The writer closes the file (its summary last) on the recorder's thread, just after.
        topics[name] = wait_for(lambda n=name: _foxglove_topics(tmp_path / "recordings" / f"{n}.mcap"), 3,
                                f"recording {name}'s summary", lambda t: t is not None)  # fmt: skip
    assert topics["plain"] == set() and len(topics["viewable"]) == 5
    assert topics["default"] == topics["viewable"]  # service.viewable.enabled is on by default
    assert client.post("/api/v1/recordings", json={"viewable": "maybe"}, headers=AUTH).status_code == 422


def test_a_recording_with_a_duration_stops_by_itself(client: TestClient) -> None:
    assert client.post("/api/v1/recordings", json={"name": "short", "duration_s": 0.3}, headers=AUTH).status_code == 201
    wait_for(lambda: client.get("/api/v1/recordings").json()["current"] is None, 3, "the recording to end")
    assert client.get("/api/v1/recordings").json()["files"][0]["name"] == "short"


def test_view_status_metrics_and_health(client: TestClient) -> None:
    view = wait_for(lambda: client.get("/api/v1/view").json(), 3, "a view", lambda v: v["available"])
    assert view["image"]["size"] == 100 and len(view["image"]["bits"]) == 1668  # base64 of 1250 bytes
    assert 50 <= len(view["slab"]) <= 2000 and view["window"]["side_m"] == 1.0
    status = client.get("/api/v1/status").json()
    assert status["sensors"]["camera"]["state"] == "streaming" and status["model"]["sha256"]
    assert status["loop"]["processed"] > 0 and "classify" in status["loop"]["stage_ms"]
    assert status["replay"]["paused"] is False and status["service"]["source"] == "replay"
    metrics = client.get("/metrics")
    assert metrics.headers["content-type"].startswith("text/plain")
    for name in ("efrs_frames_processed_total", "efrs_invalid_messages_total{reason=\"camera_stale\"}",
                 "efrs_loop_duration_seconds_bucket", "efrs_ws_clients", "efrs_sensor_reconnects_total"):
        assert name in metrics.text, name
    assert client.get("/healthz").json() == {"status": "alive"}
    assert "EFRS" in client.get("/").text


def test_a_live_source_without_its_sensors_still_serves_and_says_why(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("EFRS_ROYPY_DIR", str(tmp_path / "no-royale-here"))
    config = Config(source=LiveSource(imu_port=str(tmp_path / "no-such-tty")), service=ServiceConfig())
    with TestClient(create_app(config)) as c:
        status = wait_for(lambda: c.get("/api/v1/status").json(), 5, "both sensors to report why they failed",
                          lambda s: s["sensors"]["imu"]["last_error"] and s["sensors"]["camera"]["last_error"])
        assert status["sensors"]["camera"]["state"] == "failed" and "roypy" in status["sensors"]["camera"]["last_error"]
        assert "no-such-tty" in status["sensors"]["imu"]["last_error"]
        message = wait_for(lambda: c.get("/api/v1/estimate").json(), 2, "an invalid state naming the camera",
                           lambda m: m["reason"] != "starting")
        assert not message["valid"] and message["reason"] == Reason.CAMERA_DISCONNECTED.value
        ready = c.get("/readyz")
        assert ready.status_code == 503 and any(r.startswith("camera: failed") for r in ready.json()["reasons"])
        assert "EFRS" in c.get("/").text


# -- the hub alone: conflation, deterministic ------------------------------------------------------


def _message(seq: int) -> EstimateMessage:
    from efrs_service.service.message import SensorHealth, SensorsHealth

    health = SensorHealth(state="streaming", rate_hz=45.0, age_ms=1.0)
    return without_frame(seq, 0, SensorsHealth(camera=health, imu=health), Reason.CAMERA_STALE)


def test_a_slow_client_gets_the_newest_message_and_a_count_not_a_backlog() -> None:
    async def scenario() -> tuple[list[int], int, list[int]]:
        hub = Hub()
        hub.bind(asyncio.get_running_loop())
        slow, fast = Client("slow"), Client("fast")
        hub.add(slow)
        hub.add(fast)
        got_fast = []
        for seq in range(1, 51):
            hub._deliver(_message(seq))
            _, m = await fast.next()
            got_fast.append(m.seq)
        _, newest = await slow.next()  # the slow client only now takes one
        return got_fast, slow.conflated, [newest.seq]

    got_fast, conflated, newest = asyncio.run(scenario())
    assert got_fast == list(range(1, 51)) and newest == [50] and conflated == 49


def test_a_client_that_keeps_up_gets_one_shared_frame_written_straight_to_its_socket() -> None:
    async def scenario() -> tuple[list[bytes], list[bytes], int]:
        hub = Hub()
        framed: list[int] = []

        def frame_of(message: EstimateMessage) -> bytes:
            framed.append(message.seq)
            return f"frame {message.seq}".encode()

        hub.bind(asyncio.get_running_loop(), frame_of)
        a_wrote: list[bytes] = []
        b_wrote: list[bytes] = []
        hub.add(Client("a", lambda f: a_wrote.append(f) or True))
        hub.add(Client("b", lambda f: b_wrote.append(f) or True))
        for seq in range(1, 6):
            hub._deliver(_message(seq))
        return a_wrote, b_wrote, len(framed)

    a_wrote, b_wrote, framings = asyncio.run(scenario())
    assert a_wrote == b_wrote == [f"frame {seq}".encode() for seq in range(1, 6)]
    assert framings == 5  # once per message, not once per client


def test_a_client_that_falls_behind_is_conflated_and_never_overtaken_by_a_direct_write() -> None:
    async def scenario() -> tuple[list[object], int]:
        hub = Hub()
        hub.bind(asyncio.get_running_loop(), lambda m: f"frame {m.seq}".encode())
        order: list[object] = []
        writable = True

        def write(frame: bytes) -> bool:
            if writable:
                order.append(frame.decode())
            return writable

        client = Client("c", write)
        hub.add(client)
        hub._deliver(_message(1))  # written directly
        writable = False
        hub._deliver(_message(2))  # its buffer is full: into the slot
        hub._deliver(_message(3))  # replaces 2 in the slot
        writable = True
        hub._deliver(_message(4))  # writable again, but 3 waits in the slot: 4 must not overtake it
        _, held = await client.next()  # the sender task takes the slot...
        hub._deliver(_message(5))  # ...and while it sends, nothing is written past it
        order.append(f"task {held.seq}")
        client.sending = False
        _, held = await client.next()
        order.append(f"task {held.seq}")
        client.sending = False
        hub._deliver(_message(6))  # caught up: direct again
        return order, client.conflated

    order, conflated = asyncio.run(scenario())
    assert order == ["frame 1", "task 4", "task 5", "frame 6"]
    assert conflated == 2  # 2 and 3 replaced unsent


def test_the_loop_thread_hands_each_message_to_the_event_loop_once() -> None:
    async def scenario() -> tuple[int, int]:
        hub = Hub()
        loop = asyncio.get_running_loop()
        hub.bind(loop)
        clients = [Client(str(i)) for i in range(20)]
        for c in clients:
            hub.add(c)
        calls = 0
        real = loop.call_soon_threadsafe

        def counting(callback, *args, **kwargs):
            nonlocal calls
            calls += callback == hub._deliver  # to_thread's own hand-backs are not the hub's
            return real(callback, *args, **kwargs)

        loop.call_soon_threadsafe = counting  # type: ignore[method-assign]
        await asyncio.to_thread(lambda: [hub.publish(_message(s)) for s in range(1, 11)])
        await asyncio.sleep(0.05)
        return calls, hub.latest.seq

    calls, latest = asyncio.run(scenario())
    assert calls == 10 and latest == 10


def test_an_old_valid_message_is_never_sent_as_valid() -> None:
    from efrs_service.service.message import SensorHealth, SensorsHealth

    health = SensorHealth(state="streaming", rate_hz=45.0, age_ms=1.0)
    fresh = EstimateMessage(seq=1, capture_device_ns=0, capture_host_ns=1_000 * 10**6, publish_host_ns=1_001 * 10**6,
                            age_ms=1.0, valid=True, mode="up_stairs", confidence=0.9,
                            sensors=SensorsHealth(camera=health, imu=health))  # fmt: skip
    assert as_sent(fresh, 1_099 * 10**6, 100.0).valid
    old = as_sent(fresh, 1_101 * 10**6, 100.0)
    assert not old.valid and old.reason is Reason.STALE and old.mode is None and old.age_ms == 101.0


def test_max_hz_sends_what_is_due_and_every_change_of_validity_at_once() -> None:
    from efrs_service.service.message import SensorHealth, SensorsHealth

    health = SensorHealth(state="streaming", rate_hz=45.0, age_ms=1.0)
    sensors = SensorsHealth(camera=health, imu=health)

    def message(seq: int, t_ms: int, reason: Reason = Reason.CAMERA_STALE) -> EstimateMessage:
        return without_frame(seq, t_ms * 1_000_000, sensors, reason)

    client = Client("capped", max_hz=10)  # one message in 100 ms
    sent = [m.seq for m in (message(s, 22 * s) for s in range(1, 11)) if client.wants(m)]
    assert sent == [1, 6]  # at 22 and 132 ms; the next is due at 232
    assert client.rate_skipped == 8
    assert client.wants(message(11, 225, Reason.IMU_STALE))  # a new reason goes out at once
    assert Client("uncapped").wants(message(1, 0)) and Client("uncapped").wants(message(2, 1))
