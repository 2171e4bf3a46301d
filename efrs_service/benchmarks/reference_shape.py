"""The unknown answer's window shape in numpy, as it ran before its C form (`perception/_shape.c`).

The tests check the compiled form against it on walks, scenes and random profiles. Do not "fix"
or speed up anything here; it is the yardstick.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np

from efrs_service.perception.unknown import WindowShape

_COLUMN_M = 0.02  # a riser's points fall within one column; a ramp rises < 1 cm across one
_ROW_M = 0.01
_MAX_POINTS = 2000
_MAX_BEYOND_POINTS = 1000
_MIN_COLUMN_POINTS = 3  # fewer points in a column are too few to call its span a face
_NEAR_M = 0.05  # the nearest strip of the window, where the floor under the next step lies
_MIN_LEVEL_COLUMNS = 3
_DROP_COLUMNS = 3  # a fall is a drop within this many filled columns (across hidden ground)
_STEP_M = 0.05  # a height change this large between columns is a step, not noise or a ramp's rise


def window_shape(points_xz: np.ndarray, beyond_xz: np.ndarray | None = None) -> WindowShape:
    """The window's shape, from its (N, 2) x-ahead, z-up points (N >= 1), and the slab's points
    just past its far end (`beyond_xz`), which carry the profile on for the rise-and-fall and
    the level counts: a box's top, or a curb's lower side, runs on past the window where a
    flight shows its next step, and a box's far side drops only there when its top fills the
    window. The face and the floor are the window's own.

    The points go onto a 1 cm (z) by 2 cm (x) occupancy grid, where a column's lowest and highest
    occupied rows cost one argmax each: several times cheaper than per-point scatter reductions.
    """
    points_xz = _thinned(points_xz, _MAX_POINTS)
    x = np.ascontiguousarray(points_xz[:, 0], dtype=np.float32)
    z = np.ascontiguousarray(points_xz[:, 1], dtype=np.float32)
    x0, z0 = float(x.min()), float(z.min())
    window_cols = int((float(x.max()) - x0) * (1.0 / _COLUMN_M)) + 1
    if beyond_xz is not None and beyond_xz.shape[0]:
        beyond_xz = _thinned(beyond_xz, _MAX_BEYOND_POINTS)
        x = np.concatenate((x, beyond_xz[:, 0].astype(np.float32)))
        z = np.concatenate((z, beyond_xz[:, 1].astype(np.float32)))
    z_low = min(z0, float(z.min()))
    columns = ((x - x0) * (1.0 / _COLUMN_M)).astype(np.intp)
    rows = ((z - z_low) * (1.0 / _ROW_M)).astype(np.intp)
    n_cols, n_rows = int(columns.max()) + 1, int(rows.max()) + 1
    grid = np.zeros((n_rows, n_cols), dtype=bool)
    grid.reshape(-1)[rows * n_cols + columns] = True
    counts = np.bincount(columns, minlength=n_cols)
    filled = counts >= _MIN_COLUMN_POINTS
    bottom_row = grid.argmax(axis=0)
    top_row = n_rows - 1 - grid[::-1].argmax(axis=0)
    spans = np.where(filled[:window_cols], (top_row - bottom_row)[:window_cols], 0) * _ROW_M
    # Up stairs seen from below show their lowest surface first: the lowest point of each column
    # never falls below one nearer to the camera. A platform (a box) or a person's legs, with
    # the floor behind them, do.
    lowest = z_low + bottom_row[filled] * _ROW_M
    near = lowest[: max(1, round(_NEAR_M / _COLUMN_M))] if lowest.size else np.array([z0])
    # A column or two of far, noisy range (a few points, all high or one low) is no surface: a
    # running median over 10 cm, narrower than any tread, box or leg, keeps the steps and drops them.
    profile = running_median5(lowest)
    fall = 0.0
    if profile.size > 1:
        # A drop from the last few columns, not from the highest point yet: over two metres a
        # levelling error's tilt lowers a flat landing as far as a box's far side drops.
        risen = np.maximum.accumulate(profile) - profile[0] >= _STEP_M
        recent = profile.copy()
        for lag in range(1, _DROP_COLUMNS + 1):
            recent[lag:] = np.maximum(recent[lag:], profile[:-lag])
        drops = (recent - profile)[risen]
        fall = float(drops.max()) if drops.size else 0.0
    levels, single = _levels(profile, np.flatnonzero(filled) * _COLUMN_M)
    return WindowShape(float(points_xz[:, 0].max()) - x0, float(spans.max()), float(-near.mean()), fall, single,
                       levels)  # fmt: skip


def running_median5(values: np.ndarray) -> np.ndarray:
    """The median of each value and its two neighbours either side (the ends repeated), by the
    min/max network med3(e, max(min(a, b), min(c, d)), min(max(a, b), max(c, d))): a few array
    operations where a sort per window costs tens of microseconds."""
    if values.size < 5:
        return values
    v = np.concatenate((values[:1], values[:1], values, values[-1:], values[-1:]))
    a, b, c, d, e = v[:-4], v[1:-3], v[3:-1], v[4:], v[2:-2]
    low = np.maximum(np.minimum(a, b), np.minimum(c, d))
    high = np.minimum(np.maximum(a, b), np.maximum(c, d))
    return np.maximum(np.minimum(low, high), np.minimum(np.maximum(low, high), e))


def _thinned(points_xz: np.ndarray, most: int) -> np.ndarray:
    # Near the camera a window holds several times the points a 2 cm column needs: an even
    # stride over the raster order thins them uniformly.
    return points_xz[:: -(-points_xz.shape[0] // most)] if points_xz.shape[0] > most else points_xz


def _levels(lowest: np.ndarray, column_x: np.ndarray) -> tuple[int, float]:
    """The levels of the profile of the columns' lowest points, in x order: runs of columns
    joined by less than a step, found from neighbour to neighbour, so that a levelling error's
    tilt over two metres does not merge them. Returns how many levels the longest run of steps
    one way climbs or descends (a flight shows three or more, a box's top between two floors
    two), and, if the profile is exactly two levels (a curb, up or down), how far the far one
    runs (else 0)."""
    if lowest.size < 2:
        return int(lowest.size), 0.0
    cuts = np.flatnonzero(np.abs(np.diff(lowest)) >= _STEP_M) + 1
    bounds = np.concatenate(([0], cuts, [lowest.size])).tolist()
    runs: list[list[int]] = []
    for start, end in pairwise(bounds):
        if end - start < _MIN_LEVEL_COLUMNS:
            continue  # a level is a surface only if several columns share it: a stray point makes no tread
        if runs and abs(lowest[start] - lowest[runs[-1][1] - 1]) < _STEP_M:
            runs[-1][1] = end  # one surface, split by a stray column
        else:
            runs.append([start, end])
    if len(runs) < 2:
        return len(runs), 0.0
    ups = [bool(lowest[b[0]] > lowest[a[1] - 1]) for a, b in pairwise(runs)]
    longest = chain = 1
    for before, after in pairwise(ups):
        chain = chain + 1 if before == after else 1
        longest = max(longest, chain)
    single = float(column_x[-1] - column_x[runs[1][0]]) if len(runs) == 2 else 0.0
    return longest + 1, single
