"""Stage 6, stair dimensions (eq. 5): the two horizontal lines with most inliers.

A horizontal line is one number, its height z, so "the line with most inliers within d" is the
densest band of width 2d in the sorted z values: an exact sliding-window search finds it in
O(n log n), deterministically, where RANSAC samples candidates at random.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TreadLine:
    z_median: float
    x_max: float
    inliers: int


@dataclass(frozen=True)
class StairEstimate:
    width_m: float
    height_m: float
    lines: tuple[TreadLine, TreadLine]


def densest_band(z_sorted: np.ndarray, d: float) -> tuple[int, int]:
    """Half-open [start, stop) of the most populated run with z within +-d of one height."""
    stops = np.searchsorted(z_sorted, z_sorted + 2.0 * d, side="right")
    counts = stops - np.arange(z_sorted.shape[0])
    start = int(np.argmax(counts))
    return start, int(stops[start])


def horizontal_lines(points_xz: np.ndarray, d: float, count: int) -> list[TreadLine]:
    """Up to `count` lines found greedily as eq. 5 does: best band, remove its inliers, repeat."""
    order = np.argsort(points_xz[:, 1], kind="stable")
    z = points_xz[order, 1]
    x = points_xz[order, 0]
    lines: list[TreadLine] = []
    for _ in range(count):
        if z.shape[0] == 0:
            break
        start, stop = densest_band(z, d)
        band_z = z[start:stop]
        lines.append(TreadLine(float(np.median(band_z)), float(x[start:stop].max()), stop - start))
        # The removed inliers are one contiguous block of the sorted arrays, so what is left stays sorted.
        z = np.concatenate((z[:start], z[stop:]))
        x = np.concatenate((x[:start], x[stop:]))
    return lines


def estimate_stairs(points_xz: np.ndarray, d: float, min_line_points: int) -> StairEstimate | None:
    """Tread width and riser height from the two strongest horizontal lines (eq. 5)."""
    if points_xz.shape[0] < 2 * min_line_points:
        return None
    lines = horizontal_lines(points_xz, d, 2)
    if len(lines) < 2 or lines[1].inliers < min_line_points:
        return None
    first, second = lines
    return StairEstimate(
        width_m=abs(second.x_max - first.x_max),
        height_m=abs(second.z_median - first.z_median),
        lines=(first, second),
    )


def ransac_horizontal_line(
    points_xz: np.ndarray, d: float, iterations: int, rng: np.random.Generator
) -> tuple[float, int]:
    """Reference RANSAC for one horizontal line: sample a point's z, count |z - z_k| <= d."""
    z = points_xz[:, 1]
    best_z, best_count = float("nan"), -1
    for k in rng.integers(0, z.shape[0], size=iterations):
        count = int(np.count_nonzero(np.abs(z - z[k]) <= d))
        if count > best_count:
            best_z, best_count = float(z[k]), count
    return best_z, best_count
