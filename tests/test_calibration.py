"""Mount calibration (issue 12 part 3): standing still on level ground corrects the mount's pitch
and roll, so slopes and classes come out as with the true mount; bad attempts are refused."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
import yaml

from efrs_service.cli import main
from efrs_service.config import DEFAULT_CAMERA_TO_IMU, ConfigError, load_config, parse_config
from efrs_service.evaluation.sequences import run_labelled
from efrs_service.offline.inputs import merge_by_host_time
from efrs_service.perception.calibration import CalibrationError, calibrate_mount, imu_up_in_camera
from efrs_service.perception.classes import Terrain
from efrs_service.perception.pipeline import Pipeline
from efrs_service.perception.step import paired_frames
from efrs_service.sensing.sync import Synchroniser
from efrs_service.simulation.conditions import mount_with_error
from efrs_service.simulation.standing import simulate_standing
from efrs_service.simulation.terrain import TerrainSegment
from efrs_service.simulation.walk import render_static, scenario, simulate_walk

NOMINAL = np.asarray(DEFAULT_CAMERA_TO_IMU, dtype=float)
CONFIG = load_config().pipeline


def _pairs(walk):
    return [(f, i) for f, i in paired_frames(merge_by_host_time(walk.frames, walk.imu), Synchroniser(CONFIG.sync))
            if i is not None]  # fmt: skip


def _with_mount(mount: np.ndarray):
    rows = tuple(tuple(float(v) for v in row) for row in mount)
    return CONFIG.with_mount(rows)


@pytest.mark.parametrize("error", [(4.0, -3.0), (-5.0, 5.0), (0.0, 0.0)])
def test_the_calibrated_mount_sees_the_floor_where_the_imu_says_up_is(error) -> None:
    true = mount_with_error(NOMINAL, *error)
    standing = simulate_standing(3.0, mount=true, seed=3)
    result = calibrate_mount(_pairs(standing), NOMINAL)
    assert result.frames == len(standing.frames) and abs(result.camera_height_m - 0.5) < 0.02
    assert result.floor_rms_m < 0.01
    # What one standing pose can observe: the floor's up through the corrected mount matches the
    # IMU's up through the true one, to the IMU's own attitude noise (0.5 deg at most).
    q = standing.imu[len(standing.imu) // 2].quaternion
    angle = np.degrees(np.arccos(np.clip(imu_up_in_camera(q, true) @ imu_up_in_camera(q, result.camera_to_imu), -1, 1)))
    assert angle < 0.5, angle
    assert abs(result.residual_deg - np.hypot(*error)) < 1.0, result


def test_after_calibration_slopes_and_classes_are_as_with_the_true_mount() -> None:
    """Issue 12's target: a mount error of up to 5 deg in pitch and roll; after calibration the slope
    median error is <= 0.5 deg and the classification is what the true mount gives."""
    true = mount_with_error(NOMINAL, 5.0, 5.0)
    calibrated = calibrate_mount(_pairs(simulate_standing(3.0, mount=true, seed=4)), NOMINAL).camera_to_imu
    walk = simulate_walk(scenario("ramp_up_level_stairs_down", np.random.default_rng(23)), 23, duration_s=20, mount=true)
    scores = {}
    for name, mount in (("nominal", NOMINAL), ("calibrated", calibrated), ("true", true)):
        config = _with_mount(mount)
        seq = run_labelled(name, merge_by_host_time(walk.frames, walk.imu), walk.truths, walk.transitions, config,
                           Pipeline(config), "indoor", walk.scenario.fps)  # fmt: skip
        ramps = seq.pure & (seq.label == Terrain.UP_RAMP.value) & np.isfinite(seq.est_slope)
        scores[name] = (float(np.median(np.abs(seq.est_slope - seq.true_slope)[ramps])) if ramps.any() else np.inf,
                        float(np.mean((seq.online == seq.label)[seq.pure])))  # fmt: skip
    assert scores["nominal"][0] > 2.0  # the error is real...
    assert scores["calibrated"][0] <= 0.5, scores  # ...and calibrated away
    assert scores["calibrated"][1] >= scores["true"][1] - 0.005, scores


def test_moving_or_a_scene_that_is_no_floor_is_refused() -> None:
    standing = _pairs(simulate_standing(2.0, seed=5))
    with pytest.raises(CalibrationError, match="at least 10"):
        calibrate_mount(standing[:5], NOMINAL)
    turning = [(f, type(i)(i.device_time_ns, i.host_time_ns, i.quaternion, i.acceleration, (0.0, 0.9, 0.0)))
               for f, i in standing]  # fmt: skip
    with pytest.raises(CalibrationError, match="stand still"):
        calibrate_mount(turning, NOMINAL)
    swaying = _pairs(simulate_standing(2.0, seed=5, sway_deg=4.0))
    with pytest.raises(CalibrationError, match="moved by"):
        calibrate_mount(swaying, NOMINAL)
    stairs = (TerrainSegment(Terrain.LEVEL_GROUND, 0.6, 0.0, None, None),
              TerrainSegment(Terrain.UP_STAIRS, 3.0, None, 0.25, 0.18))  # fmt: skip
    steps = [render_static(stairs, 0.5, 30.0, seed=s) for s in range(10)]
    with pytest.raises(CalibrationError, match="not one level floor"):
        calibrate_mount(steps, NOMINAL)
    with pytest.raises(CalibrationError, match="disagree by"):
        calibrate_mount(_pairs(simulate_standing(2.0, seed=5, mount=mount_with_error(NOMINAL, 25.0, 0.0))), NOMINAL)


def _write_calibration(path: Path, mount: np.ndarray, calibrated_from: np.ndarray = NOMINAL) -> Path:
    path.write_text(yaml.safe_dump({"camera_to_imu": mount.tolist(), "calibrated_from": calibrated_from.tolist()}))
    return path


def test_the_config_applies_a_calibration_file_and_names_what_is_wrong_with_one(tmp_path: Path) -> None:
    corrected = mount_with_error(NOMINAL, 2.0, -1.0)
    good = _write_calibration(tmp_path / "cal.yaml", corrected)
    mount = parse_config({"pipeline": {"mount": {"calibration": str(good)}}}).pipeline.mount
    assert np.allclose(mount.camera_to_imu, corrected) and mount.calibration == good
    with pytest.raises(ConfigError, match=r"pipeline\.mount.*cannot read it.*efrs calibrate"):
        parse_config({"pipeline": {"mount": {"calibration": str(tmp_path / "missing.yaml")}}})
    other = _write_calibration(tmp_path / "other.yaml", corrected, calibrated_from=mount_with_error(NOMINAL, 0, 90))
    with pytest.raises(ConfigError, match="corrects another mount"):
        parse_config({"pipeline": {"mount": {"calibration": str(other)}}})
    (tmp_path / "bad.yaml").write_text("camera_to_imu: [[1, 0], [0, 1]]\ncalibrated_from: x\n")
    with pytest.raises(ConfigError, match="3 x 3 rotation"):
        parse_config({"pipeline": {"mount": {"calibration": str(tmp_path / "bad.yaml")}}})


def test_efrs_calibrate_writes_the_file_the_config_then_uses(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "stand", "--out", "stand.npz", "--mount-error", "4", "-3", "--seed", "2"]) == 0
    assert main(["calibrate", "stand.npz", "--out", "cal.yaml"]) == 0
    assert "pipeline.mount.calibration: cal.yaml" in capsys.readouterr().err
    document = yaml.safe_load(Path("cal.yaml").read_text())
    assert document["frames"] == 75 and 3.5 < document["residual_deg"] < 6.0 and document["date"].startswith("20")
    assert np.allclose(document["calibrated_from"], NOMINAL)
    Path("config.yaml").write_text("pipeline:\n  mount:\n    calibration: cal.yaml\n")
    assert np.allclose(load_config("config.yaml").pipeline.mount.camera_to_imu, document["camera_to_imu"])
    # A second run corrects the mount the first one started from, so it does not compound.
    assert main(["--config", "config.yaml", "calibrate", "stand.npz", "--out", "cal.yaml"]) == 2
    assert "exists; pass --force" in capsys.readouterr().err
    assert main(["--config", "config.yaml", "calibrate", "stand.npz", "--out", "cal.yaml", "--force"]) == 0
    again = yaml.safe_load(Path("cal.yaml").read_text())
    # This config's sync defaults pair the frames a little differently: 1e-3 is 0.06 deg, a
    # compounded correction would be 4 deg off.
    assert np.allclose(again["calibrated_from"], NOMINAL)
    assert np.allclose(again["camera_to_imu"], document["camera_to_imu"], atol=1e-3)


def test_efrs_calibrate_refuses_a_walk_with_the_reason(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    # The configured source (the walk simulator, in real time): a person walking is not standing still.
    Path("config.yaml").write_text("source:\n  kind: simulated\n  seed: 3\n")
    assert main(["--config", "config.yaml", "calibrate", "--seconds", "1.0", "--out", "cal.yaml"]) == 2
    err = capsys.readouterr().err
    assert "calibration refused" in err and ("stand still" in err or "not one level floor" in err), err
    assert not Path("cal.yaml").exists()
    assert main(["calibrate", "missing.npz"]) == 2
    assert "missing.npz" in capsys.readouterr().err


def test_a_long_stand_keeps_a_bounded_even_sample_of_frames() -> None:
    from efrs_service.perception.calibration import EvenSample

    kept = EvenSample(limit=10)
    for k in range(1000):
        kept.offer(k)
    assert 5 <= len(kept) < 10 and kept[0] == 0
    gaps = {b - a for a, b in itertools.pairwise(kept)}
    assert len(gaps) == 1 and kept[-1] >= 1000 - next(iter(gaps))  # evenly spread over all of it
