"""Stage 1, ground alignment (eq. 1): camera points into a gravity-levelled ground frame.

Only gravity is trusted: the IMU's heading comes from the magnetometer and says nothing about
where the wearer walks. The ground frame therefore has z up, x along the camera's optical axis
projected onto the horizontal plane, and y to the left; the origin stays at the camera.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from efrs_service.perception._stages import slab_rows


class OrientationError(ValueError):
    """An orientation that cannot define a ground frame (zero or non-finite quaternion)."""


def quaternion_to_matrix(q: tuple[float, float, float, float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion; normalises it, rejects a zero or NaN one."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise OrientationError(f"quaternion must be 4 finite numbers (w, x, y, z), got {q.tolist()}")
    norm = float(np.linalg.norm(q))
    if norm < 1e-6:
        raise OrientationError(f"quaternion has zero norm: {q.tolist()}")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _axes(camera_to_imu: np.ndarray | tuple) -> list[list[float]]:
    """The mount's columns (the camera's axes in the IMU frame) as plain floats."""
    return np.asarray(camera_to_imu, dtype=np.float64).T.tolist()


# The configured mount is a tuple of tuples: converted once, not on every frame.
_mount_axes = functools.lru_cache(maxsize=8)(_axes)


def ground_rotation(imu_quaternion: tuple[float, float, float, float], camera_to_imu: np.ndarray) -> np.ndarray:
    """Ground <- camera rotation from the IMU's orientation (sensor -> ENU) and the mount.

    The yaw is removed by rotating ENU about its vertical so that the optical axis has no
    sideways component; roll and pitch, which gravity observes, are kept.
    """
    try:
        w, x, y, z = map(float, imu_quaternion)
    except (TypeError, ValueError):
        w = x = y = z = math.nan
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not norm >= 1e-6 or not math.isfinite(norm):
        quaternion_to_matrix(imu_quaternion)  # raises the OrientationError that says why
    # Plain floats, written out: for 3 x 3 matrices numpy's per-call cost (and even Python's
    # loops) would be most of the time of this stage.
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    a0, a1, a2 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    b0, b1, b2 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    c0, c1, c2 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    mount = _mount_axes(camera_to_imu) if isinstance(camera_to_imu, tuple) else _axes(camera_to_imu)
    (m00, m10, m20), (m01, m11, m21), (m02, m12, m22) = mount
    # ENU <- camera = ENU <- IMU (the quaternion's matrix, rows a, b, c) times the mount.
    r00, r01, r02 = a0 * m00 + a1 * m10 + a2 * m20, a0 * m01 + a1 * m11 + a2 * m21, a0 * m02 + a1 * m12 + a2 * m22
    r10, r11, r12 = b0 * m00 + b1 * m10 + b2 * m20, b0 * m01 + b1 * m11 + b2 * m21, b0 * m02 + b1 * m12 + b2 * m22
    r20, r21, r22 = c0 * m00 + c1 * m10 + c2 * m20, c0 * m01 + c1 * m11 + c2 * m21, c0 * m02 + c1 * m12 + c2 * m22
    forward_x, forward_y = r02, r12
    if math.hypot(forward_x, forward_y) < 1e-3:
        # Looking straight down: the camera's "up" (-y) is then the best forward direction.
        forward_x, forward_y = -r01, -r11
    heading = math.atan2(forward_y, forward_x)
    c, s = math.cos(heading), math.sin(heading)
    return np.array(
        [
            [c * r00 + s * r10, c * r01 + s * r11, c * r02 + s * r12],
            [c * r10 - s * r00, c * r11 - s * r01, c * r12 - s * r02],
            [r20, r21, r22],
        ]
    )


def valid_points(points: np.ndarray, confidence: np.ndarray, max_range_m: float) -> np.ndarray:
    """The (N, 3) camera-frame points that carry a measurement: confident, finite, in range."""
    flat = points.reshape(-1, 3)
    mask = confidence.reshape(-1) > 0
    selected = flat[mask]
    # NaN/inf compare False, so one comparison both drops them and applies the range limit.
    range_sq = np.einsum("ij,ij->i", selected, selected)
    keep = (range_sq <= max_range_m * max_range_m) & (range_sq > 0.0)
    return selected[keep]


def to_ground(points_cam: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(N, 3) camera points -> (N, 3) ground-frame points, float32."""
    return (points_cam @ rotation.T.astype(np.float32)).astype(np.float32, copy=False)


