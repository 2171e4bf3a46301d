"""Stage 1, ground alignment (eq. 1): camera points into a gravity-levelled ground frame.

Only gravity is trusted: the IMU's heading comes from the magnetometer and says nothing about
where the wearer walks. The ground frame therefore has z up, x along the camera's optical axis
projected onto the horizontal plane, and y to the left; the origin stays at the camera.
"""

from __future__ import annotations

import numpy as np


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


def ground_rotation(imu_quaternion: tuple[float, float, float, float], camera_to_imu: np.ndarray) -> np.ndarray:
    """Ground <- camera rotation from the IMU's orientation (sensor -> ENU) and the mount.

    The yaw is removed by rotating ENU about its vertical so that the optical axis has no
    sideways component; roll and pitch, which gravity observes, are kept.
    """
    r_enu_cam = quaternion_to_matrix(imu_quaternion) @ np.asarray(camera_to_imu, dtype=np.float64)
    forward = r_enu_cam[:, 2]
    if np.hypot(forward[0], forward[1]) < 1e-3:
        # Looking straight down: the camera's "up" (-y) is then the best forward direction.
        forward = -r_enu_cam[:, 1]
    heading = np.arctan2(forward[1], forward[0])
    c, s = np.cos(heading), np.sin(heading)
    r_ground_enu = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return r_ground_enu @ r_enu_cam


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


def flying_pixels(depth: np.ndarray, index: np.ndarray, width: int, jump: float) -> np.ndarray:
    """Which of the pixels `index` (into the flattened H x W image) are mixed depth at an edge.

    A ToF pixel that straddles a depth edge reports a depth between the two surfaces, so it
    differs from both neighbours along one image axis; a pixel on a real surface differs from
    at most one (at an edge) or from neither. `jump` is the difference that counts, as a
    fraction of the pixel's depth; invalid neighbours (depth 0) count as no evidence.
    """
    n = depth.size
    centre = depth[index]
    limit = jump * np.abs(centre)
    column = index % width

    def differs(neighbour_index: np.ndarray) -> np.ndarray:
        # Invalid pixels carry xyz = 0 (the DepthFrame contract): depth 0 is no evidence.
        neighbour = depth[neighbour_index]
        return (np.abs(neighbour - centre) > limit) & (neighbour != 0)

    horizontal = differs(np.maximum(index - 1, 0)) & differs(np.minimum(index + 1, n - 1))
    horizontal &= (column > 0) & (column < width - 1)
    vertical = differs(np.maximum(index - width, 0)) & differs(np.minimum(index + width, n - 1))
    vertical &= (index >= width) & (index < n - width)
    return horizontal | vertical


def ground_slab(
    frame_points: np.ndarray,
    confidence: np.ndarray,
    rotation: np.ndarray,
    half_width_m: float,
    max_range_m: float,
    flying_pixel_jump: float = 0.0,
) -> tuple[np.ndarray, int]:
    """Stages 1 and 2 fused: (M, 2) ground (x, z) of the slab, and how many pixels measured anything.

    The slab test needs only the ground y of each point, so the full rotation is applied to the
    few slab points only. NaN coordinates fail every comparison and drop out on their own.
    Mixed-depth pixels (see `flying_pixels`) are dropped when `flying_pixel_jump` > 0.
    """
    flat = frame_points.reshape(-1, 3)
    flat_confidence = confidence.reshape(-1)
    y = flat @ rotation[1].astype(np.float32)
    measured = (flat_confidence > 0) & np.isfinite(y)
    index = np.flatnonzero(measured & (np.abs(y) < half_width_m))
    if flying_pixel_jump > 0.0 and index.size:
        index = index[~flying_pixels(flat[:, 2], index, confidence.shape[1], flying_pixel_jump)]
    # np.take / np.compress: row selection on (N, 3) arrays is several times faster than [] here.
    selected = np.take(flat, index, axis=0)
    range_sq = np.einsum("ij,ij->i", selected, selected)
    selected = np.compress((range_sq <= max_range_m * max_range_m) & (range_sq > 0.0), selected, axis=0)
    xz = selected @ rotation[(0, 2), :].T.astype(np.float32)
    return np.ascontiguousarray(xz), int(np.count_nonzero(measured))
