"""Builds the bundled sample recordings in fakes/recordings/ from the walk simulator.

    python -m fakes.make_recordings [--out DIR] [--check]

Deterministic: fixed scenarios, seeds and log-time offset, so a rebuild gives the same bytes.
The walks are compact (short level runs) because simulated ToF noise does not compress: a
frame costs ~50 kB, and the set must stay under 20 MB.
"""

from __future__ import annotations

import argparse
import hashlib
import logging
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from efrs_service.perception.classes import Terrain
from efrs_service.recording import RecordingWriter
from efrs_service.simulation.terrain import TerrainSegment
from efrs_service.simulation.walk import WalkPlan, WalkScenario

log = logging.getLogger("efrs.make_recordings")

RECORDINGS_DIR = Path(__file__).resolve().parent / "recordings"
MAX_TOTAL_BYTES = 20_000_000
# Log times are Unix ns; a fixed offset (2026-01-01) instead of the wall clock keeps files reproducible.
UNIX_OFFSET_NS = 1_767_225_600 * 10**9


@dataclass(frozen=True)
class Walk:
    file: str
    seed: int
    make: Callable[[], WalkScenario]
    description: str


def _forward_indoor() -> WalkScenario:
    return WalkScenario(
        "level_stairs_up_level_ramp_down_indoor",
        (
            TerrainSegment(Terrain.LEVEL_GROUND, 1.5),
            TerrainSegment(Terrain.UP_STAIRS, 4 * 0.28, tread_m=0.28, riser_m=0.17),
            TerrainSegment(Terrain.LEVEL_GROUND, 1.6),
            TerrainSegment(Terrain.DOWN_RAMP, 2.2, slope_deg=-7.0),
            TerrainSegment(Terrain.LEVEL_GROUND, 1.2),
        ),
        environment="indoor", fps=25.0, walls_m=(0.8, 0.9),
    )


def _reverse_outdoor() -> WalkScenario:
    return WalkScenario(
        "ramp_up_level_stairs_down_outdoor",
        (
            TerrainSegment(Terrain.LEVEL_GROUND, 1.5),
            TerrainSegment(Terrain.UP_RAMP, 2.4, slope_deg=6.0),
            TerrainSegment(Terrain.LEVEL_GROUND, 1.6),
            TerrainSegment(Terrain.DOWN_STAIRS, 4 * 0.33, tread_m=0.33, riser_m=0.15),
            TerrainSegment(Terrain.LEVEL_GROUND, 1.2),
        ),
        environment="outdoor", fps=15.0, walls_m=(None, 0.9),
    )


WALKS = (
    Walk("indoor_level_stairs_up_level_ramp_down.mcap", 11, _forward_indoor,
         "indoor-like: level -> up stairs -> level -> down ramp, 25 fps"),
    Walk("outdoor_ramp_up_level_stairs_down.mcap", 12, _reverse_outdoor,
         "outdoor-like: level -> up ramp -> level -> down stairs, 15 fps"),
)


def write_walk(walk: Walk, out_dir: Path) -> Path:
    plan = WalkPlan(walk.make(), walk.seed)
    path = out_dir / walk.file
    tmp = path.with_suffix(".mcap.part")
    with RecordingWriter(
        tmp,
        source=f"simulated:{plan.scenario.name}:seed={walk.seed}",
        sensors={"camera": {"model": "pmd CamBoard pico flexx (simulated)", **plan.meta["intrinsics"]},
                 "imu": {"model": "Xsens MTi 1-series (simulated)", "rate_hz": plan.meta["imu_rate_hz"]}},
        walk={"description": walk.description, "scenario": plan.scenario.to_dict(), "meta": plan.meta,
              "transitions": [t.to_dict() for t in plan.transitions],
              "gait_events": [e.to_dict() for e in plan.gait_events]},
        unix_offset_ns=UNIX_OFFSET_NS,
        fsync_interval_s=None,
    ) as writer:
        for step in plan.steps():
            for sample in step.imu:
                writer.write_imu(sample)
            writer.write_depth(step.frame)
            writer.write_truth(step.truth.to_dict(), step.frame.host_time_ns)
    tmp.replace(path)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=RECORDINGS_DIR)
    parser.add_argument("--only", default=None, help="write just this file name")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    args.out.mkdir(parents=True, exist_ok=True)
    total = 0
    for walk in WALKS:
        if args.only and walk.file != args.only:
            continue
        path = write_walk(walk, args.out)
        size = path.stat().st_size
        total += size
        digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        log.info("%s: %.2f MB sha256 %s", path.name, size / 1e6, digest)
    log.info("total %.2f MB (limit %.0f MB)", total / 1e6, MAX_TOTAL_BYTES / 1e6)
    if total > MAX_TOTAL_BYTES:
        log.error("bundled recordings exceed %d bytes", MAX_TOTAL_BYTES)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
