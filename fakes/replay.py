"""Replay fakes: a recording played back through the drivers' interface, one thread each.

`ReplayCamera` stands in for `drivers.royale.PicoFlexxCamera` and `ReplayImu` for
`drivers.xsens.XsensImu` (connect/close/read_latest/wait_next/status, context managers).
Timing, chosen per `ReplayClock`:
- realtime: paced to the recorded receipt times (times `speed`);
- fast: as fast as the threads go, still in recorded order;
- stepped: nothing moves until the test calls `step()`.
Sources sharing one clock deliver in the recorded relative order, whatever the mode.
Delivered items keep their device times; host times are shifted by one constant (the
replay's start minus the recording's first receipt), so ages and intervals stay right.
With `loop=True` the recording starts again after its end: every lap's device and host times
are shifted on by one lap, so time stays monotonic, and its items carry the lap as their
`epoch`, which tells a consumer that the stream restarted.
What is played is a `Playback`: a recording file, or anything else with the same three methods
(the walk simulator, `fakes/simulated.py`).
"""

from __future__ import annotations

import bisect
import collections
import itertools
import logging
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Protocol, TypeVar

from drivers.sensor import SensorClosedError, SensorFinishedError
from drivers.slot import PlaybackSlot
from drivers.threads import join_bounded
from drivers.types import DepthFrame, ImuSample, SensorState, SensorStatus
from efrs_service.recording import RecordingError, RecordingReader

log = logging.getLogger(__name__)

Timing = Literal["realtime", "fast", "stepped"]
TIMINGS: tuple[str, ...] = ("realtime", "fast", "stepped")
_JOIN_S = 3.0
_POLL_S = 0.1

T = TypeVar("T", DepthFrame, ImuSample)


class ReplayFinished(SensorFinishedError):
    """The recording has been played to its end."""


class Playback(Protocol):
    """What a replay plays: a timeline known up front, and the items, decoded as they are needed."""

    name: str

    def timeline(self, kinds: tuple[str, ...]) -> list[tuple[int, str]]: ...

    def frames(self, start: int = 0) -> Iterator[DepthFrame]: ...

    def imu_samples(self, start: int = 0) -> Iterator[ImuSample]: ...


DELIVERED_KEPT = 2048


