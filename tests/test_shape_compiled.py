"""The unknown answer's window shape, compiled (`perception/_shape.c`), against its numpy form
(benchmarks/reference_shape.py): equal to the last bit on walks, hand-made scenes and random
profiles, including the thinning of dense windows; bad input refused by name."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from efrs_service.benchmarks import reference_shape
from efrs_service.benchmarks.pipeline import simulated_frames
from efrs_service.config import load_config
from efrs_service.perception._shape import near_line
from efrs_service.perception._shape import window_shape as compiled_shape
from efrs_service.perception.alignment import ground_rotation, ground_slab
from efrs_service.perception.projection import crop_window
from efrs_service.perception.unknown import beyond_window, slab_window_shape, window_shape
from tests.test_unknown import face, floor, join, up_stairs


def _same(points: np.ndarray, beyond: np.ndarray | None = None) -> None:
    assert window_shape(points, beyond) == reference_shape.window_shape(points, beyond)


def test_equal_on_a_simulated_walks_windows() -> None:
    config = load_config().pipeline
    g, mount = config.geometry, config.mount.camera_to_imu
    shapes, dense = set(), 0
    for frame, imu, _ in simulated_frames(quick=True):
        slab, _ = ground_slab(frame.points, frame.confidence, ground_rotation(imu.quaternion, mount),
                              g.slab_half_width_m, g.max_range_m, g.flying_pixel_jump)  # fmt: skip
        window = crop_window(slab, g.window_m)
        if window.points.shape[0] == 0:
            continue
        far = float(window.points[:, 0].max())
        beyond = beyond_window(slab, far)
        _same(window.points, beyond)
        # The pipeline's form, selecting the beyond points itself from the slab's rows.
        assert slab_window_shape(window.points, np.ascontiguousarray(slab.T), far) == window_shape(window.points, beyond)
        shapes.add(window_shape(window.points, beyond).levels)
        dense += window.points.shape[0] > 2000
    assert dense  # the thinning path ran
    assert len(shapes) >= 2  # flights and flat ground both seen: the equality covers more than one kind


def test_equal_on_hand_made_scenes() -> None:
    flight = join(*up_stairs(0.5, 0.3, 0.16, 4))
    box = join(floor(0.3, 0.7), face(0.7, -0.5, -0.2), floor(0.7, 1.1, -0.2), face(1.1, -0.5, -0.2), floor(1.1, 1.3))
    wall = join(floor(0.3, 0.9), face(0.9, -0.5, 0.5))
    curb = join(floor(0.3, 0.8), face(0.8, -0.5, -0.35), floor(0.8, 1.3, -0.35))
    for points in (flight, box, wall, curb, join(floor(0.3, 1.3)), join(floor(0.3, 0.32))):
        _same(points)
        _same(points, join(floor(1.31, 2.3, -0.65)))
        _same(points.astype(np.float64))  # any float type: cast to float32 as the numpy form does
        _same(np.asfortranarray(points))  # any stride
    dense = np.repeat(flight, 5, axis=0)  # > 2000 points: both thin by the same stride
    assert dense.shape[0] > 2000
    _same(dense, np.repeat(join(floor(1.31, 2.3, -0.65)), 8, axis=0))  # > 1000 beyond points too
    _same(flight[:1])  # a single point


@settings(max_examples=150, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0.02, 0.5), st.floats(-0.25, 0.25)), min_size=1, max_size=8),
    st.floats(0.0, 0.02),
    st.integers(0, 2**31 - 1),
)
def test_equal_on_random_profiles(segments, noise_m, seed) -> None:
    rng = np.random.default_rng(seed)
    x, z, parts = 0.3, -0.5, []
    for length, rise in segments:
        parts += [face(x, min(z, z + rise), max(z, z + rise)), floor(x, x + length, z + rise)]
        x, z = x + length, z + rise
    points = join(*parts)
    points += rng.normal(0, noise_m, points.shape).astype(np.float32)
    far = float(points[:, 0].max())
    beyond = points[points[:, 0] > far - 0.5] + np.float32([0.5, 0.0])
    _same(points)
    _same(points, beyond)


@pytest.mark.parametrize(
    ("args", "error", "message"),
    [
        ((np.zeros(3, np.int64), np.zeros(3), np.zeros(0), np.zeros(0), -np.inf, np.inf), TypeError,
         "window_shape: x must be a 1-D float32 or float64 array, got 1-D format 'l'"),
        (([0.5], np.zeros(1), np.zeros(0), np.zeros(0), -np.inf, np.inf), TypeError, "x must be a 1-D float32 or float64 array, got list"),
        ((np.zeros(3), np.zeros(2), np.zeros(0), np.zeros(0), -np.inf, np.inf), ValueError, "x and z need the same number"),
        ((np.zeros(1), np.zeros(1), np.zeros(0), np.zeros(0), "far", np.inf), TypeError, "must be real number"),
        ((np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), -np.inf, np.inf), ValueError, r"\(>= 1\)"),
        ((np.array([0.5, np.nan]), np.zeros(2), np.zeros(0), np.zeros(0), -np.inf, np.inf), ValueError, "window point 1 is not finite"),
        ((np.array([0.5]), np.array([np.inf]), np.zeros(0), np.zeros(0), -np.inf, np.inf), ValueError, "window point 0 is not finite"),
        ((np.array([0.5]), np.zeros(1), np.array([0.4]), np.zeros(1), -np.inf, np.inf), ValueError,
         "a beyond point is nearer than the window's nearest point"),
        ((np.array([0.5]), np.zeros(1), np.array([1.6, 1.7]), np.array([0.0, np.nan]), 1.0, 2.0), ValueError,
         "beyond point 1 is not finite"),
    ],
)  # fmt: skip
def test_bad_input_is_refused_by_name(args, error, message) -> None:
    with pytest.raises(error, match=message):
        compiled_shape(*args)


def _numpy_near_line(window_xz: np.ndarray, near_m: float) -> tuple[int, float, float, float, float]:
    """mount_refine's line through the window's near part as it was computed in numpy."""
    x = window_xz[:, 0].astype(np.float64)
    near = x < float(x.min()) + near_m
    x, z = x[near], window_xz[near, 1].astype(np.float64)
    count, extent = int(near.sum()), float(np.ptp(x))
    x -= x.mean()
    z -= z.mean()
    sxx = float(x @ x)
    slope = float(x @ z) / sxx if sxx > 0 else 0.0
    residual = z - slope * x
    return count, extent, sxx, slope, math.sqrt(float(residual @ residual) / residual.size)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 3000), st.floats(-0.2, 0.2), st.floats(0.0, 0.03), st.floats(0.1, 1.2), st.integers(0, 2**31 - 1))
def test_near_line_is_the_numpy_fit(n, slope, noise_m, near_m, seed) -> None:
    rng = np.random.default_rng(seed)
    x = rng.uniform(0.3, 1.3, n)
    points = np.stack([x, -0.5 + slope * x + rng.normal(0, noise_m, n)], axis=1).astype(np.float32)
    got, want = near_line(points[:, 0], points[:, 1], near_m), _numpy_near_line(points, near_m)
    assert got[0] == want[0]
    np.testing.assert_allclose(got[1:], want[1:], rtol=1e-9, atol=1e-12)


def test_near_line_refuses_bad_input_by_name() -> None:
    with pytest.raises(ValueError, match="near_line: point 1 is not finite"):
        near_line(np.array([0.5, np.nan]), np.zeros(2), 0.5)
    with pytest.raises(ValueError, match="x and z need the same number"):
        near_line(np.zeros(2), np.zeros(3), 0.5)
    with pytest.raises(TypeError, match="near_line: x must be a 1-D float32 or float64 array"):
        near_line(np.zeros(2, np.int32), np.zeros(2), 0.5)


@settings(max_examples=60, deadline=None)
@given(n=st.integers(2, 20_000), slope=st.floats(-0.3, 0.3), noise_m=st.floats(0.0, 0.05), seed=st.integers(0, 2**31),
       float64=st.booleans())  # fmt: skip
def test_the_slope_is_the_numpy_fit(n, slope, noise_m, seed, float64) -> None:
    from efrs_service.benchmarks import reference
    from efrs_service.perception.slope import slope_deg

    rng = np.random.default_rng(seed)
    x = rng.uniform(0.2, 1.2, n)
    points = np.column_stack((x, slope * x + rng.normal(0.0, noise_m + 1e-9, n))).astype(np.float64 if float64 else np.float32)
    expected = reference.slope_deg(points)
    assert expected is not None
    assert slope_deg(points) == pytest.approx(expected, abs=1e-9)
    assert slope_deg(np.asfortranarray(points)) == pytest.approx(expected, abs=1e-9)  # any stride


def test_the_slope_of_too_little_or_no_extent_is_none_and_bad_input_is_refused() -> None:
    from efrs_service.perception._shape import line_slope
    from efrs_service.perception.slope import slope_deg

    assert slope_deg(np.zeros((1, 2), np.float32)) is None
    assert slope_deg(np.zeros((0, 2), np.float32)) is None
    assert slope_deg(np.array([[0.5, 0.0], [0.5, 0.3], [0.5, -0.1]], np.float32)) is None  # a vertical line
    assert slope_deg(np.array([[0.0, 0.0], [1.0, 1.0]])) == pytest.approx(45.0)
    with pytest.raises(ValueError, match="line_slope: the points are not all finite"):
        slope_deg(np.array([[0.0, 0.0], [1.0, np.nan], [2.0, 1.0]], np.float32))
    with pytest.raises(ValueError, match="x and z need the same number of values, got 3 and 2"):
        line_slope(np.zeros(3, np.float32), np.zeros(2, np.float32))
    with pytest.raises(TypeError, match="line_slope: x must be a 1-D float32 or float64 array"):
        line_slope([0.0, 1.0], np.zeros(2, np.float32))
