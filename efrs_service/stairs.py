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
    n = points_xz.shape[0]
    if n == 0:
        return []
    x = points_xz[:, 0]
    z = points_xz[:, 1]
    step = 2.0 * d / rows_per_band
    z_rows = ((z - z.min()) / step).astype(np.intp)
    x_cols = ((x - x.min()) / column_m).astype(np.intp)
    occupied = np.zeros((int(z_rows.max()) + rows_per_band + 1, int(x_cols.max()) + 1), dtype=np.int32)
    occupied[z_rows, x_cols] = 1
    alive = np.ones(n, dtype=bool)
    lines: list[TreadLine] = []
    for _ in range(count):
        cumulative = np.cumsum(occupied, axis=0)
        in_band = cumulative[rows_per_band:] - cumulative[:-rows_per_band]
        in_band = np.vstack((cumulative[rows_per_band - 1 : rows_per_band], in_band))
        scores = np.count_nonzero(in_band, axis=1)
        start = int(np.argmax(scores))
        if scores[start] == 0:
            break
        members = alive & (z_rows >= start) & (z_rows < start + rows_per_band)
        # The band is as tall as the noise allows; the tread's own height is where its columns
        # crowd within half of it, and the median is taken within +-d of there.
        half = rows_per_band // 2
        core_scores = [
            np.count_nonzero(occupied[start + k : start + k + half].any(axis=0)) for k in range(rows_per_band - half + 1)
        ]
        core = start + int(np.argmax(core_scores))
        centre = z.min() + (core + 0.5 * half) * step
        around = alive & (np.abs(z - centre) <= d)
        band_z, band_cols = z[around], x_cols[around]
        # Median with each column weighted once, so a riser's dense column does not pull it.
        weights = 1.0 / np.bincount(band_cols)[band_cols]
        order = np.argsort(band_z)
        cumulative_w = np.cumsum(weights[order])
        z_median = float(band_z[order][np.searchsorted(cumulative_w, 0.5 * cumulative_w[-1])])
        band_x = x[members]
        lines.append(TreadLine(z_median, float(band_x.max()), int(members.sum()), float(band_x.min()), int(scores[start])))
        alive &= ~members
        # A tread thicker than the band (noise, a slight tilt) would be found again just above
        # or below: clear a band's height on either side too. Risers are far taller than that.
        occupied[max(0, start - rows_per_band) : start + 2 * rows_per_band] = 0
    return lines


def paper_stairs(points_xz: np.ndarray, d: float) -> StairEstimate | None:
    """Eq. 5 exactly: the two strongest lines, whatever they are; kept as the reference."""
    lines = horizontal_lines(points_xz, d, 2)
    if len(lines) < 2:
        return None
    first, second = lines
    return StairEstimate(abs(second.x_max - first.x_max), abs(second.z_median - first.z_median), (first, second))


def tread_end_in_view(line: TreadLine, points_xz: np.ndarray, d: float, margin_m: float) -> bool:
    """True when the line visibly ends at a riser going up or a drop to a lower tread.

    Otherwise its x_max is where the field of view or the window cut it, which says nothing
    about the tread.
    """
    x, z = points_xz[:, 0], points_xz[:, 1]
    riser_up = (x >= line.x_max - margin_m) & (z > line.z_median + d)
    drop_down = (x > line.x_max) & (z < line.z_median - d)
    return bool(np.any(riser_up | drop_down))


def estimate_stairs(
    points_xz: np.ndarray,
    d: float,
    min_line_points: int,
    max_lines: int = 4,
    min_riser_m: float = 0.05,
    min_tread_m: float = 0.08,
    edge_margin_m: float = 0.03,
    column_m: float = 0.01,
) -> StairEstimate | None:
    """Tread width and riser height from horizontal lines found as eq. 5 finds them.

    Eq. 5 takes the two strongest lines; when they are not neighbours (ground and the second
    tread) their height difference is two risers, and when one was cut by the field of view its
    x_max is not a tread's end. So up to `max_lines` lines are found the same way, and the
    strongest pair of neighbouring lines decides: height always, width only when both lines
    visibly end (otherwise width is None: unknown, not guessed). A band of points with almost no
    extent in x is a slice of a riser, not a tread, and is ignored.
    """
    lines = [
        line
        for line in tread_lines(points_xz, d, max_lines, column_m)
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
        if all(tread_end_in_view(line, points_xz, d, edge_margin_m) for line in pair)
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
