"""`efrs bench`: every benchmark module under efrs_service/benchmarks, and the driver benchmarks
that the sensor factory hands over from `fakes/benchmarks`, single thread."""

from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
from pathlib import Path
from types import ModuleType
from typing import Any

from efrs_service import benchmarks
from efrs_service.benchmarks.profiling import profiled
from efrs_service.benchmarks.timing import BenchResult
from efrs_service.commands import one_blas_thread
from efrs_service.errors import UsageError
from efrs_service.sensing.factory import driver_benchmarks


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("bench", help="time each stage and the whole pipeline (median, p99)")
    p.add_argument("--json", action="store_true", help="print one JSON document instead of a table")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (for smoke tests)")
    p.add_argument("--only", default=None, help="comma-separated benchmark module names")
    p.add_argument("--profile", type=Path, default=None, metavar="DIR",
                   help="run each module under cProfile; write DIR/<module>.prof and a summary per stage (.txt)")
    p.set_defaults(func=run)


def _available() -> dict[str, ModuleType]:
    found = {
        m.name: importlib.import_module(f"{benchmarks.__name__}.{m.name}")
        for m in pkgutil.iter_modules(benchmarks.__path__)
        if m.name not in ("timing", "profiling")
    }
    found.update(driver_benchmarks())
    return dict(sorted(found.items()))


def _modules(only: str | None) -> list[ModuleType]:
    available = _available()
    names = list(available)
    if only:
        wanted = {n.strip().replace("-", "_") for n in only.split(",")}  # service-load is module service_load
        unknown = wanted - set(names)
        if unknown:

            raise UsageError(f"unknown benchmark(s) {sorted(unknown)}; available: {names}")
        names = [n for n in names if n in wanted]
    return [available[n] for n in names]


def _short(value: Any) -> Any:
    """A float to the four figures a benchmark on a shared machine can mean."""
    return f"{value:.4g}" if isinstance(value, float) else value


def run(args: argparse.Namespace) -> int:
    # One core, as the targets are stated (`efrs` already set it before numpy came in; this covers
    # a caller of run() that did not come through the entry point).
    one_blas_thread()
    results: list[BenchResult] = []
    for module in _modules(args.only):
        if args.profile is not None:
            name = module.__name__.rsplit(".", 1)[-1]
            results.extend(profiled(name, args.profile, lambda m=module: m.run(quick=args.quick)))
        else:
            results.extend(module.run(quick=args.quick))
    if args.json:
        print(json.dumps([r.to_dict() for r in results], indent=2))
    else:
        print(f"{'benchmark':44s} {'median':>10s} {'p99':>10s} {'n':>6s}  target")
        for r in results:
            verdict = "" if r.passed is None else ("  PASS" if r.passed else "  FAIL")
            extra = "  " + " ".join(f"{k}={_short(v)}" for k, v in r.extra.items()) if r.extra else ""
            print(
                f"{r.name:44s} {r.median:10.4g} {r.p99:10.4g} {r.count:6d}  "
                f"{r.unit}  {r.target or ''}{verdict}{extra}"
            )
    return 0 if all(r.passed is not False for r in results) else 1
