"""`efrs demo`: the main job on built-in data, no hardware: a walk through the pipeline, summarised.

With `source.kind: simulated` the walk simulator renders the walk; with `replay` the recording
named in the config is used. Prints a timeline (one line per second) and the figures against
the walk's truth.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from efrs_service.config import ReplaySource, SimulatedSource, load_config
from efrs_service.errors import UsageError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("demo", help="run the pipeline on built-in simulated data and summarise it")
    p.add_argument("--scenario", default="level_stairs_up_level_ramp_down", help="walk scenario (simulated source)")
    p.set_defaults(func=run)


def _stream(source, scenario_name: str):
    from efrs_service.offline.inputs import InputError, SensorStream, merge_by_host_time, open_input

    if isinstance(source, ReplaySource):
        try:
            return open_input(source.resolved_path)
        except InputError as exc:
            raise UsageError(str(exc)) from None
    from efrs_service.simulation.walk import scenario, simulate_walk

    sc = scenario(scenario_name, np.random.default_rng(source.seed))
    walk = simulate_walk(sc, source.seed, duration_s=source.duration_s)
    return SensorStream(
        path=None, items=merge_by_host_time(walk.frames, walk.imu), truths=list(walk.truths),
        transitions=list(walk.transitions), meta=dict(walk.meta),
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from efrs_service.offline.stream import run_stream

    config = load_config(args.config)
    if not isinstance(config.source, SimulatedSource | ReplaySource):
        raise UsageError("efrs demo runs on simulated or replayed data; set source.kind to simulated or replay")
    stream = _stream(config.source, args.scenario)
    estimates = list(run_stream(stream, config.pipeline))
    truths = stream.truths
    fps = config.pipeline.frame_rate_hz
    print(f"{'t [s]':>6s}  {'truth':12s} {'filtered':12s} {'slope':>7s} {'width':>6s} {'height':>6s}  total ms")
    step = max(1, round(fps))
    for i in range(0, len(estimates), step):
        e = estimates[i]
        truth = truths[i].label.label if i < len(truths) else "-"
        fmt = lambda v, spec: format(v, spec) if v is not None else "-"  # noqa: E731
        print(
            f"{i / fps:6.1f}  {truth:12s} {e.filtered_class or ('invalid:' + e.reason.value):12s} "
            f"{fmt(e.slope_deg, '7.1f'):>7s} {fmt(e.stair_width_m, '6.3f'):>6s} {fmt(e.stair_height_m, '6.3f'):>6s}"
            f"  {e.timings_ms['total']:.2f}"
        )
    valid = [e for e in estimates if e.valid]
    print(f"\nframes: {len(estimates)}, valid: {len(valid)}, invalid: {dict(Counter(e.reason.value for e in estimates if not e.valid))}")
    if truths:
        pure = [(e, t) for e, t in zip(estimates, truths, strict=False) if t.pure and e.valid]
        if pure:
            raw = np.mean([e.raw_class == t.label.label for e, t in pure])
            filtered = np.mean([e.filtered_class == t.label.label for e, t in pure])
            print(f"accuracy on frames whose window is one class: raw {raw:.1%}, filtered {filtered:.1%} ({len(pure)} frames)")
    totals = np.array([e.timings_ms["total"] for e in estimates])
    print(f"pipeline time per frame: median {np.median(totals):.2f} ms, p99 {np.percentile(totals, 99):.2f} ms")
    return 0
