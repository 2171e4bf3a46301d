"""`efrs process INPUT --out results.jsonl`: the pipeline frame by frame, one JSON line per Estimate."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from efrs_service.config import load_config
from efrs_service.errors import UsageError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("process", help="run the pipeline over a recording or simulated walk")
    p.add_argument("input", type=Path, help="a recording (.mcap) or a simulated walk (.npz)")
    p.add_argument("--out", type=Path, default=None, help="JSON lines output (default: standard output)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from efrs_service.offline.inputs import InputError, open_input
    from efrs_service.offline.stream import run_stream

    config = load_config(args.config)
    try:
        stream = open_input(args.input)
    except InputError as exc:
        raise UsageError(str(exc)) from None
    out = args.out.open("w") if args.out else sys.stdout
    count = invalid = 0
    try:
        for estimate in run_stream(stream, config.pipeline):
            out.write(json.dumps(estimate.to_dict()) + "\n")
            count += 1
            invalid += not estimate.valid
    except InputError as exc:  # damage found part-way: what was written stays, and says how far it got
        raise UsageError(f"{exc} (stopped after {count} frames)") from None
    finally:
        if args.out:
            out.close()
    print(f"processed {count} frames ({invalid} invalid) from {args.input}", file=sys.stderr)
    return 0
