"""The compiled edge search (`perception/_edges.c`) against its numpy form, the yardstick it was
written from (`benchmarks/reference_edges.py`): the same profile, to the last bit, on hand-made
profiles of every kind, under random noise, thinning, both input precisions and strided rows, and
on the slab of a simulated walk; and clear errors for input it cannot read."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from efrs_service.benchmarks.pipeline import simulated_frames
from efrs_service.benchmarks.reference_edges import find_edges_in_rows as numpy_edges
from efrs_service.config import load_config
from efrs_service.perception.alignment import ground_rotation, slab_columns
from efrs_service.perception.change_point import MAX_POINTS, EdgeKind, find_edges, find_edges_in_rows
from tests.memory_support import bytes_grown
from tests.test_countdown import FLOOR_Z, down_flight, ramp, surface, up_flight


def both(x: np.ndarray, z: np.ndarray, x_from: float, x_to: float):
    compiled = find_edges_in_rows(x, z, x_from, x_to)
    # numpy compares a float32 row with a Python float in float32, a float64 row in float64: so does C.
    reference = numpy_edges(x, z, x_from, x_to)
    return compiled, reference


def profile_points(kind: str, seed: int, at_m: float, noise_m: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if kind == "up_stairs":
        return up_flight(rng, at_m)
    if kind == "down_stairs":
        return down_flight(rng, at_m)
    if kind == "up_ramp":
        return ramp(rng, at_m, 8.0)
    if kind == "down_ramp":
        return ramp(rng, at_m, -8.0)
    return surface(rng, 0.4, 2.4, FLOOR_Z, FLOOR_Z, noise_m)


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(["level", "up_stairs", "down_stairs", "up_ramp", "down_ramp"]),
       seed=st.integers(0, 10_000), at_m=st.floats(0.6, 1.8), noise_m=st.floats(0.0, 0.02),
       x_from=st.floats(0.2, 0.6), float64=st.booleans())  # fmt: skip
def test_compiled_search_equals_numpy_on_hand_made_profiles(kind, seed, at_m, noise_m, x_from, float64) -> None:
    points = profile_points(kind, seed, at_m, noise_m)
    if float64:
        points = points.astype(np.float64)
    compiled, reference = both(np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1]),
                               x_from, x_from + 2.0)  # fmt: skip
    assert compiled == reference


def test_the_stairs_are_found_by_both_so_equality_means_something() -> None:
    points = up_flight(np.random.default_rng(3), 1.0)
    compiled, reference = both(np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1]), 0.3, 2.5)
    assert compiled == reference
    assert [e.kind for e in compiled.edges].count(EdgeKind.STEP_UP) >= 3
    assert compiled.edges[0].x_m == pytest.approx(1.0, abs=0.02)


def test_strided_rows_and_thinning_give_the_numpy_answer() -> None:
    """The (N, 2) form hands C strided rows; more than MAX_POINTS points in range are thinned."""
    rng = np.random.default_rng(5)
    points = np.concatenate([up_flight(rng, 0.9) for _ in range(4)])  # dense: thinned
    assert points.shape[0] > MAX_POINTS
    compiled = find_edges(points, 0.3, 2.5)
    assert compiled == numpy_edges(points[:, 0], points[:, 1], 0.3, 2.5)
    assert compiled is not None and compiled.edges


def test_compiled_search_equals_numpy_on_a_simulated_walks_slab() -> None:
    config = load_config().pipeline
    geometry = config.geometry
    found = 0
    for frame, imu, _ in simulated_frames(quick=True)[::2]:
        rows, _ = slab_columns(frame.points, frame.confidence,
                               ground_rotation(imu.quaternion, config.mount.camera_to_imu),
                               geometry.slab_half_width_m, geometry.max_range_m, geometry.flying_pixel_jump)  # fmt: skip
        if rows.shape[1] == 0:
            continue
        x_from = float(rows[0].min())
        compiled, reference = both(rows[0], rows[1], x_from, x_from + 2.0)
        assert compiled == reference
        found += len(compiled.edges) if compiled is not None else 0
    assert found > 0


def test_too_few_points_are_no_profile() -> None:
    x = np.array([1.0, 1.01, 1.02], dtype=np.float32)
    assert find_edges_in_rows(x, x, 0.0, 2.0) is None
    assert numpy_edges(x, x, 0.0, 2.0) is None


@pytest.mark.parametrize(("x", "z", "x_from", "x_to", "error", "message"), [
    (np.zeros(5, np.int64), np.zeros(5), 0.0, 1.0, TypeError, "x must be a 1-D float32 or float64"),
    (np.zeros(5), np.zeros((5, 1)), 0.0, 1.0, TypeError, "z must be a 1-D float32 or float64"),
    (np.zeros(5), np.zeros(4), 0.0, 1.0, ValueError, "x has 5 values, z 4"),
    (np.zeros(5), np.zeros(5), 1.0, 1.0, ValueError, "x_from < x_to"),
    (np.zeros(5), np.zeros(5), math.nan, 1.0, ValueError, "x_from < x_to"),
    (np.full(12, 0.5), np.array([0.0] * 7 + [math.nan] + [0.0] * 4), 0.0, 1.0, ValueError, r"z\[7\] is not finite"),
    ("not an array", np.zeros(5), 0.0, 1.0, TypeError, "x must be a 1-D float32 or float64 array, got str"),
])  # fmt: skip
def test_unreadable_input_is_refused_by_name(x, z, x_from, x_to, error, message) -> None:
    with pytest.raises(error, match=message):
        find_edges_in_rows(x, z, x_from, x_to)


def test_points_of_the_wrong_shape_are_refused() -> None:
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        find_edges(np.zeros((4, 3)), 0.0, 1.0)


def test_repeated_calls_leak_no_memory() -> None:
    """The C side must free all it allocates, and release every buffer and reference it takes, on
    success, on None and on every error (tests/memory_support.py)."""
    points = up_flight(np.random.default_rng(1), 1.0)
    x, z = np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1])
    bad_z = z.copy()
    bad_z[5] = np.nan

    def calls(n: int) -> None:
        for _ in range(n):
            find_edges_in_rows(x, z, 0.3, 2.5)
            find_edges_in_rows(x[:3], z[:3], 0.3, 2.5)
            try:
                find_edges_in_rows(x, bad_z, 0.3, 2.5)
            except ValueError:
                pass
            else:
                raise AssertionError("a NaN height was accepted")

    grown, biggest = bytes_grown(calls, 3000, 1000)
    assert grown < 10_000, f"{grown} bytes more after 1000 more calls: {biggest}"
