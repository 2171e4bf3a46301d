"""Lean clients for the service benchmarks, so the figures are the service's and not the client's.

- `ws_client`: a WebSocket subscriber on an asyncio Protocol driving websockets' sans-I/O client.
  It stamps a message when its bytes reach this process (`data_received`), before any parsing,
  and offers no extension (a controller is taken not to inflate).
- `poll`: a REST poller on a blocking keep-alive `http.client` connection, meant to run in its own
  process (`python -m efrs_service.benchmarks.clients poll ...`), away from the WebSocket
  clients' event loop, which would otherwise hold its replies up by whole milliseconds.

The benchmark process runs these under uvloop where it is installed (it comes with uvicorn[standard]),
and, where it may (root), at a raised priority (`raised_priority`): the clients stand in for
devices of their own, and on a 2-core machine they would otherwise queue for a core behind the
very server they measure, which a microcontroller on its own board never does.
"""

from __future__ import annotations

import asyncio
import contextlib
import http.client
import json
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Coroutine, Iterator
from typing import Any, Protocol
from urllib.parse import urlsplit


class Sink(Protocol):
    def append(self, item: tuple[int, bytes], /) -> None: ...


class _Stamping(asyncio.Protocol):
    def __init__(self, url: str, is_open: Callable[[], bool], sink: Sink) -> None:
        from websockets.client import ClientProtocol
        from websockets.uri import parse_uri

        self.ws = ClientProtocol(parse_uri(url), max_size=2**20)
        self.is_open, self.sink = is_open, sink
        loop = asyncio.get_running_loop()
        self.opened: asyncio.Future[None] = loop.create_future()
        self.lost: asyncio.Future[None] = loop.create_future()
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self.ws.send_request(self.ws.connect())
        self._flush()

    def data_received(self, data: bytes) -> None:
        now = time.monotonic_ns()
        from websockets.frames import Frame, Opcode
        from websockets.protocol import State

        self.ws.receive_data(data)
        for event in self.ws.events_received():
            if isinstance(event, Frame) and event.opcode is Opcode.TEXT and self.is_open():
                self.sink.append((now, bytes(event.data)))
        if not self.opened.done():
            if self.ws.handshake_exc is not None:
                self.opened.set_exception(self.ws.handshake_exc)
            elif self.ws.state is State.OPEN:
                self.opened.set_result(None)
        self._flush()  # pongs to the server's pings, the reply to a close

    def connection_lost(self, exc: Exception | None) -> None:
        if not self.opened.done():
            self.opened.set_exception(exc or ConnectionError("closed during the handshake"))
        if not self.lost.done():
            self.lost.set_result(None)

    def _flush(self) -> None:
        if self.transport is not None and not self.transport.is_closing():
            for chunk in self.ws.data_to_send():
                if chunk:
                    self.transport.write(chunk)
                else:  # the protocol's signal that the TCP connection should end
                    self.transport.close()

    def close(self) -> None:
        from websockets.protocol import State

        if self.ws.state is State.OPEN:
            self.ws.send_close(1000)
            self._flush()


async def ws_client(url: str, is_open: Callable[[], bool], sink: Sink, open_timeout_s: float = 10.0) -> int:
    """Receives until cancelled or the connection ends, and then returns the close code the server
    sent (1006: none). `(monotonic ns at receipt, payload)` goes to `sink` while `is_open()`.
    Cancelled, it sends a close frame and waits briefly for the end."""
    parts = urlsplit(url)
    loop = asyncio.get_running_loop()
    transport, protocol = await asyncio.wait_for(
        loop.create_connection(lambda: _Stamping(url, is_open, sink), parts.hostname, parts.port), open_timeout_s
    )
    try:
        await asyncio.wait_for(asyncio.shield(protocol.opened), open_timeout_s)
        await asyncio.shield(protocol.lost)
        received = protocol.ws.close_rcvd
        return received.code if received is not None else 1006
    except asyncio.CancelledError:
        protocol.close()
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.shield(protocol.lost), 2.0)
        raise
    finally:
        if not protocol.lost.done():
            transport.abort()


def run_async(main: Coroutine[Any, Any, Any]) -> Any:
    """`main` on uvloop where it is installed, else on asyncio's own loop."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(main)
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(main)


CLIENT_NICE = -10


@contextlib.contextmanager
def raised_priority(nice: int = CLIENT_NICE) -> Iterator[bool]:
    """The calling thread (Linux: nice is per thread) at `nice` for the block, and processes it
    starts meanwhile too. Yields whether it took: raising priority needs root or CAP_SYS_NICE."""
    before = os.getpriority(os.PRIO_PROCESS, 0)
    try:
        os.setpriority(os.PRIO_PROCESS, 0, nice)
    except PermissionError:
        yield False
        return
    try:
        yield True
    finally:
        os.setpriority(os.PRIO_PROCESS, 0, before)


def poll(base: str, hz: float, until_monotonic: float, stopped: Callable[[], bool] = lambda: False,
         path: str = "/api/v1/estimate") -> list[tuple[int, int, int]]:  # fmt: skip
    """GET `path` at `hz` until `until_monotonic` or `stopped()` on one keep-alive connection:
    `(monotonic ns at the request, round trip ns, status)` per request, status 0 for a failure."""
    parts = urlsplit(base)
    connection = http.client.HTTPConnection(parts.hostname, parts.port, timeout=2.0)
    out: list[tuple[int, int, int]] = []
    period = 1.0 / hz
    due = time.monotonic()
    while time.monotonic() < until_monotonic and not stopped():
        t0 = time.monotonic_ns()
        try:
            if connection.sock is None:
                connection.connect()
                connection.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            connection.request("GET", path)
            response = connection.getresponse()
            response.read()
            status = response.status
        except (OSError, http.client.HTTPException):
            connection.close()  # counted; the next request reconnects
            status = 0
        out.append((t0, time.monotonic_ns() - t0, status))
        due += period
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            due = time.monotonic()  # behind: go on from now rather than burst to catch up
    connection.close()
    return out


def start_poller(base: str, hz: float, seconds: float) -> Any:
    """A poller process for at most `seconds`; `poller_result` ends it early (SIGTERM) and reads its list."""
    import subprocess

    command = [sys.executable, "-m", "efrs_service.benchmarks.clients", "poll", base, f"{hz:g}", f"{seconds:g}"]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)


def poller_result(proc: Any, timeout_s: float, *, stop: bool = False) -> list[tuple[int, int, int]]:
    if stop and proc.poll() is None:
        proc.terminate()  # the poller's handler ends the loop; the list still comes out
    out, err = proc.communicate(timeout=timeout_s)
    if proc.returncode != 0:
        raise RuntimeError(f"REST poller exited with {proc.returncode}: {err.decode(errors='replace')[-2000:]}")
    return [tuple(row) for row in json.loads(out)]


def _main(argv: list[str]) -> int:
    if len(argv) != 4 or argv[0] != "poll":
        print("usage: python -m efrs_service.benchmarks.clients poll BASE_URL HZ SECONDS", file=sys.stderr)
        return 2
    base, hz, seconds = argv[1], float(argv[2]), float(argv[3])
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with raised_priority():
        polls = poll(base, hz, time.monotonic() + seconds, stop.is_set)
    json.dump(polls, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
