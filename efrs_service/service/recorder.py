"""Recording on request while serving: what the loop processed, written to MCAP by its own thread.

The loop hands each processed frame, the IMU samples drained with it and the published message
to `offer()`, which only queues them, so compression never delays the loop. The queue is bounded
(about two seconds); anything it must refuse is counted and reported, never silently lost.
"""

from __future__ import annotations

import logging
import os
import queue
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from stat import S_ISREG
from typing import TYPE_CHECKING, Any

from drivers.threads import join_bounded
from drivers.types import DepthFrame, ImuSample
from efrs_service.recording import RecordingWriter
from efrs_service.service.message import EstimateMessage

if TYPE_CHECKING:
    from efrs_service.recording.viewable import ViewableChannels

log = logging.getLogger(__name__)

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}")
_QUEUE_ITEMS = 90  # ~2 s at 45 fps
_JOIN_S = 10.0
_CHECK_S = 1.0  # how often the writer checks that its file is still there


class RecordingRequestError(ValueError):
    """A recording request that cannot be honoured; `status` is the HTTP status to answer with."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


def recording_path(directory: Path, name: str) -> Path:
    """`directory/name.mcap`, or a RecordingRequestError for any name that would leave `directory`."""
    stem = name[:-5] if name.endswith(".mcap") else name
    if not _NAME.fullmatch(stem) or ".." in stem:
        raise RecordingRequestError(
            f"recording name {name!r} is not allowed: use 1-100 of A-Z a-z 0-9 _ . - (no '/', no '..')", 400
        )
    path = (directory / f"{stem}.mcap").resolve()
    if path.parent != directory.resolve():
        raise RecordingRequestError(f"recording name {name!r} leaves the recordings directory", 400)
    return path


@dataclass
class ActiveRecording:
    name: str
    path: Path
    started_unix: float
    duration_s: float | None
    frames: int = 0
    imu_samples: int = 0
    estimates: int = 0
    dropped: int = 0
    error: str | None = None

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name, "started_unix": round(self.started_unix, 3), "duration_s": self.duration_s,
            "frames": self.frames, "imu_samples": self.imu_samples, "estimates": self.estimates,
            "dropped": self.dropped, "error": self.error,
        }  # fmt: skip


class Recorder:
    def __init__(self, directory: Path, max_duration_s: float, sensors: dict[str, Any], config: dict[str, Any],
                 source: str, viewable: Callable[[bool | None], ViewableChannels | None] | None = None,
                 ) -> None:  # fmt: skip
        self.directory = directory
        # Each recording's Foxglove-viewable channels, if any: the request's choice (None: config's).
        self._viewable = viewable
        self.max_duration_s = max_duration_s
        self._sensors, self._config, self._source = sensors, config, source
        self._lock = threading.Lock()
        self._active: ActiveRecording | None = None
        self._queue: queue.Queue[tuple[DepthFrame, tuple[ImuSample, ...], EstimateMessage] | None] | None = None
        self._thread: threading.Thread | None = None
        self.last: ActiveRecording | None = None

    @property
    def current(self) -> ActiveRecording | None:
        return self._active

    def start(self, name: str | None, duration_s: float | None, viewable: bool | None = None) -> ActiveRecording:
        if duration_s is not None and not 0 < duration_s <= self.max_duration_s:
            raise RecordingRequestError(f"duration_s must be in (0, {self.max_duration_s:g}] s, got {duration_s:g}", 400)
        name = name or time.strftime("efrs-%Y%m%d-%H%M%S")
        path = recording_path(self.directory, name)
        with self._lock:
            if self._active is not None:
                raise RecordingRequestError(f"recording {self._active.name!r} is already running; stop it first", 409)
            # The directory itself must be a real one: a file there is a configuration mistake, and a
            # symlink would take recordings where list() (which follows no links) never shows them.
            if self.directory.is_symlink():
                raise RecordingRequestError(f"service.recordings_dir {self.directory} is a symlink; give the real path", 400)
            if self.directory.exists() and not self.directory.is_dir():
                raise RecordingRequestError(f"service.recordings_dir {self.directory} is not a directory", 409)
            try:
                self.directory.mkdir(parents=True, exist_ok=True)
                # O_EXCL | O_NOFOLLOW: never onto an existing file, nor through a symlink (even a
                # dangling one) planted in the directory to point elsewhere.
                os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644))
            except FileExistsError:
                raise RecordingRequestError(f"recording {path.name!r} exists already; pick another name", 409) from None
            except OSError as exc:
                raise RecordingRequestError(f"cannot write {path.name}: {exc.strerror}", 500) from None
            writer = RecordingWriter(path, sensors=self._sensors, config=self._config, source=self._source,
                                     viewable=self._viewable(viewable) if self._viewable is not None else None)  # fmt: skip
            try:
                writer.open()
            except OSError as exc:
                path.unlink(missing_ok=True)
                raise RecordingRequestError(f"cannot write {path.name}: {exc.strerror}", 500) from None
            active = ActiveRecording(path.stem, path, time.time(), duration_s)
            self._queue = queue.Queue(maxsize=_QUEUE_ITEMS)
            self._thread = threading.Thread(target=self._write, args=(writer, active, self._queue),
                                            name=f"efrs-recorder-{active.name}", daemon=True)  # fmt: skip
            self._active = active
            self._thread.start()
        log.info("recording %s started", path)
        return active

    def stop(self) -> ActiveRecording:
        with self._lock:
            active, q, thread = self._active, self._queue, self._thread
            if active is None or q is None or thread is None:
                raise RecordingRequestError("no recording is running", 404)
            self._active = self._queue = self._thread = None
        q.put(None)  # after everything queued: the writer drains it, then closes the file
        join_bounded(thread, _JOIN_S, f"recorder {active.name}")
        self.last = active
        log.info("recording %s stopped: %d frames, %d IMU samples, %d dropped", active.path, active.frames,
                 active.imu_samples, active.dropped)  # fmt: skip
        return active

    def offer(self, frame: DepthFrame, imu: tuple[ImuSample, ...], message: EstimateMessage) -> None:
        """Called by the loop thread for every processed frame; never blocks."""
        active, q = self._active, self._queue
        if active is None or q is None:
            return
        try:
            q.put_nowait((frame, imu, message))
        except queue.Full:
            active.dropped += 1

    def _expire(self, active: ActiveRecording) -> bool:
        """On the writer thread: end a recording whose duration is up or that cannot go on (True if
        it was the current one)."""
        with self._lock:
            if self._active is not active:
                return False
            self._active = self._queue = self._thread = None
            self.last = active
        log.info("recording %s reached its duration: %d frames", active.path, active.frames)
        return True

    def close(self) -> None:
        if self._active is not None:
            self.stop()

    def list(self) -> list[dict[str, Any]]:
        if not self.directory.is_dir() or self.directory.is_symlink():
            return []
        out = []
        for path in sorted(self.directory.glob("*.mcap")):
            try:
                stat = path.lstat()  # a symlink planted here is listed by nothing it points to
            except OSError:
                continue  # removed meanwhile
            if not S_ISREG(stat.st_mode):
                continue
            out.append({"name": path.stem, "bytes": stat.st_size, "modified_unix": round(stat.st_mtime, 3)})
        return out

    def _write(self, writer: RecordingWriter, active: ActiveRecording,
               q: queue.Queue[tuple[DepthFrame, tuple[ImuSample, ...], EstimateMessage] | None]) -> None:  # fmt: skip
        deadline = None if active.duration_s is None else time.monotonic() + active.duration_s
        next_check = time.monotonic() + _CHECK_S
        expired = False
        try:
            while True:
                now = time.monotonic()
                if not expired and deadline is not None and now >= deadline and self._expire(active):
                    expired = True  # write what was queued before the end, then stop
                if not expired and now >= next_check:
                    next_check = now + _CHECK_S
                    if not active.path.exists():  # the directory or the file was removed under us
                        self._fail(active, f"{active.path} was removed while recording; what was written is lost")
                        expired = True
                try:
                    item = q.get(timeout=0.1)
                except queue.Empty:
                    if expired:
                        break
                    continue
                if item is None:
                    break
                if active.error is not None:
                    active.dropped += 1
                    continue
                try:
                    self._write_one(writer, active, *item)
                except Exception as exc:  # a full disk must not take the service down; stop and say so
                    self._fail(active, f"writing {active.path.name} failed: {exc}")
                    expired = True
        finally:
            try:
                writer.close()
            except Exception as exc:  # the footer could not be written either (disk full): say so
                if active.error is None:
                    active.error = f"closing {active.path.name} failed: {exc}"
                log.error("recording %s: closing failed: %s", active.path, exc)

    def _fail(self, active: ActiveRecording, error: str) -> None:
        active.error = error
        log.error("recording %s stopped: %s", active.path, error)
        self._expire(active)

    @staticmethod
    def _write_one(writer: RecordingWriter, active: ActiveRecording, frame: DepthFrame, imu: tuple[ImuSample, ...],
                   message: EstimateMessage) -> None:  # fmt: skip
        for sample in imu:
            writer.write_imu(sample)
            active.imu_samples += 1
        writer.write_depth(frame)
        active.frames += 1
        writer.write_estimate({**message.model_dump(mode="json", by_alias=True),
                               "frame_host_time_ns": frame.host_time_ns, "sequence": message.seq})  # fmt: skip
        active.estimates += 1
