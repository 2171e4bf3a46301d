"""`efrs serve`: the live service: the processing loop, REST and WebSocket for the prosthesis,
and the status page for clinicians, on the configured source (what `make run` starts)."""

from __future__ import annotations

import argparse
from pathlib import Path

from efrs_service.config import Config, LiveSource, ReplaySource, SimulatedSource, load_config
from efrs_service.errors import UsageError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("serve", help="serve estimates (REST, WebSocket) and the status page")
    p.add_argument("--host", default=None, help="address to bind (default: service.host, 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default: service.port; 0: any free port)")
    p.add_argument("--source", choices=("live", "replay", "simulated"), default=None,
                   help="override source.kind (replay needs --replay unless the config replays)")
    p.add_argument("--replay", type=Path, default=None, help="recording to replay (implies --source replay)")
    p.add_argument("--no-loop", action="store_true", help="play a replay once instead of looping it")
    p.set_defaults(func=run)


def _source(config: Config, args: argparse.Namespace) -> LiveSource | ReplaySource | SimulatedSource:
    kind = "replay" if args.replay is not None else (args.source or config.source.kind)
    current = config.source
    if kind == "live":
        return current if isinstance(current, LiveSource) else LiveSource()
    if kind == "simulated":
        source = current if isinstance(current, SimulatedSource) else SimulatedSource()
        return source.model_copy(update={"loop": not args.no_loop})
    if args.replay is not None:
        return ReplaySource(path=args.replay.resolve(), loop=not args.no_loop)
    if not isinstance(current, ReplaySource):
        raise UsageError("--source replay needs --replay FILE (or a replay source in the config)")
    return current.model_copy(update={"loop": current.loop and not args.no_loop})


def run(args: argparse.Namespace) -> int:
    from efrs_service.service.server import serve

    config = load_config(args.config)
    if args.port is not None and not 0 <= args.port <= 65535:
        raise UsageError(f"--port must be 0-65535, got {args.port}")
    service = config.service.model_copy(update={
        k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None
    })  # fmt: skip
    config = config.model_copy(update={"source": _source(config, args), "service": service})
    try:
        serve(config)
    except OSError as exc:
        raise UsageError(f"cannot listen on {service.host}:{service.port}: {exc.strerror or exc}") from None
    return 0
