"""When the terrain ahead is none of the five classes: a wall, a door, a box, legs, no floor.

The CNN has to pick one of five classes for any image, and a wall seen from the knee looks
like a riser to it. These checks use what no wrong class can fake: no stair has a riser taller
than `max_face_m`, a window with nothing lower than `min_floor_depth_m` below the camera holds
no floor, a window only `min_window_m` long says nothing, and up stairs never fall away again
behind a step, and a single step with no second one beyond a tread's depth is a curb, not a
flight. The profile runs on past the window over the slab's next metre, where a box's far side
drops and a curb's far side runs flat. `UnknownGate` adds the filter's belief and holds
`unknown` until the view has been clean for `release_frames` frames, since the gait's pitch
swing hides a wall's top, or shows only a curb's foot, every other frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from itertools import pairwise

import numpy as np

from efrs_service.config import UnknownConfig
from efrs_service.perception.classes import Terrain

_COLUMN_M = 0.02  # a riser's points fall within one column; a ramp rises < 1 cm across one
_ROW_M = 0.01
_MAX_POINTS = 2000
_MAX_BEYOND_POINTS = 1000
BEYOND_M = 1.0  # how far past the window the slab carries the profile on
_MIN_COLUMN_POINTS = 3  # fewer points in a column are too few to call its span a face
_NEAR_M = 0.05  # the nearest strip of the window, where the floor under the next step lies
_MIN_LEVEL_COLUMNS = 3
_DROP_COLUMNS = 3  # a fall is a drop within this many filled columns (across hidden ground)
_STEP_M = 0.05  # a height change this large between columns is a step, not noise or a ramp's rise


class UnknownReason(StrEnum):
    OUT_OF_DISTRIBUTION = "out_of_distribution"  # a face taller than any riser, or a step that falls away
    NO_FLOOR = "no_floor"
    SHORT_WINDOW = "short_window"
    LOW_CONFIDENCE = "low_confidence"


@dataclass(frozen=True)
class WindowShape:
    extent_m: float  # the window's horizontal length
    tallest_face_m: float  # the largest height span within one 2 cm column
    floor_depth_m: float  # how far below the camera the lowest points of the window's nearest columns lie
    fall_after_rise_m: float  # how far the profile drops below a height it rose to from the nearest
    single_step_m: float  # two levels only, one step between them: how far the far level runs (else 0)
    levels: int = 1  # height levels with a step between them: three or more is a flight in view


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


def beyond_window(slab_xz: np.ndarray, window_far_m: float) -> np.ndarray:
    """The slab's points within `BEYOND_M` past the window's far end: `window_shape`'s `beyond_xz`."""
    x = slab_xz[:, 0]
    return slab_xz[(x > window_far_m) & (x <= window_far_m + BEYOND_M)]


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


def view_reason(shape: WindowShape, config: UnknownConfig) -> UnknownReason | None:
    """Why no class can describe this view, whatever the classifier says; else None."""
    if shape.floor_depth_m < config.min_floor_depth_m:
        return UnknownReason.NO_FLOOR
    if shape.extent_m < config.min_window_m:
        return UnknownReason.SHORT_WINDOW
    if shape.tallest_face_m > config.max_face_m:
        return UnknownReason.OUT_OF_DISTRIBUTION
    return None


def class_reason(
    shape: WindowShape, decided: Terrain, config: UnknownConfig, flight_lately: bool = True
) -> UnknownReason | None:
    """Why the view cannot be the `decided` class; else None.

    A single step with flat beyond it is no flight (a flight shows its next step within a
    tread): on level ground or as "up stairs" it is a curb or a platform, unless a flight (three
    levels or more) was in view within `config.stairs_memory_s` (`flight_lately`): then it is
    the flight's last step, and the filter's switch to level ground must not be hidden.
    """
    # With a flight in view (three levels or more) a fall is a stray low point below a tread.
    if (decided in (Terrain.UP_STAIRS, Terrain.LEVEL_GROUND) and shape.levels < 3
            and shape.fall_after_rise_m > config.max_fall_m):  # fmt: skip
        return UnknownReason.OUT_OF_DISTRIBUTION
    if (shape.single_step_m >= config.min_step_run_m and not flight_lately
            and decided in (Terrain.UP_STAIRS, Terrain.LEVEL_GROUND)):  # fmt: skip
        return UnknownReason.OUT_OF_DISTRIBUTION
    return None


class UnknownGate:
    """The frame's verdict, with hysteresis: once a face, no floor, or a step no flight has
    (a curb, a box), unknown until `release_frames` clean frames, since the knee's swing looks
    down at the step's foot every other moment, where a curb's first step is a flight's. A flight
    in view (three levels or more) ends the hold of a step at once: it was the flight's first.
    A low belief is the frame's alone: holding it would hide the filter's switch.

    Too short a window is a frame without evidence, not a sighting: a knee camera swung level at
    the top of a flight, or down at the feet, sees a few centimetres of slab for a frame or two
    while the terrain is what the filter holds. It neither starts nor lifts an unknown, and is
    unknown itself only when the filter has nothing to hold yet."""

    def __init__(self, config: UnknownConfig) -> None:
        self.config = config
        self._held: UnknownReason | None = None
        self._held_step = False  # the hold is of a step no flight has, which a flight in view ends
        self._clean = 0
        self._flight_at_ns: int | None = None  # device time of the last frame with a flight in view

    def reset(self) -> None:
        self._held, self._held_step, self._clean, self._flight_at_ns = None, False, 0, None

    def flight_lately(self, shape: WindowShape, t_ns: int) -> bool:
        """Whether a flight (three levels or more) was in view within `stairs_memory_s`, this frame included."""
        if shape.levels >= 3:
            self._flight_at_ns = t_ns
            if self._held_step:
                self._held, self._held_step = None, False
        since = self._flight_at_ns
        return since is not None and 0 <= t_ns - since < self.config.stairs_memory_s * 1e9

    def update(self, seen: UnknownReason | None, decided: UnknownReason | None, belief: float | None,
               holding: bool = True) -> UnknownReason | None:  # fmt: skip
        """`seen`: the view's own reason; `decided`: the decided class's check; `belief`: the
        filter's in its class (None: it has none); `holding`: the filter has a class to hold."""
        if seen is UnknownReason.SHORT_WINDOW:
            return self._held if self._held is not None else (None if holding else seen)
        if seen is not None or decided is not None:
            self._held, self._held_step, self._clean = seen or decided, seen is None, 0
            return self._held
        if self._held is not None:
            self._clean += 1
            if self._clean < self.config.release_frames:
                return self._held
            self._held, self._held_step = None, False
        if belief is not None and belief < self.config.min_belief:
            return UnknownReason.LOW_CONFIDENCE
        return None


__all__ = ["UnknownGate", "UnknownReason", "WindowShape", "beyond_window", "class_reason", "view_reason",
           "window_shape"]
