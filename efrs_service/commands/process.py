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
    p.add_argument("input", type=Path, help="a recording (.mcap), a simulated walk (.npz), or a Royale recording "
                   "(.rrf: needs pmd's Royale SDK)")
    p.add_argument("--out", type=Path, default=None, help="JSON lines output (default: standard output)")
    p.add_argument("--imu", type=Path, default=None,
                   help=".rrf only: a companion EFRS recording (.mcap) whose IMU is aligned to the frames by Unix time")
    p.add_argument("--assume-level", action="store_true",
                   help=".rrf only, without --imu: a fixed mount; a level IMU stands in (else frames are stale_imu)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from efrs_service.offline.inputs import InputError, open_input
    from efrs_service.offline.stream import run_stream

    config = load_config(args.config)
    try:
        stream = open_input(args.input, imu=args.imu, assume_level=args.assume_level)
    except InputError as exc:
        raise UsageError(str(exc)) from None
    rrf = stream.meta.get("efrs.rrf") or {}
    if rrf:
        print(f"efrs: {args.input}: IMU: {rrf['imu']}", file=sys.stderr)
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
    print(f"processed {count} frames ({invalid} invalid) from {args.input}"
          + (f" (IMU: {rrf['imu_kind']})" if rrf else ""), file=sys.stderr)  # fmt: skip
    return 0
