"""The `efrs` command. Each subcommand lives in `efrs_service/commands/<name>.py` and
exposes `register(subparsers)`; this module only finds them and maps errors to exit codes.

Exit codes: 0 success, 1 runtime failure, 2 bad configuration or bad arguments.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys
from collections.abc import Sequence

from efrs_service import __version__, commands
from efrs_service.commands import BLAS_THREADS, one_blas_thread  # noqa: F401  (BLAS_THREADS: for the tests)
from efrs_service.errors import ConfigError, UsageError

log = logging.getLogger("efrs")


DESCRIPTION = (
    "EFRS service: the terrain ahead of a powered lower-limb prosthesis (level ground, up or down "
    "stairs, up or down ramps) with its ramp slope, tread width and riser height, from a pmd pico "
    "flexx depth camera and an Xsens MTi IMU on the knee, at up to 40 Hz. Serve it live (REST, "
    "WebSocket, status page), record and replay sensor data, and train, evaluate and benchmark "
    "the perception offline."
)
EPILOG = "Start with `efrs serve` (config.yaml's source: live sensors or a replayed recording), or `efrs demo`."


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="efrs", description=DESCRIPTION, epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"efrs {__version__}")
    parser.add_argument("--config", default=None, help="path to config.yaml (default: the project's)")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG")
    subparsers = parser.add_subparsers(dest="command", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        module.register(subparsers)
    return parser


def _interrupted(exc: BaseException) -> bool:
    """Whether Ctrl-C is behind this error: an extension module interrupted while it loads raises
    ImportError("initialization failed") from the KeyboardInterrupt."""
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, KeyboardInterrupt):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def main(argv: Sequence[str] | None = None) -> int:
    one_blas_thread()
    # Ctrl-C is an ordinary way to stop, at any moment: also while the subcommands' modules load
    # (the first second of `efrs serve`), which used to end in a traceback from deep in an import.
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        logging.basicConfig(
            level=logging.DEBUG if args.verbose else logging.INFO,
            format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        )
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"efrs: configuration error: {exc}", file=sys.stderr)
        return 2
    except UsageError as exc:
        print(f"efrs: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except ImportError as exc:
        if _interrupted(exc):
            return 130
        raise


if __name__ == "__main__":
    sys.exit(main())
