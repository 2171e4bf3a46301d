"""Playing a Royale recording (.rrf) through the SDK, with the live driver's open, listener and copy code.

An .rrf holds raw phase data: depth only exists once Royale's processing has run on playback, so there is
no way around the SDK. Royale plays it on its own thread through the normal IDepthDataListener; the
frame is copied there (DepthConverter, as live) into a short queue that the caller's thread drains.

A recording, unlike a camera, can wait, so nothing is dropped for a slow consumer. Where Royale >= 4
offers `asReplay()`, the playback runs unpaced (`useTimestamps(False)`: the caller sets the pace) and a
small flow thread pauses it when the queue fills and resumes it once drained (SDK calls inside the
callback are undefined, and the consumer may be away for long). Beyond that, and on Royale 3.21, which
has no controls and plays at the recorded rate, the callback waits for room: Royale's thread may block
in onNewData, which for a playback only holds it back.

The end: with asReplay(), once `frameCount()` frames have come (silence before that means the SDK gave up
on a damaged file); without, when no frame has come for `idle_timeout_s`.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from drivers.royale.convert import DepthConverter
from drivers.royale.errors import CameraNotFoundError, CameraSdkError, RrfError
from drivers.royale.loader import load_roypy
from drivers.royale.session import SdkCaller, Session, open_recording, start_capture
from drivers.threads import join_bounded
from drivers.types import DepthFrame

log = logging.getLogger(__name__)

SUFFIX = ".rrf"
_HIGH, _LOW, _CAP = 6, 2, 32  # queued frames: pause at, resume at, the callback waits at (~0.5 MB each)
_JOIN_S = 3.0
_POLL_S = 0.05


@dataclass(frozen=True)
class RrfInfo:
    path: Path
    camera_id: str
    camera_name: str
    use_case: str
    fps: int | None
    width: int | None
    height: int | None
    lens: dict[str, float] | None
    royale_version: str
    frame_count: int | None  # None: this roypy has no asReplay() to ask
    file_version: int | None

    @property
    def controls(self) -> bool:
        return self.frame_count is not None


def check_rrf_path(path: str | Path) -> Path:
    """`path` if it names an existing .rrf file, else RrfError saying what is wrong (before any SDK)."""
    path = Path(path)
    if path.is_dir():
        raise RrfError(f"{path}: is a directory, not a Royale recording (.rrf)")
    if not path.exists():
        raise RrfError(f"{path}: no such file")
    if path.suffix.lower() != SUFFIX:
        raise RrfError(f"{path}: not a Royale recording: expected an {SUFFIX} file, got {path.suffix or 'no suffix'!r}")
    return path


class RrfPlayer:
    """One pass over one recording: open() (raises what is wrong), then iterate frames() once."""

    def __init__(
        self, path: str | Path, *, roypy_module: ModuleType | None = None, idle_timeout_s: float | None = None,
        first_frame_timeout_s: float = 10.0, announce: bool = True,
    ) -> None:  # fmt: skip
        self.path = Path(path)
        self._roypy = roypy_module
        self._idle_s = idle_timeout_s
        self._first_s = float(first_frame_timeout_s)
        self._announce = announce  # False: a looped source's next lap, which is no news
        self._converter = DepthConverter()
        self._sdk = threading.RLock()  # open, pause/resume and close may come from different threads
        self._cond = threading.Condition()
        self._queue: collections.deque[DepthFrame] = collections.deque()
        self._session: Session | None = None
        self._replay: SdkCaller | None = None
        self._paused = False
        self._closing = False
        self._flow: threading.Thread | None = None
        self._copied = 0  # onNewData calls; touched by Royale's thread only
        self.received = 0
        self.dropped = 0
        self.info: RrfInfo | None = None

    @property
    def roypy(self) -> ModuleType | None:
        """The roypy module in use, once open() found it."""
        return self._roypy

    # --- opening --------------------------------------------------------------------------------
    def open(self) -> RrfInfo:
        path = check_rrf_path(self.path)
        roypy = self._roypy if self._roypy is not None else load_roypy()
        self._roypy = roypy
        with self._sdk:
            try:
                session = open_recording(roypy, str(path), on_data=self._on_data, on_event=self._on_event)
            except CameraNotFoundError as exc:
                raise RrfError(f"{path}: the Royale SDK cannot play it ({exc})") from exc
            except CameraSdkError as exc:
                raise RrfError(f"{path}: the Royale SDK refused it as a recording: {exc}") from exc
            except RuntimeError as exc:  # createCamera itself raising: the typemap's way of saying no
                raise RrfError(f"{path}: the Royale SDK cannot play it: {exc}") from exc
            self._session = session
            try:
                count, version = self._take_controls(session)
            except BaseException:
                self.close()
                raise
        si = session.info
        fps = si.fps_nominal
        if self._idle_s is None:
            self._idle_s = max(1.0, 5.0 / fps) if fps else 2.0
        self.info = RrfInfo(path, si.camera_id, si.camera_name, si.use_case, fps, si.width, si.height, si.lens,
                            si.royale_version, count, version)  # fmt: skip
        log.log(
            logging.INFO if self._announce else logging.DEBUG,
            "playing %s: %s %s, %s (%s fps), %s frames, Royale %s%s", path, si.camera_name, si.camera_id, si.use_case,
            fps, "?" if count is None else count, si.royale_version,
            "" if count is not None else " without asReplay(): played at the recorded rate, its end found by silence",
        )  # fmt: skip
        return self.info

    def _take_controls(self, session: Session) -> tuple[int | None, int | None]:
        cast = getattr(session.cam, "asReplay", None)
        if cast is None:  # Royale 3.21
            return None, None
        try:
            replay = SdkCaller(session.roypy, cast())
        except (SystemError, RuntimeError) as exc:  # SystemError: a live camera, not a recording
            raise RrfError(f"{self.path}: the Royale SDK did not open it as a recording ({exc})") from exc
        try:
            replay("loop", False)  # the end of the file must be the end
            replay("useTimestamps", False)  # the caller paces; the queue's pause/resume holds the SDK back
            count, version = int(replay("frameCount")), int(replay("getFileVersion"))
        except CameraSdkError as exc:
            raise RrfError(f"{self.path}: the Royale SDK's replay controls failed: {exc}") from exc
        self._replay = replay
        return count, version

    # --- Royale's thread ------------------------------------------------------------------------
    def _on_data(self, data: Any) -> None:
        host_ns = time.monotonic_ns()
        self._copied += 1
        try:
            frame = self._converter.convert(data, sequence=self._copied, host_time_ns=host_ns)
        except Exception as exc:
            with self._cond:
                self.received += 1
                self.dropped += 1
                dropped = self.dropped
                self._cond.notify_all()
            if dropped == 1 or dropped % 100 == 0:
                log.warning("%s: dropped frame %d (%d so far): copy failed: %s", self.path, self._copied, dropped, exc)
            return
        with self._cond:
            while len(self._queue) >= _CAP and not self._closing:
                self._cond.wait(_POLL_S)
            self.received += 1
            if not self._closing:
                self._queue.append(frame)
            self._cond.notify_all()

    def _on_event(self, severity: int, description: str, event_type: int) -> None:
        if severity >= 1:
            log.warning("%s: SDK event (severity %d, type %d): %s", self.path, severity, event_type, description)

    # --- the flow thread: pause() when the queue fills, resume() when it has drained ---------------
    def _regulate(self) -> None:
        while True:
            with self._cond:
                while not self._closing and (self._paused or len(self._queue) < _HIGH) and (
                    not self._paused or len(self._queue) > _LOW
                ):
                    self._cond.wait(_POLL_S)
                if self._closing:
                    return
                method, paused = ("resume", False) if self._paused else ("pause", True)
            try:
                self._control(method, paused)
            except RrfError as exc:  # the callback's wait for room still holds the SDK back
                log.error("%s: %s; pausing the playback no longer", self.path, exc)
                return

    def _control(self, method: str, paused: bool) -> None:
        with self._sdk:
            if self._replay is None:
                return
            try:
                self._replay(method)
            except CameraSdkError as exc:
                raise RrfError(f"{self.path}: the Royale SDK's {method}() failed: {exc}") from exc
            with self._cond:
                self._paused = paused

    # --- the caller's thread --------------------------------------------------------------------
    def frames(self, stop: threading.Event | None = None) -> Iterator[DepthFrame]:
        """The recording's frames in order, until its end or `stop`; closes the player when done."""
        if self._session is None or self.info is None:
            raise RuntimeError(f"{self.path}: open() the player before frames()")
        stop = stop if stop is not None else threading.Event()
        expected = self.info.frame_count
        try:
            with self._sdk:
                try:
                    start_capture(self._session)
                except CameraSdkError as exc:
                    raise RrfError(f"{self.path}: the Royale SDK cannot play it: {exc}") from exc
                if self._replay is not None:
                    self._flow = threading.Thread(target=self._regulate, name=f"rrf-flow-{self.path.name}", daemon=True)
                    self._flow.start()
            wait_s, last_stamp = self._first_s, 0
            while not stop.is_set():
                frame, received = self._take(stop, wait_s, expected)
                if frame is None:
                    if stop.is_set() or (expected is not None and received >= expected):
                        return
                    if expected is None:
                        log.info("%s: no frame for %.1f s: taken as the end (%d frames)", self.path, wait_s, received)
                        return
                    raise RrfError(f"{self.path}: the Royale SDK stopped after {received} of the {expected} frames "
                                   "the recording holds; is it damaged or cut short?")  # fmt: skip
                if expected is not None and frame.sequence > expected:
                    return  # played on past its end: the SDK looped after all
                if frame.device_time_ns and frame.device_time_ns < last_stamp:
                    log.warning("%s: timestamps went back after %d frames: the SDK restarted it; stopping there",
                                self.path, frame.sequence - 1)  # fmt: skip
                    return
                last_stamp = frame.device_time_ns
                wait_s = self._idle_s or 2.0
                yield frame
                if expected is not None and frame.sequence >= expected:
                    return
        finally:
            self.close()

    def _take(self, stop: threading.Event, wait_s: float, expected: int | None) -> tuple[DepthFrame | None, int]:
        deadline = time.monotonic() + wait_s
        with self._cond:
            while not self._queue and not stop.is_set() and not (expected is not None and self.received >= expected):
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                # A paused playback is resumed by the flow thread once the queue is this low: not silence.
                if self._paused:
                    deadline = time.monotonic() + wait_s
                self._cond.wait(min(_POLL_S, remaining))
            frame = self._queue.popleft() if self._queue else None
            self._cond.notify_all()  # room for the callback, and news for the flow thread
            return frame, self.received

    def close(self) -> None:
        """Stop the playback and let go of the SDK's objects; safe to call any number of times."""
        with self._cond:
            self._closing = True  # a callback waiting for room returns now, so stopCapture can
            self._cond.notify_all()
        flow, self._flow = self._flow, None
        if flow is not None and flow is not threading.current_thread():
            join_bounded(flow, _JOIN_S, f"{self.path}: flow thread")
        with self._sdk:
            session, self._session = self._session, None
            self._replay = None
            if session is not None:
                session.close()
        with self._cond:
            self._queue.clear()
