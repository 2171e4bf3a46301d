"""Playing a recording as Royale does: `CameraManager().createCamera(path)`, `initialize()`, the normal
IDepthDataListener, and on Royale >= 4 the `asReplay()` controls (reference section 5).

The files are the fake's own format (`_rrf_file`), not pmd's RRF. What the reference leaves open, the
fake decides, and says so here so that a driver relying on it is visibly relying on the fake:
- a recording plays once unless `loop(True)`; at its end the device stays capturing and sends nothing;
- `useTimestamps(True)` (the default, and all 3.21 can do) paces frames by their recorded timestamps,
  `False` plays them as fast as the thread goes;
- `seek(n)` out of range is OUT_OF_BOUNDS; pausing, seeking or resuming restarts the pacing there;
- `DepthData.timeStamp` is the recorded one.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from typing import Any

from fakes.roypy_fake import _status as st
from fakes.roypy_fake._data import Flavour
from fakes.roypy_fake._device import FakeCameraDevice, _callback_context
from fakes.roypy_fake._hardware import PICO_FLEXX_USE_CASES, FakeBus, FakeCameraHardware, FakeUseCase
from fakes.roypy_fake._rrf_file import FakeRrfError, FakeRrfFile

log = logging.getLogger(__name__)

_IDLE_S = 0.05  # how often an idle (paused, ended) player looks at its controls
_UNREAD = FakeUseCase("(not initialized)", 1, (1, 1))


def make_replay_device(name: str, bus: FakeBus, flavour: Flavour) -> FakeReplayDevice | None:
    """What createCamera(name) gives for a name that is no camera's id: a player for a recording's name (an
    .rrf one, there or not: initialize() then says FILE_NOT_FOUND) or an existing file, else None."""
    if not (str(name).lower().endswith(".rrf") or os.path.isfile(name)):
        return None
    return (FakeReplayDevice4 if flavour.replay_api else FakeReplayDevice)(str(name), bus, flavour)


class FakeReplayDevice(FakeCameraDevice):
    """An ICameraDevice that plays a recording. Use case, exposure and lens are the recorded ones; the
    exposure setters answer LOGIC_ERROR, as Royale's do in playback."""

    def __init__(self, path: str, bus: FakeBus, flavour: Flavour) -> None:
        hw = FakeCameraHardware(bus, path, name="", width=0, height=0, use_cases=(_UNREAD,), lens=None, frame_source=())
        bus.add_replay(hw)
        super().__init__(hw, flavour)
        self._path = path
        self._file: FakeRrfFile | None = None
        self._position = 0  # the next frame to play
        self._current = 0  # the last frame played
        self._looping = False
        self._timed = True
        self._paused = False
        self._rebase = True  # the pacing starts afresh at the next frame
        self._broken = False
        self._wake = threading.Event()

    def initialize(self) -> int:
        self._enter("initialize", needs_init=False)
        with self._lock:
            if self._initialized:
                raise st.error(st.DEVICE_ALREADY_INITIALIZED)
            try:
                recording = FakeRrfFile.open(self._path)
            except FakeRrfError as exc:
                log.info("roypy fake: cannot play %s: %s", self._path, exc)
                raise st.error(exc.status) from None
            header, hw = recording.header, self._hw
            hw.camera_id, hw.name = header["camera_id"], header["camera_name"]
            hw.width, hw.height = header["width"], header["height"]
            hw.lens = dict(header["lens"]) if isinstance(header.get("lens"), dict) else None
            known = {uc.name: uc for uc in PICO_FLEXX_USE_CASES}.get(header["use_case"])
            hw.use_cases = (FakeUseCase(header["use_case"], header["fps"], known.exposure_limits if known else (27, 2000),
                                        known.streams if known else (57082,)),)  # fmt: skip
            self._file = recording
            self._initialized = True
            self._set_use_case(hw.use_cases[0])
        return st.SUCCESS

    def setExposureMode(self, mode: int, streamId: int = 0) -> int:
        self._enter("setExposureMode")
        raise st.error(st.LOGIC_ERROR)

    def setExposureTime(self, exposureTime: int, streamId: int = 0) -> int:
        self._enter("setExposureTime")
        raise st.error(st.LOGIC_ERROR)

    # --- the controls asReplay() hands out (also what 3.21 does without them) ---------------------
    def _control(self, **changes: Any) -> None:
        with self._lock:
            for name, value in changes.items():
                setattr(self, name, value)
            self._rebase = True
        self._wake.set()

    def _frame_count(self) -> int:
        return self._file.frame_count if self._file is not None else 0

    def _halt(self) -> None:
        self._stop.set()
        self._wake.set()
        super()._halt()

    # --- Royale's replay thread ---------------------------------------------------------------------
    def _capture_loop(self) -> None:
        base: tuple[float, int] | None = None  # (monotonic s, recorded us) the pacing counts from
        while not self._stop.is_set():
            self._wake.clear()
            with self._lock:
                recording = self._file
                assert recording is not None  # startCapture needs initialize
                if self._rebase:
                    base, self._rebase = None, False
                if self._position >= recording.frame_count and self._looping and not self._broken:
                    self._position, base = 0, None
                position, paused, timed = self._position, self._paused, self._timed
            if paused or self._broken or position >= recording.frame_count:
                self._wake.wait(_IDLE_S)
                continue
            try:
                points, confidence, stamp_us = recording.read(position)
            except FakeRrfError as exc:
                log.warning("roypy fake: %s: frame %d: %s", self._path, position, exc)
                self._broken = True  # Royale's reader gives up on a damaged file; nothing more is played
                continue
            if timed:
                now = time.monotonic()
                if base is None:
                    base = (now, stamp_us)
                due = base[0] + (stamp_us - base[1]) / 1e6
                if due > now and self._wake.wait(due - now):
                    continue  # a control changed (or stop): look again before playing anything
            listener = self._current_listener()
            if listener is not None:
                self._deliver(listener, (points, confidence), time_stamp_us=stamp_us)
            with self._lock:
                if self._position == position:  # not seeked meanwhile
                    self._current, self._position = position, position + 1


