"""The EFRS pipeline: one depth frame and its IMU sample in, one Estimate out (stages 1-6)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import ConfigError, FilterConfig, PipelineConfig
from efrs_service.perception.alignment import (
    OrientationError,
    SlabScratch,
    ground_rotation,
    interleave,
    slab_columns,
)
from efrs_service.perception.change_point import find_edges_in_rows
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES, Terrain
from efrs_service.perception.classifier import Classifier, load_classifier
from efrs_service.perception.countdown import Countdown, CountdownTracker
from efrs_service.perception.estimate import Estimate, InvalidReason
from efrs_service.perception.filters import CausalMedianFilter, Coming, DecisionFilter, HmmForwardFilter, RawArgmax
from efrs_service.perception.flight import StairFlight
from efrs_service.perception.mount_refine import PitchRefiner, pitch_rotation
from efrs_service.perception.projection import Window, window_image
from efrs_service.perception.slope import slope_deg
from efrs_service.perception.stairs import estimate_stairs
from efrs_service.perception.unknown import UnknownGate, class_reason, slab_window_shape, view_reason


class FrameError(ValueError):
    """A frame whose arrays cannot be a depth frame (shape or dtype); a driver or caller bug."""


def check_frame(frame: DepthFrame) -> None:
    points, confidence = frame.points, frame.confidence
    if not isinstance(points, np.ndarray) or points.ndim != 3 or points.shape[2] != 3:
        raise FrameError(f"points must be an (H, W, 3) array, got {getattr(points, 'shape', type(points))}")
    if points.dtype != np.float32:
        raise FrameError(f"points must be float32, got {points.dtype}")
    if not isinstance(confidence, np.ndarray) or confidence.shape != points.shape[:2]:
        raise FrameError(
            f"confidence must be (H, W) = {points.shape[:2]}, got {getattr(confidence, 'shape', type(confidence))}"
        )
    if confidence.dtype != np.uint8:
        raise FrameError(f"confidence must be uint8, got {confidence.dtype}")


def build_hmm(config: FilterConfig) -> HmmForwardFilter:
    """The HMM filter with the config's parameters (whatever `kind` picks online)."""
    return HmmForwardFilter(config.hmm_switch_probability, config.hmm_min_likelihood, config.hmm_blind_reach_m,
                            config.hmm_full_reach_m, weighting=config.hmm_weighting,
                            full_pitch_deg=config.hmm_full_pitch_deg, blind_pitch_deg=config.hmm_blind_pitch_deg,
                            change_prior=config.hmm_change_prior, change_within_m=config.hmm_change_within_m,
                            burst_start=config.hmm_burst_start, burst_continue=config.hmm_burst_continue,
                            burst_likelihood=config.hmm_burst_likelihood, hold_within_m=config.hmm_hold_within_m,
                            hold_within_s=config.hmm_hold_within_s, hold_frames=config.hmm_hold_frames)  # fmt: skip


def build_filter(config: FilterConfig) -> DecisionFilter:
    if config.kind == "raw":
        return RawArgmax()
    if config.kind == "median_causal":
        return CausalMedianFilter(config.median_window)
    if config.kind == "hmm":
        return build_hmm(config)
    raise ConfigError(
        f"pipeline.filter.kind: {config.kind!r} needs the whole sequence and cannot run online; "
        "use it in `efrs evaluate`, and raw, median_causal or hmm in the pipeline"
    )


@dataclass(frozen=True)
class SideView:
    """Stages 1-3 of one frame: the levelled slab, the window ahead, and the image the CNN sees."""

    slab: np.ndarray  # (N, 2) x ahead, z up, metres
    window: Window
    image: np.ndarray  # uint8 (size, size)
    # The window's farthest x when stage 3 had it at hand (a pass over the window's points less).
    window_far_m: float | None = None
    # The optical axis' angle below the horizon, by the IMU: how far down the camera looks.
    camera_pitch_deg: float | None = None
    # The slab's x and z as contiguous (2, N) rows, when stage 1 made them.
    columns: np.ndarray | None = None


