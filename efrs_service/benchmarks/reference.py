"""The pipeline's geometry stages as they were before the single-pass rewrite, frozen.

Only the stage-equivalence test and `efrs bench --only pipeline` use this module: the test
checks the current stages against it, the benchmark reports the speed-up over it. Do not
"fix" or speed up anything here; it is the yardstick.
"""

from __future__ import annotations

import itertools
import time

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.benchmarks.reference_stairs import (
    StairEstimate,
    TreadLine,
    face_estimate,
    is_cut_tread,
    is_face_slice,
    stair_dimensions,
    tread_end_in_view,
)
from efrs_service.config import PipelineConfig
from efrs_service.perception.alignment import OrientationError
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES, Terrain
from efrs_service.perception.estimate import Estimate, InvalidReason
from efrs_service.perception.mount_refine import pitch_rotation
from efrs_service.perception.pipeline import Pipeline, SideView, check_frame, coming_change
from efrs_service.perception.projection import Window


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


def slope_deg(points_xz: np.ndarray) -> float | None:
    """Angle of the fitted line in degrees, positive uphill; None when x does not vary."""
    if points_xz.shape[0] < 2:
        return None
    x = points_xz[:, 0].astype(np.float64)
    z = points_xz[:, 1].astype(np.float64)
    dx = x - x.mean()
    sxx = float(dx @ dx)
    if sxx < 1e-9:
        return None
    sxz = float(dx @ (z - z.mean()))
    return float(np.degrees(np.arctan(sxz / sxx)))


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
        self.occupied = np.zeros((n_rows, int(self.cols.max()) + 1), dtype=np.int32)
        self.occupied[self.rows, self.cols] = 1

    def row_of(self, z: float) -> int:
        return int(np.floor((z - self.z0) / self.step))

    def col_of(self, x: float) -> int:
        return int(np.floor((x - self.x0) / self.column_m))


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
        # or below: bands centred within 1.5 bands (3d) of this tread's own height are out. Counted
        # from the height, not from the band's start, which may lie half a band below it: from
        # there, the next tread of a 10 cm riser was out too.
        centred = core + half // 2 - k // 2
        scores[max(0, centred - 3 * k // 2 + 1) : max(0, centred + 3 * k // 2)] = -1
    return lines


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
    min_cut_tread_m: float = 0.04,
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
    found = _tread_lines(grid, max_lines)
    lowest = min(found, key=lambda line: line.z_median) if found else None
    lines = [
        line
        for line in found
        if line.inliers >= min_line_points and (
            line.columns * column_m >= min_tread_m
            or (line is lowest and line.columns * column_m >= min_cut_tread_m and is_cut_tread(line, grid))
        )
        and not is_face_slice(line, grid)  # type: ignore[arg-type]
    ]
    lines.sort(key=lambda line: line.z_median)
    pairs = [
        (low, high)
        for low, high in itertools.pairwise(lines)
        if high.z_median - low.z_median >= min_riser_m
    ]
    if not pairs:
        return face_estimate(points_xz, lines, grid, min_riser_m, min_tread_m)  # type: ignore[arg-type]
    strongest = max(pairs, key=lambda pair: min(pair[0].columns, pair[1].columns))
    closed = [
        pair
        for pair in pairs
        if all(tread_end_in_view(line, grid, edge_margin_m) for line in pair)
    ]
    widest_evidence = max(closed, key=lambda pair: min(pair[0].columns, pair[1].columns)) if closed else None
    # The riser and tread definitions are production's (they are not what the rewrite sped up).
    width, height = stair_dimensions(points_xz, strongest, widest_evidence, d)
    if width is not None and width < min_tread_m:
        width = None
    return StairEstimate(width_m=width, height_m=height, lines=strongest)


def side_view(
    frame: DepthFrame, imu: ImuSample | None, config: PipelineConfig, timings: dict[str, float] | None = None,
    pitch_correction_deg: float = 0.0,
) -> SideView | tuple[InvalidReason, int]:
    """Stages 1-3 (eqs. 1-3), or why the frame gives no image and how many slab points it had.

    The seam between geometry and classification: training takes its images here.
    """
    check_frame(frame)
    geometry = config.geometry
    clock = time.perf_counter_ns
    t0 = clock()
    if imu is None:
        return InvalidReason.STALE_IMU, 0
    try:
        rotation = ground_rotation(imu.quaternion, np.asarray(config.mount.camera_to_imu, dtype=np.float64))
    except OrientationError:
        return InvalidReason.BAD_ORIENTATION, 0
    if pitch_correction_deg:
        # The mount refinement is production's (it is not what the rewrite sped up).
        rotation = pitch_rotation(pitch_correction_deg) @ rotation
    slab, measured = ground_slab(
        frame.points, frame.confidence, rotation, geometry.slab_half_width_m, geometry.max_range_m,
        geometry.flying_pixel_jump,
    )  # fmt: skip
    if measured == 0:
        return InvalidReason.NO_POINTS, 0
    t1 = clock()
    if timings is not None:
        timings["align_slab"] = (t1 - t0) / 1e6
    if slab.shape[0] < geometry.min_slab_points:
        return InvalidReason.TOO_FEW_SLAB_POINTS, int(slab.shape[0])
    window = crop_window(slab, geometry.window_m)
    image = binary_image(window, geometry.pixel_m, geometry.image_size)
    if timings is not None:
        timings["window_image"] = (clock() - t1) / 1e6
    # The filter's input besides the image: the optical axis' angle below the horizon.
    pitch = float(np.degrees(np.arcsin(np.clip(-rotation[2, 2], -1.0, 1.0))))
    return SideView(slab, window, image, camera_pitch_deg=pitch)


class ReferencePipeline(Pipeline):
    """`Pipeline` with the frozen stages above (same classifier, filter and Estimate)."""

    def process(self, frame: DepthFrame, imu: ImuSample | None) -> Estimate:
        sequence = self._sequence
        self._sequence += 1
        timings: dict[str, float] = {}
        clock = time.perf_counter_ns
        t0 = clock()
        view = side_view(frame, imu, self.config, timings, self.refiner.correction_deg)
        if not isinstance(view, SideView):
            reason, slab_points = view
            timings["total"] = (clock() - t0) / 1e6
            self.last_view = None
            return Estimate(
                sequence, frame.device_time_ns, frame.host_time_ns, False, reason,
                slab_points=slab_points, timings_ms=timings,
            )  # fmt: skip
        self.last_view = view
        window = view.window
        t2 = clock()
        probabilities = np.asarray(self.classifier(view.image), dtype=np.float32).reshape(-1)
        if probabilities.shape != (NUM_CLASSES,) or not np.all(np.isfinite(probabilities)):
            raise RuntimeError(f"classifier returned {probabilities.tolist()}, expected {NUM_CLASSES} probabilities")
        raw = int(np.argmax(probabilities))
        t3 = clock()
        timings["classify"] = (t3 - t2) / 1e6
        window_far_m = float(window.points[:, 0].max())
        filtered = self.filter.update(probabilities, window_far_m, view.camera_pitch_deg, self._coming)
        t4 = clock()
        timings["filter"] = (t4 - t3) / 1e6

        decided = Terrain(filtered)
        slope = width = height = None
        if decided.is_stairs:
            stairs = estimate_stairs(window.points, self.config.stairs.inlier_distance_m,
                                     self.config.stairs.min_line_points)  # fmt: skip
            if stairs is not None:
                width, height = stairs.width_m, stairs.height_m
        else:
            slope = slope_deg(window.points)
            if decided is Terrain.LEVEL_GROUND:
                belief = getattr(self.filter, "belief", None)
                self.refiner.update(window.points, float(belief[filtered]) if belief is not None else None)
        # The flight's geometry is production's too (issue 12 part 5, after the freeze).
        flight = self.flight.update(frame.device_time_ns / 1e9, decided, height, width)
        t5 = clock()
        timings["features"] = (t5 - t4) / 1e6
        # The countdown is production's (issue 14 came after the reference was frozen).
        countdown = self._count_down(frame.device_time_ns, view, decided)
        self._coming = coming_change(countdown)
        t6 = clock()
        timings["countdown"] = (t6 - t5) / 1e6
        timings["total"] = (t6 - t0) / 1e6
        return Estimate(
            sequence=sequence,
            frame_device_time_ns=frame.device_time_ns,
            frame_host_time_ns=frame.host_time_ns,
            valid=True,
            raw_class=CLASS_NAMES[raw],
            filtered_class=CLASS_NAMES[filtered],
            probabilities=tuple(float(p) for p in probabilities),
            slope_deg=slope,
            stair_width_m=width,
            stair_height_m=height,
            **flight.estimate_fields(),
            slab_points=int(view.slab.shape[0]),
            window_points=int(window.points.shape[0]),
            window_near_m=window.x_min,
            window_far_m=window_far_m,
            camera_pitch_deg=view.camera_pitch_deg,
            **countdown.estimate_fields(),
            timings_ms=timings,
        )
