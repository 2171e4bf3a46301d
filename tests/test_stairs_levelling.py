"""Riser height and tread width on simulated stair walks whose mount is 3 deg off in pitch, as a
levelling error (issue 12 part 5: median error <= 3 %, p90 <= 8 %). Treads that slope as well
(`WalkConditions.tread_slope_deg`) are measured by `efrs evaluate --randomised`, against the walk's
truth: the distance between the tread planes (`terrain.tread_plane_distance`)."""

from __future__ import annotations

import numpy as np
import pytest

from efrs_service.config import load_config
from efrs_service.evaluation.sequences import run_labelled
from efrs_service.offline.inputs import merge_by_host_time
from efrs_service.perception.classes import Terrain
from efrs_service.perception.pipeline import Pipeline
from efrs_service.simulation.conditions import WalkConditions
from efrs_service.simulation.walk import scenario, simulate_walk

CONFIG = load_config().pipeline


def _errors(pitch_error_deg: float, tread_slope_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    heights, widths = [], []
    for name, seed in (("on_up_stairs", 43), ("on_down_stairs", 44), ("level_stairs_up_level_ramp_down", 41)):
        walk = simulate_walk(scenario(name, np.random.default_rng(seed)), seed, duration_s=20,
                             conditions=WalkConditions(mount_error_deg=(pitch_error_deg, 0.0),
                                                       tread_slope_deg=tread_slope_deg),
                             mount=np.asarray(CONFIG.mount.camera_to_imu))  # fmt: skip
        seq = run_labelled(name, merge_by_host_time(walk.frames, walk.imu), walk.truths, walk.transitions, CONFIG,
                           Pipeline(CONFIG), "indoor", walk.scenario.fps)  # fmt: skip
        stairs = seq.pure & np.isin(seq.label, [Terrain.UP_STAIRS.value, Terrain.DOWN_STAIRS.value])
        heights.append((np.abs(seq.est_height - np.abs(seq.true_height)) / np.abs(seq.true_height))[stairs])
        widths.append((np.abs(seq.est_width - seq.true_width) / seq.true_width)[stairs])
    return np.concatenate(heights), np.concatenate(widths)


@pytest.mark.parametrize(("pitch_error_deg", "tread_slope_deg"), [(-3.0, 0.0), (3.0, 0.0)])
def test_stair_features_hold_under_a_3_degree_levelling_error(pitch_error_deg: float, tread_slope_deg: float) -> None:
    height, width = _errors(pitch_error_deg, tread_slope_deg)
    given = height[np.isfinite(height)]
    assert given.size > 100
    assert np.median(given) <= 0.03 and np.percentile(given, 90) <= 0.08, (np.median(given), np.percentile(given, 90))
    known = width[np.isfinite(width)]
    assert known.size > 50 and np.median(known) <= 0.05, np.median(known)
