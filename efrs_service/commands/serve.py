"""`efrs serve`: the live service: the processing loop, REST and WebSocket for the prosthesis,
and the status page for clinicians, on the configured source (what `make run` starts)."""

from __future__ import annotations

import argparse
import socket
from pathlib import Path

from efrs_service.config import Config, LiveSource, ReplaySource, RrfSource, SimulatedSource, load_config
from efrs_service.errors import UsageError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("serve", help="serve estimates (REST, WebSocket) and the status page")
    p.add_argument("--host", default=None, help="address to bind (default: service.host, 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default: service.port; 0: any free port)")
    p.add_argument("--source", choices=("live", "replay", "simulated"), default=None,
                   help="override source.kind (replay needs --replay unless the config replays)")
    p.add_argument("--replay", type=Path, default=None, help="recording to replay (implies --source replay)")
    p.add_argument("--no-loop", action="store_true", help="play a replay once instead of looping it")
    p.add_argument("--foxglove", action="store_true",
                   help="also serve the Foxglove WebSocket protocol on 127.0.0.1 (the viewable channels, live)")
    p.add_argument("--foxglove-port", type=int, default=None,
                   help="its port (default: service.viewable.live_port, else 8765; 0: any free port); implies --foxglove")
    p.set_defaults(func=run)


def _source(config: Config, args: argparse.Namespace) -> LiveSource | ReplaySource | RrfSource | SimulatedSource:
    kind = "replay" if args.replay is not None else (args.source or config.source.kind)
    current = config.source
    if kind == "live":
        return current if isinstance(current, LiveSource) else LiveSource()
    if kind == "simulated":
        source = current if isinstance(current, SimulatedSource) else SimulatedSource()
        return source.model_copy(update={"loop": not args.no_loop})
    if args.replay is not None:
        return ReplaySource(path=args.replay.resolve(), loop=not args.no_loop)
    if isinstance(current, RrfSource) and kind == "rrf":  # a Royale recording, as the config describes it
        return current.model_copy(update={"loop": current.loop and not args.no_loop})
    if not isinstance(current, ReplaySource):
        raise UsageError("--source replay needs --replay FILE (or a replay source in the config)")
    return current.model_copy(update={"loop": current.loop and not args.no_loop})


def _foxglove_port(configured: int | None, args: argparse.Namespace) -> int | None:
    """The live Foxglove server's port, checked free now: a taken one is said here, not in a log."""
    from efrs_service.service.foxglove_live import DEFAULT_PORT, HOST

    port = configured
    if args.foxglove or args.foxglove_port is not None:
        port = args.foxglove_port if args.foxglove_port is not None else (configured if configured is not None else DEFAULT_PORT)
    if port is not None and not 0 <= port <= 65535:
        raise UsageError(f"--foxglove-port must be 0-65535, got {port}")
    if port:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
            # As a server binds: a port left in TIME_WAIT is free, one that something listens on is not.
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind((HOST, port))
            except OSError as exc:
                raise UsageError(f"cannot serve Foxglove on {HOST}:{port}: {exc.strerror or exc}; "
                                 "pick another with --foxglove-port") from None  # fmt: skip
    return port


def _check_rrf(source: RrfSource) -> None:
    """Open the recording once before serving: the service builds its sensors inside the server's start-up,
    where a missing SDK or a bad file would end as a traceback and exit 3, not as a message and exit 2."""
    from efrs_service.sensing.factory import SensorSetupError, open_sensors

    try:
        open_sensors(source).close()
    except SensorSetupError as exc:
        raise UsageError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from efrs_service.service.server import serve

    config = load_config(args.config)
    if args.port is not None and not 0 <= args.port <= 65535:
        raise UsageError(f"--port must be 0-65535, got {args.port}")
    service = config.service.model_copy(update={
        k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None
    })  # fmt: skip
    live_port = _foxglove_port(service.viewable.live_port, args)
    if live_port is not None:
        service = service.model_copy(update={"viewable": service.viewable.model_copy(update={"live_port": live_port})})
    config = config.model_copy(update={"source": _source(config, args), "service": service})
    if isinstance(config.source, RrfSource):
        _check_rrf(config.source)
    try:
        serve(config)
    except OSError as exc:
        raise UsageError(f"cannot listen on {service.host}:{service.port}: {exc.strerror or exc}") from None
    return 0
