"""Mount calibration: the camera-to-IMU rotation's pitch and roll from a few seconds of standing
still on level ground.

A misaligned mount tilts every levelled cloud: 2 deg of pitch error is already four times the
slope error target. Standing on a level floor, the floor's normal seen by the camera and the
IMU's gravity must be the same direction once the mount maps one frame into the other; the
smallest rotation that makes them agree corrects the mount's pitch and roll. A rotation about
that shared up direction leaves both unchanged, so it cannot be observed this way and is kept.

Pure functions on numpy arrays; `efrs calibrate` feeds them frames from the configured source.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.perception.alignment import quaternion_to_matrix, valid_points

# What "standing on a level floor" allows; past these the attempt is refused, not averaged.
MAX_FLOOR_RMS_M = 0.012
MIN_FLOOR_SHARE = 0.6  # of the frame's valid points on the plane
MAX_SPREAD_DEG = 1.0  # of the per-frame floor normals, and of the IMU's up, around their means
MAX_RATE_OF_TURN = 0.2  # rad/s, any sample
MIN_FRAMES = 10
MAX_CORRECTION_DEG = 15.0  # beyond this the mount in config is wrong, not slightly off
_INLIER_M = 0.02
_RANSAC_TRIALS = 200
_SAMPLE_POINTS = 4000


MAX_KEPT_FRAMES = 150  # ~75 MB of frames at most, however long the wearer stands


class EvenSample(list):
    """A list that keeps at most `limit` items spread evenly over everything appended: when full,
    every other item goes and from then on every other one offered is taken (and so on)."""

    def __init__(self, limit: int = MAX_KEPT_FRAMES) -> None:
        super().__init__()
        self.limit, self.stride, self.offered = max(2, limit), 1, 0

    def offer(self, item: object) -> None:
        self.offered += 1
        if (self.offered - 1) % self.stride:
            return
        self.append(item)
        if len(self) >= self.limit:
            del self[1::2]
            self.stride *= 2


class CalibrationError(ValueError):
    """The frames cannot calibrate the mount: the message says what was wrong with them."""


@dataclass(frozen=True)
class FloorFit:
    normal: np.ndarray  # (3,) unit, camera frame, pointing from the floor to the camera
    height_m: float  # the camera's distance from the plane
    rms_m: float  # of the inliers' distances to the plane
    share: float  # of the valid points within the inlier distance


@dataclass(frozen=True)
class MountCalibration:
    camera_to_imu: np.ndarray  # (3, 3) corrected R_imu_cam
    residual_deg: float  # angle between the floor's up and the IMU's up with the old mount
    pitch_deg: float  # the correction about the camera's x axis (optical axis down is +)
    roll_deg: float  # the correction about the camera's optical axis
    floor_rms_m: float
    camera_height_m: float
    frames: int

    def to_dict(self) -> dict:
        return {
            "camera_to_imu": [[round(float(v), 9) for v in row] for row in self.camera_to_imu],
            "residual_deg": round(self.residual_deg, 4),
            "pitch_deg": round(self.pitch_deg, 4),
            "roll_deg": round(self.roll_deg, 4),
            "floor_rms_m": round(self.floor_rms_m, 5),
            "camera_height_m": round(self.camera_height_m, 4),
            "frames": self.frames,
        }


def fit_floor(frame: DepthFrame, max_range_m: float, rng: np.random.Generator) -> FloorFit | None:
    """The dominant plane of a frame (RANSAC, then least squares on its inliers); None without
    enough valid points."""
    points = valid_points(frame.points, frame.confidence, max_range_m).astype(np.float64)
    if points.shape[0] < 100:
        return None
    sample = points[rng.choice(points.shape[0], min(_SAMPLE_POINTS, points.shape[0]), replace=False)]
    best, best_count = None, -1
    for _ in range(_RANSAC_TRIALS):
        a, b, c = sample[rng.choice(sample.shape[0], 3, replace=False)]
        normal = np.cross(b - a, c - a)
        norm = np.linalg.norm(normal)
        if norm < 1e-9:
            continue
        normal /= norm
        count = int(np.count_nonzero(np.abs((sample - a) @ normal) <= _INLIER_M))
        if count > best_count:
            best, best_count = (normal, float(normal @ a)), count
    if best is None:
        return None
    normal, offset = best
    inliers = points[np.abs(points @ normal - offset) <= _INLIER_M]
    centre = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centre, full_matrices=False)[2][-1]
    offset = float(normal @ centre)
    if offset > 0:  # the camera (the origin) lies on the normal's side: the normal points up
        normal, offset = -normal, -offset
    distances = points @ normal - offset
    on_plane = np.abs(distances) <= _INLIER_M
    rms = float(np.sqrt(np.mean(distances[on_plane] ** 2)))
    return FloorFit(normal, -offset, rms, float(on_plane.mean()))


def imu_up_in_camera(quaternion: Sequence[float], camera_to_imu: np.ndarray) -> np.ndarray:
    """The world's up as the camera would see it if the mount were `camera_to_imu`."""
    up_imu = quaternion_to_matrix(quaternion).T @ np.array([0.0, 0.0, 1.0])
    return np.asarray(camera_to_imu, dtype=np.float64).T @ up_imu


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b (Rodrigues)."""
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.clip(a @ b, -1.0, 1.0))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        raise CalibrationError("the floor's up and the IMU's up point in opposite directions: the mount is upside down")
    k = axis / s
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    angle = math.atan2(s, c)
    return np.eye(3) + math.sin(angle) * skew + (1 - math.cos(angle)) * skew @ skew


def _spread_deg(vectors: np.ndarray, mean: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(vectors @ mean, -1.0, 1.0))).max())


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def calibrate_mount(
    pairs: Sequence[tuple[DepthFrame, ImuSample]], camera_to_imu: np.ndarray, max_range_m: float = 4.0, seed: int = 0
) -> MountCalibration:
    """The corrected mount from frames taken standing still on a level floor, each with the IMU
    sample at its time. Raises CalibrationError naming what the frames fail."""
    if len(pairs) < MIN_FRAMES:
        raise CalibrationError(f"{len(pairs)} frames with an IMU sample; calibration needs at least {MIN_FRAMES}")
    mount = np.asarray(camera_to_imu, dtype=np.float64)
    rng = np.random.default_rng(seed)
    normals, ups, fits = [], [], []
    for k, (frame, imu) in enumerate(pairs):
        turning = math.hypot(*imu.rate_of_turn) if imu.rate_of_turn is not None else 0.0
        if turning > MAX_RATE_OF_TURN:
            raise CalibrationError(f"frame {k}: the IMU turns at {turning:.2f} rad/s (> {MAX_RATE_OF_TURN}): "
                                   "stand still for the calibration")  # fmt: skip
        fit = fit_floor(frame, max_range_m, rng)
        if fit is None:
            raise CalibrationError(f"frame {k}: too few valid points to find the floor")
        if fit.share < MIN_FLOOR_SHARE or fit.rms_m > MAX_FLOOR_RMS_M:
            raise CalibrationError(
                f"frame {k}: the view is not one level floor ({fit.share:.0%} of the points on the best plane, "
                f"rms {fit.rms_m * 1000:.1f} mm; needs >= {MIN_FLOOR_SHARE:.0%} and <= {MAX_FLOOR_RMS_M * 1000:.0f} mm)"
            )
        fits.append(fit)
        normals.append(fit.normal)
        ups.append(imu_up_in_camera(imu.quaternion, mount))
    normals_a, ups_a = np.asarray(normals), np.asarray(ups)
    floor_up, imu_up = _unit(normals_a.mean(axis=0)), _unit(ups_a.mean(axis=0))
    for what, vectors, mean in (("floor's normal", normals_a, floor_up), ("IMU's up", ups_a, imu_up)):
        spread = _spread_deg(vectors, mean)
        if spread > MAX_SPREAD_DEG:
            raise CalibrationError(f"the {what} moved by {spread:.1f} deg over the frames (> {MAX_SPREAD_DEG} deg): "
                                   "stand still for the calibration")  # fmt: skip
    residual = float(np.degrees(np.arccos(np.clip(floor_up @ imu_up, -1.0, 1.0))))
    if residual > MAX_CORRECTION_DEG:
        raise CalibrationError(f"the floor and the IMU disagree by {residual:.1f} deg (> {MAX_CORRECTION_DEG}): "
                               "check the mount rotation in the config, or that the floor is level")  # fmt: skip
    # M_new^T up_imu must be the floor's up: M_new = M @ R(floor_up -> imu_up).
    correction = rotation_between(floor_up, imu_up)
    rotvec = rotation_vector(correction)
    return MountCalibration(
        camera_to_imu=mount @ correction, residual_deg=residual,
        pitch_deg=float(np.degrees(rotvec[0])), roll_deg=float(np.degrees(rotvec[2])),
        floor_rms_m=float(np.mean([f.rms_m for f in fits])),
        camera_height_m=float(np.mean([f.height_m for f in fits])), frames=len(pairs),
    )  # fmt: skip


def rotation_vector(r: np.ndarray) -> np.ndarray:
    """The axis times the angle (radians) of rotation matrix `r`."""
    angle = math.acos(float(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)))
    if angle < 1e-12:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(angle))
    return axis * angle