class SlabScratch:
    """The full-frame array stage 1 needs (its pass's output, room for every pixel), kept by a
    caller that processes frame after frame so that none is allocated per frame. Grown when a
    frame needs more; one caller thread only."""

    def __init__(self) -> None:
        self._buffers: dict[str, np.ndarray] = {}

    def take(self, name: str, n: int, dtype: type) -> np.ndarray:
        """A flat, contiguous array of `n` items of buffer `name`, grown (never shrunk) as needed."""
        buffer = self._buffers.get(name)
        if buffer is None or buffer.shape[0] < n or buffer.dtype != dtype:
            buffer = self._buffers[name] = np.empty(max(n, 1), dtype=dtype)
        return buffer[:n]


def slab_columns(
    frame_points: np.ndarray,
    confidence: np.ndarray,
    rotation: np.ndarray,
    half_width_m: float,
    max_range_m: float,
    flying_pixel_jump: float = 0.0,
    scratch: SlabScratch | None = None,
) -> tuple[np.ndarray, int]:
    """`ground_slab` as a (2, M) float32 array, ground x in row 0 and ground z in row 1, and the
    measured count. With `scratch`, the one full-frame buffer (the pass's output) is its.

    One compiled pass over the frame (`_stages.c`): for each confident pixel the ground y (the only
    row of the rotation the slab test needs), the slab, flying-pixel and range tests, then x and z.
    """
    h, w = confidence.shape
    if h * w == 0:
        return np.zeros((2, 0), dtype=np.float32), 0
    points = np.ascontiguousarray(frame_points, dtype=np.float32)
    if confidence.dtype == np.bool_:
        confidence = confidence.view(np.uint8)
    elif confidence.dtype != np.uint8:
        confidence = (confidence != 0).view(np.uint8)  # not the DepthFrame contract, but clear enough
    r = np.ascontiguousarray(rotation, dtype=np.float32)
    out = scratch.take("slab", 2 * h * w, np.float32) if scratch is not None else np.empty(2 * h * w, np.float32)
    n, measured = slab_rows(points, np.ascontiguousarray(confidence), r, half_width_m, max_range_m,
                            flying_pixel_jump, out)  # fmt: skip
    columns = np.empty((2, n), dtype=np.float32)
    columns[0] = out[:n]
    columns[1] = out[h * w : h * w + n]
    return columns, measured


def interleave(columns: np.ndarray) -> np.ndarray:
    """A (2, N) array of x and z rows -> the (N, 2) array of (x, z) rows."""
    rows = np.empty((columns.shape[1], 2), dtype=columns.dtype)
    rows[:, 0] = columns[0]
    rows[:, 1] = columns[1]
    return rows


def ground_slab(
    frame_points: np.ndarray,
    confidence: np.ndarray,
    rotation: np.ndarray,
    half_width_m: float,
    max_range_m: float,
    flying_pixel_jump: float = 0.0,
) -> tuple[np.ndarray, int]:
    """Stages 1 and 2 fused: (M, 2) ground (x, z) of the slab, and how many pixels measured anything.

    A pixel is in the slab when it is confident, its ground |y| < half_width, it is no mixed-depth
    pixel (see `benchmarks.reference.flying_pixels`; only when `flying_pixel_jump` > 0) and
    0 < |p| <= max_range.
    NaN coordinates fail every comparison and drop out on their own.
    """
    columns, measured = slab_columns(frame_points, confidence, rotation, half_width_m, max_range_m, flying_pixel_jump)
    return interleave(columns), measured
