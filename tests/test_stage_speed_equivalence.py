"""The single-pass geometry stages give what the frozen pre-rewrite stages (benchmarks/reference.py) gave.

Frames: a simulated indoor walk, a noisier outdoor one (down stairs, 15 fps) and both bundled
recordings, over 500 frames. Where the two differ at all it is float32 rounding: the new
stages compute the ground coordinates with cv2.transform, the old ones with a BLAS matmul, and
the two can round the last bit of x or z differently. Hence slab and window points are compared
to 2 float32 ulps at 4 m (1e-6 m), and a window point that sits exactly on a pixel edge may land
in the neighbouring pixel: the images may differ in a handful of pixels on a few frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from drivers.types import DepthFrame
from efrs_service.benchmarks import reference
from efrs_service.benchmarks.pipeline import simulated_frames
from efrs_service.config import load_config
from efrs_service.offline.inputs import open_input
from efrs_service.perception.alignment import (
    OrientationError,
    ground_rotation,
    ground_slab,
    interleave,
    slab_columns,
)
from efrs_service.perception.classes import NUM_CLASSES
from efrs_service.perception.pipeline import Pipeline, SideView, side_view
from efrs_service.perception.projection import Window, binary_image, crop_window, window_image
from efrs_service.perception.slope import slope_deg
from efrs_service.perception.stairs import estimate_stairs, tread_lines
from efrs_service.perception.step import paired_frames
from efrs_service.sensing.sync import Synchroniser
from efrs_service.simulation.walk import scenario, simulate_walk

ROOT = Path(__file__).resolve().parent.parent
CONFIG = load_config().pipeline
GEOMETRY = CONFIG.geometry
MOUNT = np.asarray(CONFIG.mount.camera_to_imu)
SLAB_ARGS = (GEOMETRY.slab_half_width_m, GEOMETRY.max_range_m, GEOMETRY.flying_pixel_jump)
POINT_ATOL = 1e-6  # metres: 2 float32 ulps at the 4 m range limit
FEATURE_ATOL = 1e-4  # degrees and metres
# Over all frames: at most this many frames whose images differ, each in at most this many pixels.
MAX_IMAGE_FRAMES, MAX_IMAGE_PIXELS = 3, 2


@pytest.fixture(scope="module")
def frames() -> list[tuple[DepthFrame, object, object]]:
    """(frame, IMU sample, truth or None) of every test frame."""
    out = list(simulated_frames(quick=True))
    walk = simulate_walk(scenario("ramp_up_level_stairs_down_outdoor", np.random.default_rng(2)), seed=2,
                         duration_s=8.0)  # fmt: skip
    imu_times = np.array([s.host_time_ns for s in walk.imu])
    for frame, truth in zip(walk.frames, walk.truths, strict=True):
        i = int(np.searchsorted(imu_times, frame.host_time_ns, side="right")) - 1
        if i >= 0:
            out.append((frame, walk.imu[i], truth))
    for name in ("indoor_level_stairs_up_level_ramp_down", "outdoor_ramp_up_level_stairs_down"):
        stream = open_input(ROOT / "fakes" / "recordings" / f"{name}.mcap")
        truths = iter(stream.truths)
        for frame, imu in paired_frames(stream.items, Synchroniser(CONFIG.sync)):
            out.append((frame, imu, next(truths, None)))
    assert len(out) > 500
    return out


def assert_points_close(new: np.ndarray, old: np.ndarray) -> None:
    assert new.shape == old.shape and new.dtype == old.dtype
    assert new.flags.c_contiguous
    np.testing.assert_allclose(new, old, rtol=0, atol=POINT_ATOL)


def assert_stairs_close(new, old) -> None:
    assert (new is None) == (old is None)
    if new is None:
        return
    assert (new.width_m is None) == (old.width_m is None)
    if new.width_m is not None:
        assert new.width_m == pytest.approx(old.width_m, abs=FEATURE_ATOL)
    assert new.height_m == pytest.approx(old.height_m, abs=FEATURE_ATOL)
    for a, b in zip(new.lines, old.lines, strict=True):
        assert (a.inliers, a.columns) == (b.inliers, b.columns)
        assert (a.z_median, a.x_max, a.x_min) == pytest.approx((b.z_median, b.x_max, b.x_min), abs=FEATURE_ATOL)


def assert_stairs_equal(new, old, context) -> None:
    """Equal lines and decisions; width and height to 1e-12 m, the rounding of sums added in another order."""
    assert (new is None) == (old is None), context
    if new is None:
        return
    assert new.lines == old.lines, context
    assert (new.width_m is None) == (old.width_m is None), context
    if new.width_m is not None:
        assert abs(new.width_m - old.width_m) <= 1e-12, context
    assert abs(new.height_m - old.height_m) <= 1e-12, context


def test_stages_match_the_reference_on_every_frame(frames) -> None:
    image_diffs = []
    stairs_found = 0
    for k, (frame, imu, _) in enumerate(frames):
        new = side_view(frame, imu, CONFIG)
        old = reference.side_view(frame, imu, CONFIG)
        assert isinstance(new, SideView) == isinstance(old, SideView), k
        if not isinstance(new, SideView):
            assert new == old, k
            continue
        assert_points_close(new.slab, old.slab)
        assert_points_close(new.window.points, old.window.points)
        assert new.window.x_min == pytest.approx(old.window.x_min, abs=POINT_ATOL)
        assert new.window.z_min == pytest.approx(old.window.z_min, abs=POINT_ATOL)
        assert new.image.dtype == old.image.dtype and new.image.shape == old.image.shape
        differing = int(np.count_nonzero(new.image != old.image))
        if differing:
            image_diffs.append((k, differing))
        # Features on the old window: the stage alone, free of the slab's rounding.
        points = old.window.points
        new_slope, old_slope = slope_deg(points), reference.slope_deg(points)
        assert (new_slope is None) == (old_slope is None), k
        if new_slope is not None:
            assert new_slope == pytest.approx(old_slope, abs=FEATURE_ATOL), k
        d, min_points = CONFIG.stairs.inlier_distance_m, CONFIG.stairs.min_line_points
        new_stairs, old_stairs = estimate_stairs(points, d, min_points), reference.estimate_stairs(points, d, min_points)
        # The same lines to the bit; the plane fit's sums run in another order (compiled).
        assert_stairs_equal(new_stairs, old_stairs, k)
        # And on the new window, within the tolerance.
        assert_stairs_close(estimate_stairs(new.window.points, d, min_points), old_stairs)
        stairs_found += old_stairs is not None
    assert stairs_found > 100
    assert len(image_diffs) <= MAX_IMAGE_FRAMES, image_diffs
    assert all(n <= MAX_IMAGE_PIXELS for _, n in image_diffs), image_diffs


class _TruthClassifier:
    """The frame's true class, so the pipeline runs the stairs branch on stair frames."""

    def __init__(self) -> None:
        self.label = 0

    def __call__(self, image: np.ndarray) -> np.ndarray:
        p = np.full(NUM_CLASSES, 0.01, dtype=np.float32)
        p[self.label] = 0.96
        return p


