"""WS /api/v1/stream, fuzzed against the real server (`efrs serve` in a subprocess on 127.0.0.1):
random text, frames over the size limit, binary frames, floods, garbage on a raw socket. The
offending client is closed (1008 protocol, 1009 too big, 1013 too slow to take its replies), and a
well-behaved client watching all along gets every message at the replay's rate, no gap > 0.3 s."""

from __future__ import annotations

import asyncio
import base64
import json
import os
import random
import signal
import socket
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import websockets
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.asyncio.client import connect

from tests.fuzz_support import LONG, Watcher, budget, long_only, start_configured
from tests.test_service_server import Server, stop_server

MAX_GAP_S = 0.3
CLOSE_WITHIN_S = 5.0
PING = json.dumps({"type": "ping"})

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = start_configured(tmp_path_factory.mktemp("fuzz-ws"), {})
    yield s
    log = stop_server(s)  # no traceback, no WebSocket task left behind
    assert "internal error" not in log and "websocket " not in log, log[-2000:]


@pytest.fixture
def watcher(server: Server) -> Iterator[Watcher]:
    """The well-behaved client, watching through each test; its gaps are checked at the end."""
    with Watcher(server.ws_url) as w:
        t0 = time.monotonic()
        yield w
        t1 = time.monotonic()
    assert not w.errors, w.errors
    assert w.max_gap(t0, t1) <= MAX_GAP_S, f"the good client waited {w.max_gap(t0, t1):.2f} s for a message"
    received = w.since(t0)
    if t1 - t0 > 1.0:  # the replay runs at 25 fps
        assert len(received) / (t1 - t0) > 20, (len(received), t1 - t0)
    seqs = w.seqs
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def _address(server: Server) -> tuple[str, int]:
    host, port = server.url.split("//")[1].strip("/").split(":")
    assert host == "127.0.0.1"
    return host, int(port)


async def close_code_after(url: str, *messages: str | bytes, max_size: int = 2**21) -> int | None:
    """Send `messages` and read until the server closes: its close code (None: it never did)."""
    async with connect(url, max_size=max_size, open_timeout=5, close_timeout=1) as ws:
        for message in messages:
            try:
                await ws.send(message)
            except websockets.ConnectionClosed:
                break
        try:
            async with asyncio.timeout(CLOSE_WITHIN_S):
                while True:
                    await ws.recv()
        except websockets.ConnectionClosed as closed:
            return closed.rcvd.code if closed.rcvd else None
        except TimeoutError:
            return None


def expect(server: Server, *messages: str | bytes) -> int | None:
    return asyncio.run(close_code_after(server.ws_url, *messages))


@pytest.mark.parametrize("text", [
    "", " ", "ping", "{", "}", "null", "1", "[]", '"ping"', '{"type": "pong"}', '{"type": "PING"}',
    '{"type": "ping", "x": 1}', '{"Type": "ping"}', '{"type": ["ping"]}', '{"type": "ping"}x', "\x00" * 10,
    "[" * 128 + "]" * 128, "[" * 200 + "]" * 28, "é" * 200, PING + " " * 241,  # 257 characters: one past the limit
], ids=repr)  # fmt: skip
def test_a_text_message_other_than_ping_closes_that_client_with_1008(server: Server, watcher: Watcher,
                                                                     text: str) -> None:  # fmt: skip
    assert expect(server, text) == 1008


@settings(max_examples=budget(20, 400), deadline=None, database=None, derandomize=not LONG,
          suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip
@given(st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=400))
def test_random_text_is_answered_only_if_it_is_a_ping(server: Server, watcher: Watcher, text: str) -> None:
    async def run() -> tuple[list[str], int | None]:
        async with connect(server.ws_url, open_timeout=5, close_timeout=1) as ws:
            await ws.send(text)
            replies: list[str] = []
            try:
                async with asyncio.timeout(CLOSE_WITHIN_S):
                    while not any("pong" in r for r in replies):
                        replies.append(await ws.recv())  # type: ignore[arg-type]
            except websockets.ConnectionClosed as closed:
                return replies, closed.rcvd.code if closed.rcvd else None
            return replies, None

    replies, code = asyncio.run(run())
    try:
        is_ping = len(text) <= 256 and json.loads(text) == {"type": "ping"}
    except ValueError:
        is_ping = False
    if is_ping:
        assert code is None and json.dumps({"type": "pong"}) in replies
    else:
        assert code == 1008, (text[:80], code)


