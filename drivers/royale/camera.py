"""PicoFlexxCamera: the pmd CamBoard pico flexx through Royale's `roypy`, with a reconnecting watchdog.

Threads: Royale's own thread runs onNewData, which only copies the frame into the latest-value slot;
the driver's watchdog thread is the only one besides the caller's that talks to the camera.
"""

from __future__ import annotations

import functools
import logging
import statistics
import threading
import time
from collections import deque
from types import ModuleType, TracebackType
from typing import Any

from drivers.royale.convert import DepthConverter
from drivers.royale.errors import RoyaleError
from drivers.royale.loader import load_roypy
from drivers.royale.session import Session, open_session
from drivers.royale.usecase import PER_POINT_SHARE, Exposure, fastest_keeping_up, parse_fps, validate_exposure
from drivers.sensor import SensorClosedError, fresh_or_raise
from drivers.threads import join_bounded
from drivers.types import DepthFrame, SensorState, SensorStatus

log = logging.getLogger(__name__)

_FATAL = 3  # EventSeverity ROYALE_FATAL
_ERROR = 2
_EVENT_CAPTURE_STREAM = 0
_EVENT_DEVICE_DISCONNECTED = 1
_JOIN_S = 3.0
_COPY_SAMPLES = 3  # per-point copies timed before the use case is judged (the first one also probes)


