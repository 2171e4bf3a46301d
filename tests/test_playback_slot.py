"""The playback sensors' shared consumer side (drivers/slot.py), on its own."""

from __future__ import annotations

import threading
import time

import pytest

from drivers.sensor import SensorClosedError
from drivers.slot import PlaybackSlot
from drivers.types import ImuSample


class _Slot(PlaybackSlot[ImuSample]):
    noun = "IMU sample"

    def __init__(self) -> None:
        super().__init__(history=3)
        self.now_ns = 0
        self.closed = False

    def _name(self) -> str:
        return "test-slot"

    def _now_ns(self) -> int:
        return self.now_ns

    def _stop_waiting(self) -> None:
        if self.closed:
            raise SensorClosedError("test-slot: closed")

    def deliver(self, host_ns: int) -> None:
        with self._cond:
            self._deliver_locked(ImuSample(host_ns, host_ns, (1.0, 0.0, 0.0, 0.0), None, None, host_ns))
            self._cond.notify_all()


def test_newest_item_its_age_and_the_drained_history() -> None:
    slot = _Slot()
    with pytest.raises(TimeoutError, match=r"test-slot: no IMU sample yet \(state closed\)"):
        slot.read_latest()
    for t in (10, 20, 30, 40):
        slot.deliver(t * 10**6)
    slot.now_ns = 60 * 10**6
    assert slot.read_latest(max_age_s=0.05).host_time_ns == 40 * 10**6
    with pytest.raises(TimeoutError, match=r"0\.020 s old"):
        slot.read_latest(max_age_s=0.01)
    batch = slot.drain(1)  # four delivered, three kept: the second is the oldest held
    assert [s.host_time_ns for s in batch.samples] == [20 * 10**6, 30 * 10**6, 40 * 10**6] and batch.cursor == 4
    assert slot.drain(4).samples == ()


def test_waiting_ends_with_the_next_item_a_timeout_or_what_stops_it() -> None:
    slot = _Slot()
    with pytest.raises(TimeoutError, match=r"no new IMU sample within 0\.05 s"):
        slot.wait_next(0.05)
    timer = threading.Timer(0.05, slot.deliver, args=(7,))
    timer.start()
    assert slot.wait_next(2.0).host_time_ns == 7
    timer.join()
    slot.closed = True
    started = time.monotonic()
    with pytest.raises(SensorClosedError):
        slot.wait_next(5.0)
    assert time.monotonic() - started < 0.5


def test_the_rate_is_measured_over_the_deliveries() -> None:
    slot = _Slot()
    with slot._cond:
        assert slot._rate_hz_locked() == 0.0
    for _ in range(5):
        slot.deliver(0)
        time.sleep(0.01)
    with slot._cond:
        assert 20.0 < slot._rate_hz_locked() < 150.0