def side_view(
    frame: DepthFrame, imu: ImuSample | None, config: PipelineConfig, timings: dict[str, float] | None = None,
    pitch_correction_deg: float = 0.0, scratch: SlabScratch | None = None,
) -> SideView | tuple[InvalidReason, int]:
    """Stages 1-3 (eqs. 1-3), or why the frame gives no image and how many slab points it had.
    `pitch_correction_deg`: the mount's pitch as refined on level ground (`mount_refine`);
    `scratch`: the caller's full-frame buffers, so that a stream of frames allocates none.

    The seam between geometry and classification: training takes its images here.
    """
    check_frame(frame)
    geometry = config.geometry
    clock = time.perf_counter_ns
    t0 = clock()
    if imu is None:
        return InvalidReason.STALE_IMU, 0
    try:
        rotation = ground_rotation(imu.quaternion, config.mount.camera_to_imu)
    except OrientationError:
        return InvalidReason.BAD_ORIENTATION, 0
    if pitch_correction_deg:
        rotation = pitch_rotation(pitch_correction_deg) @ rotation
    # The slab's x and z as contiguous rows as well as (N, 2) points: the window and image
    # passes below run several times faster on them.
    columns, measured = slab_columns(
        frame.points, frame.confidence, rotation, geometry.slab_half_width_m, geometry.max_range_m,
        geometry.flying_pixel_jump, scratch,
    )  # fmt: skip
    if measured == 0:
        return InvalidReason.NO_POINTS, 0
    slab = interleave(columns)
    t1 = clock()
    if timings is not None:
        timings["align_slab"] = (t1 - t0) / 1e6
    if slab.shape[0] < geometry.min_slab_points:
        return InvalidReason.TOO_FEW_SLAB_POINTS, int(slab.shape[0])
    window, image, window_far_m = window_image(columns, geometry.window_m, geometry.pixel_m, geometry.image_size)
    if timings is not None:
        timings["window_image"] = (clock() - t1) / 1e6
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -float(rotation[2, 2])))))
    return SideView(slab, window, image, window_far_m, pitch, columns)


def coming_change(countdown: Countdown) -> Coming | None:
    """The filter's view of a tracked change (the evaluation rebuilds it from the stored fields)."""
    if countdown.to_class is None or countdown.distance_m is None:
        return None
    return Coming(int(countdown.to_class), countdown.distance_m, countdown.time_s)