# The stages alone: the mount refinement learns from window points, which the two pipelines may
# round differently within POINT_ATOL; it is compared on its own below.
UNREFINED = CONFIG.model_copy(update={"mount": CONFIG.mount.model_copy(
    update={"refine": CONFIG.mount.refine.model_copy(update={"enabled": False})})})  # fmt: skip


def test_pipeline_estimates_match_the_reference(frames) -> None:
    classifier = _TruthClassifier()
    new = Pipeline(UNREFINED, classifier=classifier)
    old = reference.ReferencePipeline(UNREFINED, classifier=classifier)
    with_stairs = 0
    for k, (frame, imu, truth) in enumerate(frames):
        classifier.label = int(truth.label) if truth is not None else 0
        a, b = new.process(frame, imu), old.process(frame, imu)
        assert set(a.timings_ms) == set(b.timings_ms), k
        with_stairs += b.stair_height_m is not None
        a, b = a.to_dict(), b.to_dict()
        for key in ("timings_ms", "window_near_m", "window_far_m", "slope_deg", "stair_width_m", "stair_height_m",
                    "flight_height_m", "flight_width_m", "flight_age_s", "camera_pitch_deg", "transition_distance_m", "transition_distance_sd_m", "time_to_transition_s",
                    "time_to_transition_sd_s", "walking_speed_mps"):  # fmt: skip
            x, y = a.pop(key), b.pop(key)
            if key == "timings_ms":
                continue
            assert (x is None) == (y is None), (k, key)
            if x is not None:
                # the rotation is the same to float64 rounding: the pitch agrees to 1e-9 deg
                tolerance = 1e-9 if key == "camera_pitch_deg" else POINT_ATOL if key.startswith("window") else FEATURE_ATOL
                assert x == pytest.approx(y, abs=tolerance), (k, key)
        assert a == b, k
    assert with_stairs > 50


def test_the_mount_refinement_runs_alike_in_both_pipelines(frames) -> None:
    """With the refinement on, both learn the same correction from their windows: the same
    frames move it, to within what their points' rounding (POINT_ATOL over a metre) allows."""
    classifier = _TruthClassifier()
    new, old = Pipeline(CONFIG, classifier=classifier), reference.ReferencePipeline(CONFIG, classifier=classifier)
    for frame, imu, truth in frames:
        classifier.label = int(truth.label) if truth is not None else 0
        a, b = new.process(frame, imu), old.process(frame, imu)
        assert a.filtered_class == b.filtered_class
        assert new.refiner.updates == old.refiner.updates
        assert new.refiner.correction_deg == pytest.approx(old.refiner.correction_deg, abs=1e-6)
        if a.camera_pitch_deg is not None:
            assert a.camera_pitch_deg == pytest.approx(b.camera_pitch_deg, abs=1e-6)
    assert new.refiner.updates > 50


