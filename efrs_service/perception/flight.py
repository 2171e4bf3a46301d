"""The flight's riser height and tread width, from the frames of the flight seen so far.

A single frame shows a height only where a riser and both its treads' levels are in view, and a
width only where a tread's two ends are. Climbing, a knee camera's view often ends on the riser
face above the one tread it sees; coming down, the far tread end hides behind a nosing. Those
frames measure nothing, yet the controller still needs the geometry of the step it is about to
take. Stairs are built with one riser and one tread along a flight (building codes allow about
1 cm of variation), so the flight's earlier measurements say what this frame cannot: the median
of the last `window_s` of them, which also outvotes a single frame's bad fit.

A flight ends, and its measurements are forgotten, when the filter's class leaves that stair
class, when the terrain is unknown, or after a gap in the stream; measurements older than
`window_s` are not used, so nothing stale is published. `age_s` says how old the newest one is.
"""

from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass

from efrs_service.config import FlightConfig
from efrs_service.perception.classes import Terrain


@dataclass(frozen=True)
class FlightEstimate:
    """The flight's geometry; None where this flight has not measured it within the window."""

    height_m: float | None = None
    width_m: float | None = None
    age_s: float | None = None  # since the newest measurement either value uses

    def estimate_fields(self) -> dict[str, float | None]:
        return {"flight_height_m": self.height_m, "flight_width_m": self.width_m, "flight_age_s": self.age_s}


class _Recent:
    """One feature's measurements in time order, and the same values sorted for the median: a
    frame adds one and drops the expired in O(log n) searches, not a sort of them all."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._timed: deque[tuple[float, float]] = deque()
        self._sorted: list[float] = []

    def clear(self) -> None:
        self._timed.clear()
        self._sorted.clear()

    def _drop_oldest(self) -> None:
        _, value = self._timed.popleft()
        del self._sorted[bisect.bisect_left(self._sorted, value)]

    def add(self, time_s: float, value: float) -> None:
        if len(self._timed) == self.capacity:
            self._drop_oldest()
        self._timed.append((time_s, value))
        bisect.insort(self._sorted, value)

    def median_since(self, oldest_s: float) -> tuple[float | None, float | None]:
        """The median of the values measured at or after `oldest_s`, and when the newest was."""
        while self._timed and self._timed[0][0] < oldest_s:
            self._drop_oldest()
        n = len(self._sorted)
        if n == 0:
            return None, None
        middle = self._sorted[n // 2] if n % 2 else (self._sorted[n // 2 - 1] + self._sorted[n // 2]) / 2
        return float(middle), self._timed[-1][0]


class StairFlight:
    """Collects one flight's per-frame measurements; `update` once per processed frame."""

    def __init__(self, config: FlightConfig) -> None:
        self.config = config
        self._heights = _Recent(config.max_measurements)
        self._widths = _Recent(config.max_measurements)
        self._stairs: Terrain | None = None
        self._last_s: float | None = None

    def reset(self) -> None:
        self._heights.clear()
        self._widths.clear()
        self._stairs = None
        self._last_s = None

    def update(self, time_s: float, decided: Terrain | None, height_m: float | None,
               width_m: float | None) -> FlightEstimate:  # fmt: skip
        """`decided`: the filter's class, None while the terrain is unknown; the frame's own
        height and width (None where it measured none)."""
        gap = self._last_s is not None and not 0.0 <= time_s - self._last_s <= self.config.max_gap_s
        self._last_s = time_s
        stairs = decided if decided is not None and decided.is_stairs else None
        if gap or stairs is not self._stairs:
            self._heights.clear()
            self._widths.clear()
        self._stairs = stairs
        if stairs is None or not self.config.enabled:
            return FlightEstimate()
        if height_m is not None:
            self._heights.add(time_s, height_m)
        if width_m is not None:
            self._widths.add(time_s, width_m)
        oldest_s = time_s - self.config.window_s
        height, height_at = self._heights.median_since(oldest_s)
        width, width_at = self._widths.median_since(oldest_s)
        newest = max((t for t in (height_at, width_at) if t is not None), default=None)
        return FlightEstimate(height, width, None if newest is None else round(time_s - newest, 6))
