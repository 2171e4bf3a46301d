"""`efrs simulate paper|walk`: the paper's database (eqs. 6-9) and the knee-camera walk simulator."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from efrs_service.config import load_config
from efrs_service.errors import UsageError
from efrs_service.offline.progress import progress


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("simulate", help="generate simulated data")
    kinds = p.add_subparsers(dest="kind", required=True)

    paper = kinds.add_parser("paper", help="the paper's simulation database: images, 2D points, truth")
    paper.add_argument("--out", type=Path, required=True, help="output directory")
    paper.add_argument("--per-class", type=int, default=1000, help="samples per class (paper: t = 1..1000)")
    paper.add_argument("--seed", type=int, default=0)
    paper.set_defaults(func=run_paper)

    walk = kinds.add_parser("walk", help="a simulated walk seen by the knee-mounted camera")
    walk.add_argument("--out", type=Path, required=True, help="output file")
    walk.add_argument("--scenario", default="level_stairs_up_level_ramp_down")
    walk.add_argument("--seed", type=int, default=0)
    walk.add_argument("--duration", type=float, default=None, help="seconds (default: the whole scenario)")
    walk.set_defaults(func=run_walk)

    stand = kinds.add_parser("stand", help="standing still on level ground, for `efrs calibrate`")
    stand.add_argument("--out", type=Path, required=True, help="output file (.npz)")
    stand.add_argument("--seconds", type=float, default=3.0)
    stand.add_argument("--pitch", type=float, default=35.0, help="camera pitch below the horizon (deg)")
    stand.add_argument("--mount-error", type=float, nargs=2, default=(0.0, 0.0), metavar=("PITCH", "ROLL"),
                       help="the true mount differs from the config's by this much (deg)")
    stand.add_argument("--seed", type=int, default=0)
    stand.set_defaults(func=run_stand)


def run_paper(args: argparse.Namespace) -> int:
    from efrs_service.simulation.paper_db import iter_database, write_database
    from efrs_service.simulation.paper_eval import evaluate_paper_features

    if args.per_class < 1:
        raise UsageError(f"--per-class must be at least 1, got {args.per_class}")
    config = load_config(args.config).pipeline
    total = 5 * args.per_class
    samples = list(progress(iter_database(args.per_class, args.seed), total=total, desc="paper db", unit="sample"))
    path = write_database(samples, args.out, config.geometry.window_m, config.geometry.pixel_m)
    errors = evaluate_paper_features(
        samples, config.stairs.inlier_distance_m, config.stairs.min_line_points, config.geometry.window_m
    ).summary()
    (args.out / "feature_errors.json").write_text(json.dumps(errors, indent=2))
    print(f"wrote {path} ({total} samples)")
    print(f"{'feature':24s} {'max %':>8s} {'median %':>9s} {'p90 %':>8s}   (paper's max: slope 0.57/0.71, width 0, height 1.45)")
    for key, row in errors.items():
        print(f"{key:24s} {row['max_pct']:8.3f} {row['median_pct']:9.3f} {row['p90_pct']:8.3f}")
    return 0


def run_walk(args: argparse.Namespace) -> int:
    import numpy as np

    from efrs_service.simulation import walk as walk_sim
    from efrs_service.simulation.walk_io import save_walk

    try:
        scenario = walk_sim.scenario(args.scenario, np.random.default_rng(args.seed))
    except (KeyError, ValueError) as exc:
        raise UsageError(f"unknown scenario {args.scenario!r}: {exc}") from None
    walk = walk_sim.simulate_walk(scenario, args.seed, duration_s=args.duration)
    save_walk(walk, args.out)
    print(f"wrote {args.out}: {len(walk.frames)} frames, {len(walk.imu)} IMU samples, "
          f"{len(walk.transitions)} transitions")  # fmt: skip
    return 0


def run_stand(args: argparse.Namespace) -> int:
    import numpy as np

    from efrs_service.simulation.conditions import mount_with_error
    from efrs_service.simulation.standing import simulate_standing
    from efrs_service.simulation.walk_io import save_walk

    config = load_config(args.config)
    mount = mount_with_error(np.asarray(config.pipeline.mount.camera_to_imu), *args.mount_error)
    try:
        walk = simulate_standing(args.seconds, pitch_deg=args.pitch, mount=mount, seed=args.seed)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    save_walk(walk, args.out)
    print(f"wrote {args.out}: {len(walk.frames)} frames standing still, mount error {args.mount_error[0]:+g} deg "
          f"pitch, {args.mount_error[1]:+g} deg roll")  # fmt: skip
    return 0
