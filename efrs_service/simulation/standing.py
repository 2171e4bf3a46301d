"""Standing still on level ground, as `efrs calibrate` asks: a few seconds of frames and 100 Hz
IMU samples from a knee camera that only sways a little, with a mount of our choosing (for
example the nominal one with an error), so the calibration can be tested against the truth."""

from __future__ import annotations

import itertools

import numpy as np

from drivers.types import ImuSample
from efrs_service.perception.calibration import rotation_vector
from efrs_service.perception.classes import Terrain
from efrs_service.simulation.gait import attitude_error, camera_rotation, matrix_to_quaternion, rot_z
from efrs_service.simulation.raycast import IDEAL, INDOOR, CameraPose, render_frame
from efrs_service.simulation.terrain import TerrainProfile, TerrainSegment
from efrs_service.simulation.walk import IMU_RATE_HZ, FrameTruth, SimulatedWalk, WalkScenario, check_mount

_HOST_EPOCH_NS = 5 * 10**9
_CAMERA_EPOCH_NS = 7 * 10**10
_SWAY_HZ = (0.31, 0.23)


def simulate_standing(
    seconds: float = 3.0, *, fps: float = 25.0, pitch_deg: float = 35.0, camera_height_m: float = 0.5,
    heading_deg: float = 20.0, mount: np.ndarray | None = None, seed: int = 0, noise: bool = True,
    sway_deg: float = 0.3,
) -> SimulatedWalk:  # fmt: skip
    """`seconds` of standing on a level floor; the camera's pitch and roll sway by `sway_deg`."""
    if not 0.2 <= seconds <= 60.0:
        raise ValueError(f"seconds must lie in [0.2, 60], got {seconds!r}")
    m = check_mount(mount)
    model = INDOOR if noise else IDEAL
    rng = np.random.default_rng(seed)
    segments = (TerrainSegment(Terrain.LEVEL_GROUND, 10.0, 0.0, None, None),)
    profile = TerrainProfile(segments, walls_m=(None, None), unevenness_m=model.unevenness_m, rng=rng)
    phases = rng.uniform(0, 2 * np.pi, 2)

    def camera_at(t: np.ndarray) -> np.ndarray:
        pitch = pitch_deg + sway_deg * np.sin(2 * np.pi * _SWAY_HZ[0] * t + phases[0])
        roll = sway_deg * np.sin(2 * np.pi * _SWAY_HZ[1] * t + phases[1])
        return np.stack([camera_rotation(p, r, 0.0) for p, r in zip(np.atleast_1d(pitch), np.atleast_1d(roll),
                                                                     strict=True)])  # fmt: skip

    frame_t = np.arange(int(seconds * fps)) / fps
    imu_t = np.arange(int(seconds * IMU_RATE_HZ)) / IMU_RATE_HZ
    error = attitude_error(imu_t, model.attitude_error_deg, rng) if noise else np.broadcast_to(np.eye(3), (len(imu_t), 3, 3))
    r_cam = camera_at(imu_t)
    world_imu = rot_z(np.radians(heading_deg)) @ error @ r_cam @ m.T
    rate = np.zeros((len(imu_t), 3))
    # One sample's turn, in the IMU's own frame, over the sample period.
    rate[1:] = np.array([rotation_vector(a.T @ b) for a, b in itertools.pairwise(world_imu)]) * IMU_RATE_HZ
    imu = [ImuSample(_CAMERA_EPOCH_NS + 3 * 10**9 + round(t * 1e9), _HOST_EPOCH_NS + round(t * 1e9) + 2_000_000,
                     tuple(float(v) for v in matrix_to_quaternion(r)),  # type: ignore[arg-type]
                     tuple(float(v) for v in r.T @ np.array([0.0, 0.0, 9.81])),  # type: ignore[arg-type]
                     tuple(float(v) for v in w), j % 65536)  # type: ignore[arg-type]
           for j, (t, r, w) in enumerate(zip(imu_t, world_imu, rate, strict=True))]  # fmt: skip
    frames, truths = [], []
    z = camera_height_m + float(profile.height_at(0.0, "left")[0])
    for k, t in enumerate(frame_t):
        frames.append(render_frame(profile, CameraPose(np.array([0.0, 0.0, z]), camera_at(np.array([t]))[0]), rng,
                                   noise=model, device_time_ns=_CAMERA_EPOCH_NS + round(t * 1e9),
                                   host_time_ns=_HOST_EPOCH_NS + round(t * 1e9) + 8_000_000, sequence=k))  # fmt: skip
        truths.append(FrameTruth(float(t), Terrain.LEVEL_GROUND, True, 0.0, 1.0, 0.0, None, None, None,
                                 camera_height_m=camera_height_m, pitch_deg=pitch_deg))  # fmt: skip
    scenario = WalkScenario("standing", segments, "indoor", fps, (None, None))
    meta = {"seed": seed, "scenario": "standing", "environment": "indoor", "fps": fps, "heading_deg": heading_deg,
            "imu_rate_hz": IMU_RATE_HZ, "pitch_deg": pitch_deg, "camera_height_m": camera_height_m,
            "mount": m.tolist()}  # fmt: skip
    return SimulatedWalk(scenario, frames, imu, truths, [], m.copy(), meta)
