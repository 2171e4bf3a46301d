"""Labelled frame sequences: a walk or recording run through the pipeline, with its truth."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from efrs_service.config import PipelineConfig
from efrs_service.offline.inputs import SensorStream, merge_by_host_time
from efrs_service.perception.classes import NUM_CLASSES, Terrain
from efrs_service.perception.pipeline import Pipeline
from efrs_service.perception.step import paired_frames
from efrs_service.sensing.sync import Synchroniser


@dataclass(frozen=True)
class TransitionTruth:
    time_s: float  # the camera passes the change: what the training labels look ahead to
    from_class: int
    to_class: int
    deadline_s: float | None = None  # the gait event the lead time is measured to; None: not scored
    deadline_event: str = ""


@dataclass
class LabelledSequence:
    """Per valid frame (the pipeline gave a class): time, CNN output, online decision, truth."""

    name: str
    environment: str
    fps: float
    t_s: np.ndarray  # (N,) seconds from the first frame
    probabilities: np.ndarray  # (N, 5)
    online: np.ndarray  # (N,) the pipeline's filtered class (config's filter)
    label: np.ndarray  # (N,) true class
    pure: np.ndarray  # (N,) bool
    true_slope: np.ndarray  # (N,) NaN where not a road
    true_width: np.ndarray
    true_height: np.ndarray
    est_slope: np.ndarray  # (N,) NaN where the pipeline gave none
    est_width: np.ndarray
    est_height: np.ndarray
    transitions: list[TransitionTruth] = field(default_factory=list)
    frames: int = 0  # all frames, valid or not
    online_filter: str = ""
    fractions: np.ndarray | None = None  # (N, 5) share of each class in the true window; NaN where unknown
    visible_fractions: np.ndarray | None = None  # (N, 5) share of the window's points in view per class
    window_near_m: np.ndarray | None = None  # (N,) how far ahead the window starts and ends (m); NaN where unknown
    window_far_m: np.ndarray | None = None
    camera_pitch_deg: np.ndarray | None = None  # (N,) the camera's pitch below the horizon by the IMU
    unknown: np.ndarray | None = None  # (N,) bool: the pipeline answered "unknown" (holding `online`)
    # The next terrain change (issue 14), NaN / -1 where none: the pipeline's countdown per frame
    # (distance m, its sd, class, time s, its sd) and the simulator's truth (distance, class,
    # time until the camera passes it, and the farthest slab point in view).
    countdown: np.ndarray | None = None  # (N, 5)
    change_truth: np.ndarray | None = None  # (N, 4)
    # The flight's riser height and tread width as published (perception/flight.py), NaN where none.
    est_flight_height: np.ndarray | None = None
    est_flight_width: np.ndarray | None = None

    @property
    def published(self) -> np.ndarray:
        """The mode the service publishes per frame: `online`, or -1 where the terrain is unknown."""
        if self.unknown is None or len(self.unknown) != len(self.online):
            return self.online
        return np.where(self.unknown, -1, self.online)

    @property
    def raw(self) -> np.ndarray:
        return self.probabilities.argmax(axis=1) if len(self.t_s) else np.zeros(0, np.int64)



_EVENTS = ("", "toe_off", "heel_contact")  # a transition's deadline event, as its column in the npz


def save_sequences(sequences: list[LabelledSequence], path: Path) -> Path:
    """All sequences in one npz (arrays per sequence, prefixed by its index), for re-analysis."""
    arrays: dict[str, np.ndarray] = {"count": np.array(len(sequences))}
    for i, seq in enumerate(sequences):
        for f in dataclasses.fields(seq):
            value = getattr(seq, f.name)
            if value is None:
                value = np.zeros(0)
            if f.name == "transitions":
                value = np.array([[t.time_s, t.from_class, t.to_class, np.nan if t.deadline_s is None else t.deadline_s,
                                   _EVENTS.index(t.deadline_event) if t.deadline_event in _EVENTS else 0]
                                  for t in value], float).reshape(-1, 5)  # fmt: skip
            arrays[f"{i}/{f.name}"] = np.asarray(value)
    np.savez_compressed(path, **arrays)
    return path


def load_sequences(path: Path) -> list[LabelledSequence]:
    with np.load(path) as data:
        out = []
        for i in range(int(data["count"])):
            # Files written before a field existed lack it: an empty array stands for None.
            values = {f.name: data[f"{i}/{f.name}"] if f"{i}/{f.name}" in data else np.zeros(0)
                      for f in dataclasses.fields(LabelledSequence)}  # fmt: skip
            # Files written before deadlines have three columns: their transitions are not scored.
            values["transitions"] = [TransitionTruth(float(row[0]), int(row[1]), int(row[2]),
                                                     float(row[3]) if len(row) > 3 and np.isfinite(row[3]) else None,
                                                     _EVENTS[int(row[4])] if len(row) > 4 else "")
                                     for row in values["transitions"]]  # fmt: skip
            for key in ("fractions", "visible_fractions", "countdown", "change_truth"):
                if values[key].ndim != 2 or values[key].shape[0] != values["t_s"].shape[0]:
                    values[key] = None
            for key in ("window_near_m", "window_far_m", "camera_pitch_deg", "unknown", "est_flight_height",
                        "est_flight_width"):
                if values[key].shape != values["t_s"].shape:
                    values[key] = None
            for key in ("name", "environment", "online_filter"):
                values[key] = str(values[key])
            values["fps"], values["frames"] = float(values["fps"]), int(values["frames"])
            out.append(LabelledSequence(**values))
    return out


def _get(truth: Any, key: str, default: Any = None) -> Any:
    return truth.get(key, default) if isinstance(truth, dict) else getattr(truth, key, default)


def _terrain(value: Any) -> int:
    if isinstance(value, str):
        return int(Terrain[value.upper()])
    return int(Terrain(int(value)))


def _nan(value: Any) -> float:
    return float("nan") if value is None else float(value)


def _class_or_minus_one(value: Any) -> int:
    return -1 if value is None else _terrain(value)


def _fractions(value: Any) -> tuple[float, ...]:
    if value is None or len(value) != NUM_CLASSES:
        return (float("nan"),) * NUM_CLASSES
    return tuple(float(v) for v in value)


def _transitions(items: Iterable[Any]) -> list[TransitionTruth]:
    out = []
    for t in items:
        deadline = _get(t, "deadline_s")
        out.append(TransitionTruth(float(_get(t, "time_s")), _terrain(_get(t, "from_class")),
                                   _terrain(_get(t, "to_class")), None if deadline is None else float(deadline),
                                   str(_get(t, "deadline_event") or "")))  # fmt: skip
    return out


def run_labelled(
    name: str,
    frames_and_imu: Iterable[Any],
    truths: list[Any],
    transitions: Iterable[Any],
    config: PipelineConfig,
    pipeline: Pipeline,
    environment: str = "",
    fps: float = 0.0,
) -> LabelledSequence:
    """Runs the pipeline (with Synchroniser pairing, as online) over one stream with per-frame truth."""
    pipeline.reset()
    rows: list[tuple] = []
    k = 0
    t0_ns: int | None = None
    for item, imu in paired_frames(frames_and_imu, Synchroniser(config.sync)):
        estimate = pipeline.process(item, imu)
        truth = truths[k] if k < len(truths) else None
        k += 1
        if t0_ns is None:
            t0_ns = item.device_time_ns
        if not estimate.valid or truth is None:
            continue
        t_s = _get(truth, "t_s")
        t_s = float(t_s) if t_s is not None else (item.device_time_ns - t0_ns) / 1e9
        rows.append((
            t_s, estimate.probabilities, Terrain[estimate.filtered_class.upper()].value, _terrain(_get(truth, "label")),
            bool(_get(truth, "pure", True)), _nan(_get(truth, "slope_deg")), _nan(_get(truth, "stair_width_m")),
            _nan(_get(truth, "stair_height_m")), _nan(estimate.slope_deg), _nan(estimate.stair_width_m),
            _nan(estimate.stair_height_m), _fractions(_get(truth, "class_fractions")),
            _fractions(_get(truth, "visible_fractions")), _nan(estimate.window_near_m), _nan(estimate.window_far_m),
            _nan(estimate.camera_pitch_deg), estimate.unknown_reason is not None,
            (_nan(estimate.transition_distance_m), _nan(estimate.transition_distance_sd_m),
             _class_or_minus_one(estimate.transition_to), _nan(estimate.time_to_transition_s),
             _nan(estimate.time_to_transition_sd_s)),
            (_nan(_get(truth, "change_ahead_m")), _class_or_minus_one(_get(truth, "change_to")),
             _nan(_get(truth, "time_to_change_s")), _nan(_get(truth, "view_end_x_m"))),
            _nan(estimate.flight_height_m), _nan(estimate.flight_width_m),
        ))  # fmt: skip
    if rows:
        cols = list(zip(*rows, strict=True))
        arrays = [np.asarray(cols[0]), np.asarray(cols[1], dtype=np.float32), np.asarray(cols[2], np.int64),
                  np.asarray(cols[3], np.int64), np.asarray(cols[4], bool)] + [np.asarray(c, float) for c in cols[5:11]]
        fractions = np.asarray(cols[11], float).reshape(-1, NUM_CLASSES)
        visible = np.asarray(cols[12], float).reshape(-1, NUM_CLASSES)
        window_near_m, window_far_m = np.asarray(cols[13], float), np.asarray(cols[14], float)
        camera_pitch = np.asarray(cols[15], float)
        unknown = np.asarray(cols[16], bool)
        countdown, change_truth = np.asarray(cols[17], float), np.asarray(cols[18], float)
        flight_height, flight_width = np.asarray(cols[19], float), np.asarray(cols[20], float)
    else:
        arrays = [np.zeros(0), np.zeros((0, NUM_CLASSES), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64),
                  np.zeros(0, bool)] + [np.zeros(0) for _ in range(6)]
        fractions = np.zeros((0, NUM_CLASSES))
        window_near_m, window_far_m, camera_pitch = np.zeros(0), np.zeros(0), np.zeros(0)
        visible = np.zeros((0, NUM_CLASSES))
        unknown = np.zeros(0, bool)
        countdown, change_truth = np.zeros((0, 5)), np.zeros((0, 4))
        flight_height, flight_width = np.zeros(0), np.zeros(0)
    return LabelledSequence(name, environment, fps, *arrays, transitions=_transitions(transitions), frames=k,
                            online_filter=getattr(pipeline.filter, "name", ""), fractions=fractions,
                            visible_fractions=visible, window_near_m=window_near_m,
                            window_far_m=window_far_m, camera_pitch_deg=camera_pitch, unknown=unknown,
                            countdown=countdown, change_truth=change_truth, est_flight_height=flight_height,
                            est_flight_width=flight_width)  # fmt: skip


def from_stream(stream: SensorStream, config: PipelineConfig, pipeline: Pipeline) -> LabelledSequence:
    if not stream.truths:
        raise ValueError(f"{stream.path}: carries no per-frame truth; `efrs evaluate` needs a labelled input")
    first = stream.truths[0]
    start, end = _get(first, "window_start_s"), _get(first, "window_end_s")
    if start is not None and end is not None and not math.isclose(end - start, config.geometry.window_m, abs_tol=1e-6):
        # Its labels describe another window than the pipeline crops: scoring them would be made up.
        raise ValueError(f"{stream.path}: its truth labels windows of {end - start:g} m, but "
                         f"pipeline.geometry.window_m is {config.geometry.window_m:g} m; record it again "
                         "(python -m fakes.make_recordings for the bundled ones)")
    meta = stream.meta if isinstance(stream.meta, dict) else {}
    walk_meta = meta.get("efrs.walk", meta)
    # Recordings keep the walk's scenario under efrs.walk; simulated .npz walks at the top level.
    scenario = walk_meta.get("scenario") if isinstance(walk_meta.get("scenario"), dict) else walk_meta
    environment = str(scenario.get("environment", walk_meta.get("environment", "")) or "")
    fps = float(scenario.get("fps", walk_meta.get("fps", 0.0)) or 0.0)
    return run_labelled(stream.path.name, stream.items, stream.truths, stream.transitions, config, pipeline,
                        environment, fps)  # fmt: skip


def simulated_sequence(args: tuple[str, int, float | None, PipelineConfig]) -> LabelledSequence:
    """A fresh simulated walk through the pipeline with the configured CNN (picklable for a process pool)."""
    from efrs_service.simulation.walk import scenario, simulate_walk

    name, seed, duration_s, config = args
    walk = simulate_walk(scenario(name, np.random.default_rng(seed)), seed, duration_s=duration_s)
    pipeline = Pipeline(config)
    return run_labelled(f"{name}#{seed}", merge_by_host_time(walk.frames, walk.imu), walk.truths, walk.transitions,
                        config, pipeline, walk.scenario.environment, walk.scenario.fps)  # fmt: skip
