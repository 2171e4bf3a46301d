"""The change-point edge search in numpy, as it ran before its C form (`perception/_edges.c`).

The tests check the compiled search against it point for point, and `efrs bench --only pipeline`
reports the speed-up over it. Do not "fix" or speed up anything here; it is the yardstick.
"""

from __future__ import annotations

import itertools
import math
import statistics

import numpy as np

from efrs_service.benchmarks.reference_shape import running_median5
from efrs_service.perception import change_point as c
from efrs_service.perception.change_point import Edge, EdgeKind, Profile


def _line(n: float, sx: float, sz: float, sxx: float, sxz: float, szz: float) -> tuple[float, float]:
    """Slope and residual sum of squares of the least-squares line z = a + b x from its moments."""
    if n < 3:
        return 0.0, 0.0
    vxx = sxx - sx * sx / n
    vxz = sxz - sx * sz / n
    vzz = szz - sz * sz / n
    if vxx <= 1e-12:
        return 0.0, max(vzz, 0.0)
    b = vxz / vxx
    return b, max(vzz - b * vxz, 0.0)


def _break_in_run(moments: np.ndarray, col_x: np.ndarray, lo: int, hi: int, near_side_m: float) -> Edge | None:
    """The best split of columns [lo, hi) into two lines, if two fit much better than one."""
    m = moments[lo:hi]
    n_side = max(2, round(c.MIN_SIDE_M / c.COLUMN_M))
    if hi - lo < 2 * n_side:
        return None
    cum = np.cumsum(m, axis=0)
    total = cum[-1]
    splits = np.arange(n_side, hi - lo - n_side + 1)
    left = cum[splits - 1]
    right = total - left
    # A split must leave both sides real extent, not a few columns separated by a gap.
    span_ok = (col_x[lo + splits - 1] - col_x[lo] >= near_side_m - c.COLUMN_M) & (
        col_x[hi - 1] - col_x[lo + splits] >= c.MIN_SIDE_M - c.COLUMN_M
    )
    if not span_ok.any():
        return None

    def fit(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, sx, sz, sxx, sxz, szz = s.T
        n = np.maximum(n, 1.0)
        vxx = np.maximum(sxx - sx * sx / n, 1e-12)
        vxz = sxz - sx * sz / n
        b = vxz / vxx
        a = (sz - b * sx) / n
        return a, b, np.maximum(szz - sz * sz / n - b * vxz, 0.0)

    a1, b1, r1 = fit(left)
    a2, b2, r2 = fit(right)
    two = np.where(span_ok, r1 + r2, np.inf)
    k = int(np.argmin(two))
    _, r_one = _line(*total)
    n_points = float(total[0])
    dof = max(n_points - 4.0, 1.0)
    f = (r_one - two[k]) / max(two[k] / dof, 1e-12)
    before, after = math.degrees(math.atan(b1[k])), math.degrees(math.atan(b2[k]))
    if f < c.BREAK_F or abs(after - before) < c.MIN_BREAK_DEG:
        return None
    # Where the two lines meet, if they do near the split; else the split itself.
    x_split = 0.5 * (col_x[lo + splits[k] - 1] + col_x[lo + splits[k]])
    gap = (a2[k] + b2[k] * x_split) - (a1[k] + b1[k] * x_split)
    if abs(gap) > c.MAX_BREAK_GAP_M:
        return None
    x_meet = (a1[k] - a2[k]) / (b2[k] - b1[k]) if b2[k] != b1[k] else x_split
    if abs(x_meet - x_split) > 2 * c.COLUMN_M * 5:
        x_meet = x_split
    return Edge(float(x_meet), EdgeKind.BREAK, before, after)


def _riser_x(x: np.ndarray, z: np.ndarray, x_guess: float, z_low: float, z_high: float) -> float:
    """An up step's riser: the median x of its face's middle half. Range noise moves a face's
    points along their rays, mostly in x and both ways alike; the columns' lowest points put
    the step late by the noise's reach (up to ~8 cm at 2 m), a face point pushed on."""
    quarter = 0.25 * (z_high - z_low)
    face = (z > z_low + quarter) & (z < z_high - quarter) & (np.abs(x - x_guess) < c.RISER_SEARCH_M)
    on_face = x[face]
    return statistics.median(on_face.tolist()) if on_face.size >= c.MIN_FACE_POINTS else x_guess


def _nosing_x(x: np.ndarray, z: np.ndarray, x_guess: float, z_mid: float) -> float:
    """A down step's nosing, whose riser is hidden: where the upper level's points, at the density
    measured inside it, would run out, so the noise's spread past the nosing cancels the points
    it took from before it. The last filled column lies late by that spread."""
    lo, hi = x_guess - c.REFINE_FAR_M, x_guess - c.REFINE_NEAR_M
    upper = z > z_mid
    inner = upper & (x >= lo) & (x < hi)
    if int(inner.sum()) < c.MIN_FACE_POINTS:
        return x_guess
    top = float(np.median(z[inner]))
    surface = upper & (z > top - c.TOP_BAND_M)
    density = float((surface & (x >= lo) & (x < hi)).sum()) / (hi - lo)
    after = float((surface & (x >= hi) & (x < x_guess + c.REFINE_FAR_M)).sum())
    return float(min(hi + after / density, x_guess + c.COLUMN_M)) if density > 0 else x_guess


def find_edges_in_rows(x_all: np.ndarray, z_all: np.ndarray, x_from: float, x_to: float) -> Profile | None:
    """`change_point.find_edges_in_rows`, in numpy."""
    keep = np.flatnonzero((x_all >= x_from) & (x_all < x_to))
    if keep.size > c.MAX_POINTS:
        keep = keep[:: -(-keep.size // c.MAX_POINTS)]
    x, z = x_all[keep].astype(np.float64), z_all[keep].astype(np.float64)
    if x.size < c.MIN_COLUMN_POINTS * c.MIN_RUN_COLUMNS:
        return None
    col = ((x - x_from) * (1.0 / c.COLUMN_M)).astype(np.intp)
    n_cols = int(col.max()) + 1
    counts = np.bincount(col, minlength=n_cols).astype(np.float64)
    filled = np.flatnonzero(counts >= c.MIN_COLUMN_POINTS)
    if filled.size < 2 * c.MIN_RUN_COLUMNS:
        return None
    lowest_all = np.full(n_cols, np.inf)
    np.minimum.at(lowest_all, col, z)
    lowest = running_median5(lowest_all[filled])
    sums = [counts] + [np.bincount(col, weights=w, minlength=n_cols) for w in (x, z, x * x, x * z, z * z)]
    moments = np.stack(sums, axis=1)[filled]
    # Lines are fitted to surfaces only: a riser face's column would tilt its tread's line.
    n = moments[:, 0]
    spread = moments[:, 5] / n - (moments[:, 2] / n) ** 2
    moments = moments * (spread <= c.MAX_SURFACE_SD_M**2)[:, None]
    col_x = x_from + (filled + 0.5) * c.COLUMN_M

    cuts = np.flatnonzero(np.abs(np.diff(lowest)) >= c.STEP_M)
    bounds = [0, *(cuts + 1).tolist(), filled.size]
    runs: list[list[int]] = []
    for start, end in itertools.pairwise(bounds):
        if end - start < c.MIN_RUN_COLUMNS:
            continue
        if runs and abs(lowest[start] - lowest[runs[-1][1] - 1]) < c.STEP_M:
            runs[-1][1] = end  # one surface, split by a stray column
        else:
            runs.append([start, end])
    if not runs:
        return None
    slopes = [math.degrees(math.atan(_line(*moments[a:b].sum(axis=0))[0])) for a, b in runs]
    edges: list[Edge] = []
    for i, (a, b) in enumerate(runs):
        if i > 0:
            pa, pb = runs[i - 1]
            z_before = statistics.median(lowest[max(pa, pb - 3) : pb].tolist())
            rise = statistics.median(lowest[a : min(b, a + 3)].tolist()) - z_before
            if rise > 0:  # a riser stands where the higher level starts
                x_edge = _riser_x(x, z, 0.5 * (col_x[pb - 1] + col_x[a]), z_before, z_before + rise)
            else:  # the upper level's nosing; the riser below it is hidden
                x_edge = _nosing_x(x, z, col_x[pb - 1] + 0.5 * c.COLUMN_M, z_before + 0.5 * rise)
            kind = EdgeKind.STEP_UP if rise > 0 else EdgeKind.STEP_DOWN
            edges.append(Edge(float(x_edge), kind, slopes[i - 1], slopes[i], rise))
        brk = _break_in_run(moments, col_x, a, b, c.MIN_NEAR_SIDE_M if i == 0 else c.MIN_SIDE_M)
        if brk is not None:
            edges.append(brk)
    return Profile(tuple(edges), float(col_x[0] - 0.5 * c.COLUMN_M), float(col_x[-1] + 0.5 * c.COLUMN_M))
