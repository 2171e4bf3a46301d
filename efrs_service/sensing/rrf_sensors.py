"""The `rrf` source: a Royale recording played through pmd's SDK as a camera and an IMU for the service.

One thread (`RrfPlayback`) takes the merged stream of `rrf_stream` (frames from the SDK, the IMU beside
them) and hands each item to `RrfCamera` or `RrfImu` when it is due: at the recorded pace (realtime), or
as fast as the SDK plays (fast). Host times are the recorded ones shifted by one constant, so ages and
intervals stay right; with `loop` the recording is opened afresh at its end, each lap shifted on by one
lap and carried as the items' `epoch`, as the replay fakes do. `RrfPlayback` is also the pair's replay
clock (pause, resume, paused, loop, finished).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from pathlib import Path
from types import ModuleType, TracebackType
from typing import TypeVar

from drivers.royale.rrf import RrfPlayer, check_rrf_path
from drivers.sensor import SensorClosedError, SensorFinishedError
from drivers.slot import PlaybackSlot
from drivers.threads import join_bounded
from drivers.types import DepthFrame, ImuSample, SensorState, SensorStatus
from efrs_service.config import RrfSource
from efrs_service.sensing.rrf_stream import CompanionImu, rrf_stream

log = logging.getLogger(__name__)

_JOIN_S = 5.0
_POLL_S = 0.1
T = TypeVar("T", DepthFrame, ImuSample)


class RrfFinished(SensorFinishedError):
    """The recording has been played to its end."""


class _Feed(PlaybackSlot[T]):
    """The consumer side of one sensor of the pair: newest item, history, waiting, status."""

    def __init__(self, playback: RrfPlayback, source: str, history: int) -> None:
        super().__init__(history)
        self._playback = playback
        self._source = source
        self._connected = False

    # -- fed by the playback thread ----------------------------------------------------------
    def _put(self, item: T) -> None:
        with self._cond:
            if not self._connected:
                return
            self._deliver_locked(item)
            self._state = SensorState.STREAMING
            self._finished = False
            self._cond.notify_all()

    def _end(self, error: str | None = None) -> None:
        with self._cond:
            if self._connected:
                self._state = SensorState.FAILED if error else SensorState.STALE
                self._finished = error is None
                self._last_error = error or self._last_error
            self._cond.notify_all()

    # -- the slot's questions ------------------------------------------------------------------
    def _name(self) -> str:
        return self._source

    def _now_ns(self) -> int:
        return self._playback.now_ns()

    def _stop_waiting(self) -> None:
        if not self._connected:
            raise SensorClosedError(f"{self._source}: not connected")
        if self._finished:
            raise RrfFinished(f"{self._source}: recording played to its end")
        if self._state is SensorState.FAILED and self.noun == "frame":
            raise SensorClosedError(f"{self._source}: playback failed: {self._last_error}")

    # -- the sensor contract -------------------------------------------------------------------
    def connect(self) -> _Feed[T]:
        with self._cond:
            if not self._connected:
                self._connected = True
                self._state = SensorState.CONNECTING
                self._finished = False
        return self

    def close(self) -> None:
        with self._cond:
            self._connected = False
            self._state = SensorState.CLOSED
            self._latest = None
            self._cond.notify_all()

    def __enter__(self) -> _Feed[T]:
        return self.connect()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    @property
    def is_connected(self) -> bool:
        return self._connected

    @property
    def status(self) -> SensorStatus:
        with self._cond:
            extra = {"fps": round(self._rate_hz_locked(), 2), "finished": self._finished, **self._playback.describe()}
            return SensorStatus(self._source, self._state, self._delivered, 0, self._last_error, extra)


class RrfCamera(_Feed[DepthFrame]):
    """The recording's frames; connect() opens it through the SDK (raising what is wrong) and plays it."""

    noun = "frame"

    def connect(self) -> RrfCamera:
        super().connect()
        try:
            self._playback.start()
        except Exception as exc:
            with self._cond:
                self._state, self._last_error = SensorState.FAILED, str(exc)
            raise
        return self

    def close(self) -> None:
        self._playback.stop()
        super().close()


