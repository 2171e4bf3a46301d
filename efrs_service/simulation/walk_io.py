"""Saving a `SimulatedWalk` as one compressed `.npz` (until recordings move to MCAP).

Format (`np.savez_compressed`, loadable with `allow_pickle=False`), N frames, M IMU samples:

    frame_points          float32 (N, H, W, 3)  camera frame, metres; 0 where invalid
    frame_confidence      uint8   (N, H, W)     0 = invalid
    frame_device_time_ns  int64   (N,)
    frame_host_time_ns    int64   (N,)
    frame_sequence        int64   (N,)
    imu_device_time_ns    int64   (M,)
    imu_host_time_ns      int64   (M,)
    imu_quaternion        float64 (M, 4)        (w, x, y, z), sensor -> ENU
    imu_acceleration      float64 (M, 3)        NaN where the sample had none
    imu_rate_of_turn      float64 (M, 3)        NaN where the sample had none
    imu_packet_counter    int64   (M,)          -1 where the sample had none
    mount                 float64 (3, 3)        R_imu_cam
    document              str (0-d)             JSON: {"format": "efrs-simulated-walk", "version": 1,
                                                "scenario", "truths", "transitions", "meta",
                                                "gait_events"}; files written before gait events
                                                have no "gait_events" and no transition deadlines:
                                                both are derived again from the walk's gait on load
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.simulation.gait_events import GaitEvent, derive_deadlines
from efrs_service.simulation.walk import FrameTruth, SimulatedWalk, Transition, WalkScenario

FORMAT = "efrs-simulated-walk"
VERSION = 1
_KEYS = (
    "frame_points", "frame_confidence", "frame_device_time_ns", "frame_host_time_ns", "frame_sequence",
    "imu_device_time_ns", "imu_host_time_ns", "imu_quaternion", "imu_acceleration", "imu_rate_of_turn",
    "imu_packet_counter", "mount", "document",
)


def _triples(values: list, n: int) -> np.ndarray:
    return np.array([v if v is not None else (np.nan,) * n for v in values], dtype=float).reshape(-1, n)


def save_walk(walk: SimulatedWalk, path: str | Path) -> Path:
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"{path}: a simulated walk is saved as .npz")
    if not walk.frames:
        raise ValueError("cannot save a walk without frames")
    document = {
        "format": FORMAT,
        "version": VERSION,
        "scenario": walk.scenario.to_dict(),
        "truths": [t.to_dict() for t in walk.truths],
        "transitions": [t.to_dict() for t in walk.transitions],
        "meta": walk.meta,
        "gait_events": [e.to_dict() for e in walk.gait_events],
    }
    imu = walk.imu
    np.savez_compressed(
        path,
        frame_points=np.stack([f.points for f in walk.frames]).astype(np.float32, copy=False),
        frame_confidence=np.stack([f.confidence for f in walk.frames]).astype(np.uint8, copy=False),
        frame_device_time_ns=np.array([f.device_time_ns for f in walk.frames], dtype=np.int64),
        frame_host_time_ns=np.array([f.host_time_ns for f in walk.frames], dtype=np.int64),
        frame_sequence=np.array([f.sequence for f in walk.frames], dtype=np.int64),
        imu_device_time_ns=np.array([s.device_time_ns for s in imu], dtype=np.int64),
        imu_host_time_ns=np.array([s.host_time_ns for s in imu], dtype=np.int64),
        imu_quaternion=np.array([s.quaternion for s in imu], dtype=float).reshape(-1, 4),
        imu_acceleration=_triples([s.acceleration for s in imu], 3),
        imu_rate_of_turn=_triples([s.rate_of_turn for s in imu], 3),
        imu_packet_counter=np.array(
            [s.packet_counter if s.packet_counter is not None else -1 for s in imu], dtype=np.int64
        ),
        mount=np.asarray(walk.mount, dtype=float),
        document=np.array(json.dumps(document)),
    )
    return path


def _optional(row: np.ndarray) -> tuple[float, ...] | None:
    return None if np.isnan(row).any() else tuple(float(v) for v in row)


def load_walk(path: str | Path) -> SimulatedWalk:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise ValueError("a single array, not an .npz archive")
            missing = [k for k in _KEYS if k not in data.files]
            if missing:
                raise ValueError(f"not a simulated walk, missing arrays {missing}")
            arrays = {k: data[k] for k in _KEYS}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise ValueError(f"{path}: cannot read simulated walk ({exc})") from None
    try:
        document = json.loads(str(arrays["document"]))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: document is not valid JSON ({exc})") from None
    if document.get("format") != FORMAT or document.get("version") != VERSION:
        raise ValueError(
            f"{path}: format {document.get('format')!r} v{document.get('version')!r}, expected {FORMAT} v{VERSION}"
        )
    points, confidence = arrays["frame_points"], arrays["frame_confidence"]
    n = len(points)
    if points.ndim != 4 or points.shape[-1] != 3 or confidence.shape != points.shape[:3]:
        raise ValueError(f"{path}: frame arrays have inconsistent shapes {points.shape} / {confidence.shape}")
    if len(document["truths"]) != n or any(len(arrays[k]) != n for k in _KEYS[2:5]):
        raise ValueError(f"{path}: {n} frames but per-frame arrays or truths of other lengths")
    m = len(arrays["imu_device_time_ns"])
    if any(len(arrays[k]) != m for k in _KEYS[6:11]):
        raise ValueError(f"{path}: IMU arrays have different lengths")
    frames = [
        DepthFrame(
            int(arrays["frame_device_time_ns"][i]), int(arrays["frame_host_time_ns"][i]),
            points[i], confidence[i], int(arrays["frame_sequence"][i]),
        )
        for i in range(n)
    ]
    imu = [
        ImuSample(
            int(arrays["imu_device_time_ns"][j]), int(arrays["imu_host_time_ns"][j]),
            tuple(float(v) for v in arrays["imu_quaternion"][j]),  # type: ignore[arg-type]
            _optional(arrays["imu_acceleration"][j]),  # type: ignore[arg-type]
            _optional(arrays["imu_rate_of_turn"][j]),  # type: ignore[arg-type]
            int(arrays["imu_packet_counter"][j]) if arrays["imu_packet_counter"][j] >= 0 else None,
        )
        for j in range(m)
    ]
    transitions = [Transition.from_dict(t) for t in document["transitions"]]
    events = [GaitEvent.from_dict(e) for e in document.get("gait_events", [])]
    if not events:
        transitions, events = derive_deadlines(transitions, document["scenario"], document["meta"])
    return SimulatedWalk(
        scenario=WalkScenario.from_dict(document["scenario"]),
        frames=frames,
        imu=imu,
        truths=[FrameTruth.from_dict(t) for t in document["truths"]],
        transitions=transitions,
        mount=arrays["mount"],
        meta=document["meta"],
        gait_events=events,
    )
