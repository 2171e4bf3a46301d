"""The consumer side of a playback sensor (`sensor.py`'s contract): the newest item, the history an
IMU is drained from, the delivery rate, and waiting for the next item.

The replay fakes and the `rrf` source both play recorded items from a thread of their own into
this slot; what differs between them is only what ends a wait (`_stop_waiting`), whose clock an
item's age is read on (`_now_ns`) and what the sensor is called (`_name`).
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Generic, TypeVar

from drivers.sensor import ImuBatch, batch_after, fresh_or_raise
from drivers.types import DepthFrame, ImuSample, SensorState

T = TypeVar("T", DepthFrame, ImuSample)
POLL_S = 0.1  # how often a waiting consumer looks again at what would end its wait
RATE_WINDOW = 64  # deliveries the rate is measured over


class PlaybackSlot(Generic[T]):
    """Holds what the playing thread delivered, under one condition variable."""

    noun = ""

    def __init__(self, history: int) -> None:
        self._cond = threading.Condition()
        self._latest: T | None = None
        self._delivered = 0
        self._history: collections.deque[T] = collections.deque(maxlen=history)
        self._times: collections.deque[int] = collections.deque(maxlen=RATE_WINDOW)
        self._state = SensorState.CLOSED
        self._last_error: str | None = None
        self._finished = False

    # -- what the subclass says ------------------------------------------------------------
    def _name(self) -> str:
        raise NotImplementedError

    def _now_ns(self) -> int:
        """Now on the clock the items' host times are on."""
        raise NotImplementedError

    def _stop_waiting(self) -> None:
        """Raises what ends a wait for the next item (closed, played out, failed); the condition is held."""
        raise NotImplementedError

    # -- the playing thread ------------------------------------------------------------------
    def _deliver_locked(self, item: T) -> None:
        """The condition must be held; the caller notifies once it has said all it has to."""
        self._latest = item
        self._delivered += 1
        self._history.append(item)
        self._times.append(time.monotonic_ns())

    # -- consumers --------------------------------------------------------------------------
    def read_latest(self, max_age_s: float | None = None) -> T:
        """The newest item; TimeoutError if there is none or it is older than `max_age_s`."""
        with self._cond:
            item, state = self._latest, self._state
        return fresh_or_raise(item, self._now_ns(), max_age_s, self._name(), self.noun, state)

    def wait_next(self, timeout_s: float) -> T:
        """The first item delivered after this call; TimeoutError after `timeout_s`, or what
        `_stop_waiting` raises."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            seen = self._delivered
            while self._delivered == seen:
                self._stop_waiting()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"{self._name()}: no new {self.noun} within {timeout_s} s")
                self._cond.wait(min(remaining, POLL_S))
            assert self._latest is not None
            return self._latest

    def drain(self, cursor: int = 0) -> ImuBatch:
        """The items delivered after item number `cursor` (1-based), oldest first."""
        with self._cond:
            return batch_after(list(self._history), self._delivered, cursor)  # type: ignore[arg-type]

    def _rate_hz_locked(self) -> float:
        times = self._times
        if len(times) < 2 or times[-1] <= times[0]:
            return 0.0
        return (len(times) - 1) / ((times[-1] - times[0]) / 1e9)
