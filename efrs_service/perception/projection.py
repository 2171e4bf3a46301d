"""Stages 2 and 3: the side-view slab (eq. 2) and the window's binary image (eq. 3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def side_view_slab(points_ground: np.ndarray, half_width_m: float) -> np.ndarray:
    """(N, 3) ground points -> (M, 2) (x, z) of those within |y| < half_width (eq. 2)."""
    keep = np.abs(points_ground[:, 1]) < half_width_m
    return np.ascontiguousarray(points_ground[keep][:, (0, 2)])


@dataclass(frozen=True)
class Window:
    """The 2D points of the square window ahead and the corner it is measured from."""

    points: np.ndarray  # (K, 2) x, z
    x_min: float
    z_min: float


def crop_window(slab_xz: np.ndarray, window_m: float) -> Window:
    """The first `window_m` ahead in x, then in z from the lowest point of that part.

    Cropping x before taking z_min matters: far points (a flight of stairs going down, a wall)
    would otherwise set z_min and push the near terrain out of the image.
    """
    if slab_xz.shape[0] == 0:
        return Window(slab_xz, 0.0, 0.0)
    x = slab_xz[:, 0]
    x_min = float(x.min())
    # np.compress: boolean row selection of an (N, 2) array is several times faster than [].
    near = np.compress(x < x_min + window_m, slab_xz, axis=0)
    z_min = float(near[:, 1].min())
    inside = np.compress(near[:, 1] < z_min + window_m, near, axis=0)
    return Window(inside, x_min, z_min)


def binary_image(window: Window, pixel_m: float, size: int) -> np.ndarray:
    """uint8 (size, size) occupancy image; row r holds z in [z_min + r*pixel, ...), column c x (eq. 3)."""
    image = np.zeros((size, size), dtype=np.uint8)
    if window.points.shape[0] == 0:
        return image
    cols = ((window.points[:, 0] - window.x_min) / pixel_m).astype(np.intp)
    rows = ((window.points[:, 1] - window.z_min) / pixel_m).astype(np.intp)
    inside = (cols >= 0) & (cols < size) & (rows >= 0) & (rows < size)
    image[rows[inside], cols[inside]] = 1
    return image
