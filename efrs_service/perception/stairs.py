"""Stage 6, stair dimensions (eq. 5): the two horizontal lines with most support.

A horizontal line is one number, its height z, so "the line with most inliers within d" is the
best band of height 2d: an exact search over every band start on a fine z grid finds it
deterministically, where the paper's RANSAC samples candidates at random.

The stage runs compiled (`_stairs.c`, issue 13: <= 0.1 ms a frame); its numpy form, with the
reasons for each rule beside the code, is frozen in `efrs_service/benchmarks/reference_stairs.py`
as the tests' oracle. In short:

- A band's support is its occupied 1 cm columns, not its points: a ToF camera samples a riser
  it faces ten times more densely than a tread it sees at a grazing angle.
- Up to `max_lines` bands are found greedily; the strongest pair of neighbouring lines gives the
  height, and the width only when both treads visibly end (a riser going up, a drop beyond).
  A band that is a slice of a riser face (most of its columns go on below it) is no tread; the
  tread underfoot cut short by the view's near edge counts when nothing lies below it.
- Riser height is the perpendicular distance between the tread planes, fitted to the range
  along each point's ray (a ToF camera's error lies along the ray); points not seen from the
  origin (the paper's database) use a least-squares fit over the treads' columns instead.
- With one tread, a riser face rising from its end to a visible nosing gives the height alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efrs_service.perception import _stairs


@dataclass(frozen=True)
class TreadLine:
    z_median: float
    x_max: float
    inliers: int
    x_min: float = float("nan")
    columns: int = 0  # distinct x cells the line's inliers occupy


@dataclass(frozen=True)
class StairEstimate:
    width_m: float | None  # None when a tread's far edge is not in view
    height_m: float
    lines: tuple[TreadLine, TreadLine]


def _xz(points_xz: np.ndarray, function: str) -> np.ndarray:
    points = np.asarray(points_xz)
    if points.ndim != 2 or points.shape[1] != 2 or points.dtype not in (np.float32, np.float64):
        raise ValueError(f"{function}: points must be an (N, 2) float32 or float64 array of x, z, got shape "
                         f"{points.shape} {points.dtype}")  # fmt: skip
    return points


def tread_lines(
    points_xz: np.ndarray, d: float, count: int, column_m: float = 0.01, rows_per_band: int = 8
) -> list[TreadLine]:
    """Eq. 5's greedy line search: up to `count` lines, strongest first, each band's support
    counted in occupied x cells of `column_m`, every band start on a z grid of 2d / rows_per_band."""
    points = _xz(points_xz, "tread_lines")
    return [TreadLine(*line) for line in _stairs.tread_lines(points[:, 0], points[:, 1], d, count, column_m,
                                                             rows_per_band)]  # fmt: skip


def estimate_stairs(
    points_xz: np.ndarray,
    d: float,
    min_line_points: int,
    max_lines: int = 3,
    min_riser_m: float = 0.05,
    min_tread_m: float = 0.08,
    edge_margin_m: float = 0.03,
    column_m: float = 0.01,
    max_points: int = 4000,
    camera_at_origin: bool = True,
    min_cut_tread_m: float = 0.04,
) -> StairEstimate | None:
    """Tread width and riser height from horizontal lines found as eq. 5 finds them; None when no
    pair of treads (or tread and riser face) is in view. Width None: a tread's end is not in view,
    so it is unknown, not guessed.

    More than `max_points` points are thinned by an even stride over their order. Points not seen
    from the origin (the paper's database): `camera_at_origin=False`.
    """
    points = _xz(points_xz, "estimate_stairs")
    found = _stairs.estimate(points[:, 0], points[:, 1], d, min_line_points, max_lines, min_riser_m, min_tread_m,
                             edge_margin_m, column_m, max_points, camera_at_origin, min_cut_tread_m)  # fmt: skip
    if found is None:
        return None
    width, height, low, high = found
    return StairEstimate(width_m=width, height_m=height, lines=(TreadLine(*low), TreadLine(*high)))
