"""`efrs serve` for real: uvicorn in a subprocess on a free port of 127.0.0.1, clients over TCP."""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import websockets
from websockets.asyncio.client import connect

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "fakes" / "recordings" / "indoor_level_stairs_up_level_ramp_down.mcap"
TOKEN = "server-test-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}

pytestmark = pytest.mark.timeout(120)


class Server:
    def __init__(self, process: subprocess.Popen, url: str, log: Path) -> None:
        self.process, self.url, self.log = process, url, log
        self.ws_url = url.replace("http://", "ws://") + "api/v1/stream"

    def get(self, path: str, **kwargs) -> httpx.Response:
        return httpx.get(self.url + path.lstrip("/"), timeout=5.0, **kwargs)

    def post(self, path: str, **kwargs) -> httpx.Response:
        return httpx.post(self.url + path.lstrip("/"), timeout=5.0, **kwargs)


def start_server(tmp_path: Path, *extra: str, service: dict | None = None, source: Path = BUNDLED) -> Server:
    """`efrs serve` on a looped replay of `source` (the bundled recording) on a free port of
    127.0.0.1, ready; `service` replaces the default service section (a token, recordings in
    `tmp_path`)."""
    if service is None:
        # keep-alive pings rarer than the stuck-client test lasts, so that test sees conflation close it
        service = {"api_token": TOKEN, "recordings_dir": str(tmp_path / "recordings"), "ws_ping_s": 60.0}
    config = tmp_path / "config.yaml"
    config.write_text(json.dumps({
        "source": {"kind": "replay", "path": str(source), "timing": "realtime", "loop": True},
        "service": service,
    }))  # fmt: skip
    log = tmp_path / "server.log"  # a file, not a pipe: a chatty server must never block on a full pipe
    with log.open("w") as stderr:
        process = subprocess.Popen(
            [sys.executable, "-m", "efrs_service", "--config", str(config), "serve", "--port", "0", *extra],
            stdout=subprocess.PIPE, stderr=stderr, text=True, cwd=tmp_path, env={**os.environ, "OMP_NUM_THREADS": "1"},
        )  # fmt: skip
    deadline = time.monotonic() + 30
    assert process.stdout is not None
    line = process.stdout.readline()  # the server prints its URL once it listens
    if "http://" not in line:
        process.kill()
        process.wait(5)
        raise AssertionError(f"server did not start: {line!r} {log.read_text()}")
    url = line[line.index("http://"):].split()[0]
    server = Server(process, url, log)
    while time.monotonic() < deadline:
        try:
            if server.get("/readyz").status_code == 200:
                return server
        except httpx.TransportError:
            pass
        time.sleep(0.05)
    stop_server(server)
    raise AssertionError("server never became ready")


def stop_server(server: Server) -> str:
    """SIGTERM, and the server's log once it has shut down in order (uvicorn then re-raises the signal)."""
    server.process.send_signal(signal.SIGTERM)
    try:
        server.process.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        server.process.kill()
        server.process.communicate(timeout=5)
        raise AssertionError("server ignored SIGTERM for 10 s") from None
    stderr = server.log.read_text()
    assert server.process.returncode in (0, -signal.SIGTERM), (server.process.returncode, stderr)
    assert "Traceback" not in stderr and "service stopped:" in stderr, stderr
    assert "0 WebSocket tasks left at shutdown" in stderr, stderr  # leaked tasks fail the test
    return stderr


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = start_server(tmp_path_factory.mktemp("serve"))
    yield s
    stop_server(s)


async def _collect(url: str, count: int, timeout_s: float = 10.0) -> list[dict]:
    async with connect(url) as ws:
        return [json.loads(await asyncio.wait_for(ws.recv(), timeout_s)) for _ in range(count)]


def test_the_page_and_the_api_are_served(server: Server) -> None:
    assert "EFRS" in server.get("/").text
    deadline = time.monotonic() + 3  # a frame may be invalid now and then (a busy machine, a seam)
    while not (body := server.get("/api/v1/estimate").json())["valid"] and time.monotonic() < deadline:
        time.sleep(0.02)
    assert body["schema"] == 3 and body["valid"], body
    assert server.get("/openapi.json").json()["paths"]["/api/v1/estimate"]
    assert server.get("/api/v1/nothing").status_code == 404


def test_fifty_websocket_clients_all_get_every_message_in_order(server: Server) -> None:
    async def run() -> list[list[dict]]:
        return await asyncio.gather(*(_collect(server.ws_url, 30) for _ in range(50)))

    streams = asyncio.run(run())
    for messages in streams:
        seqs = [m["seq"] for m in messages]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    # the clients overlap in time: the same seqs reach all of them, without gaps for most
    gaps = sum(b - a - 1 for messages in streams for a, b in itertools.pairwise(messages)
               for a, b in [(a["seq"], b["seq"])])  # fmt: skip
    assert gaps <= 50, f"{gaps} messages missed across 50 clients"
    # Clients that keep up are written to by the hub's fan-out, one framing for all of them.
    assert server.get("/api/v1/status").json()["clients"]["direct_writes"] >= 50 * 20


