"""The whole pipeline on hand-made scenes, and what it does with bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import parse_config
from efrs_service.perception.classes import CLASS_NAMES, Terrain
from efrs_service.perception.estimate import Estimate, InvalidReason
from efrs_service.perception.pipeline import FrameError, Pipeline
from efrs_service.simulation.walk import TerrainSegment, render_static

SEGMENTS = {
    "level": (TerrainSegment(Terrain.LEVEL_GROUND, 4.0),),
    "ramp": (TerrainSegment(Terrain.LEVEL_GROUND, 0.2), TerrainSegment(Terrain.UP_RAMP, 4.0, slope_deg=12.0)),
    "stairs": (
        TerrainSegment(Terrain.LEVEL_GROUND, 0.5),
        TerrainSegment(Terrain.UP_STAIRS, 2.4, tread_m=0.30, riser_m=0.15),
    ),
}


def scene(kind: str, pitch_deg: float = 30.0, heading_deg: float = 0.0, noise: bool = False):
    """A raster frame of hand-made terrain as the pico flexx sees it, and its IMU sample."""
    return render_static(SEGMENTS[kind], 0.5, pitch_deg, heading_deg=heading_deg, noise=noise, seed=1)


def make_pipeline(**filter_overrides) -> Pipeline:
    config = parse_config({"pipeline": {"filter": {"kind": "raw", **filter_overrides}}}).pipeline
    return Pipeline(config)


def test_ramp_scene_gives_valid_estimate_with_slope() -> None:
    frame, imu = scene("ramp", 30.0, heading_deg=200.0)
    est = make_pipeline().process(frame, imu)
    assert est.valid and est.reason is None
    assert est.raw_class == "up_ramp" and est.filtered_class == "up_ramp"
    assert est.slope_deg == pytest.approx(12.0, abs=0.1)
    assert est.stair_width_m is None and est.stair_height_m is None
    assert len(est.probabilities) == len(CLASS_NAMES)
    assert {"align_slab", "window_image", "classify", "filter", "features", "total"} <= set(est.timings_ms)


def test_stairs_scene_gives_dimensions() -> None:
    frame, imu = scene("stairs", 25.0, heading_deg=77.0)
    est = make_pipeline().process(frame, imu)
    assert est.filtered_class == "up_stairs"
    assert est.slope_deg is None
    assert est.stair_height_m == pytest.approx(0.15, rel=0.03)
    assert est.stair_width_m == pytest.approx(0.30, rel=0.03)


def test_sequence_numbers_count_every_frame() -> None:
    pipeline = make_pipeline()
    frame, imu = scene("level")
    seqs = [pipeline.process(frame, imu).sequence for _ in range(3)]
    seqs.append(pipeline.process(frame, None).sequence)
    assert seqs == [0, 1, 2, 3]


def test_estimate_round_trips_through_dict() -> None:
    frame, imu = scene("level")
    est = make_pipeline().process(frame, imu)
    assert Estimate.from_dict(est.to_dict()) == est
    bad = make_pipeline().process(frame, None)
    assert Estimate.from_dict(bad.to_dict()) == bad


def blank_frame(h: int = 171, w: int = 224) -> DepthFrame:
    return DepthFrame(1, 2, np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.uint8))


LEVEL_IMU = scene("level")[1]


def test_all_invalid_frame_is_invalid_estimate_without_class() -> None:
    est = make_pipeline().process(blank_frame(), LEVEL_IMU)
    assert not est.valid and est.reason == InvalidReason.NO_POINTS
    assert est.raw_class is None and est.filtered_class is None and est.probabilities is None


def test_nan_points_are_dropped_not_propagated() -> None:
    frame, imu = scene("level")
    points = frame.points.copy()
    points[::3] = np.nan
    est = make_pipeline().process(dataclasses.replace(frame, points=points), imu)
    assert est.valid and est.filtered_class == "level_ground"
    nan_only = DepthFrame(0, 0, np.full((171, 224, 3), np.nan, np.float32), np.full((171, 224), 9, np.uint8))
    assert make_pipeline().process(nan_only, imu).reason == InvalidReason.NO_POINTS


def test_too_few_points_in_slab() -> None:
    frame, imu = scene("level")
    # Keep only points far to the side.
    confidence = np.where(np.abs(frame.points[..., 0]) > 0.12, frame.confidence, 0).astype(np.uint8)
    est = make_pipeline().process(dataclasses.replace(frame, confidence=confidence), imu)
    assert est.reason == InvalidReason.TOO_FEW_SLAB_POINTS


def test_missing_or_degenerate_imu() -> None:
    frame, _ = scene("level")
    assert make_pipeline().process(frame, None).reason == InvalidReason.STALE_IMU
    zero = ImuSample(0, 0, (0.0, 0.0, 0.0, 0.0))
    assert make_pipeline().process(frame, zero).reason == InvalidReason.BAD_ORIENTATION
    nan = ImuSample(0, 0, (float("nan"), 0.0, 0.0, 1.0))
    assert make_pipeline().process(frame, nan).reason == InvalidReason.BAD_ORIENTATION


@pytest.mark.parametrize(
    ("points", "confidence", "message"),
    [
        (np.zeros((171, 224), np.float32), np.zeros((171, 224), np.uint8), r"\(H, W, 3\)"),
        (np.zeros((171, 224, 3), np.float64), np.zeros((171, 224), np.uint8), "float32"),
        (np.zeros((171, 224, 3), np.float32), np.zeros((170, 224), np.uint8), "confidence must be"),
        (np.zeros((171, 224, 3), np.float32), np.zeros((171, 224), np.float32), "uint8"),
        ([[0.0]], np.zeros((171, 224), np.uint8), "points must be"),
    ],
)
def test_wrong_shape_or_dtype_is_frame_error(points, confidence, message) -> None:
    with pytest.raises(FrameError, match=message):
        make_pipeline().process(DepthFrame(0, 0, points, confidence), LEVEL_IMU)


def test_invalid_frames_do_not_feed_the_filter() -> None:
    pipeline = Pipeline(parse_config({"pipeline": {"filter": {"kind": "median_causal"}}}).pipeline)
    frame, imu = scene("level")
    for _ in range(3):
        assert pipeline.process(frame, imu).filtered_class == "level_ground"
    labels_before = list(pipeline.filter._labels)
    pipeline.process(blank_frame(), imu)
    assert list(pipeline.filter._labels) == labels_before


def test_classifier_garbage_is_reported_not_used() -> None:
    config = parse_config({"pipeline": {"filter": {"kind": "raw"}}}).pipeline
    pipeline = Pipeline(config, classifier=lambda image: np.array([np.nan, 0, 0, 0, 0]))
    frame, imu = scene("level")
    with pytest.raises(RuntimeError, match="classifier returned"):
        pipeline.process(frame, imu)


def test_offline_only_filter_is_refused_at_start_up() -> None:
    from efrs_service.config import ConfigError

    config = parse_config({"pipeline": {"filter": {"kind": "median_centred"}}}).pipeline
    with pytest.raises(ConfigError, match=r"pipeline\.filter\.kind.*cannot run online"):
        Pipeline(config)


def test_window_reach_follows_where_the_camera_looks() -> None:
    # Camera 0.5 m up; the pico flexx sees 22.5 deg either side of its axis vertically.
    pipeline = make_pipeline()
    ahead = pipeline.process(*scene("level", 30.0))
    down = pipeline.process(*scene("level", 60.0))
    assert ahead.window_near_m == pytest.approx(0.5 / np.tan(np.radians(52.5)), abs=0.05)
    assert ahead.window_far_m == pytest.approx(ahead.window_near_m + 1.0, abs=0.02)
    # Looking down, the window ends where the view ends, ~0.65 m ahead: about the feet, not what comes.
    assert down.window_far_m == pytest.approx(0.5 / np.tan(np.radians(37.5)), abs=0.05)
    assert down.window_far_m < ahead.window_far_m - 0.5
    back = Estimate.from_dict(ahead.to_dict())
    assert (back.window_near_m, back.window_far_m) == (ahead.window_near_m, ahead.window_far_m)


class _RecordingFilter:
    """A raw filter that keeps what the pipeline told it of the change ahead."""

    name = "recording"
    delay_frames = 0.0

    def __init__(self) -> None:
        self.hints: list = []
        self.current = None

    def update(self, probabilities, window_far_m=None, camera_pitch_deg=None, coming=None) -> int:
        self.hints.append(coming)
        self.current = int(np.argmax(probabilities))
        return self.current

    def reset(self) -> None:
        self.current = None


def test_the_filter_is_told_the_change_the_countdown_tracked_at_the_frame_before(monkeypatch) -> None:
    from efrs_service.perception.countdown import Countdown
    from efrs_service.perception.filters import Coming

    recorder = _RecordingFilter()
    pipeline = Pipeline(parse_config({}).pipeline, decision_filter=recorder)
    tracked = iter([Countdown(1.25, 0.02, Terrain.UP_STAIRS, 1.1), Countdown(), Countdown(0.9, 0.02, Terrain.UP_RAMP),
                    Countdown(0.8, 0.02, Terrain.UP_RAMP)])  # fmt: skip
    monkeypatch.setattr(pipeline, "_count_down", lambda *args: next(tracked))
    frame, imu = scene("level")
    for _ in range(3):
        pipeline.process(frame, imu)
    pipeline.process(frame, None)  # no view: what was tracked before it is no hint after it
    pipeline.process(frame, imu)
    assert recorder.hints == [None, Coming(int(Terrain.UP_STAIRS), 1.25, 1.1), None, None]  # with its time
    pipeline.reset()
    assert pipeline._coming is None
