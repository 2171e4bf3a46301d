"""Hand-made geometry for tests: surface points posed in front of a camera with a known IMU quaternion.

The poses are built independently of the simulator's camera model; only its rotation helpers are shared.
"""

from __future__ import annotations

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import DEFAULT_CAMERA_TO_IMU
from efrs_service.simulation import gait

MOUNT = np.array(DEFAULT_CAMERA_TO_IMU)


def rot_x(deg: float) -> np.ndarray:
    return gait.rot_x(np.radians(deg))


def rot_z(deg: float) -> np.ndarray:
    return gait.rot_z(np.radians(deg))


def matrix_to_quaternion(r: np.ndarray) -> tuple[float, float, float, float]:
    w, x, y, z = gait.matrix_to_quaternion(r)
    return (float(w), float(x), float(y), float(z))


def camera_pose(pitch_down_deg: float, roll_deg: float = 0.0, heading_deg: float = 0.0) -> np.ndarray:
    """ENU <- camera rotation for a camera looking along `heading` (from east, counter-clockwise)."""
    # Level camera looking east: optical axis = +E, right = -N, down = -U.
    level = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    # Pitch down is a rotation about the camera's right axis; roll about its optical axis.
    return rot_z(heading_deg) @ level @ rot_x(-pitch_down_deg) @ rot_z(roll_deg)


def surface_profile(kind: str, **geometry: float) -> np.ndarray:
    """(N, 3) points in a walker frame (s forward, lateral, up) starting 0.1 m ahead, 2 mm grid."""
    s = np.arange(0.05, 3.0, 0.004)
    lateral = np.arange(-0.3, 0.3, 0.01)
    ss, ll = np.meshgrid(s, lateral)
    ss, ll = ss.ravel(), ll.ravel()
    if kind == "ramp":
        start = geometry.get("start", 0.3)
        up = np.where(ss > start, (ss - start) * np.tan(np.radians(geometry["slope_deg"])), 0.0)
        pts = [np.column_stack((ss, ll, up))]
    elif kind == "stairs":
        tread, riser, start = geometry["tread"], geometry["riser"], geometry.get("start", 0.3)
        sign = 1.0 if riser > 0 else -1.0
        step = np.floor(np.maximum(ss - start, -1e-9) / tread + 1.0) * (ss > start)
        pts = [np.column_stack((ss, ll, step * riser))]
        if sign > 0:  # risers face the walker only going up
            for k in range(8):
                z = np.arange(k * riser + 0.004, (k + 1) * riser, 0.004)
                zz, lz = np.meshgrid(z, lateral)
                pts.append(np.column_stack((np.full(zz.size, start + k * tread), lz.ravel(), zz.ravel())))
    else:
        pts = [np.column_stack((ss, ll, np.zeros_like(ss)))]
    return np.vstack(pts)


def pose_scene(
    walker_points: np.ndarray,
    pitch_down_deg: float,
    roll_deg: float = 0.0,
    heading_deg: float = 0.0,
    height_m: float = 0.5,
    width: int = 224,
) -> tuple[DepthFrame, ImuSample]:
    """Camera-frame frame (points visible in a 62 x 45 degree field of view) and its IMU sample."""
    r_enu_walker = rot_z(heading_deg)
    world = walker_points @ r_enu_walker.T - np.array([0.0, 0.0, height_m])
    r_enu_cam = camera_pose(pitch_down_deg, roll_deg, heading_deg)
    cam = world @ r_enu_cam  # rows: R_cam_enu @ p
    in_view = (cam[:, 2] > 0.05) & (np.abs(cam[:, 0]) < cam[:, 2] * np.tan(np.radians(31))) & (
        np.abs(cam[:, 1]) < cam[:, 2] * np.tan(np.radians(22.5))
    )
    cam = cam[in_view]
    n_rows = int(np.ceil(cam.shape[0] / width))
    points = np.zeros((n_rows * width, 3), dtype=np.float32)
    points[: cam.shape[0]] = cam
    confidence = np.zeros(n_rows * width, dtype=np.uint8)
    confidence[: cam.shape[0]] = 200
    frame = DepthFrame(0, 0, points.reshape(n_rows, width, 3), confidence.reshape(n_rows, width))
    r_enu_imu = r_enu_cam @ MOUNT.T
    return frame, ImuSample(0, 0, matrix_to_quaternion(r_enu_imu))
