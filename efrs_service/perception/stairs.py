"""Stage 6, stair dimensions (eq. 5): the two horizontal lines with most inliers.

A horizontal line is one number, its height z, so "the line with most inliers within d" is the
densest band of width 2d in the sorted z values: an exact sliding-window search finds it in
O(n log n), deterministically, where RANSAC samples candidates at random.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TreadLine:
    z_median: float
    x_max: float
    inliers: int
    x_min: float = float("nan")
    columns: int = 0  # distinct x cells the line's inliers occupy

    @property
    def extent_m(self) -> float:
        return self.x_max - self.x_min


@dataclass(frozen=True)
class StairEstimate:
    width_m: float | None  # None when a tread's far edge is not in view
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
        band_x = x[start:stop]
        lines.append(
            TreadLine(float(np.median(z[start:stop])), float(band_x.max()), stop - start, float(band_x.min()))
        )
        # The removed inliers are one contiguous block of the sorted arrays, so what is left stays sorted.
        z = np.concatenate((z[:start], z[stop:]))
        x = np.concatenate((x[:start], x[stop:]))
    return lines


class _Grid:
    """The window's points on a z-row by x-column occupancy grid (no sorting of the points).

    Rows are 2d / rows_per_band tall, columns `column_m` wide. Per row it keeps the farthest
    occupied column, with running maxima from below and from above for the tread-end tests.
    """

    def __init__(self, points_xz: np.ndarray, d: float, column_m: float, rows_per_band: int) -> None:
        # Contiguous copies: every later pass over x or z runs several times faster.
        self.x = np.ascontiguousarray(points_xz[:, 0])
        self.z = np.ascontiguousarray(points_xz[:, 1])
        self.d = d
        self.rows_per_band = rows_per_band
        self.step = 2.0 * d / rows_per_band
        self.column_m = column_m
        self.z0 = float(self.z.min())
        self.x0 = float(self.x.min())
        self.rows = ((self.z - self.z0) / self.step).astype(np.intp)
        self.cols = ((self.x - self.x0) / column_m).astype(np.intp)
        n_rows = int(self.rows.max()) + rows_per_band + 1
        self.occupied = np.zeros((n_rows, int(self.cols.max()) + 1), dtype=np.int32)
        self.occupied[self.rows, self.cols] = 1
        any_col = self.occupied.any(axis=1)
        last_col = self.occupied.shape[1] - 1 - np.argmax(self.occupied[:, ::-1], axis=1)
        row_max_col = np.where(any_col, last_col, -1)
        self.max_col_up_to = np.maximum.accumulate(row_max_col)
        self.max_col_from = np.maximum.accumulate(row_max_col[::-1])[::-1]

    def row_of(self, z: float) -> int:
        return int(np.floor((z - self.z0) / self.step))

    def col_of(self, x: float) -> int:
        return int(np.floor((x - self.x0) / self.column_m))


def tread_lines(
    points_xz: np.ndarray, d: float, count: int, column_m: float = 0.01, rows_per_band: int = 8
) -> list[TreadLine]:
    """Eq. 5's greedy line search, with a line's support counted in occupied x cells.

    A ToF camera samples a riser it faces ten times more densely than a tread it sees at a
    grazing angle, so counting raw points picks slices of risers. Counting each centimetre of
    x once makes the support the horizontal extent, which is what a tread has and a riser
    lacks. The search stays exact: every band start on a z grid of 2d / rows_per_band is
    scored at once from column-wise cumulative sums.
    """
    if points_xz.shape[0] == 0:
        return []
    return _tread_lines(_Grid(points_xz, d, column_m, rows_per_band), count)


def _count_in_windows(cumulative: np.ndarray, height: int) -> np.ndarray:
    """Occupied columns of every run of `height` rows, indexed by the run's first row.

    `cumulative` is the column-wise running sum with a leading row of zeros.
    """
    return np.count_nonzero(cumulative[height:] - cumulative[:-height], axis=1)


def _weighted_median_z(z: np.ndarray, cols: np.ndarray, lo: float, resolution: float) -> float:
    """Median of z with each x column weighted once, on a `resolution` histogram (no sort)."""
    weights = 1.0 / np.bincount(cols)[cols]
    bins = ((z - lo) / resolution).astype(np.intp)
    cumulative = np.cumsum(np.bincount(bins, weights=weights))
    return lo + (int(np.searchsorted(cumulative, 0.5 * cumulative[-1])) + 0.5) * resolution


def _tread_lines(grid: _Grid, count: int) -> list[TreadLine]:
    k, d = grid.rows_per_band, grid.d
    cumulative = np.zeros((grid.occupied.shape[0] + 1, grid.occupied.shape[1]), dtype=np.int32)
    np.cumsum(grid.occupied, axis=0, out=cumulative[1:])
    scores = _count_in_windows(cumulative, k)
    half = k // 2
    half_scores = _count_in_windows(cumulative, half)
    lines: list[TreadLine] = []
    for _ in range(count):
        start = int(np.argmax(scores))
        if scores[start] <= 0:
            break
        # The band is as tall as the noise allows; the tread's own height is where its columns
        # crowd within half of it, and the median is taken within +-d of there.
        core = start + int(np.argmax(half_scores[start : start + k - half + 1]))
        centre = grid.z0 + (core + 0.5 * half) * grid.step
        members = np.abs(grid.z - centre) <= d
        band_x = grid.x[members]
        z_median = _weighted_median_z(grid.z[members], grid.cols[members], centre - d, d / 40.0)
        lines.append(TreadLine(z_median, float(band_x.max()), int(band_x.size), float(band_x.min()), int(scores[start])))
        # A tread thicker than the band (noise, a slight tilt) would be found again just above
        # or below: bands within a band's height of this one are out. Risers are far taller.
        scores[max(0, start - 2 * k + 1) : start + 2 * k] = -1
    return lines


def tread_end_in_view(line: TreadLine, grid: _Grid, margin_m: float) -> bool:
    """True when the line visibly ends at a riser going up or a drop to a lower tread.

    Otherwise its x_max is where the field of view or the window cut it, which says nothing
    about the tread. Judged on the grid: a riser is something above the line (beyond d) that
    reaches back to the line's end, a drop is something below it that lies beyond the end.
    """
    above = grid.row_of(line.z_median + grid.d) + 1
    below = grid.row_of(line.z_median - grid.d) - 1
    riser_up = above < grid.max_col_from.shape[0] and grid.max_col_from[max(above, 0)] >= grid.col_of(line.x_max - margin_m)
    drop_down = below >= 0 and grid.max_col_up_to[min(below, grid.max_col_up_to.shape[0] - 1)] > grid.col_of(line.x_max)
    return bool(riser_up or drop_down)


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
) -> StairEstimate | None:
    """Tread width and riser height from horizontal lines found as eq. 5 finds them.

    Eq. 5 takes the two strongest lines; when they are not neighbours (ground and the second
    tread) their height difference is two risers, and when one was cut by the field of view its
    x_max is not a tread's end. So up to `max_lines` lines are found the same way, and the
    strongest pair of neighbouring lines decides: height always, width only when both lines
    visibly end (otherwise width is None: unknown, not guessed). A band of points with almost no
    extent in x is a slice of a riser, not a tread, and is ignored.
    """
    if points_xz.shape[0] == 0:
        return None
    if points_xz.shape[0] > max_points:
        # Near the camera a ToF slab holds far more points than centimetre lines need; an
        # even stride over the raster order thins them uniformly and keeps the stage fast.
        points_xz = points_xz[:: -(-points_xz.shape[0] // max_points)]
    grid = _Grid(points_xz, d, column_m, rows_per_band=8)
    lines = [
        line
        for line in _tread_lines(grid, max_lines)
        if line.inliers >= min_line_points and line.columns * column_m >= min_tread_m
    ]
    lines.sort(key=lambda line: line.z_median)
    pairs = [
        (low, high)
        for low, high in itertools.pairwise(lines)
        if high.z_median - low.z_median >= min_riser_m
    ]
    if not pairs:
        return None
    strongest = max(pairs, key=lambda pair: min(pair[0].columns, pair[1].columns))
    closed = [
        pair
        for pair in pairs
        if all(tread_end_in_view(line, grid, edge_margin_m) for line in pair)
    ]
    widest_evidence = max(closed, key=lambda pair: min(pair[0].columns, pair[1].columns)) if closed else None
    width = None
    if widest_evidence is not None:
        low, high = widest_evidence
        width = abs(high.x_max - low.x_max)
    low, high = strongest
    return StairEstimate(width_m=width, height_m=high.z_median - low.z_median, lines=(low, high))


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
