"""Offline inputs for `efrs process` / `efrs evaluate`: recorded or simulated sensor streams.

Every input becomes one stream of DepthFrame and ImuSample objects in host receive order, the
order the live service saw them in, plus the per-frame truth where the input carries it.
"""

from __future__ import annotations

import heapq
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from drivers.types import DepthFrame, ImuSample


class InputError(ValueError):
    """An input file that cannot be read as a sensor stream; the message names the file."""


@dataclass
class SensorStream:
    path: Path
    items: Iterator[DepthFrame | ImuSample]
    truths: list[Any] = field(default_factory=list)  # one per frame where known, in frame order
    transitions: list[Any] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)


def merge_by_host_time(frames: list[DepthFrame], imu: list[ImuSample]) -> Iterator[DepthFrame | ImuSample]:
    # On equal receive times the IMU sample goes first: it was available to the frame.
    keyed_imu = ((s.host_time_ns, 0, i, s) for i, s in enumerate(imu))
    keyed_frames = ((f.host_time_ns, 1, i, f) for i, f in enumerate(frames))
    for *_, item in heapq.merge(keyed_imu, keyed_frames):
        yield item


def _open_walk(path: Path) -> SensorStream:
    from efrs_service.simulation.walk_io import load_walk

    walk = load_walk(path)
    return SensorStream(
        path, merge_by_host_time(walk.frames, walk.imu), list(walk.truths), list(walk.transitions), dict(walk.meta)
    )


def _read_through(path: Path, items: Iterator[DepthFrame | ImuSample]) -> Iterator[DepthFrame | ImuSample]:
    from efrs_service.recording import RecordingError

    # A recording is decoded as it is consumed, so damage past the first chunk shows up here,
    # mid-stream: as an InputError like any other unreadable input, not as a reader's own error.
    try:
        yield from items
    except RecordingError as exc:
        raise InputError(str(exc)) from exc


def _open_recording(path: Path) -> SensorStream:
    from efrs_service.recording import RecordingReader
    from efrs_service.simulation.gait_events import derive_deadlines
    from efrs_service.simulation.walk import FrameTruth, Transition

    reader = RecordingReader(path)
    truths = [FrameTruth.from_dict(t) for t in reader.truths()]
    transitions = [Transition.from_dict(t) for t in reader.transitions()]
    walk = reader.metadata().get("efrs.walk") or {}
    if transitions and isinstance(walk.get("scenario"), dict) and isinstance(walk.get("meta"), dict):
        # Recorded before the simulator wrote gait events: the deadlines from its gait, integrated again.
        transitions, _ = derive_deadlines(transitions, walk["scenario"], walk["meta"])
    return SensorStream(path, _read_through(path, reader.sensor_stream()), truths, transitions, reader.metadata())


def open_input(path: Path | str, *, imu: Path | None = None, assume_level: bool = False) -> SensorStream:
    """`imu` (a companion recording) and `assume_level` are for a Royale recording (.rrf) only."""
    path = Path(path)
    if path.suffix.lower() == ".rrf" and not path.is_dir():
        from efrs_service.offline.rrf_input import open_rrf

        return open_rrf(path, imu, assume_level)
    if imu is not None or assume_level:
        raise InputError(f"{path}: --imu and --assume-level are for a Royale recording (.rrf); this input has its IMU")
    if path.is_dir():
        raise InputError(f"{path}: is a directory, not a recording (.mcap, .rrf) or a simulated walk (.npz)")
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    openers = {".npz": _open_walk, ".mcap": _open_recording}
    opener = openers.get(path.suffix.lower())
    if opener is None:
        raise InputError(f"{path}: unknown input type {path.suffix!r}; expected one of {sorted([*openers, '.rrf'])}")
    from efrs_service.recording import RecordingError

    try:
        return opener(path)
    except InputError:
        raise
    except (RecordingError, OSError, ValueError, KeyError, TypeError) as exc:
        raise InputError(f"{path}: cannot be read as a sensor stream ({exc})") from exc