class FakeReplayDevice4(FakeReplayDevice):
    """A recording of a Royale >= 4 wrapper: asReplay() gives its IReplay."""

    def asReplay(self) -> FakeReplay:
        return FakeReplay(self)


class FakeReplay:
    """`royale::IReplay` as roypy >= 4 wraps it (seek, loop, useTimestamps, frameCount, currentFrame,
    pause, resume, getFileVersion). Like every SDK call, none of these may be made inside a callback."""

    def __init__(self, device: FakeReplayDevice) -> None:
        self._device = device

    def _enter(self, method: str) -> None:
        if getattr(_callback_context, "kind", None) is not None:
            self._device._bus.record_violation(
                f"IReplay.{method} called from inside the {_callback_context.kind} callback (undefined behaviour)"
            )

    def frameCount(self) -> int:
        self._enter("frameCount")
        return self._device._frame_count()

    def currentFrame(self) -> int:
        self._enter("currentFrame")
        return self._device._current

    def seek(self, frameNumber: int) -> int:
        self._enter("seek")
        if not 0 <= int(frameNumber) < self._device._frame_count():
            raise st.error(st.OUT_OF_BOUNDS)
        self._device._control(_position=int(frameNumber), _current=int(frameNumber))
        return st.SUCCESS

    def loop(self, restart: bool) -> None:
        self._enter("loop")
        self._device._control(_looping=_swig_bool("loop", restart))

    def useTimestamps(self, timestampsUsed: bool) -> None:
        self._enter("useTimestamps")
        self._device._control(_timed=_swig_bool("useTimestamps", timestampsUsed))

    def pause(self) -> None:
        self._enter("pause")
        self._device._control(_paused=True)

    def resume(self) -> None:
        self._enter("resume")
        self._device._control(_paused=False)

    def getFileVersion(self) -> int:
        self._enter("getFileVersion")
        recording = self._device._file
        return recording.version if recording is not None else 0


def _swig_bool(method: str, value: object) -> bool:
    if not isinstance(value, bool):  # SWIG's bool typemap takes only a bool
        raise TypeError(f"in method 'IReplay_{method}', argument 2 of type 'bool'")
    return value