class Pipeline:
    """Runs stages 1-6 on each frame. Not thread-safe: one processing loop owns it."""

    def __init__(
        self,
        config: PipelineConfig,
        classifier: Classifier | None = None,
        decision_filter: DecisionFilter | None = None,
    ) -> None:
        self.config = config
        self.classifier = classifier if classifier is not None else load_classifier(config)
        self.filter = decision_filter if decision_filter is not None else build_filter(config.filter)
        self.unknown = UnknownGate(config.unknown)
        self.refiner = PitchRefiner(config.mount.refine)
        self.countdown = CountdownTracker(config.countdown)
        self.flight = StairFlight(config.stairs.flight)
        self._scratch = SlabScratch()  # stage 1's full-frame buffers, reused frame after frame
        self._sequence = 0
        # The change the countdown tracked at the last frame: the filter's hint for this one.
        self._coming: Coming | None = None
        # Stages 1-3 of the last frame processed (None if it gave no image), for a live view.
        self.last_view: SideView | None = None

    def reset(self) -> None:
        """Forget the past (a new walk, or a gap in the stream): the filter's belief, any held unknown,
        the pitch refined on level ground, the change being counted down to and the flight's geometry."""
        self.filter.reset()
        self.unknown.reset()
        self.refiner.reset()
        self.countdown.reset()
        self.flight.reset()
        self._coming = None

    def process(self, frame: DepthFrame, imu: ImuSample | None) -> Estimate:
        sequence = self._sequence
        self._sequence += 1
        timings: dict[str, float] = {}
        clock = time.perf_counter_ns
        t0 = clock()
        view = side_view(frame, imu, self.config, timings, self.refiner.correction_deg, self._scratch)
        if not isinstance(view, SideView):
            reason, slab_points = view
            timings["total"] = (clock() - t0) / 1e6
            self.last_view = None
            self._coming = None  # a change tracked before a frame without a view is no hint for after it
            return Estimate(
                sequence, frame.device_time_ns, frame.host_time_ns, False, reason,
                slab_points=slab_points, timings_ms=timings,
            )  # fmt: skip
        self.last_view = view
        window = view.window
        t2 = clock()
        probabilities = np.asarray(self.classifier(view.image), dtype=np.float32).reshape(-1)
        if probabilities.shape != (NUM_CLASSES,) or not np.isfinite(probabilities).all():
            raise RuntimeError(f"classifier returned {probabilities.tolist()}, expected {NUM_CLASSES} probabilities")
        raw = int(probabilities.argmax())
        t3 = clock()
        timings["classify"] = (t3 - t2) / 1e6
        window_far_m = view.window_far_m if view.window_far_m is not None else float(window.points[:, 0].max())
        checks = self.config.unknown
        rows = view.columns if view.columns is not None else view.slab.T
        shape = slab_window_shape(window.points, rows, window_far_m) if checks.enabled else None
        # A view no class describes is no evidence about the terrain: the filter holds its mode.
        seen = view_reason(shape, checks) if shape is not None else None
        if seen is None:
            filtered = self.filter.update(probabilities, window_far_m, view.camera_pitch_deg, self._coming)
        else:
            held = self.filter.current
            filtered = int(Terrain.LEVEL_GROUND) if held is None else held  # a prosthesis starts in level walking
        decided = Terrain(filtered)
        belief = getattr(self.filter, "belief", None)
        unknown = None
        if shape is not None:
            lately = self.unknown.flight_lately(shape, frame.device_time_ns)
            verdict = class_reason(shape, decided, checks, lately) if seen is None else None
            unknown = self.unknown.update(seen, verdict, float(belief[filtered]) if belief is not None else None,
                                          holding=self.filter.current is not None)  # fmt: skip
        t4 = clock()
        timings["filter"] = (t4 - t3) / 1e6

        slope = width = height = None
        if unknown is not None:
            pass  # the geometry of a wall is no slope and no stair
        elif decided.is_stairs:
            stairs = estimate_stairs(window.points, self.config.stairs.inlier_distance_m,
                                     self.config.stairs.min_line_points)  # fmt: skip
            if stairs is not None:
                width, height = stairs.width_m, stairs.height_m
        else:
            slope = slope_deg(window.points)
            if decided is Terrain.LEVEL_GROUND:
                self.refiner.update(window.points, float(belief[filtered]) if belief is not None else None)
        flight = self.flight.update(frame.device_time_ns / 1e9, None if unknown is not None else decided, height, width)
        t5 = clock()
        timings["features"] = (t5 - t4) / 1e6
        countdown = self._count_down(frame.device_time_ns, view, None if unknown is not None else decided)
        self._coming = coming_change(countdown)
        t6 = clock()
        timings["countdown"] = (t6 - t5) / 1e6
        timings["total"] = (t6 - t0) / 1e6
        return Estimate(
            sequence=sequence,
            frame_device_time_ns=frame.device_time_ns,
            frame_host_time_ns=frame.host_time_ns,
            valid=True,
            raw_class=CLASS_NAMES[raw],
            filtered_class=CLASS_NAMES[filtered],
            unknown_reason=unknown,
            probabilities=tuple(probabilities.tolist()),
            slope_deg=slope,
            stair_width_m=width,
            stair_height_m=height,
            **flight.estimate_fields(),
            slab_points=int(view.slab.shape[0]),
            window_points=int(window.points.shape[0]),
            window_near_m=window.x_min,
            window_far_m=window_far_m,
            camera_pitch_deg=view.camera_pitch_deg,
            **countdown.estimate_fields(),
            timings_ms=timings,
        )

    def _count_down(self, device_time_ns: int, view: SideView, decided: Terrain | None) -> Countdown:
        """The next change ahead, on the slab's profile from the window's start. While the terrain
        is unknown (a wall, an obstacle) its edges are no terrain change: the tracker only
        predicts, and nothing is reported."""
        config = self.config.countdown
        if not config.enabled:
            return Countdown()
        profile = None
        if decided is not None:
            x, z = view.columns if view.columns is not None else (view.slab[:, 0], view.slab[:, 1])
            x_from = view.window.x_min
            profile = find_edges_in_rows(x, z, x_from, x_from + config.search_m)
        countdown = self.countdown.update(device_time_ns / 1e9, profile, decided)
        return countdown if decided is not None else Countdown()
