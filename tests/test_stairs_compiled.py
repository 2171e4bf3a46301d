"""Stage 6, compiled (`perception/_stairs.c`), against its numpy form (benchmarks/reference_stairs.py):
the same lines and decisions to the bit, width and height to 1e-12 m (the plane fits' sums run in
another order), on walks, flights, one-tread faces and random points, float32 and float64, any
stride, thinned or not; bad input refused by name; no memory kept per call."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from efrs_service.benchmarks import reference_stairs
from efrs_service.benchmarks.pipeline import simulated_frames
from efrs_service.config import load_config
from efrs_service.perception.alignment import ground_rotation, ground_slab
from efrs_service.perception.classes import Terrain
from efrs_service.perception.projection import crop_window
from efrs_service.perception.stairs import estimate_stairs, tread_lines
from tests.memory_support import bytes_grown
from tests.test_stages import _one_tread_between_risers


def _same(points: np.ndarray, **kwargs) -> object:
    new, old = estimate_stairs(points, **kwargs), reference_stairs.estimate_stairs(points, **kwargs)
    assert (new is None) == (old is None), (new, old)
    if new is None:
        return None
    assert new.lines == old.lines
    assert (new.width_m is None) == (old.width_m is None), (new, old)
    if new.width_m is not None:
        assert abs(new.width_m - old.width_m) <= 1e-12
    assert abs(new.height_m - old.height_m) <= 1e-12
    return new


def flight(rng: np.random.Generator, n: int, dtype=np.float32, outliers: bool = True) -> np.ndarray:
    """A noisy flight below the camera (z < 0), up or down, with stray points."""
    tread, riser = rng.uniform(0.2, 0.4), rng.choice([-1, 1]) * rng.uniform(0.08, 0.2)
    x = rng.uniform(0.2, 1.2, n)
    z = -0.5 + np.floor(x / tread) * riser + rng.normal(0, rng.uniform(0.001, 0.01), n)
    parts = [np.column_stack((x, z))]
    if outliers:
        parts.append(np.column_stack((rng.uniform(0.2, 1.2, n // 20), rng.uniform(-0.9, 0.1, n // 20))))
    return np.vstack(parts).astype(dtype)


def test_equal_on_a_simulated_walks_windows() -> None:
    config = load_config().pipeline
    g, mount = config.geometry, config.mount.camera_to_imu
    d, min_points = config.stairs.inlier_distance_m, config.stairs.min_line_points
    found = widths = thinned = 0
    for frame, imu, truth in simulated_frames(quick=True):
        slab, _ = ground_slab(frame.points, frame.confidence, ground_rotation(imu.quaternion, mount),
                              g.slab_half_width_m, g.max_range_m, g.flying_pixel_jump)  # fmt: skip
        points = crop_window(slab, g.window_m).points
        estimate = _same(points, d=d, min_line_points=min_points)
        found += estimate is not None and Terrain(truth.label).is_stairs
        widths += estimate is not None and estimate.width_m is not None
        thinned += points.shape[0] > 4000
    # Flights seen, widths given, dense windows thinned: the equality covers every path that decides.
    assert found >= 20 and widths >= 5 and thinned >= 20, (found, widths, thinned)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("camera_at_origin", [True, False])
def test_equal_on_synthetic_flights(dtype, camera_at_origin) -> None:
    rng = np.random.default_rng(31)
    found = 0
    for _ in range(60):
        points = flight(rng, int(rng.integers(50, 9000)), dtype)
        d = float(rng.choice([0.01, 0.02, 0.03]))
        found += _same(points, d=d, min_line_points=10, camera_at_origin=camera_at_origin) is not None
    assert found >= 40


def one_tread_and_face(rng: np.random.Generator, dtype) -> np.ndarray:
    """A tread, the riser face rising from its end, and a few centimetres of the next tread seen
    edge-on past the face's top (too short to be a tread itself)."""
    tread = np.column_stack((rng.uniform(0.4, 0.7, 800), -0.2 + rng.normal(0, 0.002, 800)))
    face = np.column_stack((0.7 + rng.normal(0, 0.002, 600), rng.uniform(-0.2, -0.05, 600)))
    edge = np.column_stack((rng.uniform(0.71, 0.76, 60), -0.05 + rng.normal(0, 0.002, 60)))
    return np.vstack((tread, face, edge)).astype(dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_equal_with_one_tread_and_its_riser_face(dtype) -> None:
    faces = 0
    for seed in range(8):
        rng = np.random.default_rng(seed)
        seen = _same(one_tread_and_face(rng, dtype), d=0.02, min_line_points=10)
        faces += seen is not None and seen.lines[1].inliers == 0  # the upper level is the nosing: the face path
        assert _same(_one_tread_between_risers(rng, -0.09, False), d=0.02, min_line_points=10) is None
    assert faces >= 6


def test_any_stride_and_the_thinning_give_the_numpy_answer() -> None:
    points = flight(np.random.default_rng(4), 12_000)
    expected = _same(points, d=0.02, min_line_points=10)
    assert expected is not None
    assert estimate_stairs(np.asfortranarray(points), 0.02, 10) == estimate_stairs(points, 0.02, 10)
    wide = np.zeros((points.shape[0], 5), dtype=np.float32)
    wide[:, 1], wide[:, 3] = points[:, 0], points[:, 1]
    assert estimate_stairs(wide[:, 1::2], 0.02, 10) == estimate_stairs(points, 0.02, 10)
    for max_points in (500, 3999, 4000, 20_000):
        _same(points, d=0.02, min_line_points=10, max_points=max_points)


@pytest.mark.parametrize("rows_per_band", [2, 3, 6, 8])
def test_tread_lines_equal_the_numpy_search(rows_per_band) -> None:
    rng = np.random.default_rng(rows_per_band)
    for _ in range(20):
        points = flight(rng, int(rng.integers(20, 5000)), rng.choice([np.float32, np.float64]))
        d = float(rng.choice([0.01, 0.02]))
        lines = tread_lines(points, d, 3, rows_per_band=rows_per_band)
        assert lines == reference_stairs.tread_lines(points, d, 3, rows_per_band=rows_per_band)
        assert len(lines) == 3


@settings(max_examples=60, deadline=None)
@given(
    levels=st.lists(st.tuples(st.floats(0.05, 0.5), st.floats(-0.25, 0.25)), min_size=1, max_size=5),
    noise_m=st.floats(0.0, 0.02),
    n=st.integers(1, 6000),
    seed=st.integers(0, 2**31),
    float64=st.booleans(),
)
def test_equal_on_random_profiles(levels, noise_m, n, seed, float64) -> None:
    """Runs of level or sloping ground of any length and rise, the camera above them or not."""
    rng = np.random.default_rng(seed)
    ends = 0.2 + np.cumsum([length for length, _ in levels])
    heights = -0.4 + np.cumsum([rise for _, rise in levels])
    x = rng.uniform(0.2, float(ends[-1]), n)
    run = np.minimum(np.searchsorted(ends, x), len(levels) - 1)
    z = heights[run] + rng.uniform(-0.05, 0.05) * x + rng.normal(0.0, noise_m + 1e-9, n)
    points = np.column_stack((x, z)).astype(np.float64 if float64 else np.float32)
    for camera_at_origin in (True, False):
        _same(points, d=0.02, min_line_points=10, camera_at_origin=camera_at_origin)


def test_no_points_and_too_few_are_no_estimate() -> None:
    assert estimate_stairs(np.zeros((0, 2), np.float32), 0.02, 10) is None
    assert estimate_stairs(np.zeros((3, 2), np.float32), 0.02, 10) is None
    assert tread_lines(np.zeros((0, 2)), 0.02, 3) == []


@pytest.mark.parametrize(("points", "kwargs", "message"), [
    (np.array([[0.5, -0.4], [0.6, np.nan]], np.float32), {}, "point 1 is not finite"),
    (np.array([[np.inf, -0.4], [0.6, -0.4]]), {}, "point 0 is not finite"),
    (np.zeros((4, 3), np.float32), {}, r"\(N, 2\)"),
    (np.zeros((4, 2), np.int64), {}, "float32 or float64"),
    (np.zeros(4, np.float32), {}, r"\(N, 2\)"),
    (np.array([[0.0, 0.0], [1e6, 0.0]]), {}, "columns of column_m"),
    (np.array([[0.0, 0.0], [0.0, 1e6]]), {}, "rows of 2d"),
    (np.zeros((4, 2), np.float32), {"d": 0.0}, "d must be a positive finite number, got 0"),
    (np.zeros((4, 2), np.float32), {"column_m": -0.01}, "column_m must be a positive"),
    (np.zeros((4, 2), np.float32), {"max_points": 0}, "max_points be >= 1"),
])  # fmt: skip
def test_bad_input_is_refused_by_name(points, kwargs, message) -> None:
    args = {"d": 0.02, "min_line_points": 10, **kwargs}
    with pytest.raises(ValueError, match=message):
        estimate_stairs(points, **args)


def test_repeated_calls_keep_no_memory() -> None:
    """The C side keeps one working buffer per purpose, grown to the largest window and reused:
    after a warm-up, further calls, on estimates, on None and on every error, must not grow what
    tracemalloc sees (tests/memory_support.py)."""
    rng = np.random.default_rng(2)
    points, bad = flight(rng, 6000), flight(rng, 100)
    bad[7, 1] = np.nan
    one_face = one_tread_and_face(rng, np.float32)

    def calls(n: int) -> None:
        for _ in range(n):
            assert estimate_stairs(points, 0.02, 10) is not None
            assert estimate_stairs(one_face, 0.02, 10) is not None
            estimate_stairs(points[:5], 0.02, 10)
            tread_lines(points, 0.02, 3)
            with pytest.raises(ValueError):
                estimate_stairs(bad, 0.02, 10)

    grown, biggest = bytes_grown(calls, 300, 300)
    assert grown < 10_000, f"{grown} bytes more after 300 more calls: {biggest}"
