"""The mount's pitch refined on level ground while walking (`perception/mount_refine.py`)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from efrs_service.config import MountRefineConfig, load_config
from efrs_service.evaluation.sequences import run_labelled
from efrs_service.offline.inputs import merge_by_host_time
from efrs_service.perception.mount_refine import PitchRefiner, pitch_rotation
from efrs_service.perception.pipeline import Pipeline
from efrs_service.simulation.conditions import WalkConditions
from efrs_service.simulation.walk import scenario, simulate_walk

CONFIG = load_config().pipeline


def _floor(rng: np.random.Generator, tilt_deg: float, step_m: float = 0.0, step_at_m: float = 0.6,
           ramp_from_m: float | None = None) -> np.ndarray:
    """A level floor 0.3-1.3 m ahead seen `tilt_deg` off, optionally with a step up at `step_at_m`
    or a 6 deg ramp up from `ramp_from_m`."""
    x = rng.uniform(0.3, 1.3, 2000)
    z = -0.5 + np.where(x > step_at_m, step_m, 0.0) + rng.normal(0, 0.002, x.size)
    if ramp_from_m is not None:
        z += np.clip(x - ramp_from_m, 0.0, None) * math.tan(math.radians(6.0))
    a = math.radians(tilt_deg)
    return np.column_stack((x * math.cos(a) - z * math.sin(a), x * math.sin(a) + z * math.cos(a)))


def _levelled(points: np.ndarray, correction_deg: float) -> np.ndarray:
    r = pitch_rotation(correction_deg)
    return points @ np.array([[r[0, 0], r[2, 0]], [r[0, 2], r[2, 2]]])


def test_a_tilted_floor_is_learnt_and_bounded() -> None:
    refiner = PitchRefiner(MountRefineConfig())
    rng = np.random.default_rng(0)
    for _ in range(400):
        assert refiner.update(_levelled(_floor(rng, 3.0), refiner.correction_deg), 0.99)
    assert refiner.correction_deg == pytest.approx(3.0, abs=0.1)
    # What the correction levels, it levels: the corrected floor is flat.
    flat = _levelled(_floor(rng, 3.0), refiner.correction_deg)
    assert abs(np.polyfit(flat[:, 0], flat[:, 1], 1)[0]) < math.tan(math.radians(0.1))
    refiner.reset()
    assert refiner.correction_deg == 0.0 and refiner.updates == 0


def test_what_is_not_a_level_floor_moves_nothing() -> None:
    rng = np.random.default_rng(1)
    refiner = PitchRefiner(MountRefineConfig())
    assert not refiner.update(_floor(rng, 3.0), 0.5)  # the filter is not sure of level ground
    assert not refiner.update(_floor(rng, 3.0), None)
    assert not refiner.update(_floor(rng, 3.0, step_m=0.05), 0.99)  # a step in the window
    assert not refiner.update(_floor(rng, 8.0), 0.99)  # steeper than any levelling error: a ramp
    assert not refiner.update(_floor(rng, 3.0)[:30], 0.99)  # too few points
    short = _floor(rng, 3.0)
    assert not refiner.update(short[short[:, 0] < 0.7], 0.99)  # too short a window
    assert not PitchRefiner(MountRefineConfig(enabled=False)).update(_floor(rng, 3.0), 0.99)
    assert refiner.correction_deg == 0.0
    # The terrain coming enters the far end: a ramp there, beyond the near 0.6 m measured, is not
    # taken for a levelling error, though it tilts a line fitted to the whole window by ~2 deg.
    ahead = _floor(rng, 0.0, ramp_from_m=0.95)
    assert abs(np.degrees(np.arctan(np.polyfit(ahead[:, 0], ahead[:, 1], 1)[0]))) > 1.0
    assert refiner.update(ahead, 0.99) and abs(refiner.correction_deg) < 0.01


@pytest.mark.parametrize("pitch_error_deg", [-3.0, 3.0])
def test_a_walk_on_a_mount_seated_off_is_levelled_within_seconds(pitch_error_deg: float) -> None:
    """The walk's true mount is 3 deg off the config's: level ground first reads as a 3 deg
    slope; after the refinement has seen some level walking, it reads as level again."""
    walk = simulate_walk(scenario("on_level_ground", np.random.default_rng(5)), 5, duration_s=12,
                         conditions=WalkConditions(mount_error_deg=(pitch_error_deg, 0.0)),
                         mount=np.asarray(CONFIG.mount.camera_to_imu))  # fmt: skip
    pipeline = Pipeline(CONFIG)
    seq = run_labelled("level", merge_by_host_time(walk.frames, walk.imu), walk.truths, walk.transitions, CONFIG,
                       pipeline, "indoor", walk.scenario.fps)  # fmt: skip
    slopes = seq.est_slope[np.isfinite(seq.est_slope)]
    assert slopes.size > 100
    assert abs(np.median(slopes[:10])) > 1.5  # the first frames see the error
    assert abs(np.median(slopes[-50:])) < 0.5, np.median(slopes[-50:])
    assert pipeline.refiner.updates > 50
