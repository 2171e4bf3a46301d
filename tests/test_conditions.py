"""The randomised family of walk conditions (issue 12 part 1) and its per-family report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from efrs_service.cli import main
from efrs_service.config import DEFAULT_CAMERA_TO_IMU
from efrs_service.evaluation.families import families
from efrs_service.perception.classes import Terrain
from efrs_service.simulation import conditions as C
from efrs_service.simulation.walk import scenario, simulate_walk

NOMINAL = np.asarray(DEFAULT_CAMERA_TO_IMU, dtype=float)


def test_draws_cover_the_independent_walks_ranges() -> None:
    rng = np.random.default_rng(0)
    draws = [C.sample_conditions(rng) for _ in range(400)]
    for name, (lo, hi) in (("pitch_mean_deg", C.PITCH_MEAN_DEG), ("height_m", C.HEIGHT_M), ("speed_mps", C.SPEED_MPS),
                           ("range_sigma_frac", C.RANGE_NOISE), ("dropout_prob", C.DROPOUT)):  # fmt: skip
        values = np.array([getattr(d, name) for d in draws])
        assert lo <= values.min() and values.max() <= hi, name
        assert values.min() < lo + 0.1 * (hi - lo) and values.max() > hi - 0.1 * (hi - lo), name  # the whole range
    assert {d.fps for d in draws} == {15.0, 25.0}
    errors = np.array([d.mount_error_deg for d in draws])
    assert np.abs(errors).max() <= C.MOUNT_ERROR_DEG and np.abs(errors).max() > 0.9 * C.MOUNT_ERROR_DEG
    assert C.sample_conditions(rng, mount_error=False).mount_error_deg == (0.0, 0.0)


def test_a_walk_takes_its_conditions() -> None:
    conditions = C.WalkConditions(pitch_mean_deg=46.0, height_m=0.44, speed_mps=0.85, fps=15.0,
                                  range_sigma_frac=0.018, dropout_prob=0.08, mount_error_deg=(2.0, -1.0))  # fmt: skip
    walk = simulate_walk(scenario("level", np.random.default_rng(1), fps=15.0), 1, duration_s=4.0,
                         mount=NOMINAL, conditions=conditions)  # fmt: skip
    assert walk.scenario.fps == 15.0 and len(walk.frames) == 60
    pitch = np.array([t.pitch_deg for t in walk.truths])
    height = np.array([t.camera_height_m for t in walk.truths])
    assert abs(np.mean(pitch) - 46.0) < 4.0 and abs(np.mean(height) - 0.44) < 0.02
    assert walk.meta["gait"]["level_speed_mps"] == 0.85 and walk.meta["noise"]["dropout_prob"] == 0.08
    assert walk.meta["conditions"]["mount_error_deg"] == [2.0, -1.0]
    assert np.allclose(walk.mount, C.mount_with_error(NOMINAL, 2.0, -1.0))
    invalid = np.mean([np.mean(f.confidence == 0) for f in walk.frames])
    assert invalid > 0.08  # the dropouts, and what the camera cannot see
    # The default conditions change nothing: the same walk as before conditions existed.
    plain = simulate_walk(scenario("level", np.random.default_rng(1)), 1, duration_s=1.0)
    default = simulate_walk(scenario("level", np.random.default_rng(1)), 1, duration_s=1.0, conditions=C.WalkConditions())
    assert np.array_equal(plain.frames[-1].points, default.frames[-1].points)


@pytest.mark.parametrize("terrain", list(Terrain))
def test_static_walks_start_on_the_terrain(terrain: Terrain) -> None:
    walk = simulate_walk(scenario(f"on_{terrain.label}", np.random.default_rng(2)), 2, duration_s=1.0)
    assert walk.truths[0].label is terrain and walk.truths[0].pure


def test_each_walk_falls_in_one_value_of_each_family() -> None:
    tags = families({"pitch_mean_deg": 41.0, "mount_error_deg": [0.5, -2.0], "fps": 15.0, "environment": "outdoor",
                     "scenario": "on_up_ramp"})  # fmt: skip
    assert tags == {"pitch": "40-48 deg", "fps": "15 fps", "environment": "outdoor", "start": "static on the terrain",
                    "mount error": "1.5-3 deg"}  # fmt: skip


def test_efrs_evaluate_reports_the_randomised_walks_per_family(tmp_path: Path) -> None:
    out = tmp_path / "eval"
    assert main(["evaluate", "--out", str(out), "--walks", "0", "--no-paper", "--randomised", "2",
                 "--walk-duration", "4", "--workers", "1"]) == 0  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    randomised = summary["randomised"]
    assert randomised["walks"] == 2 and len(randomised["conditions"]) == 2
    assert set(randomised["by_family"]) == {"pitch", "fps", "environment", "start", "mount error"}
    assert {"indoor", "outdoor"} == set(randomised["by_family"]["environment"])
    online = randomised["overall"][randomised["online_filter"]]
    assert online["pure_frames"] > 50 and 0.0 <= online["accuracy"] <= 1.0
    calibrated = randomised["calibrated"][randomised["online_filter"]]
    # the same walks: a frame or two may change validity with the mount (slab membership), no more
    assert abs(calibrated["pure_frames"] - online["pure_frames"]) <= 0.02 * online["pure_frames"]
    assert 0.0 <= calibrated["accuracy"] <= 1.0
    assert sum("randomised conditions" in t["target"] for t in summary["targets"]) == 3
    assert "## Randomised conditions (2 walks)" in (out / "report.md").read_text()