class RecordingPlayback:
    """A recording file; every call to frames() / imu_samples() reads it afresh (one reader per thread)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.name = str(self.path)

    def timeline(self, kinds: tuple[str, ...]) -> list[tuple[int, str]]:
        return RecordingReader(self.path).timeline(kinds)

    def frames(self, start: int = 0) -> Iterator[DepthFrame]:
        with RecordingReader(self.path) as reader:
            yield from itertools.islice(reader.frames(), start, None)

    def imu_samples(self, start: int = 0) -> Iterator[ImuSample]:
        with RecordingReader(self.path) as reader:
            yield from itertools.islice(reader.imu_samples(), start, None)


def _frame_step_ns(timeline: list[tuple[int, str]]) -> int:
    times = [t for t, kind in timeline if kind == "depth"] or [t for t, _ in timeline]
    gaps = sorted(b - a for a, b in itertools.pairwise(times))
    return gaps[len(gaps) // 2] if gaps else 1_000_000


def _loopable(timeline: list[tuple[int, str]]) -> tuple[list[tuple[int, str]], dict[str, int], int]:
    """The part of a timeline that repeats without a hole, how many leading items of each kind it
    leaves out, and the lap length.

    A recording's IMU usually starts before its first frame and may end after its last; looped
    as they are, those stretches would leave the camera silent at every seam for longer than a
    frame interval. So a lap keeps the IMU from one frame interval before the first frame to the
    last frame, and the next lap's first frame follows the last one by one frame interval.
    """
    step = _frame_step_ns(timeline)
    depth = [t for t, kind in timeline if kind == "depth"]
    if not depth:
        return timeline, {}, max(1, timeline[-1][0] - timeline[0][0] + step)
    start, end = depth[0] - step // 2, depth[-1]
    kept = [(t, kind) for t, kind in timeline if start <= t <= end]
    leading: dict[str, int] = {}
    for t, kind in timeline:
        if t < start:
            leading[kind] = leading.get(kind, 0) + 1
    return kept, leading, max(1, end - depth[0] + step)


class ReplayClock:
    """Hands out turns to the replay sources of one recording, in recorded order.

    It starts when every kind in `kinds` has a connected source (or on `start()` /
    the first `step()`); events of kinds without a connected source are skipped.
    """

    def __init__(
        self, source: str | Path | Playback, timing: Timing = "realtime", *, speed: float = 1.0,
        kinds: tuple[str, ...] = ("depth", "imu"), loop: bool = False,
    ) -> None:
        if timing not in TIMINGS:
            raise ValueError(f"replay timing must be one of {TIMINGS}, got {timing!r}")
        if not speed > 0:
            raise ValueError(f"replay speed must be > 0, got {speed!r}")
        unknown = set(kinds) - {"depth", "imu"}
        if unknown or not kinds:
            raise ValueError(f"replay kinds must be depth and/or imu, got {kinds!r}")
        self.playback: Playback = RecordingPlayback(source) if isinstance(source, str | Path) else source
        self.path = Path(self.playback.name)
        self.timing: Timing = timing
        self.speed = float(speed)
        self.kinds = tuple(kinds)
        self.loop = bool(loop)
        self._timeline = self.playback.timeline(self.kinds)
        if self.loop and not self._timeline:
            raise RecordingError(f"{self.path}: nothing to loop over")
        # Items of each kind a source passes over before its first turn (a looped replay's trim).
        self.leading: dict[str, int] = {}
        self.lap_ns = 1
        if self.loop:
            self._timeline, self.leading, self.lap_ns = _loopable(self._timeline)
        self._by_kind: dict[str, list[int]] = {k: [] for k in self.kinds}
        for index, (_t, kind) in enumerate(self._timeline):
            self._by_kind[kind].append(index)
        self._first_ns = self._timeline[0][0] if self._timeline else 0
        self._cond = threading.Condition()
        self._attached: set[str] = set()
        self._started = False
        self._start_mono = 0
        self._paused_at: int | None = None
        self._next = 0
        self._allowed = 0
        self._last_ns: int | None = None
        # The last deliveries, in order: (timeline index, kind), for tests of the ordering. Short:
        # at 100 000 a served replay filled it for 11 minutes (~10 MB), which read as a leak.
        self.delivered: collections.deque[tuple[int, str]] = collections.deque(maxlen=DELIVERED_KEPT)

    # -- the looped timeline: event i is recorded event i % n of lap i // n --------------------

    def _event(self, index: int) -> tuple[int, str]:
        n = len(self._timeline)
        lap, k = divmod(index, n)
        t, kind = self._timeline[k]
        return t + lap * self.lap_ns, kind

    @property
    def _end(self) -> float:
        return float("inf") if self.loop else len(self._timeline)

    # -- queries -----------------------------------------------------------------------

    @property
    def offset_ns(self) -> int:
        """Added to every recorded host time on delivery."""
        with self._cond:
            return self._start_mono - self._first_ns if self._started else 0

    def count(self, kind: str) -> int:
        return len(self._by_kind.get(kind, []))

    def now_ns(self) -> int:
        """The replay's present in host time: the real clock in realtime mode, else the
        (shifted) receipt time of the last event delivered."""
        if self.timing == "realtime":
            return time.monotonic_ns()
        with self._cond:
            if self._last_ns is None:
                return self._start_mono
            return self._last_ns + self._start_mono - self._first_ns

    @property
    def finished(self) -> bool:
        with self._cond:
            return self._next >= self._end

    @property
    def paused(self) -> bool:
        with self._cond:
            return self._paused_at is not None

    # -- control -----------------------------------------------------------------------

    def start(self) -> None:
        with self._cond:
            self._start_locked()

    def _start_locked(self) -> None:
        if not self._started:
            self._started = True
            self._start_mono = time.monotonic_ns()
            self._skip_unattached()
            self._cond.notify_all()

    def pause(self) -> None:
        """Hold every delivery until resume(); a realtime replay then goes on where it stopped."""
        with self._cond:
            if self._paused_at is None:
                self._paused_at = time.monotonic_ns()

    def resume(self) -> None:
        with self._cond:
            if self._paused_at is not None:
                if self._started:
                    self._start_mono += time.monotonic_ns() - self._paused_at
                self._paused_at = None
                self._cond.notify_all()

    def attach(self, kind: str) -> None:
        if kind not in self._by_kind:
            raise ValueError(f"this replay clock plays {self.kinds}, not {kind!r}")
        with self._cond:
            if kind in self._attached:
                raise RuntimeError(f"a {kind} source is already connected to this replay clock")
            self._attached.add(kind)
            if self._attached >= set(self.kinds):
                self._start_locked()
            self._skip_unattached()
            self._cond.notify_all()

    def detach(self, kind: str) -> None:
        with self._cond:
            self._attached.discard(kind)
            self._skip_unattached()
            self._cond.notify_all()

    def step(self, kind: str | None = None, timeout_s: float = 5.0) -> str:
        """Stepped mode: let the next event (of `kind`, with everything recorded before it)
        be delivered, and wait until it has been. Returns the kind delivered."""
        if self.timing != "stepped":
            raise RuntimeError(f"step() needs timing='stepped'; this replay is {self.timing!r}")
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._start_locked()
            target = self._next
            while target < self._end and (
                self._event(target)[1] not in self._attached
                or (kind is not None and self._event(target)[1] != kind)
            ):
                target += 1
                if self.loop and target - self._next > len(self._timeline):
                    raise RuntimeError(f"no {kind} source is connected to step")
            if target >= self._end:
                raise ReplayFinished(f"replay:{self.path}: no {kind or 'event'} left to step to")
            if self._event(target)[1] not in self._attached:
                raise RuntimeError(f"no {kind} source is connected to step")
            self._allowed = max(self._allowed, target + 1)
            self._cond.notify_all()
            while self._next <= target:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(f"replay:{self.path}: event {target} not delivered within {timeout_s} s")
                self._cond.wait(min(remaining, _POLL_S))
            return self._event(target)[1]

    # -- used by the sources' threads ----------------------------------------------------

    @property
    def timeline(self) -> list[tuple[int, str]]:
        """(recorded host time, kind) of every event this clock plays, in order."""
        return list(self._timeline)

    def index(self, kind: str, nth: int, lap: int = 0) -> int:
        return lap * len(self._timeline) + self._by_kind[kind][nth]

    def pending(self, kind: str) -> tuple[int, int]:
        """(lap, nth) of the first `kind` item not yet past: where a (re)connected source starts."""
        with self._cond:
            n = len(self._timeline)
            lap, k = divmod(self._next, n) if n else (0, 0)
            return lap, bisect.bisect_left(self._by_kind[kind], k)

    def wait_until_near(self, index: int, lead_ns: int, stop: threading.Event) -> bool:
        """Realtime: block until `lead_ns` before event `index` is due (at once in other modes, or
        while not started or paused: wait_turn then holds it). False if `stop` was set."""
        if self.timing != "realtime":
            return not stop.is_set()
        with self._cond:
            while not stop.is_set():
                if not self._started or self._paused_at is not None:
                    return True
                due = self._start_mono + (self._event(index)[0] - self._first_ns) / self.speed - lead_ns
                remaining = (due - time.monotonic_ns()) / 1e9
                if remaining <= 0:
                    return True
                self._cond.wait(min(remaining, _POLL_S))
            return False

    def wait_turn(self, index: int, stop: threading.Event) -> bool | None:
        """Block until event `index` may be delivered: True; None if it was skipped (its
        source was not connected when its turn came); False if `stop` was set."""
        with self._cond:
            while True:
                if stop.is_set():
                    return False
                if index < self._next:
                    return None
                if index == self._next and self._started and self._paused_at is None:
                    if self.timing == "fast":
                        return True
                    if self.timing == "stepped":
                        if index < self._allowed:
                            return True
                    else:
                        due = self._start_mono + (self._event(index)[0] - self._first_ns) / self.speed
                        remaining = (due - time.monotonic_ns()) / 1e9
                        if remaining <= 0:
                            return True
                        self._cond.wait(min(remaining, _POLL_S))
                        continue
                self._cond.wait(_POLL_S)

    def done(self, index: int) -> None:
        with self._cond:
            if index + 1 > self._next:
                self._next = index + 1
                self._last_ns, kind = self._event(index)
                self.delivered.append((index, kind))
            self._skip_unattached()
            self._cond.notify_all()

    def _skip_unattached(self) -> None:
        if not self._started:
            return  # sources may still be connecting: nothing is skipped yet
        skipped = 0
        while self._next < self._end and self._event(self._next)[1] not in self._attached:
            self._next += 1
            skipped += 1
            if skipped > len(self._timeline):  # a looped replay with nothing attached: wait for a source
                break


class _ReplaySource(PlaybackSlot[T]):
    kind = ""
    history_default = 1024

    def __init__(
        self, source: str | Path | Playback, timing: Timing | None = None, *, clock: ReplayClock | None = None,
        speed: float = 1.0, history_size: int | None = None, loop: bool = False,
    ) -> None:
        path = Path(source.name) if not isinstance(source, str | Path) else Path(source)
        if clock is None:
            clock = ReplayClock(source, timing or "realtime", speed=speed, kinds=(self.kind,), loop=loop)
        elif clock.path != path:
            raise ValueError(f"replay clock plays {clock.path}, not {path}")
        elif timing is not None and timing != clock.timing:
            raise ValueError(f"timing {timing!r} differs from the shared clock's {clock.timing!r}")
        if clock.count(self.kind) == 0:
            raise RecordingError(f"{path}: recording has no {self.noun}s to replay")
        super().__init__(history_size if history_size is not None else self.history_default)
        self.path = path
        self.clock = clock
        self._skipped = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._decode_ns = 2e6  # running estimate of one item's decode time

    @property
    def _decode_lead_ns(self) -> int:
        return int(2 * self._decode_ns + 1e6)

    # -- lifecycle ---------------------------------------------------------------------

    def connect(self) -> _ReplaySource[T]:
        if self._thread is not None:
            return self
        with self._cond:
            self._state = SensorState.CONNECTING
            self._finished = False
        self._stop.clear()
        self.clock.attach(self.kind)
        self._thread = threading.Thread(target=self._run, name=f"replay-{self.kind}-{self.path.name}", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            self.clock.detach(self.kind)
            join_bounded(thread, _JOIN_S, f"replay:{self.path}: {self.kind} thread")
        with self._cond:
            self._state = SensorState.CLOSED
            self._latest = None
            self._cond.notify_all()

    def __enter__(self) -> _ReplaySource[T]:
        return self.connect()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # -- consumers ---------------------------------------------------------------------

    def _name(self) -> str:
        return self._source()

    def _now_ns(self) -> int:
        return self.clock.now_ns()  # the replay's clock: ages as they were when recorded

    def _stop_waiting(self) -> None:
        if self._state is SensorState.CLOSED:
            raise SensorClosedError(f"{self._source()}: replay is closed")
        if self._finished:
            raise ReplayFinished(f"{self._source()}: recording played to its end")

    def step(self, timeout_s: float = 5.0) -> T:
        """Stepped mode: deliver this source's next item (and all recorded before it); return it."""
        if self._thread is None:
            raise RuntimeError(f"{self._source()}: connect() before step()")
        self.clock.step(self.kind, timeout_s)
        with self._cond:
            assert self._latest is not None
            return self._latest

    def history(self) -> list[T]:
        with self._cond:
            return list(self._history)

    @property
    def is_connected(self) -> bool:
        return self._thread is not None

    @property
    def status(self) -> SensorStatus:
        with self._cond:
            rate = self._rate_hz_locked()
            return SensorStatus(
                source=self._source(),
                state=self._state,
                frames=self._delivered,
                reconnects=0,
                last_error=self._last_error,
                extra={
                    "fake": True,
                    "timing": self.clock.timing,
                    "speed": self.clock.speed,
                    "recorded": self.clock.count(self.kind),
                    "loop": self.clock.loop,
                    "paused": self.clock.paused,
                    "skipped": self._skipped,
                    "finished": self._finished,
                    "fps": round(rate, 2),
                },
            )

    # -- the replay thread ---------------------------------------------------------------

    def _source(self) -> str:
        return f"replay:{self.path}"

    def _shift(self, item: T, offset_ns: int, lap: int) -> T:
        raise NotImplementedError

    def _items(self, start: int) -> Any:
        raise NotImplementedError

    def _run(self) -> None:
        try:
            with self._cond:
                self._state = SensorState.STREAMING
            count = self.clock.count(self.kind)
            first_lap, start = self.clock.pending(self.kind)
            laps = itertools.count(first_lap) if self.clock.loop else range(first_lap, 1)
            for lap in laps:
                begin, start = start, 0
                skip = self.clock.leading.get(self.kind, 0)
                items = iter(self._items(begin + skip))
                for nth in range(begin, count):
                    index = self.clock.index(self.kind, nth, lap)
                    # Decode just before the item is due, not just after the last one went out:
                    # that is when the consumer works on it, and the two would fight for the GIL.
                    if not self.clock.wait_until_near(index, self._decode_lead_ns, self._stop):
                        return
                    t0 = time.perf_counter_ns()
                    item = next(items, None)
                    if item is None:
                        break  # fewer items than the timeline announced
                    self._decode_ns = 0.9 * self._decode_ns + 0.1 * (time.perf_counter_ns() - t0)
                    turn = self.clock.wait_turn(index, self._stop)
                    if turn is False:
                        return
                    if turn is None:
                        with self._cond:
                            self._skipped += 1
                        continue
                    shifted = self._shift(item, self.clock.offset_ns, lap)
                    last = not self.clock.loop and nth == count - 1
                    with self._cond:
                        self._deliver_locked(shifted)
                        if last:  # before the clock hears of it, so a finished clock means finished sources
                            self._finished = True
                            self._state = SensorState.STALE
                        self._cond.notify_all()
                    self.clock.done(index)
            with self._cond:
                self._finished = True
                self._state = SensorState.STALE
                self._cond.notify_all()
        except Exception as exc:  # the thread must report, not die silently
            log.error("replay:%s: %s replay failed: %s", self.path, self.kind, exc)
            with self._cond:
                self._state = SensorState.FAILED
                self._last_error = str(exc)
                self._cond.notify_all()
            self.clock.detach(self.kind)


