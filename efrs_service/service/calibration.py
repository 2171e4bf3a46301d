"""Mount calibration through the API: the loop's next seconds of frames, paired with the IMU as
the pipeline pairs them, then `calibrate_mount`; a good result is written to the calibration
file and used from the next frame on.

`POST` starts it and returns at once (a request held for seconds would look hung); `GET` tells
whether it still collects and how the last one ended. The loop thread only appends to a list
while a calibration collects (`offer`); the fit runs on a worker thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import Config, Matrix3, write_mount_calibration
from efrs_service.perception.calibration import CalibrationError, EvenSample, calibrate_mount
from efrs_service.sensing.sync import Synchroniser

log = logging.getLogger(__name__)

DEFAULT_FILE = Path("calibration.yaml")
_WAIT_MARGIN_S = 2.0
_POLL_S = 0.05


class CalibrationRequestError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class _Collection:
    deadline_ns: int
    synchroniser: Synchroniser
    pairs: EvenSample
    done: threading.Event


class LiveCalibration:
    def __init__(self, config: Config, apply: Callable[[Matrix3], None], clock: Callable[[], int] = time.monotonic_ns
                 ) -> None:  # fmt: skip
        self._config = config
        self._apply = apply
        self._clock = clock
        self._base = config.pipeline.mount.uncalibrated
        self.path = config.pipeline.mount.calibration or DEFAULT_FILE
        self.current: Matrix3 = config.pipeline.mount.camera_to_imu
        self.last: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self._collection: _Collection | None = None
        self._task: asyncio.Task[None] | None = None

    def offer(self, frame: DepthFrame, imu: tuple[ImuSample, ...], message: Any) -> None:
        """Called by the loop thread for every processed frame; cheap, never blocks."""
        collection = self._collection
        if collection is None:
            return
        for sample in imu:
            collection.synchroniser.add_imu(sample)
        paired = collection.synchroniser.pair(frame)
        if paired is not None:
            collection.pairs.offer((frame, paired))
        if frame.host_time_ns >= collection.deadline_ns:
            self._collection = None
            collection.done.set()

    def describe(self) -> dict[str, Any]:
        running = self._collection is not None or (self._task is not None and not self._task.done())
        return {"camera_to_imu": [list(row) for row in self.current], "calibrated_from": [list(r) for r in self._base],
                "file": str(self.path), "collecting": running, "last": self.last}  # fmt: skip

    def start(self, seconds: float) -> dict[str, Any]:
        """Begin collecting `seconds` of frames (on the event loop's thread); the fit, the file and
        the switch follow on a task, and `describe()["last"]` says how it ended. 409 while one runs."""
        with self._lock:
            if self._collection is not None or (self._task is not None and not self._task.done()):
                raise CalibrationRequestError(409, "a calibration is already collecting frames")
            collection = _Collection(self._clock() + int(seconds * 1e9), Synchroniser(self._config.pipeline.sync),
                                     EvenSample(), threading.Event())  # fmt: skip
            self._collection = collection
        self._task = asyncio.get_running_loop().create_task(self._finish(collection, seconds), name="efrs-calibration")
        return {"collecting": True, "seconds": seconds, "file": str(self.path)}

    async def aclose(self) -> None:
        """Cancel a calibration still running (the service is stopping): nothing is written."""
        self._collection = None
        task = self._task
        if task is not None and not task.done():
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def _finish(self, collection: _Collection, seconds: float) -> None:
        give_up = time.monotonic() + seconds + _WAIT_MARGIN_S
        while not collection.done.is_set() and time.monotonic() < give_up:
            await asyncio.sleep(_POLL_S)
        self._collection = None
        if not collection.pairs:
            self.last = {"accepted": False, "reason": f"no frames with an IMU sample in {seconds + _WAIT_MARGIN_S:g} s: "
                                                      "is the source streaming?"}  # fmt: skip
            return
        try:
            result = await asyncio.to_thread(calibrate_mount, collection.pairs, np.asarray(self._base),
                                             self._config.pipeline.geometry.max_range_m)  # fmt: skip
            document = await asyncio.to_thread(write_mount_calibration, self.path, result.to_dict(), self._base,
                                               "efrs serve")  # fmt: skip
        except CalibrationError as exc:
            self.last = {"accepted": False, "reason": f"calibration refused: {exc}"}
            log.warning("mount calibration refused: %s", exc)
            return
        except OSError as exc:
            self.last = {"accepted": False, "reason": f"cannot write {self.path}: {exc.strerror}"}
            log.error("mount calibration not written to %s: %s", self.path, exc)
            return
        corrected = tuple(tuple(float(v) for v in row) for row in result.camera_to_imu)
        self._apply(corrected)  # type: ignore[arg-type]
        self.current = corrected  # type: ignore[assignment]
        self.last = {"accepted": True, **document}
        log.info("mount calibrated over %d frames: %+.2f deg pitch, %+.2f deg roll (residual %.2f deg), written to %s",
                 result.frames, result.pitch_deg, result.roll_deg, result.residual_deg, self.path)  # fmt: skip
