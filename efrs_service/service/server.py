"""Running the app under uvicorn: one worker, bound where config says, the page's URL printed."""

from __future__ import annotations

import ipaddress
import logging
import socket
import sys
from typing import Any

import uvicorn
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from websockets.http11 import Request
from websockets.protocol import State

from efrs_service.config import Config
from efrs_service.service.app import create_app
from efrs_service.service.stream import WRITE_FRAME

log = logging.getLogger(__name__)

WS_MAX_BYTES = 64 * 1024  # clients only ever send pings
CLOSE_TIMEOUT_S = 2.0


class BoundedCloseProtocol(WebSocketsSansIOProtocol):
    """uvicorn's WebSocket protocol, with three changes:

    - what a connection may hold unsent is a few messages (`bound_send_queue`), not ~100;
    - a connection the service closed is gone within CLOSE_TIMEOUT_S even if the peer never
      reads: uvicorn's own close timer calls transport.close(), which waits for the unsent
      buffer of such a peer for ever;
    - the app may write a frame it serialised once for every client (`WRITE_FRAME` in the scope's
      extensions) straight to the socket, instead of one ASGI send, one task wake-up and one
      framing per client and message.
    """

    close_timeout = CLOSE_TIMEOUT_S

    def connection_made(self, transport: Any) -> None:
        super().connection_made(transport)
        bound_send_queue(transport)

    def handle_connect(self, event: Request) -> None:
        super().handle_connect(event)
        scope = getattr(self, "scope", None)
        if scope is not None:  # the ASGI task it created has not run yet: it sees the extension
            scope["extensions"][WRITE_FRAME] = self.write_frame

    def write_frame(self, frame: bytes) -> bool:
        """Writes `frame` (a complete unmasked server frame) now, if the connection is open with no
        extension that would change its bytes and the transport is below its high-water mark.
        False: not written, and the caller keeps the message for the connection's own sender."""
        if (not self.handshake_complete or self.close_sent or self.initial_response is not None
                or self.conn.state is not State.OPEN or self.conn.extensions or not self.writable.is_set()
                or self.transport.is_closing()):  # fmt: skip
            return False
        self.transport.write(frame)
        return True

    async def send(self, message: Any) -> None:
        if message.get("type") == "websocket.close" and not self.writable.is_set():
            # The peer takes nothing: a close frame would queue behind what it never read.
            self.transport.abort()
            return
        await super().send(message)
        if message.get("type") == "websocket.close" and self.close_timer is not None:
            self.close_timer.cancel()
            self.close_timer = self.loop.call_later(self.close_timeout, self.transport.abort)


class _NoTraceback(logging.Filter):
    """A client's invalid UTF-8 is its fault, answered with 1007: one line, not a traceback each."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and "Invalid UTF-8" in record.getMessage():
            record.exc_info = None
            record.exc_text = None
        return True


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


# A WebSocket's unsent bytes, in the kernel (TCP_NOTSENT_LOWAT) and in the transport (its
# high-water mark): a few ~600-byte messages each. A reader that falls behind stops being written
# to within a few messages and gets the newest one from its slot when it catches up; left at the
# defaults (64 KiB each), ~200 messages, minutes of them for a client reading one a second, would
# queue in front of it.
WS_NOTSENT_LOWAT_BYTES = 2048
WS_TRANSPORT_HIGH_BYTES = 4096


def bound_send_queue(transport: Any) -> None:
    sock = transport.get_extra_info("socket")
    if sock is not None and hasattr(socket, "TCP_NOTSENT_LOWAT"):
        try:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NOTSENT_LOWAT, WS_NOTSENT_LOWAT_BYTES)
        except OSError as exc:  # not TCP (a test's socket pair): the transport's own bound still holds
            log.debug("TCP_NOTSENT_LOWAT not set: %s", exc)
    transport.set_write_buffer_limits(high=WS_TRANSPORT_HIGH_BYTES)


# Accepted connections inherit the listener's send buffer. Left to autotune, the kernel would
# queue megabytes (minutes of messages) for a client that stopped reading before the server's
# send ever blocked; capped, a stuck client backs up within seconds and is conflated, then closed.
SEND_BUFFER_BYTES = 32 * 1024


def bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # IPPROTO_TCP explicitly: asyncio turns Nagle off (TCP_NODELAY) only on sockets that say so,
    # and with Nagle each small reply waits ~40 ms for the client's delayed ACK.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def serve(config: Config) -> None:
    """Serve until SIGINT/SIGTERM. Binding happens first, so the printed URL has the real port."""
    service = config.service
    # The loop thread and the event loop share the GIL; at the default 5 ms switch interval a frame
    # that arrives while the event loop is busy waits up to 5 ms for its turn.
    sys.setswitchinterval(0.0005)
    sock = bind(service.host, service.port)
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    if _is_loopback(service.host):
        log.info("listening on %s:%d (loopback only: this machine)", shown, port)
    else:
        log.warning("listening on %s:%d: REACHABLE FROM OTHER HOSTS (service.host / --host)", shown, port)
    app = create_app(config)
    logging.getLogger("uvicorn.error").addFilter(_NoTraceback())
    server = uvicorn.Server(uvicorn.Config(
        # No permessage-deflate: each client's compressor would cost CPU per message for ~600-byte
        # messages, and make every client's bytes differ, where one framing now serves them all.
        app, log_level="warning", access_log=False, lifespan="on", ws=BoundedCloseProtocol, ws_per_message_deflate=False,
        ws_ping_interval=service.ws_ping_s, ws_ping_timeout=service.ws_ping_s, ws_max_size=WS_MAX_BYTES,
        timeout_graceful_shutdown=3,
    ))  # fmt: skip
    url_host = "127.0.0.1" if host in ("0.0.0.0", "::") else shown
    print(f"EFRS service: open http://{url_host}:{port}/ (API: /api/v1/estimate, /api/v1/stream, /docs)", flush=True)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
    if not server.started:
        sys.exit(1)
