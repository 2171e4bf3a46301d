"""Stages 2 and 3: the side-view slab (eq. 2) and the window's binary image (eq. 3)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efrs_service.perception._stages import window_rows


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


def select_rows(rows: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """rows[keep] for an (N, C) array, contiguous.

    A C-contiguous array is viewed as one opaque item per row: boolean selection then copies
    whole rows at once, several times faster than selecting (N, C) elements.
    """
    if rows.flags.c_contiguous and rows.ndim == 2 and rows.shape[1]:
        items = rows.view(np.dtype((np.void, rows.itemsize * rows.shape[1]))).reshape(-1)
        return items[keep].view(rows.dtype).reshape(-1, rows.shape[1])
    return np.compress(keep, rows, axis=0)


def window_mask(x: np.ndarray, z: np.ndarray, window_m: float) -> tuple[np.ndarray, float, float]:
    """Which points lie in the window, and its corner: the first `window_m` ahead in x, then in z
    from the lowest point of that part. `x` and `z` are non-empty; contiguous is fastest.

    Cropping x before taking z_min matters: far points (a flight of stairs going down, a wall)
    would otherwise set z_min and push the near terrain out of the image.
    """
    x_min = float(x.min())
    near = x < x_min + window_m
    z_min = float(np.min(z, where=near, initial=np.inf))
    inside = np.less(z, z_min + window_m)
    np.logical_and(inside, near, out=inside)
    return inside, x_min, z_min


def crop_window(slab_xz: np.ndarray, window_m: float) -> Window:
    """The window (see `window_mask`) of an (N, 2) slab."""
    if slab_xz.shape[0] == 0:
        return Window(slab_xz, 0.0, 0.0)
    x, z = np.ascontiguousarray(slab_xz[:, 0]), np.ascontiguousarray(slab_xz[:, 1])
    inside, x_min, z_min = window_mask(x, z, window_m)
    return Window(select_rows(slab_xz, inside), x_min, z_min)


def occupancy(x: np.ndarray, z: np.ndarray, x_min: float, z_min: float, pixel_m: float, size: int) -> np.ndarray:
    """uint8 (size, size) occupancy image; row r holds z in [z_min + r*pixel, ...), column c x (eq. 3)."""
    image = np.zeros((size, size), dtype=np.uint8)
    if x.shape[0] == 0:
        return image
    cols = ((x - x_min) / pixel_m).astype(np.intp)
    rows = ((z - z_min) / pixel_m).astype(np.intp)
    flat = rows * size
    flat += cols
    # One test for both axes: an index is inside when it lies in [0, size), i.e. when its
    # unsigned view is below size (a negative index wraps to a huge one).
    inside = np.maximum(cols.view(np.uintp), rows.view(np.uintp)) < size
    if not inside.all():
        flat = flat[inside]
    image.reshape(-1)[flat] = 1
    return image


def binary_image(window: Window, pixel_m: float, size: int) -> np.ndarray:
    """The occupancy image (eq. 3) of a window's points."""
    points = window.points
    return occupancy(points[:, 0], points[:, 1], window.x_min, window.z_min, pixel_m, size)


def window_image(
    columns: np.ndarray, window_m: float, pixel_m: float, size: int
) -> tuple[Window, np.ndarray, float | None]:
    """`crop_window` and `binary_image` of a slab at once, from its finite x and z as the rows of
    a (2, N) float32 array; and the window's farthest x (None for no points).

    Compiled (`_stages.c`): numpy's form needed a dozen whole-slab temporaries for three passes.
    """
    image = np.zeros((size, size), dtype=np.uint8)
    n = columns.shape[1]
    if n == 0:
        return Window(np.zeros((0, 2), dtype=np.float32), 0.0, 0.0), image, None
    rows = np.ascontiguousarray(columns, dtype=np.float32)
    points = np.empty((n, 2), dtype=np.float32)
    k, x_min, z_min, x_far = window_rows(rows[0], rows[1], window_m, pixel_m, image, points)
    return Window(points[:k], x_min, z_min), image, x_far