def _flat_scene(depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points at ground y = 0 under the identity rotation, whose x names the pixel (raster index + 1,
    in cm) and whose z is `depth`: every confident finite pixel is in the slab, so what the compiled
    pass drops beyond range is exactly its flying-pixel test."""
    h, w = depth.shape
    points = np.zeros((h, w, 3), dtype=np.float32)
    points[..., 0] = (np.arange(h * w, dtype=np.float32).reshape(h, w) + 1) * 0.01
    points[..., 2] = depth
    return points, (depth != 0).astype(np.uint8)


def test_the_compiled_flying_pixel_test_is_flying_pixels(frames) -> None:
    rng = np.random.default_rng(5)
    depths = [frame.points[..., 2] for frame, _, _ in frames[::7]]
    depths += [rng.choice([0.0, 1.0, 1.02, 1.5, 2.0, np.nan, -1.5], size=shape).astype(np.float32)
               for shape in [(1, 1), (1, 7), (7, 1), (2, 2), (3, 3), (2, 9), (9, 2), (40, 31)]]  # fmt: skip
    for depth in depths:
        points, confidence = _flat_scene(depth)
        h, w = depth.shape
        columns, measured = slab_columns(points, confidence, np.eye(3), 0.1, 1e6, GEOMETRY.flying_pixel_jump)
        index = np.arange(h * w)
        flat = depth.reshape(-1)
        expected = (flat != 0) & np.isfinite(flat)
        assert measured == int(expected.sum())
        expected &= ~reference.flying_pixels(flat, index, w, GEOMETRY.flying_pixel_jump)
        kept = np.rint(columns[0] * 100).astype(np.intp) - 1
        np.testing.assert_array_equal(kept, index[expected])
        np.testing.assert_array_equal(columns[1], flat[expected])


def _damaged(frame: DepthFrame, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The frame with what a broken driver might hand over, where it matters most: in the slab."""
    points, confidence = frame.points.copy(), frame.confidence.copy()
    h, w = confidence.shape
    n = 300
    rows, cols = rng.integers(0, h, n), rng.integers(w // 3, 2 * w // 3, n)
    kinds = rng.integers(0, 7, n)
    points[rows[kinds == 0], cols[kinds == 0]] = np.nan  # a NaN point
    points[rows[kinds == 1], cols[kinds == 1], 1] = np.inf  # one infinite coordinate
    points[rows[kinds == 2], cols[kinds == 2]] = 0.0  # a confident pixel at the origin
    confidence[rows[kinds == 3], cols[kinds == 3]] = 0  # an unconfident pixel that kept its xyz
    points[rows[kinds == 4], cols[kinds == 4], 2] = 0.0  # zero depth, x and y kept
    points[rows[kinds == 5], cols[kinds == 5]] *= 3.0  # beyond the range limit
    points[rows[kinds == 6], cols[kinds == 6], 2] *= 1.3  # a mixed-depth pixel
    return points, confidence


@pytest.mark.parametrize("jump", [0.0, 0.05, 0.3])
@pytest.mark.parametrize(("half_width_m", "max_range_m"), [(0.1, 4.0), (0.1, 1.5), (0.5, 0.3)])
def test_ground_slab_matches_the_reference_on_damaged_frames(frames, jump, half_width_m, max_range_m) -> None:
    rng = np.random.default_rng(int(jump * 100))
    for frame, imu, _ in frames[::25]:
        rotation = reference.ground_rotation(imu.quaternion, MOUNT)
        points, confidence = _damaged(frame, rng)
        new, new_measured = ground_slab(points, confidence, rotation, half_width_m, max_range_m, jump)
        old, old_measured = reference.ground_slab(points, confidence, rotation, half_width_m, max_range_m, jump)
        assert new_measured == old_measured
        assert_points_close(new, old)


@pytest.mark.parametrize("shape", [(0, 224), (1, 1), (1, 9), (9, 1), (2, 2), (3, 3), (171, 224)])
def test_ground_slab_matches_the_reference_on_odd_shapes(frames, shape: tuple[int, int]) -> None:
    frame, imu, _ = frames[40]
    rotation = reference.ground_rotation(imu.quaternion, MOUNT)
    h, w = shape
    points = np.ascontiguousarray(frame.points[60 : 60 + h, 100 : 100 + w])
    confidence = np.ascontiguousarray(frame.confidence[60 : 60 + h, 100 : 100 + w])
    for conf in (confidence, np.zeros_like(confidence)):
        new, new_measured = ground_slab(points, conf, rotation, *SLAB_ARGS)
        old, old_measured = reference.ground_slab(points, conf, rotation, *SLAB_ARGS)
        assert new_measured == old_measured
        assert_points_close(new, old)


def test_ground_rotation_matches_the_reference() -> None:
    rng = np.random.default_rng(9)
    mounts = [MOUNT, np.eye(3), reference.quaternion_to_matrix(rng.normal(size=4))]
    for _ in range(200):
        q = rng.normal(size=4)
        if rng.random() < 0.2:
            q[1:3] = 0.0  # some poses straight down or up
        for mount in mounts:
            np.testing.assert_allclose(ground_rotation(tuple(q), mount), reference.ground_rotation(tuple(q), mount),
                                       rtol=0, atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(ground_rotation((0.5, 0.5, 0.5, 0.5), CONFIG.mount.camera_to_imu),
                               reference.ground_rotation((0.5, 0.5, 0.5, 0.5), MOUNT), rtol=0, atol=1e-12)  # fmt: skip
    for bad in [(0.0, 0.0, 0.0, 0.0), (np.nan, 0.0, 0.0, 1.0), (np.inf, 0.0, 0.0, 1.0), (1.0, 0.0, 0.0)]:
        with pytest.raises(OrientationError, match="quaternion"):
            reference.ground_rotation(bad, MOUNT)
        with pytest.raises(OrientationError, match="quaternion"):
            ground_rotation(bad, MOUNT)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_window_and_image_match_the_reference_on_any_slab(dtype) -> None:
    rng = np.random.default_rng(11)
    for n in (1, 2, 50, 3000):
        slab = np.column_stack((rng.uniform(0.2, 3.5, n), rng.uniform(-1.5, 0.5, n))).astype(dtype)
        for window_m in (0.3, 1.0, 2.5):
            new, old = crop_window(slab, window_m), reference.crop_window(slab, window_m)
            np.testing.assert_array_equal(new.points, old.points)
            assert (new.x_min, new.z_min) == (old.x_min, old.z_min)
            for pixel_m, size in ((0.01, 100), (0.013, 77), (0.05, 10)):
                np.testing.assert_array_equal(binary_image(new, pixel_m, size), reference.binary_image(old, pixel_m, size))
        # A window whose points lie partly off its image, on every side.
        window = Window(slab, float(rng.uniform(0.5, 1.0)), float(rng.uniform(-1.0, 0.0)))
        np.testing.assert_array_equal(binary_image(window, 0.02, 50), reference.binary_image(window, 0.02, 50))
    empty = np.zeros((0, 2), dtype=dtype)
    assert crop_window(empty, 1.0).points.shape == (0, 2)
    assert binary_image(crop_window(empty, 1.0), 0.01, 100).sum() == 0


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_stairs_match_the_reference_on_synthetic_flights(dtype) -> None:
    rng = np.random.default_rng(13)
    for trial in range(60):
        tread, riser = rng.uniform(0.2, 0.4), rng.choice([-1, 1]) * rng.uniform(0.08, 0.2)
        n = int(rng.integers(50, 9000))
        x = rng.uniform(0.0, 1.0, n)
        z = np.floor(x / tread) * riser + rng.normal(0, rng.uniform(0.001, 0.01), n)
        points = np.vstack((np.column_stack((x, z)), rng.uniform(-0.5, 1.0, (n // 20, 2)))).astype(dtype)
        d = float(rng.choice([0.01, 0.02, 0.03]))
        assert_stairs_equal(estimate_stairs(points, d, 10), reference.estimate_stairs(points, d, 10), trial)
        for rows_per_band in (2, 3, 6, 8):
            new = tread_lines(points, d, 3, rows_per_band=rows_per_band)
            old = reference._tread_lines(reference._Grid(points, d, 0.01, rows_per_band), 3)
            assert new == old, (trial, rows_per_band)


def test_window_image_is_crop_window_and_binary_image(frames) -> None:
    # Training draws its images through crop_window + binary_image, the pipeline through
    # window_image: the two must be the same function of the slab.
    for frame, imu, _ in frames[::5]:
        columns, _ = slab_columns(frame.points, frame.confidence, ground_rotation(imu.quaternion, MOUNT), *SLAB_ARGS)
        slab = interleave(columns)
        window, image, far = window_image(columns, GEOMETRY.window_m, GEOMETRY.pixel_m, GEOMETRY.image_size)
        expected = crop_window(slab, GEOMETRY.window_m)
        np.testing.assert_array_equal(window.points, expected.points)
        assert (window.x_min, window.z_min) == (expected.x_min, expected.z_min)
        np.testing.assert_array_equal(image, binary_image(expected, GEOMETRY.pixel_m, GEOMETRY.image_size))
        assert far == float(expected.points[:, 0].max())
