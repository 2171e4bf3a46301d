"""Stage 6 (stair dimensions) in numpy, as it ran before its C form (`perception/_stairs.c`).

The tests check the compiled form against it on walks, flights and random points. Do not "fix"
or speed up anything here; it is the yardstick. Its data types are production's.

A horizontal line is one number, its height z, so "the line with most inliers within d" is the
best band of height 2d: an exact search over every band start on a fine z grid finds it
deterministically, where the paper's RANSAC samples candidates at random (`tread_lines`).
"""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np

from efrs_service.perception.stairs import StairEstimate, TreadLine


class _Grid:
    """The window's points on a z-row by x-column occupancy grid (no sorting of the points).

    Rows are 2d / rows_per_band tall, columns `column_m` wide.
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
        n_cols = int(self.cols.max()) + 1
        # Flat indices into bool cells: a 2D fancy assignment into int32 costs several times more.
        self.occupied = np.zeros((n_rows, n_cols), dtype=bool)
        self.occupied.reshape(-1)[self.rows * n_cols + self.cols] = True

    def row_of(self, z: float) -> int:
        return math.floor((z - self.z0) / self.step)

    def col_of(self, x: float) -> int:
        return math.floor((x - self.x0) / self.column_m)


def tread_lines(
    points_xz: np.ndarray, d: float, count: int, column_m: float = 0.01, rows_per_band: int = 8
) -> list[TreadLine]:
    """Eq. 5's greedy line search, with a line's support counted in occupied x cells.

    A ToF camera samples a riser it faces ten times more densely than a tread it sees at a
    grazing angle, so counting raw points picks slices of risers. Counting each centimetre of
    x once makes the support the horizontal extent, which is what a tread has and a riser
    lacks. The search stays exact: every band start on a z grid of 2d / rows_per_band is
    scored at once from running ORs of the grid rows.
    """
    if points_xz.shape[0] == 0:
        return []
    grid = _Grid(points_xz, d, column_m, rows_per_band)
    return _line_statistics(grid, *_bands(grid, count))


def _occupied_in_runs(occupied: np.ndarray, heights: tuple[int, ...]) -> list[np.ndarray]:
    """Per height h, the occupied columns of every run of h rows, indexed by the run's first row.

    Runs are ORed together by doubling (1, 2, 4, ... rows); a height between two powers of two
    ORs two overlapping runs of the lower one. About log2(h) passes over the grid in all.
    """
    runs = {1: occupied}
    span = 1
    while 2 * span <= max(heights):
        runs[2 * span] = runs[span][:-span] | runs[span][span:]
        span *= 2
    out = []
    for height in heights:
        power = 1 << (height.bit_length() - 1)
        run = runs[power] if power == height else runs[power][: power - height] | runs[power][height - power :]
        # cv2's row sums of bytes are several times faster than numpy's bool reductions.
        out.append(cv2.reduce(run.view(np.uint8), 1, cv2.REDUCE_SUM, dtype=cv2.CV_32S).reshape(-1))
    return out


def _bands(grid: _Grid, count: int) -> tuple[list[float], list[int]]:
    """Centre height and occupied columns of up to `count` bands, greedily from the strongest."""
    k = grid.rows_per_band
    half = k // 2
    scores, half_scores = _occupied_in_runs(grid.occupied, (k, half))
    centres: list[float] = []
    columns: list[int] = []
    for _ in range(count):
        start = int(scores.argmax())
        best = int(scores[start])
        if best <= 0:
            break
        # The band is as tall as the noise allows; the tread's own height is where its columns
        # crowd within half of it, and the median is taken within +-d of there.
        core = start + int(half_scores[start : start + k - half + 1].argmax())
        centres.append(grid.z0 + (core + 0.5 * half) * grid.step)
        columns.append(best)
        # A tread thicker than the band (noise, a slight tilt) would be found again just above
        # or below: bands centred within 1.5 bands (3d) of this tread's own height are out. Counted
        # from the height, not from the band's start, which may lie half a band below it: from
        # there, the next tread of a 10 cm riser was out too.
        centred = core + half // 2 - k // 2
        scores[max(0, centred - 3 * k // 2 + 1) : max(0, centred + 3 * k // 2)] = -1
    return centres, columns


def _line_statistics(grid: _Grid, centres: list[float], columns: list[int]) -> list[TreadLine]:
    """The TreadLine of each band: its points within +-d of the centre, x extent, weighted median z."""
    d = grid.d
    resolution = d / 40.0
    lines = []
    for centre, n_columns in zip(centres, columns, strict=True):
        members = np.abs(grid.z - centre) <= d
        band_x = grid.x[members]
        low = centre - d
        z_median = _weighted_median_z(grid.z[members], grid.cols[members], low, resolution)
        lines.append(TreadLine(z_median, float(band_x.max()), int(band_x.size), float(band_x.min()), n_columns))
    return lines


def _weighted_median_z(z: np.ndarray, cols: np.ndarray, lo: float, resolution: float) -> float:
    """Median of z with each x column weighted once, on a `resolution` histogram (no sort)."""
    weights = 1.0 / np.bincount(cols)[cols]
    bins = ((z - lo) / resolution).astype(np.intp)
    cumulative = np.cumsum(np.bincount(bins, weights=weights))
    return lo + (int(cumulative.searchsorted(0.5 * cumulative[-1])) + 0.5) * resolution


def is_cut_tread(line: TreadLine, grid: _Grid) -> bool:
    """The tread underfoot, cut by the near edge of the view, can show only a few centimetres in
    front of the first riser. A band that short is a tread only if nothing lies below it, which no
    slice of a riser can pass; its level is all a riser height needs."""
    return grid.row_of(line.z_median - 2.0 * grid.d) < 0


def _rows(grid: _Grid, low_z: float | None, high_z: float | None) -> slice:
    """The grid rows from height low_z to high_z (None: open), clipped to the grid."""
    n_rows = grid.occupied.shape[0]
    first = 0 if low_z is None else min(max(grid.row_of(low_z), 0), n_rows)
    last = n_rows if high_z is None else min(max(grid.row_of(high_z) + 1, 0), n_rows)
    return slice(first, last)


def is_face_slice(line: TreadLine, grid: _Grid) -> bool:
    """True when most of the line's columns go on below it: a slice of a riser or a wall, which
    noise along grazing rays can spread over several centimetres of x. Nothing lies beneath a
    tread at its own x; the stair is solid there."""
    d = grid.d
    first, last = grid.col_of(line.x_min), grid.col_of(line.x_max) + 1
    band = grid.occupied[_rows(grid, line.z_median - d, line.z_median + d), first:last].any(axis=0)
    beneath = grid.occupied[_rows(grid, line.z_median - 3.0 * d, line.z_median - 2.0 * d), first:last].any(axis=0)
    columns = int(np.count_nonzero(band))
    return columns > 0 and int(np.count_nonzero(band & beneath)) >= 0.5 * columns


def tread_end_in_view(line: TreadLine, grid: _Grid, margin_m: float, min_cells: int = 3) -> bool:
    """True when the line visibly ends at a riser going up or a drop to a lower tread.

    Otherwise its x_max is where the field of view or the window cut it, which says nothing
    about the tread. Judged on the grid: a riser is something above the line that reaches back to
    the line's end, a drop is something below it that lies beyond the end. Above means beyond
    2d, past the tread's own noise, and something means `min_cells` occupied cells, not a stray
    point or two.
    """
    d = grid.d
    n_cols = grid.occupied.shape[1]
    end = min(max(grid.col_of(line.x_max - margin_m), 0), n_cols)
    above = grid.occupied[_rows(grid, line.z_median + 2.0 * d, None), end:]
    if int(np.count_nonzero(above)) >= min_cells:
        return True  # a riser going up
    beyond = min(max(grid.col_of(line.x_max) + 1, 0), n_cols)
    below = grid.occupied[_rows(grid, None, line.z_median - 2.0 * d), beyond:]
    return int(np.count_nonzero(below)) >= min_cells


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
    """Tread width and riser height from horizontal lines found as eq. 5 finds them.

    Eq. 5 takes the two strongest lines; when they are not neighbours (ground and the second
    tread) their height difference is two risers, and when one was cut by the field of view its
    x_max is not a tread's end. So up to `max_lines` lines are found the same way, and the
    strongest pair of neighbouring lines decides: height always, width only when both lines
    visibly end (otherwise width is None: unknown, not guessed). A band of points with almost no
    extent in x is a slice of a riser, not a tread, and is ignored.

    `camera_at_origin`: the points are the pipeline's, seen from the origin, so their noise lies
    along rays through it (`ray_planes`); False for points from elsewhere (the paper's database).
    """
    if points_xz.shape[0] == 0:
        return None
    if points_xz.shape[0] > max_points:
        # Near the camera a ToF slab holds far more points than centimetre lines need; an
        # even stride over the raster order thins them uniformly and keeps the stage fast.
        points_xz = points_xz[:: -(-points_xz.shape[0] // max_points)]
    grid = _Grid(points_xz, d, column_m, rows_per_band=8)
    centres, columns = _bands(grid, max_lines)
    # A band's columns are known before its points are looked at: bands too short for a tread
    # (and, below, too few of them for a pair) cost nothing more.
    wide = [i for i, n in enumerate(columns) if n * column_m >= min_tread_m]
    lowest = min(range(len(centres)), key=centres.__getitem__) if centres else -1
    cut = bool(wide) and lowest not in wide and columns[lowest] * column_m >= min_cut_tread_m
    if not wide:
        return None
    kept = [*wide, lowest] if cut else wide
    lines = [
        line
        for line in _line_statistics(grid, [centres[i] for i in kept], [columns[i] for i in kept])
        if line.inliers >= min_line_points and (line.columns * column_m >= min_tread_m or is_cut_tread(line, grid))
        and not is_face_slice(line, grid)
    ]
    lines.sort(key=lambda line: line.z_median)
    pairs = [
        (low, high)
        for low, high in itertools.pairwise(lines)
        if high.z_median - low.z_median >= min_riser_m
    ]
    if not pairs:
        return face_estimate(points_xz, lines, grid, min_riser_m, min_tread_m, camera_at_origin)
    strongest = max(pairs, key=lambda pair: min(pair[0].columns, pair[1].columns))
    closed = [
        pair
        for pair in pairs
        if all(tread_end_in_view(line, grid, edge_margin_m) for line in pair)
    ]
    widest_evidence = max(closed, key=lambda pair: min(pair[0].columns, pair[1].columns)) if closed else None
    width, height = stair_dimensions(points_xz, strongest, widest_evidence, d, camera_at_origin)
    if width is not None and width < min_tread_m:
        width = None  # no tread is that short: an end test was fooled, and a guess is worse than none
    return StairEstimate(width_m=width, height_m=height, lines=strongest)


def riser_face_top(line: TreadLine, grid: _Grid, max_riser_m: float = 0.25, margin_m: float = 0.03,
                   min_points: int = 10, min_cells: int = 3) -> float | None:  # fmt: skip
    """The height of the nosing above `line`'s end, from the riser face rising there; None unless
    the face visibly ends in a nosing.

    Climbing, the treads above the camera's height face away from it: it sees their risers, and
    between two risers one tread at most. A riser from a tread to its top is then the height, if
    the top is the nosing and not where the view ends: a ray that passed over the face's top and
    met something beyond it (the next tread edge-on, the next riser) says the face ended there;
    a view cut at the top has no ray above it.
    """
    d = grid.d
    face = np.abs(grid.x - line.x_max) <= margin_m
    face &= grid.z > line.z_median + 2.0 * d
    face &= grid.z <= line.z_median + max_riser_m + d
    z_face = grid.z[face]
    if z_face.size < min_points:
        return None
    # The face must rise from the tread without a gap bigger than a band (a wall's patch is no riser).
    rows = np.unique(((z_face - grid.z0) / grid.step).astype(np.intp))
    if rows[0] > grid.row_of(line.z_median + 3.0 * d) or np.any(np.diff(rows) > grid.rows_per_band):
        return None
    top = float(np.partition(z_face, z_face.size - 1 - z_face.size // 100)[z_face.size - 1 - z_face.size // 100])
    beyond = grid.occupied[_rows(grid, top - d, top + 2.0 * d), min(max(grid.col_of(line.x_max + margin_m) + 1, 0),
                                                                   grid.occupied.shape[1]):]  # fmt: skip
    return top if int(np.count_nonzero(beyond)) >= min_cells else None


def face_estimate(points_xz: np.ndarray, lines: list[TreadLine], grid: _Grid, min_riser_m: float, min_tread_m: float,
                  camera_at_origin: bool = True) -> StairEstimate | None:  # fmt: skip
    """A riser height from one tread and the riser face rising from its end (`riser_face_top`):
    the widest tread that has one. Width is unknown with one tread."""
    for line in sorted(lines, key=lambda line: -line.columns):
        if line.columns * grid.column_m < min_tread_m:
            continue
        top = riser_face_top(line, grid)
        if top is None or top - line.z_median < min_riser_m:
            continue
        planes = ray_planes(points_xz, (line,), grid.d) if camera_at_origin else None
        slope, offset = (planes[0], planes[1][0]) if planes is not None else (0.0, line.z_median)
        # The upper tread's plane passes through the nosing, parallel to this one.
        height = (top - slope * line.x_max - offset) / math.sqrt(1.0 + slope * slope)
        nosing = TreadLine(top, line.x_max, 0, line.x_max, 0)
        return StairEstimate(width_m=None, height_m=height, lines=(line, nosing))
    return None


def stair_dimensions(
    points_xz: np.ndarray, strongest: tuple[TreadLine, TreadLine], widest_evidence: tuple[TreadLine, TreadLine] | None,
    d: float, camera_at_origin: bool = True,
) -> tuple[float | None, float]:  # fmt: skip
    """(tread width or None, riser height) from the chosen pairs of neighbouring treads.

    Riser height is the perpendicular distance between the tread planes, z = a_k + slope x. In a
    frame levelled a few degrees off (an IMU or mount error), or on treads that slope, the plain
    difference of the treads' heights also holds slope times their offset along the walk: 1 deg
    is ~5 mm of a 0.3 m tread. Width is measured along the treads, between where each ends.
    """
    low, high = strongest
    planes = ray_planes(points_xz, strongest, d) if camera_at_origin else None
    if planes is not None:
        slope, (offset_low, offset_high) = planes
    else:
        slope = tread_slope(points_xz, strongest, d)
        offset_low, offset_high = low.z_median - slope * _mid_x(low), high.z_median - slope * _mid_x(high)
    scale = 1.0 / math.sqrt(1.0 + slope * slope)
    height = (offset_high - offset_low) * scale
    width = None
    if widest_evidence is not None:
        a, b = widest_evidence
        width = abs((b.x_max + slope * b.z_median) - (a.x_max + slope * a.z_median)) * scale
    return width, height


def _mid_x(line: TreadLine) -> float:
    return 0.5 * (line.x_min + line.x_max)


def tread_slope(points_xz: np.ndarray, lines: tuple[TreadLine, ...], d: float, max_slope: float = 0.14,
                column_m: float = 0.01, trim_m: float = 0.03) -> float:  # fmt: skip
    """dz/dx shared by the treads `lines`: least squares over each tread's 1 cm columns (the mean
    z of its inliers in each, about the tread's own mean: one slope, an intercept per tread).
    Columns, not points, so a riser's dense points at a tread's end cannot tip it; and the last
    `trim_m` at either end are left out for the same reason. 0 where the treads are too short to
    say; clipped to +-8 deg, past which it would be a stair, not a levelling error."""
    sxx = sxz = 0.0
    # Contiguous columns: the masks below then run over plain arrays, not strided views.
    x_all, z_all = np.ascontiguousarray(points_xz[:, 0]), np.ascontiguousarray(points_xz[:, 1])
    for line in lines:
        lo, hi = line.x_min + trim_m, line.x_max - trim_m
        if hi - lo < 0.05:
            continue
        inside = np.abs(z_all - line.z_median) <= d
        inside &= x_all >= lo
        inside &= x_all <= hi
        x_in = x_all[inside]
        cols = ((x_in - lo) * (1.0 / column_m)).astype(np.intp)
        counts = np.bincount(cols)
        occupied = counts > 0
        if np.count_nonzero(occupied) < 3:
            continue
        z = np.bincount(cols, weights=z_all[inside])[occupied] / counts[occupied]
        x = lo + (np.flatnonzero(occupied) + 0.5) * column_m
        dx = x - x.mean()
        sxx += float(dx @ dx)
        sxz += float(dx @ (z - z.mean()))
    if sxx <= 0.0:
        return 0.0
    return max(-max_slope, min(max_slope, sxz / sxx))


def ray_planes(points_xz: np.ndarray, lines: tuple[TreadLine, ...], d: float, max_slope: float = 0.14,
               trim_m: float = 0.03, min_depth_m: float = 0.1, iterations: int = 2,
               max_points_per_tread: int = 1000) -> tuple[float, list[float]] | None:  # fmt: skip
    """Shared slope s and per-tread offsets a_k of the tread planes z = a_k + s x, fitted to the
    range along each point's ray; None where the treads do not allow it.

    A ToF camera's error is in range, along the ray from the camera (the origin). A least-squares
    fit in x and z treats it as vertical, and on a far tread, seen at a grazing angle, range noise
    is mostly in x: points pushed out along their rays drop below the tread's far end and tip the
    fitted slope by several degrees (and the height by tens of percent). Here each tread's points
    are chosen by their ray's direction, which noise leaves exact, and the residual is the range.
    A tread less than `min_depth_m` below the camera is seen edge-on: no fit then.
    """
    x_all, z_all = points_xz[:, 0], points_xz[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = x_all / z_all
    chosen, groups = [], []
    for k, line in enumerate(lines):
        lo, hi = line.x_min + trim_m, line.x_max - trim_m
        if hi - lo < 0.05 or line.z_median > -min_depth_m:
            return None
        # Rays through the trimmed tread at its height: x / z between lo / z and hi / z (z < 0).
        inside = np.abs(z_all - line.z_median) <= 2.0 * d
        inside &= ratio <= lo / line.z_median
        inside &= ratio >= hi / line.z_median
        index = np.flatnonzero(inside)
        if index.size < 5:
            return None
        # A few hundred rays fix a plane as well as thousands do, at a fraction of the cost.
        index = index[:: -(-index.size // max_points_per_tread)]
        chosen.append(index)
        groups.append(np.full(index.size, k))
    index, group = np.concatenate(chosen), np.concatenate(groups)
    x, z = x_all[index].astype(np.float64), z_all[index].astype(np.float64)
    rho = np.hypot(x, z)
    cos, sin = x / rho, z / rho
    slope, offsets = 0.0, np.array([line.z_median for line in lines])
    count = len(lines)
    weight_all = 1.0 / (rho * rho)  # range noise grows with range
    for _ in range(iterations):
        # Range predicted by the planes: rho = a / (sin - s cos); Gauss-Newton in (s, a_k).
        d_offset = 1.0 / (sin - slope * cos)
        residual = rho - offsets[group] * d_offset
        # Points beyond 3 sigma of the relative residual (a riser's, a neighbour's) are out.
        relative = np.abs(residual) / rho
        sigma = 1.4826 * float(np.partition(relative, relative.size // 2)[relative.size // 2]) + 1e-4
        weight = weight_all * (relative <= 3.0 * sigma)
        d_slope = offsets[group] * cos * d_offset * d_offset
        w_slope, w_offset = weight * d_slope, weight * d_offset
        # The normal equations are an arrowhead (s couples to every a_k, the a_k to nothing else):
        # eliminate the a_k and solve for s alone.
        slope_slope, slope_rhs = float(w_slope @ d_slope), float(w_slope @ residual)
        cross = np.bincount(group, weights=w_slope * d_offset, minlength=count)
        diagonal = np.bincount(group, weights=w_offset * d_offset, minlength=count)
        offset_rhs = np.bincount(group, weights=w_offset * residual, minlength=count)
        if not np.all(diagonal > 0.0):
            return None
        reduced = slope_slope - float(cross @ (cross / diagonal))
        if not reduced > 0.0:
            return None
        step = (slope_rhs - float(cross @ (offset_rhs / diagonal))) / reduced
        slope += step
        offsets = offsets + (offset_rhs - cross * step) / diagonal
        if not math.isfinite(slope) or abs(slope) > max_slope:
            return None
    return slope, [float(a) for a in offsets]