class PicoFlexxCamera:
    """connect() opens the camera and starts streaming; frames via read_latest()/wait_next()."""

    def __init__(
        self,
        *,
        camera_id: str | None = None,
        use_case: str | None = None,
        exposure: Exposure = "auto",
        watchdog_s: float = 1.0,
        roypy_module: ModuleType | None = None,
        reconnect_backoff_s: float = 0.2,
        max_reconnect_backoff_s: float = 1.0,
    ) -> None:
        if not watchdog_s > 0:
            raise ValueError(f"watchdog_s must be > 0, got {watchdog_s!r}")
        if not 0 < reconnect_backoff_s <= max_reconnect_backoff_s:
            raise ValueError(
                "need 0 < reconnect_backoff_s <= max_reconnect_backoff_s, got "
                f"{reconnect_backoff_s!r} and {max_reconnect_backoff_s!r}"
            )
        self._camera_id = camera_id
        self._use_case = use_case
        self._use_case_explicit = use_case is not None
        self._exposure = validate_exposure(exposure)
        self._watchdog_s = float(watchdog_s)
        self._poll_s = min(0.1, self._watchdog_s / 5)
        self._backoff = (float(reconnect_backoff_s), float(max_reconnect_backoff_s))
        # Listing cameras is cheap next to an open, so an absent camera is looked for often and
        # the growing delay only spaces out opens that fail while the camera is listed.
        self._probe_s = min(0.1, self._backoff[0])
        self._roypy = roypy_module
        self._converter = DepthConverter()

        self._dev_lock = threading.RLock()  # serialises SDK calls of the caller and the watchdog
        self._cond = threading.Condition()  # guards everything below; never held across an SDK call
        self._session: Session | None = None
        self._generation = 0
        self._state = SensorState.CLOSED
        self._latest: DepthFrame | None = None
        self._sequence = 0
        self._frames = 0
        self._dropped = 0
        self._reconnects = 0
        self._last_error: str | None = None
        self._lost_reason: str | None = None
        self._last_frame_ns = 0
        self._frame_times: deque[int] = deque(maxlen=64)
        self._info: dict[str, object] = {}
        self._last_event: str | None = None
        self._copy_times: deque[float] = deque(maxlen=16)
        self._per_point_frames = 0  # this session's, up to _COPY_SAMPLES; then the use case is judged once
        self._judge_due = False
        self._judged_copy_s: float | None = None

        self._stop = threading.Event()
        self._wake = threading.Event()
        self._watchdog: threading.Thread | None = None

    # --- lifecycle ------------------------------------------------------------------------------
    def connect(self) -> PicoFlexxCamera:
        """Import roypy if needed, open the camera and start the watchdog. Raises what went wrong."""
        with self._dev_lock:
            if self._session is not None or (self._watchdog is not None and self._watchdog.is_alive()):
                return self  # open, or the watchdog is already reopening it
            self._stop.clear()
            self._wake.clear()
            with self._cond:
                self._state = SensorState.CONNECTING
            try:
                if self._roypy is None:
                    self._roypy = load_roypy()
                self._open()
            except Exception as exc:
                with self._cond:
                    self._state = SensorState.FAILED
                    self._last_error = str(exc)
                raise
            self._watchdog = threading.Thread(
                target=self._watch, name=f"royale-watchdog-{self._label()}", daemon=True
            )
            self._watchdog.start()
        return self

    def close(self) -> None:
        """Stop streaming and the watchdog; safe to call any number of times."""
        self._stop.set()
        self._wake.set()
        thread, self._watchdog = self._watchdog, None
        if thread is not None and thread is not threading.current_thread():
            join_bounded(thread, _JOIN_S, f"{self._label()}: watchdog")
        with self._dev_lock:
            self._teardown()
        with self._cond:
            self._state = SensorState.CLOSED
            self._latest = None
            self._cond.notify_all()

    def __enter__(self) -> PicoFlexxCamera:
        return self.connect()

    @property
    def is_connected(self) -> bool:
        return self._watchdog is not None

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # --- frames ---------------------------------------------------------------------------------
    def read_latest(self, max_age_s: float | None = None) -> DepthFrame:
        """The newest frame; TimeoutError if there is none or it is older than `max_age_s`."""
        with self._cond:
            frame, state = self._latest, self._state
        return fresh_or_raise(frame, time.monotonic_ns(), max_age_s, self._source(), "frame", state)

    def wait_next(self, timeout_s: float) -> DepthFrame:
        """The first frame that arrives after this call; TimeoutError after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            seen = self._sequence
            while True:
                if self._state is SensorState.CLOSED or (self._state is SensorState.FAILED and self._watchdog is None):
                    raise SensorClosedError(f"{self._source()}: camera is not connected (state {self._state.value})")
                frame = self._latest
                if frame is not None and frame.sequence > seen:
                    return frame
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError(
                        f"{self._source()}: no new frame within {timeout_s} s (state {self._state.value})"
                    )
                self._cond.wait(remaining)

    # --- camera settings ------------------------------------------------------------------------
    def use_cases(self) -> list[str]:
        """The use cases the connected camera offers."""
        with self._dev_lock:
            session = self._require_session()
            return [str(u) for u in session.call("getUseCases")]

    def set_use_case(self, name: str) -> None:
        """Switch use case (validated against the camera's list), then re-apply the exposure setting."""
        self._switch_use_case(name, explicit=True)

    def _switch_use_case(self, name: str, *, explicit: bool) -> None:
        with self._dev_lock:
            session = self._require_session()
            try:
                session.set_use_case(name, self._exposure)
                self._use_case = name
                self._use_case_explicit |= explicit
            finally:
                with self._cond:
                    self._last_frame_ns = time.monotonic_ns()  # the SDK pauses for eye safety on a switch
                    self._info.update(self._describe(session))

    @property
    def status(self) -> SensorStatus:
        now = time.monotonic_ns()
        with self._cond:
            times = list(self._frame_times)
            fps = 0.0
            if len(times) >= 2 and now - times[-1] < 2 * self._watchdog_s * 1e9:
                fps = (len(times) - 1) / ((times[-1] - times[0]) / 1e9)
            extra: dict[str, object] = dict(self._info)
            extra.update(
                fps=round(fps, 2),
                dropped=self._dropped,
                last_event=self._last_event,
                copy_path={None: "unknown", True: "npoints", False: "per-point"}[self._converter.uses_numpy],
                copy_ms=round(statistics.median(self._copy_times) * 1e3, 2) if self._copy_times else None,
                per_point_copy_ms=None if self._judged_copy_s is None else round(self._judged_copy_s * 1e3, 2),
            )
            return SensorStatus(
                source=self._source(),
                state=self._state,
                frames=self._frames,
                reconnects=self._reconnects,
                last_error=self._last_error,
                extra=extra,
            )

    # --- SDK callbacks (Royale's threads: copy, store, return; never call the camera) -------------
    def _on_data(self, generation: int, data: Any) -> None:
        host_ns = time.monotonic_ns()
        if generation != self._generation:
            return  # a late frame from a torn-down session
        t0 = time.perf_counter()
        try:
            frame = self._converter.convert(data, sequence=self._sequence + 1, host_time_ns=host_ns)
            copy_s = time.perf_counter() - t0
        except Exception as exc:
            with self._cond:
                self._dropped += 1
                dropped = self._dropped
            if dropped == 1 or dropped % 100 == 0:
                log.warning("%s: dropped a frame (%d so far): %s", self._label(), dropped, exc)
            return
        with self._cond:
            if generation != self._generation:
                return
            self._sequence = frame.sequence
            self._latest = frame
            self._frames += 1
            self._last_frame_ns = host_ns
            self._frame_times.append(host_ns)
            self._copy_times.append(copy_s)
            if self._state is not SensorState.STREAMING:
                self._state = SensorState.STREAMING
            self._cond.notify_all()
            if self._converter.uses_numpy is False and self._per_point_frames < _COPY_SAMPLES:
                self._per_point_frames += 1
                self._judge_due = self._per_point_frames == _COPY_SAMPLES
                if self._judge_due:
                    self._wake.set()  # the watchdog, not this SDK thread, may change the use case

    def _on_event(self, generation: int, severity: int, description: str, event_type: int) -> None:
        lost = event_type == _EVENT_DEVICE_DISCONNECTED or severity >= _FATAL
        lost |= event_type == _EVENT_CAPTURE_STREAM and severity >= _ERROR  # no frames until restarted
        with self._cond:
            self._last_event = f"severity {severity} type {event_type}: {description}"
            if lost and generation == self._generation:
                self._lost_reason = f"SDK event (severity {severity}, type {event_type}): {description}"
        if lost:
            self._wake.set()
        elif severity >= 1:
            log.warning("%s: SDK event: %s", self._label(), description)

    # --- watchdog --------------------------------------------------------------------------------
    def _watch(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self._poll_s)
            self._wake.clear()
            if self._stop.is_set():
                return
            with self._cond:
                judge, self._judge_due = self._judge_due, False
            if judge and not self._fit_use_case_to_copy():
                return
            reason = self._health_problem()
            if reason is not None:
                self._recover(reason)

    def _fit_use_case_to_copy(self) -> bool:
        """With per-point copying, move to a use case the copy keeps up with; False if none can (refused)."""
        with self._cond:
            copy_s = statistics.median(list(self._copy_times)[-_COPY_SAMPLES:])
            self._judged_copy_s = copy_s
        with self._dev_lock:
            session = self._session
            if session is None:
                return True
            current = session.info.use_case
            fps = session.info.fps_nominal or parse_fps(current)
            if fps is not None and copy_s <= PER_POINT_SHARE / fps:
                log.info("%s: per-point copy %.1f ms a frame; %s keeps up", self._label(), copy_s * 1e3, current)
                return True
            if self._use_case_explicit:
                log.warning(
                    "%s: per-point copy takes %.1f ms a frame, more than %d%% of %s's period: frames will drop "
                    "(camera_use_case is set, so it stays)", self._label(), copy_s * 1e3, PER_POINT_SHARE * 100,
                    current,
                )  # fmt: skip
                return True
            offered = session.info.offered_use_cases
            choice = fastest_keeping_up(copy_s, offered, session._streams_of)
            share = PER_POINT_SHARE
            if choice is None:  # a slow machine or a busy moment: a tight fit beats no camera at all
                choice, share = fastest_keeping_up(copy_s, offered, session._streams_of, share=1.0), 1.0
            if choice is None:
                self._refuse(
                    f"this roypy has no numpy support (DepthData.npoints()), and copying a frame point by point "
                    f"takes {copy_s * 1e3:.0f} ms here: longer than the frame period of every single-stream use "
                    "case of this camera, so frames would drop and Royale's thread would stall. Set "
                    "camera_use_case explicitly to accept that, or use a Royale >= 4 roypy built with numpy"
                )
                return False
            log.warning(
                "%s: this roypy copies per point (%.1f ms a frame): using %s instead of %s, the fastest use case "
                "whose frame period is at least %gx the copy%s; set camera_use_case to override",
                self._label(), copy_s * 1e3, choice, current, 1 / share,
                "" if share == PER_POINT_SHARE else " (none leaves half of it for the processing loop)",
            )  # fmt: skip
            try:
                self._switch_use_case(choice, explicit=False)
            except RoyaleError as exc:  # the watchdog must live on; a lost camera is its job anyway
                log.warning("%s: switching to %s failed: %s", self._label(), choice, exc)
                with self._cond:
                    self._last_error = f"switching to {choice} (per-point copy) failed: {exc}"
        return True

    def _refuse(self, message: str) -> None:
        log.error("%s: %s", self._label(), message)
        with self._dev_lock:
            self._teardown()
        with self._cond:
            self._state = SensorState.FAILED
            self._last_error = message
            self._latest = None
            self._watchdog = None  # nothing will reopen it: waiters learn that the camera is gone
            self._cond.notify_all()

    def _health_problem(self) -> str | None:
        with self._cond:
            if self._lost_reason is not None:
                return self._lost_reason
            age_s = (time.monotonic_ns() - self._last_frame_ns) / 1e9
        with self._dev_lock:
            session = self._session
            if session is None:
                return "no open session"
            if not session.is_connected():
                return "isConnected() is False: the camera was unplugged"
        if age_s > self._watchdog_s:
            return f"no frame for {age_s:.2f} s (watchdog {self._watchdog_s:g} s)"
        return None

    def _recover(self, reason: str) -> None:
        log.warning("%s: camera lost: %s; reopening", self._label(), reason)
        with self._cond:
            self._state = SensorState.RECONNECTING
            self._last_error = reason
            self._latest = None  # never hand out a frame from before the loss as if it were current
            self._frame_times.clear()
        with self._dev_lock:
            self._teardown()
        delay, cap = self._backoff
        attempts = 0
        while not self._stop.is_set():
            manager = self._manager_listing_camera()
            if manager is None:
                with self._cond:
                    self._last_error = (
                        f"{reason}; waiting for the camera to be listed (checking every {self._probe_s:g} s)"
                    )
                if self._stop.wait(self._probe_s):
                    return
                continue
            attempts += 1
            try:
                with self._dev_lock:
                    if self._stop.is_set():
                        return
                    self._open(manager)
            except Exception as exc:
                with self._cond:
                    self._last_error = f"{reason}; reopen attempt {attempts} failed: {exc}"
                log.log(logging.INFO if attempts == 1 else logging.DEBUG, "%s: reopen failed: %s", self._label(), exc)
                del manager  # Royale wants one CameraManager at a time
                if self._stop.wait(delay):
                    return
                delay = min(delay * 2, cap)
                continue
            with self._cond:
                self._reconnects += 1
            log.info("%s: reopened after %d attempt(s)", self._label(), attempts)
            return

    def _manager_listing_camera(self) -> Any:
        """A fresh CameraManager if it lists the wanted camera, else None."""
        try:
            manager = self._roypy.CameraManager()  # type: ignore[union-attr]
            listed = [str(c) for c in manager.getConnectedCameraList()]
        except Exception as exc:  # the SDK's RuntimeError while the bus settles: just look again
            log.debug("%s: listing cameras failed: %s", self._label(), exc)
            return None
        wanted = listed if self._camera_id is None else [c for c in listed if c == self._camera_id]
        return manager if wanted else None

    # --- helpers (call with _dev_lock held) --------------------------------------------------------
    def _open(self, manager: Any = None) -> None:
        with self._cond:
            self._generation += 1
            generation = self._generation
            self._lost_reason = None
            self._per_point_frames = 0
            self._judge_due = False
        session = open_session(
            self._roypy,
            camera_id=self._camera_id,
            use_case=self._use_case,
            exposure=self._exposure,
            on_data=functools.partial(self._on_data, generation),
            on_event=functools.partial(self._on_event, generation),
            manager=manager,
        )
        with self._cond:
            self._session = session
            self._last_frame_ns = time.monotonic_ns()  # the first frame gets a full watchdog period
            self._state = SensorState.CONNECTING
            self._info = self._describe(session)

    def _teardown(self) -> None:
        with self._cond:
            self._generation += 1  # callbacks still in flight for the old session are ignored
            session, self._session = self._session, None
        if session is not None:
            session.close()

    def _require_session(self) -> Session:
        if self._session is None:
            raise RoyaleError(f"{self._source()}: not connected")
        return self._session

    @staticmethod
    def _describe(session: Session) -> dict[str, object]:
        info = session.info
        return {
            "camera_id": info.camera_id,
            "camera_name": info.camera_name,
            "use_case": info.use_case,
            "use_cases": list(info.offered_use_cases),
            "fps_nominal": info.fps_nominal,
            "exposure": info.exposure,
            "width": info.width,
            "height": info.height,
            "lens": info.lens,
            "royale_version": info.royale_version,
            "sdk_events": info.event_listener,
        }

    def _label(self) -> str:
        return str(self._info.get("camera_id") or self._camera_id or "auto")

    def _source(self) -> str:
        return f"royale:{self._label()}"