@pytest.mark.parametrize(("size", "code"), [(65_537, 1009), (1 << 20, 1009), (65_000, 1008), (257, 1008)])
def test_a_text_frame_over_the_limits_is_closed(server: Server, watcher: Watcher, size: int, code: int) -> None:
    # over 64 KiB the server refuses the frame itself (1009); under it, the protocol's 256 characters (1008)
    assert expect(server, "x" * size) == code


@pytest.mark.parametrize("data", [b"", b"\x00", b'{"type": "ping"}', os.urandom(1000), b"\xff" * 65_537,
                                  os.urandom(1 << 20)],
                         ids=["empty", "zero", "ping-as-bytes", "1k", "64k+1", "1M"])  # fmt: skip
def test_a_binary_frame_is_closed(server: Server, watcher: Watcher, data: bytes) -> None:
    assert expect(server, data) == (1009 if len(data) > 64 * 1024 else 1008)


def test_a_flood_of_pings_is_answered_or_closed_and_slows_nobody(server: Server, watcher: Watcher) -> None:
    count = 2_000  # as fast as they go; 25 times as many hold others back up to ~0.9 s (no rate cap per client)

    async def run() -> tuple[int, int | None]:
        pongs, code = 0, None
        async with connect(server.ws_url, open_timeout=5, close_timeout=1, max_queue=None) as ws:
            try:
                for _ in range(count):
                    await ws.send(PING)
                async with asyncio.timeout(10):
                    while pongs < count:
                        if json.loads(await ws.recv()) == {"type": "pong"}:
                            pongs += 1
            except websockets.ConnectionClosed as closed:
                code = closed.rcvd.code if closed.rcvd else None
        return pongs, code

    for _ in range(budget(1, 10)):
        pongs, code = asyncio.run(run())
        assert pongs == count or code in (1008, 1009, 1013), (pongs, code)


def _server_side_established(server: Server, client_port: int) -> bool:
    """Whether the server still holds its end of the connection from `client_port` (/proc/net/tcp)."""
    port = _address(server)[1]
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, remote, state = line.split()[1:4]
        if int(local.split(":")[1], 16) == port and int(remote.split(":")[1], 16) == client_port and state == "01":
            return True
    return False


def flood_without_reading(server: Server, then: Callable[[int], None], pings: int = 20_000) -> None:
    """Pings, never a read, from a socket with a tiny window, until the service drops the client;
    then `then(client_port)` while the connection is still open on this side."""
    rejected = server.get("/api/v1/status").json()["clients"]["rejected"]

    async def run() -> None:
        stuck = socket.socket()
        stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)  # the server's replies back up at once
        stuck.connect(_address(server))
        ws = await connect(server.ws_url, sock=stuck, open_timeout=5, close_timeout=1, max_queue=1)
        try:
            deadline = time.monotonic() + 15.0
            sent = 0
            # each ping asks for a reply it never takes: enough of them back the server's sends up (some
            # 130 kB of pongs, buffers included), and 2 s later it lets the client go
            while server.get("/api/v1/status").json()["clients"]["rejected"] == rejected:
                assert time.monotonic() < deadline, f"a client that takes nothing was not dropped within 15 s ({sent})"
                poll = time.monotonic() + 0.2
                while time.monotonic() < poll:
                    if sent < pings:
                        for _ in range(100):
                            await ws.send(PING)
                        sent += 100
                    await asyncio.sleep(0.002)
            then(stuck.getsockname()[1])  # blocking is fine: this side reads nothing anyway
        finally:
            ws.transport.abort()
            await asyncio.sleep(0)

    asyncio.run(run())


