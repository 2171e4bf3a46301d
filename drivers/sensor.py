"""The one contract every camera and IMU meets: the live drivers, the replay fakes and the simulator.

A sensor runs its own acquisition thread and keeps the newest item in a slot:
- `connect()` starts it and returns the sensor; it raises what went wrong if the device cannot
  be opened at all (a driver that later loses the device reconnects by itself);
- `close()` stops it; any number of calls, from any state;
- `read_latest(max_age_s)` is the newest item now, `wait_next(timeout_s)` the first one after the
  call. Both raise one set of exceptions, whatever the class:
  `TimeoutError` (nothing new, or too old), `SensorClosedError` (not connected, or closed while
  waiting), `SensorFinishedError` (a finite source, such as a replay, has played out);
- `status` is what the sensor says about itself (state, counts, last error).

The IMU also keeps every sample in order for the processing loop, which must hand each one to
the synchroniser exactly once: `drain(cursor)` returns the samples numbered after `cursor`.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import TracebackType
from typing import Protocol, Self, TypeVar, runtime_checkable

from drivers.types import DepthFrame, ImuSample, SensorState, SensorStatus

T = TypeVar("T", DepthFrame, ImuSample)


class SensorClosedError(RuntimeError):
    """The sensor is not connected (never connected, or closed, possibly while a caller waited)."""


class SensorFinishedError(EOFError):
    """A finite source has delivered its last item; nothing more will come."""


@dataclass(frozen=True, slots=True)
class ImuBatch:
    """IMU samples numbered `cursor - len(samples) + 1 .. cursor`, oldest first.

    `missed` counts the samples after the caller's cursor that were no longer held (a caller
    that drains too seldom); the next call passes `cursor` back.
    """

    samples: tuple[ImuSample, ...]
    cursor: int
    missed: int = 0


@runtime_checkable
class Sensor(Protocol):
    def connect(self) -> Self: ...

    def close(self) -> None: ...

    @property
    def is_connected(self) -> bool: ...

    @property
    def status(self) -> SensorStatus: ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...


@runtime_checkable
class Camera(Sensor, Protocol):
    def read_latest(self, max_age_s: float | None = None) -> DepthFrame: ...

    def wait_next(self, timeout_s: float) -> DepthFrame: ...


@runtime_checkable
class Imu(Sensor, Protocol):
    def read_latest(self, max_age_s: float | None = None) -> ImuSample: ...

    def wait_next(self, timeout_s: float) -> ImuSample: ...

    def drain(self, cursor: int = 0) -> ImuBatch: ...


def batch_after(history: list[ImuSample], newest: int, cursor: int) -> ImuBatch:
    """The `ImuBatch` after `cursor` from a history whose last sample is number `newest`.

    Samples are numbered from 1 in delivery order; `history` holds the most recent ones.
    """
    wanted = max(0, newest - max(cursor, 0))
    held = min(wanted, len(history))
    samples = tuple(history[len(history) - held :]) if held else ()
    return ImuBatch(samples, newest, wanted - held)


def fresh_or_raise(item: T | None, now_ns: int, max_age_s: float | None, source: str, noun: str,
                   state: SensorState) -> T:  # fmt: skip
    """`read_latest`'s answer, the same for every driver: the newest item, or TimeoutError that
    says why not (none yet, or older than `max_age_s` on the clock of its host time). Stale data
    is never handed on as fresh."""
    if item is None:
        raise TimeoutError(f"{source}: no {noun} yet (state {state.value})")
    if max_age_s is not None:
        age = (now_ns - item.host_time_ns) / 1e9
        if age > max_age_s:
            raise TimeoutError(f"{source}: newest {noun} is {age:.3f} s old (max {max_age_s:g} s; state {state.value})")
    return item