class ReplayCamera(_ReplaySource[DepthFrame]):
    """Depth frames of a recording, through PicoFlexxCamera's interface."""

    kind = "depth"
    noun = "frame"
    history_default = 32  # a frame is ~0.5 MB: a long history would be most of a served replay's memory

    def _items(self, start: int) -> Any:
        return self.clock.playback.frames(start)

    def _shift(self, item: DepthFrame, offset_ns: int, lap: int) -> DepthFrame:
        lap_ns = lap * self.clock.lap_ns
        return DepthFrame(item.device_time_ns + lap_ns, item.host_time_ns + offset_ns + lap_ns, item.points,
                          item.confidence, item.sequence, epoch=lap)


class ReplayImu(_ReplaySource[ImuSample]):
    """IMU samples of a recording, through XsensImu's interface."""

    kind = "imu"
    noun = "IMU sample"

    def _items(self, start: int) -> Any:
        return self.clock.playback.imu_samples(start)

    def _shift(self, item: ImuSample, offset_ns: int, lap: int) -> ImuSample:
        lap_ns = lap * self.clock.lap_ns
        return ImuSample(item.device_time_ns + lap_ns, item.host_time_ns + offset_ns + lap_ns, item.quaternion,
                         item.acceleration, item.rate_of_turn, item.packet_counter, epoch=lap)


def open_replay(
    source: str | Path | Playback, timing: Timing = "realtime", speed: float = 1.0, loop: bool = False,
    frame_history: int | None = None,
) -> tuple[ReplayCamera, ReplayImu]:
    """A camera and an IMU replaying one recording on a shared clock (not yet connected)."""
    clock = ReplayClock(source, timing, speed=speed, loop=loop)
    return ReplayCamera(source, clock=clock, history_size=frame_history), ReplayImu(source, clock=clock)