def test_a_flooding_client_that_never_reads_is_dropped_as_too_slow(server: Server, watcher: Watcher) -> None:
    def check(_port: int) -> None:
        assert server.get("/api/v1/status").json()["clients"]["websocket"] == 1  # the watcher alone

    flood_without_reading(server, check)


def test_a_dropped_client_that_never_reads_loses_its_connection_too(server: Server) -> None:
    def check(client_port: int) -> None:
        deadline = time.monotonic() + 11.0  # uvicorn closes 10 s after its close frame, sent at the drop
        while _server_side_established(server, client_port) and time.monotonic() < deadline:
            time.sleep(0.25)
        assert not _server_side_established(server, client_port), "the server still holds the connection"

    flood_without_reading(server, check)


def _handshake(sock: socket.socket) -> bytes:
    key = base64.b64encode(os.urandom(16))
    sock.sendall(b"GET /api/v1/stream HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 b"Sec-WebSocket-Key: " + key + b"\r\nSec-WebSocket-Version: 13\r\n\r\n")  # fmt: skip
    answer = b""
    while b"\r\n\r\n" not in answer:
        chunk = sock.recv(4096)
        assert chunk, "the server closed during the handshake"
        answer += chunk
    assert answer.startswith(b"HTTP/1.1 101"), answer[:200]
    return answer.split(b"\r\n\r\n", 1)[1]


def _closed_within(sock: socket.socket, seconds: float) -> tuple[bool, bytes]:
    """Whether the server closed the connection within `seconds`; what it sent meanwhile."""
    sock.settimeout(0.2)
    deadline = time.monotonic() + seconds
    received = b""
    while time.monotonic() < deadline:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        except ConnectionResetError:
            return True, received
        if not chunk:
            return True, received
        received += chunk
    return False, received


def _close_codes(stream: bytes) -> list[int]:
    """The codes of the close frames (opcode 8) in what the server sent."""
    codes, at = [], 0
    while at + 2 <= len(stream):
        opcode, length = stream[at] & 0x0F, stream[at + 1] & 0x7F
        at += 2
        if length == 126:
            length, at = struct.unpack_from(">H", stream, at)[0], at + 2
        elif length == 127:
            length, at = struct.unpack_from(">Q", stream, at)[0], at + 8
        if opcode == 8 and length >= 2:
            codes.append(struct.unpack_from(">H", stream, at)[0])
        at += length
    return codes


def _frame(opcode: int, payload: bytes, masked: bool = True, first: int | None = None) -> bytes:
    mask = os.urandom(4) if masked else b""
    head = bytes([first if first is not None else 0x80 | opcode])
    length = len(payload)
    size = bytes([(0x80 if masked else 0) | length]) if length < 126 else bytes([(0x80 if masked else 0) | 126]) + \
        struct.pack(">H", length)  # fmt: skip
    body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload)) if masked else payload
    return head + size + mask + body


RAW = {
    "random-bytes-reserved-bits": lambda rnd: bytes([0x70 | rnd.randrange(16)]) + rnd.randbytes(200),
    "unmasked-text": lambda rnd: _frame(1, PING.encode(), masked=False),
    "unknown-opcode": lambda rnd: _frame(3, b"hi"),
    "fragmented-control-frame": lambda rnd: _frame(9, b"x", first=0x09),
    "length-2-to-the-63": lambda rnd: bytes([0x81, 0xFF]) + struct.pack(">Q", 2**63 - 1) + os.urandom(4),
    "close-code-invalid": lambda rnd: _frame(8, struct.pack(">H", 999)),
    "http-after-upgrade": lambda rnd: b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",
}


