"""Running the app under uvicorn: one worker, bound where config says, the page's URL printed."""

from __future__ import annotations

import ipaddress
import logging
import socket
import sys

import uvicorn

from efrs_service.config import Config
from efrs_service.service.app import create_app

log = logging.getLogger(__name__)

WS_MAX_BYTES = 64 * 1024  # clients only ever send pings


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def bind(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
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
    sock = bind(service.host, service.port)
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    if _is_loopback(service.host):
        log.info("listening on %s:%d (loopback only: this machine)", shown, port)
    else:
        log.warning("listening on %s:%d: REACHABLE FROM OTHER HOSTS (service.host / --host)", shown, port)
    app = create_app(config)
    server = uvicorn.Server(uvicorn.Config(
        app, log_level="warning", access_log=False, lifespan="on", ws="websockets-sansio",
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
