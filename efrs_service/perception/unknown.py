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

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from efrs_service.config import UnknownConfig
from efrs_service.perception._shape import window_shape as compiled_shape
from efrs_service.perception.classes import Terrain

BEYOND_M = 1.0  # how far past the window the slab carries the profile on
_NO_POINTS = np.zeros((0, 2), dtype=np.float32)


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
    """The window's shape, from its (N, 2) x-ahead, z-up points (N >= 1, finite), and the slab's
    points just past its far end (`beyond_xz`), which carry the profile on for the rise-and-fall
    and the level counts: a box's top, or a curb's lower side, runs on past the window where a
    flight shows its next step, and a box's far side drops only there when its top fills the
    window. The face and the floor are the window's own.

    The points go onto a 1 cm (z) by 2 cm (x) grid of columns, each with its lowest and highest
    occupied row and its count, at most 2000 window and 1000 beyond points, evenly thinned.
    Compiled (`_shape.c`); its numpy form is benchmarks/reference_shape.py, the tests' oracle.
    """
    beyond = beyond_xz if beyond_xz is not None else _NO_POINTS
    inf = math.inf
    return WindowShape(*compiled_shape(points_xz[:, 0], points_xz[:, 1], beyond[:, 0], beyond[:, 1], -inf, inf))


def slab_window_shape(points_xz: np.ndarray, slab_columns: np.ndarray, window_far_m: float) -> WindowShape:
    """`window_shape` with `beyond_window(slab, window_far_m)`, from the slab's (2, N) x and z rows,
    without the selection's temporaries: the pipeline's form."""
    x, z = slab_columns[0], slab_columns[1]
    return WindowShape(*compiled_shape(points_xz[:, 0], points_xz[:, 1], x, z, window_far_m, window_far_m + BEYOND_M))


def beyond_window(slab_xz: np.ndarray, window_far_m: float) -> np.ndarray:
    """The slab's points within `BEYOND_M` past the window's far end: `window_shape`'s `beyond_xz`."""
    x = slab_xz[:, 0]
    return slab_xz[(x > window_far_m) & (x <= window_far_m + BEYOND_M)]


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


__all__ = ["UnknownGate", "UnknownReason", "WindowShape", "beyond_window", "class_reason", "slab_window_shape",
           "view_reason", "window_shape"]