@pytest.mark.parametrize("name", list(RAW))
def test_garbage_after_the_handshake_closes_that_connection(server: Server, watcher: Watcher, name: str) -> None:
    rnd = random.Random(name)
    with socket.create_connection(_address(server), timeout=5) as sock:
        _handshake(sock)
        sock.sendall(RAW[name](rnd))
        closed, sent = _closed_within(sock, CLOSE_WITHIN_S)
    assert closed, f"{name}: the connection stayed open for {CLOSE_WITHIN_S} s"
    codes = _close_codes(sent)
    assert not codes or codes[-1] in (1002, 1007, 1008, 1009), codes


@pytest.fixture(scope="module")
def utf8_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A server of its own: what invalid UTF-8 does to the log must not fail the shared one's checks."""
    s = start_configured(tmp_path_factory.mktemp("fuzz-ws-utf8"), {})
    with socket.create_connection(_address(s), timeout=5) as sock:
        _handshake(sock)
        sock.sendall(_frame(1, b"\xff\xfe\xfd"))
        s.closed_with = _close_codes(_closed_within(sock, CLOSE_WITHIN_S)[1])  # type: ignore[attr-defined]
    yield s
    s.process.send_signal(signal.SIGTERM)
    s.process.communicate(timeout=10)


def test_invalid_utf8_in_a_text_frame_closes_with_1007(utf8_server: Server) -> None:
    assert utf8_server.closed_with == [1007]  # type: ignore[attr-defined]
    assert utf8_server.get("/readyz").status_code == 200


def test_invalid_utf8_from_a_client_puts_no_traceback_in_the_log(utf8_server: Server) -> None:
    time.sleep(0.2)
    assert "Traceback" not in utf8_server.log.read_text()


def test_random_bytes_after_the_handshake_never_disturb_others(server: Server, watcher: Watcher) -> None:
    rnd = random.Random(20261215)
    for _ in range(budget(30, 500)):
        with socket.create_connection(_address(server), timeout=5) as sock:
            _handshake(sock)
            sock.sendall(rnd.randbytes(rnd.randrange(1, 4096)))
            # a prefix of a frame that announces more bytes may stay open, waiting: dropped by this close
            _closed_within(sock, 0.05)


@pytest.mark.parametrize("request_bytes", [
    b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(64),  # a TLS ClientHello
    b"GET /api/v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
    b"Sec-WebSocket-Version: 13\r\n\r\n",  # no key
    b"GET /api/v1/stream HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
    b"Sec-WebSocket-Key: x\r\nSec-WebSocket-Version: 99\r\n\r\n",
    b"\x00" * 4096, b"GET /" + b"a" * 100_000 + b" HTTP/1.1\r\n\r\n",
], ids=["tls", "no-key", "bad-version", "zeros", "huge-request-line"])  # fmt: skip
def test_a_broken_handshake_is_refused_and_disturbs_nobody(
    server: Server, watcher: Watcher, request_bytes: bytes
) -> None:
    with socket.create_connection(_address(server), timeout=5) as sock:
        try:
            sock.sendall(request_bytes)
        except (BrokenPipeError, ConnectionResetError):
            return  # refused before it was all sent
        closed, sent = _closed_within(sock, CLOSE_WITHIN_S)
    assert not sent.startswith(b"HTTP/1.1 101"), sent[:200]
    assert closed or sent.startswith(b"HTTP/1.1 4"), sent[:200]


def test_the_server_counted_the_rejected_clients_and_still_serves(server: Server) -> None:
    clients = server.get("/api/v1/status").json()["clients"]
    assert clients["rejected"] >= 10, clients
    with Watcher(server.ws_url) as w:
        time.sleep(0.5)
    assert len(w.arrivals) >= 8 and not w.errors


def test_a_long_websocket_fuzz(server: Server, watcher: Watcher) -> None:
    long_only()
    rnd = random.Random(7)
    for _ in range(2_000):
        size = rnd.choice([1, 10, 256, 257, 4096, 65_536, 65_537])
        text = "".join(rnd.choice('{}[]":, pingtype') for _ in range(size))
        data = rnd.randbytes(size) if rnd.random() < 0.3 else text
        assert expect(server, data) in (1008, 1009)