class RrfImu(_Feed[ImuSample]):
    """The IMU beside the recording: a companion's samples, a level stand-in, or none."""

    noun = "IMU sample"

    def connect(self) -> RrfImu:
        super().connect()
        if self._playback.imu_kind == "none":
            with self._cond:
                self._state = SensorState.STALE
                self._last_error = "no IMU for this .rrf: its frames are stale_imu (set imu: or assume_level: true)"
        return self


class RrfPlayback:
    """The thread that plays one `RrfSource` into its camera and IMU; the pair's replay clock."""

    def __init__(self, source: RrfSource, *, timing: str | None = None, roypy_module: ModuleType | None = None) -> None:
        self.path = source.resolved_path
        self.imu_path: Path | None = source.resolved_imu
        self.assume_level = source.assume_level
        self.timing = timing or source.timing
        if self.timing not in ("realtime", "fast"):
            raise ValueError(f"an rrf source plays realtime or fast, not {self.timing!r}: the SDK plays on its thread")
        self.loop = source.loop
        self.imu_kind = "companion" if self.imu_path is not None else "assumed level" if self.assume_level else "none"
        self._roypy = roypy_module
        self.camera = RrfCamera(self, f"rrf:{self.path}", 32)
        imu_source = {"companion": f"rrf-imu:{self.imu_path}", "assumed level": "assumed-level", "none": "none"}
        self.imu = RrfImu(self, imu_source[self.imu_kind], 1024)
        self._companion: CompanionImu | None = None
        self._player: RrfPlayer | None = None  # opened, not yet playing
        self._lock = threading.Lock()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._paused_at: int | None = None
        self._offset_ns: int | None = None  # monotonic minus (recorded host time + the lap's shift)
        self._lap = 0
        self._shift_ns = 0  # added to this run's recorded times: the laps already played
        self._finished = False
        self._info: dict[str, object] = {}

    # -- opening -------------------------------------------------------------------------------
    def check(self) -> None:
        """Open the recording (and its companion) now: what is wrong shows before anything starts."""
        with self._lock:
            self._open_locked()

    def _open_locked(self) -> RrfPlayer:
        if self._player is None:
            check_rrf_path(self.path)
            if self.imu_path is not None and self._companion is None:
                self._companion = CompanionImu(self.imu_path)
            player = RrfPlayer(self.path, roypy_module=self._roypy, announce=not self._info)
            info = player.open()
            self._roypy = player.roypy  # later laps reuse the module the first found
            self._info = {"royale": info.royale_version, "use_case": info.use_case, "fps_nominal": info.fps,
                          "frames": info.frame_count, "imu": self.imu_kind, "timing": self.timing, "loop": self.loop}  # fmt: skip
            self._player = player
        return self._player

    def start(self) -> None:
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return
            player = self._open_locked()
            self._player = None
            self._stop.clear()
            with self._cond:
                self._finished = False
                if self._offset_ns is not None:  # connected again: from the start, as a new epoch, from now
                    self._lap, self._shift_ns, self._offset_ns = self._lap + 1, 0, None
            self._thread = threading.Thread(target=self._run, args=(player,), name=f"rrf-playback-{self.path.name}",
                                            daemon=True)  # fmt: skip
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        with self._lock:
            thread, self._thread = self._thread, None
            player, self._player = self._player, None
        if thread is not None and thread is not threading.current_thread():
            join_bounded(thread, _JOIN_S, f"rrf:{self.path}: playback thread")
        if player is not None:
            player.close()

    # -- the replay clock ----------------------------------------------------------------------
    def pause(self) -> None:
        with self._cond:
            if self._paused_at is None:
                self._paused_at = time.monotonic_ns()

    def resume(self) -> None:
        with self._cond:
            if self._paused_at is not None:
                if self._offset_ns is not None:
                    self._offset_ns += time.monotonic_ns() - self._paused_at
                self._paused_at = None
                self._cond.notify_all()

    @property
    def paused(self) -> bool:
        with self._cond:
            return self._paused_at is not None

    @property
    def finished(self) -> bool:
        with self._cond:
            return self._finished

    def now_ns(self) -> int:
        return time.monotonic_ns()

    @property
    def info(self) -> dict[str, object]:
        """What the SDK said of the recording when it was opened (Royale version, use case, frames)."""
        return dict(self._info)

    def describe(self) -> dict[str, object]:
        with self._cond:
            return {**self._info, "lap": self._lap, "paused": self._paused_at is not None}

    # -- the thread ------------------------------------------------------------------------------
    def _run(self, player: RrfPlayer) -> None:
        try:
            while True:
                first, last, period = self._play(player)
                if self._stop.is_set() or not self.loop or first is None:
                    break
                with self._cond:
                    self._shift_ns += last - first + period  # type: ignore[operator]
                    self._lap += 1
                with self._lock:
                    player = self._open_locked()
                    self._player = None
            if not self._stop.is_set():
                with self._cond:
                    self._finished = True
                self.camera._end()
                self.imu._end()
                log.info("rrf:%s: played to its end", self.path)
        except Exception as exc:  # the thread must report, not die silently
            log.error("rrf:%s: playback failed: %s", self.path, exc)
            self.camera._end(str(exc))
            self.imu._end(str(exc) if self.imu_kind != "none" else None)
        finally:
            player.close()

    def _play(self, player: RrfPlayer) -> tuple[int | None, int | None, int]:
        """One lap; returns its first and last frame's recorded host times and its frame period."""
        assert player.info is not None
        fps = player.info.fps
        items = rrf_stream(player.frames(self._stop), name=str(self.path), fps=fps, companion=self._companion,
                           assume_level=self.assume_level)  # fmt: skip
        first = last = None
        lead: list[ImuSample] = []  # the companion's samples before the first frame: history, due at once
        with contextlib.closing(items):
            for item in items:
                with self._cond:
                    lap, shift = self._lap, self._shift_ns
                    if self._offset_ns is None:
                        if not isinstance(item, DepthFrame):
                            lead.append(item)
                            continue
                        self._offset_ns = time.monotonic_ns() - (item.host_time_ns + shift)  # the first frame: now
                for sample in lead:
                    self._deliver(sample, shift, lap)
                lead.clear()
                if not self._wait_due(item.host_time_ns + shift):
                    break
                if isinstance(item, DepthFrame):
                    first = item.host_time_ns if first is None else first
                    last = item.host_time_ns
                self._deliver(item, shift, lap)
        return first, last, int(1e9 / fps) if fps else 40_000_000

    def _deliver(self, item: DepthFrame | ImuSample, shift: int, lap: int) -> None:
        with self._cond:
            offset = self._offset_ns
        assert offset is not None
        if isinstance(item, DepthFrame):
            self.camera._put(DepthFrame(item.device_time_ns + shift, item.host_time_ns + shift + offset, item.points,
                                        item.confidence, item.sequence, epoch=lap))  # fmt: skip
        else:
            self.imu._put(ImuSample(item.device_time_ns + shift, item.host_time_ns + shift + offset, item.quaternion,
                                    item.acceleration, item.rate_of_turn, item.packet_counter, epoch=lap))  # fmt: skip

    def _wait_due(self, recorded_ns: int) -> bool:
        """Realtime: until the item is due (held while paused); False once stopped."""
        with self._cond:
            while not self._stop.is_set():
                if self._paused_at is not None:
                    self._cond.wait(_POLL_S)
                    continue
                if self.timing == "fast":
                    return True
                assert self._offset_ns is not None
                remaining = (recorded_ns + self._offset_ns - time.monotonic_ns()) / 1e9
                if remaining <= 0:
                    return True
                self._cond.wait(min(remaining, _POLL_S))
            return False
