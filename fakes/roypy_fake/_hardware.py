"""The fake USB bus and the cameras on it, with the hooks tests use (unplug, replug, stall)."""

from __future__ import annotations

import logging
import threading
import time
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

from fakes.roypy_fake._scene import FAKE_LENS, Frame, FrameSource, check_frame, frame_iterator

if TYPE_CHECKING:
    from fakes.roypy_fake._device import FakeCameraDevice

log = logging.getLogger(__name__)

SINGLE_STREAM_ID = 57082  # the id a real pico flexx reported for its one stream


@dataclass(frozen=True)
class FakeUseCase:
    name: str
    fps: int
    exposure_limits: tuple[int, int]  # microseconds
    streams: tuple[int, ...] = (SINGLE_STREAM_ID,)


# The pico flexx list under Royale 3.21 (reference 2.3). Limits other than 27-2000 at 5 fps are the
# use case's maximum from its name; the minimum for the other modes is an assumption.
PICO_FLEXX_USE_CASES: tuple[FakeUseCase, ...] = (
    FakeUseCase("MODE_9_5FPS_2000", 5, (27, 2000)),
    FakeUseCase("MODE_9_10FPS_1000", 10, (27, 1000)),
    FakeUseCase("MODE_9_15FPS_700", 15, (27, 700)),
    FakeUseCase("MODE_9_25FPS_450", 25, (27, 450)),
    FakeUseCase("MODE_5_35FPS_600", 35, (27, 600)),
    FakeUseCase("MODE_5_45FPS_500", 45, (27, 500)),
    FakeUseCase("MODE_MIXED_30_5", 30, (27, 300), (57082, 57083)),
    FakeUseCase("MODE_MIXED_50_5", 50, (27, 250), (57082, 57083)),
    FakeUseCase("Low_Noise_Extended", 5, (27, 2000)),
    FakeUseCase("Fast_Acquisition", 45, (27, 500)),
)


class FakeCameraHardware:
    """One pico flexx on the fake bus. Device objects come and go; this is the physical unit."""

    def __init__(
        self,
        bus: FakeBus,
        camera_id: str,
        *,
        name: str,
        width: int,
        height: int,
        use_cases: tuple[FakeUseCase, ...],
        lens: dict[str, float] | None,
        frame_source: FrameSource | None,
    ) -> None:
        self.bus = bus
        self.camera_id = camera_id
        self.name = name
        self.width = width
        self.height = height
        self.use_cases = use_cases
        self.lens = lens
        self._lock = threading.Lock()
        self._plugged = True
        self._frames: Iterator[Frame] = frame_iterator(frame_source, width, height)
        self._devices: weakref.WeakSet[FakeCameraDevice] = weakref.WeakSet()
        self.frames_delivered = 0
        self.devices_created = 0
        self.device_created_at: list[float] = []  # time.monotonic() of each createCamera
        self.start_failures = 0  # the next this many startCapture calls fail

    @property
    def plugged(self) -> bool:
        return self._plugged

    def unplug(self) -> None:
        """Pull the cable: frames stop, the SDK reports a disconnect, device calls raise."""
        with self._lock:
            self._plugged = False
            devices = list(self._devices)
        for device in devices:
            device._hardware_lost()

    def replug(self) -> None:
        """Plug it back in: a fresh CameraManager lists it again; old device objects stay dead."""
        with self._lock:
            self._plugged = True

    def stall(self) -> None:
        """The open devices keep reporting connected but deliver no frames (a hung stream that a fresh
        open clears)."""
        for device in self.live_devices():
            device._stalled = True

    def resume(self) -> None:
        for device in self.live_devices():
            device._stalled = False

    def fail_next_starts(self, count: int) -> None:
        """The next `count` startCapture calls raise 'Camera device is disconnected' although the camera is
        plugged in, as Royale sporadically does right after a (re)connect (reference 2.6)."""
        with self._lock:
            self.start_failures = count

    def _take_start_failure(self) -> bool:
        with self._lock:
            if self.start_failures <= 0:
                return False
            self.start_failures -= 1
            return True

    def raise_event(self, severity: int, description: str, event_type: int) -> None:
        """Have Royale's thread report an event to the open devices' event listeners."""
        for device in self.live_devices():
            device._pending_events.append((severity, description, event_type))

    def set_frame_source(self, source: FrameSource | None) -> None:
        with self._lock:
            self._frames = frame_iterator(source, self.width, self.height)

    def next_frame(self) -> Frame | None:
        """The next frame of the source, None once a finite source has ended."""
        with self._lock:
            try:
                raw = next(self._frames)
            except StopIteration:
                return None
        return check_frame(raw)

    def _attach(self, device: FakeCameraDevice) -> None:
        with self._lock:
            self._devices.add(device)
            self.devices_created += 1
            self.device_created_at.append(time.monotonic())

    def live_devices(self) -> list[FakeCameraDevice]:
        with self._lock:
            return list(self._devices)


class FakeBus:
    """The cameras one fake roypy module can see, and the record of API misuse it observed."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.cameras: dict[str, FakeCameraHardware] = {}
        # The players of recordings (createCamera(path)): on no bus listing, but stopped by shutdown().
        self._replays: weakref.WeakSet[FakeCameraHardware] = weakref.WeakSet()
        self._violations: list[str] = []
        self.managers_created = 0
        self.camera_list_calls = 0

    def add_camera(
        self,
        camera_id: str = "0005-4804-0050-1916",
        *,
        name: str = "PICOFLEXX",
        width: int = 224,
        height: int = 171,
        use_cases: tuple[FakeUseCase, ...] = PICO_FLEXX_USE_CASES,
        lens: dict[str, float] | None = FAKE_LENS,
        frame_source: FrameSource | None = None,
    ) -> FakeCameraHardware:
        hw = FakeCameraHardware(
            self,
            camera_id,
            name=name,
            width=width,
            height=height,
            use_cases=use_cases,
            lens=None if lens is None else dict(lens),
            frame_source=frame_source,
        )
        with self._lock:
            self.cameras[camera_id] = hw
        return hw

    def add_replay(self, hw: FakeCameraHardware) -> None:
        with self._lock:
            self._replays.add(hw)

    def plugged_ids(self) -> list[str]:
        with self._lock:
            return [cid for cid, hw in self.cameras.items() if hw.plugged]

    def record_violation(self, message: str) -> None:
        log.warning("roypy fake: %s", message)
        with self._lock:
            self._violations.append(message)

    @property
    def violations(self) -> list[str]:
        with self._lock:
            return list(self._violations)

    def shutdown(self) -> None:
        """Stop every capture thread this bus started (test teardown; the SDK does this on unload)."""
        with self._lock:
            units = [*self.cameras.values(), *self._replays]
        for hw in units:
            for device in hw.live_devices():
                device._halt()