def test_a_client_that_sends_garbage_is_closed_with_1008_and_others_go_on(server: Server) -> None:
    async def run() -> tuple[int | None, list[dict]]:
        async with connect(server.ws_url) as good, connect(server.ws_url) as bad:
            await good.recv()
            await bad.send("{definitely not the protocol")
            code = None
            try:
                for _ in range(200):
                    await asyncio.wait_for(bad.recv(), 5)
            except websockets.ConnectionClosed as closed:
                code = closed.rcvd.code if closed.rcvd else None
            after = [json.loads(await asyncio.wait_for(good.recv(), 5)) for _ in range(10)]
            await good.send(json.dumps({"type": "ping"}))
            replies = [json.loads(await asyncio.wait_for(good.recv(), 5)) for _ in range(5)]
            return code, after + replies

    code, after = asyncio.run(run())
    assert code == 1008
    assert {"type": "pong"} in after and len([m for m in after if "seq" in m]) >= 10


def test_a_client_that_vanishes_mid_stream_leaves_the_others_alone(server: Server) -> None:
    async def run() -> list[dict]:
        async with connect(server.ws_url) as good:
            raw = socket.create_connection((server.url.split("//")[1].split(":")[0], int(server.url.rsplit(":", 1)[1].strip("/"))))
            raw.sendall(b"GET /api/v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                        b"Sec-WebSocket-Key: " + base64.b64encode(os.urandom(16)) + b"\r\nSec-WebSocket-Version: 13\r\n\r\n")
            raw.recv(4096)
            raw.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
            raw.close()  # RST, no close frame
            return [json.loads(await asyncio.wait_for(good.recv(), 5)) for _ in range(20)]

    after = asyncio.run(run())
    assert len(after) == 20
    deadline = time.monotonic() + 5
    while server.get("/api/v1/status").json()["clients"]["websocket"] != 0 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.get("/api/v1/status").json()["clients"]["websocket"] == 0


def test_a_stuck_client_is_conflated_then_dropped_and_slows_nobody(server: Server) -> None:
    host, port = server.url.split("//")[1].strip("/").split(":")

    async def run() -> tuple[list[float], bool]:
        stuck = socket.socket()
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)  # a tiny window: the server's sends back up
        stuck.connect((host, int(port)))
        stuck.sendall(b"GET /api/v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                      b"Sec-WebSocket-Key: " + base64.b64encode(os.urandom(16)) + b"\r\nSec-WebSocket-Version: 13\r\n\r\n")
        try:
            arrivals: list[float] = []
            async with connect(server.ws_url) as good:
                t_end = time.monotonic() + 30  # ~8 s: the capped send buffer and the transport's fill first
                while time.monotonic() < t_end:
                    await asyncio.wait_for(good.recv(), 5)
                    arrivals.append(time.monotonic())
                    status = server.get("/api/v1/status").json()["clients"] if len(arrivals) % 25 == 0 else None
                    if status is not None and status["rejected"] >= 1 and status["conflated"] >= 1:
                        return arrivals, True
            return arrivals, False
        finally:
            stuck.close()

    arrivals, dropped = asyncio.run(run())
    assert dropped, "the stuck client was neither conflated nor dropped within 30 s"
    gaps = [b - a for a, b in itertools.pairwise(arrivals)]
    assert max(gaps) < 0.3, f"the good client waited {max(gaps):.2f} s for a message"
    rate = (len(arrivals) - 1) / (arrivals[-1] - arrivals[0])
    assert rate > 20, rate  # the replay runs at 25 fps


def test_readyz_flips_when_the_replay_stops_and_back(server: Server) -> None:
    assert server.get("/readyz").status_code == 200
    assert server.post("/api/v1/replay", json={"paused": True}, headers=AUTH).status_code == 200
    t0 = time.monotonic()
    while server.get("/readyz").status_code != 503:
        assert time.monotonic() - t0 < 1.0
        time.sleep(0.02)
    reasons = server.get("/readyz").json()["reasons"]
    assert any(r.startswith("data:") for r in reasons), reasons
    assert server.post("/api/v1/replay", json={"paused": False}, headers=AUTH).status_code == 200
    t0 = time.monotonic()
    while server.get("/readyz").status_code != 200:
        assert time.monotonic() - t0 < 2.0
        time.sleep(0.02)


def test_the_replay_plays_once_with_no_loop_and_then_says_so(tmp_path: Path) -> None:
    server = start_server(tmp_path, "--no-loop")
    try:
        deadline = time.monotonic() + 30
        while (body := server.get("/api/v1/estimate").json())["reason"] != "replay_finished":
            assert time.monotonic() < deadline, body
            time.sleep(0.1)
        assert not body["valid"] and body["mode"] is None
        assert server.get("/readyz").status_code == 503
    finally:
        stop_server(server)


def test_a_port_in_use_is_a_clear_error(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        port = taken.getsockname()[1]
        result = subprocess.run(
            [sys.executable, "-m", "efrs_service", "serve", "--port", str(port)], capture_output=True, text=True,
            timeout=60, cwd=tmp_path,
        )  # fmt: skip
    assert result.returncode == 2 and f"cannot listen on 127.0.0.1:{port}" in result.stderr


async def _read_slowly(url: str, reads: int, every_s: float) -> list[float]:
    """Age of each message when this client reads it (capture -> read, same host clock), reading
    one message every `every_s`: what a controller that polls its socket slowly acts on."""
    ages = []
    async with connect(url, compression=None) as ws:
        for _ in range(reads):
            await asyncio.sleep(every_s)
            message = json.loads(await asyncio.wait_for(ws.recv(), 5))
            if message["capture_host_ns"] is not None:
                ages.append((time.monotonic_ns() - message["capture_host_ns"]) / 1e9)
    return ages


def test_a_slow_reader_with_max_hz_reads_fresh_messages_and_one_without_reads_its_own_queue(server: Server) -> None:
    async def run() -> tuple[list[float], list[float]]:
        return await asyncio.gather(_read_slowly(server.ws_url + "?max_hz=2", 10, 0.4),
                                    _read_slowly(server.ws_url, 10, 0.4))  # fmt: skip

    capped, uncapped = asyncio.run(run())
    # Sent at most every 0.5 s (a change of `valid` at once), read within 0.4 s: one at a time.
    assert len(capped) >= 8 and max(capped) < 1.0, capped
    # The hazard the cap is for: the server conflates, but what sits in the client's own buffers
    # ages while it reads one message at a time. `age_ms` is the age at send, not at read.
    assert max(uncapped) > 1.5, uncapped
    assert server.get("/api/v1/status").json()["clients"]["rate_skipped"] > 0


def test_max_hz_never_delays_bad_news(server: Server) -> None:
    async def run() -> float:
        async with connect(server.ws_url + "?max_hz=0.2", compression=None) as ws:
            first = json.loads(await asyncio.wait_for(ws.recv(), 5))  # the latest, at once
            assert first["seq"] >= 1
            t0 = time.monotonic()
            assert server.post("/api/v1/replay", json={"paused": True}, headers=AUTH).status_code == 200
            try:
                while True:  # a 5 s cap, yet the change of `valid` comes at once
                    message = json.loads(await asyncio.wait_for(ws.recv(), 2))
                    if not message["valid"]:
                        return time.monotonic() - t0
            finally:
                assert server.post("/api/v1/replay", json={"paused": False}, headers=AUTH).status_code == 200

    assert asyncio.run(run()) < 0.5


@pytest.mark.parametrize("value", ["0", "-1", "nan", "abc", "1e9"])
def test_a_bad_max_hz_is_refused_with_1008_naming_it(server: Server, value: str) -> None:
    async def run() -> websockets.ConnectionClosed:
        async with connect(server.ws_url + f"?max_hz={value}") as ws:
            with pytest.raises(websockets.ConnectionClosed) as closed:
                await asyncio.wait_for(ws.recv(), 5)
            return closed.value

    closed = asyncio.run(run())
    assert closed.rcvd is not None and closed.rcvd.code == 1008 and "max_hz" in closed.rcvd.reason


def test_a_client_that_stops_reading_has_only_a_few_messages_queued_for_it(server: Server) -> None:
    host, port = server.url.split("//")[1].strip("/").split(":")
    stuck = socket.socket()
    stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a microcontroller-sized buffer
    stuck.connect((host, int(port)))
    stuck.sendall(b"GET /api/v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                  b"Sec-WebSocket-Key: " + base64.b64encode(os.urandom(16)) + b"\r\nSec-WebSocket-Version: 13\r\n\r\n")
    try:
        time.sleep(4.0)  # reads nothing: 100 messages are published meanwhile, and it is closed (1013)
        stuck.settimeout(0.5)
        received = b""
        deadline = time.monotonic() + 3.0  # bounded: a server that never closes it fails on the count
        try:
            while time.monotonic() < deadline and (chunk := stuck.recv(65536)):
                received += chunk
        except (ConnectionResetError, TimeoutError):
            pass
    finally:
        stuck.close()
    queued = received.count(b'"seq":')
    # Its own 4 KiB and the server's bound (2 KiB unsent in the kernel, 4 KiB in the transport):
    # ~20 of the ~600-byte messages at most, where the kernel's defaults held ~200.
    assert 1 <= queued <= 30, queued
