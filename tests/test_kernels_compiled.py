"""The compiled kernels of stages 1-3 (`_stages.c`) refuse what they cannot read, by name.

What they compute is held to the frozen reference in tests/test_stage_speed_equivalence.py; here
only their contract at the boundary: wrong types, shapes and sizes are errors that say which
argument is wrong, never a read past a buffer's end.
"""

from __future__ import annotations

import numpy as np
import pytest

from efrs_service.perception._stages import slab_rows, window_rows

H, W = 4, 5


def _slab_args(**change):
    args = {
        "points": np.zeros((H, W, 3), np.float32), "confidence": np.ones((H, W), np.uint8),
        "rotation": np.eye(3, dtype=np.float32), "half_width_m": 0.1, "max_range_m": 4.0,
        "flying_pixel_jump": 0.05, "out": np.empty(2 * H * W, np.float32),
    }  # fmt: skip
    args.update(change)
    return list(args.values())


@pytest.mark.parametrize(
    ("change", "error", "message"),
    [
        ({"points": [[0.0, 0.0, 1.0]]}, TypeError, "points must be a C-contiguous float32 array, got list"),
        ({"points": np.zeros((H, W, 3))}, TypeError, "points must be a 3-D float32 array, got 3-D format 'd'"),
        ({"points": np.zeros((H, W * 3), np.float32)}, TypeError, "points must be a 3-D"),
        ({"points": np.zeros((H, W, 4), np.float32)}, ValueError, r"points must be \(H, W, 3\)"),
        ({"points": np.zeros((W, H, 3), np.float32).transpose(1, 0, 2)}, ValueError, "contiguous"),
        ({"confidence": np.ones((H, W + 1), np.uint8)}, ValueError, r"confidence \(H, W\)"),
        ({"confidence": np.ones((H, W), np.int32)}, TypeError, "confidence must be a 2-D uint8 array"),
        ({"rotation": np.eye(2, dtype=np.float32)}, ValueError, "rotation must hold 9 float32 values"),
        ({"out": np.empty(2 * H * W - 1, np.float32)}, ValueError, "out must hold 2 \\* H \\* W = 40"),
        ({"out": np.empty(2 * H * W, np.float32)[::-1]}, ValueError, "contiguous"),
        ({"half_width_m": "wide"}, TypeError, "must be real number"),
    ],
)
def test_slab_rows_refuses_bad_input_by_name(change, error, message) -> None:
    with pytest.raises(error, match=message):
        slab_rows(*_slab_args(**change))


def test_slab_rows_refuses_a_read_only_output_and_a_wrong_argument_count() -> None:
    out = np.empty(2 * H * W, np.float32)
    out.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        slab_rows(*_slab_args(out=out))
    with pytest.raises(TypeError, match="slab_rows takes 7 arguments"):
        slab_rows(*_slab_args()[:6])


def test_slab_rows_counts_what_it_writes() -> None:
    points = np.zeros((H, W, 3), np.float32)
    points[..., 0] = 1.0  # 1 m ahead, on the slab's plane, in range
    points[0, 0] = np.nan
    points[1, 1, 1] = 0.5  # beside the slab
    confidence = np.ones((H, W), np.uint8)
    confidence[3, 4] = 0
    out = np.full(2 * H * W, -7.0, np.float32)
    n, measured = slab_rows(*_slab_args(points=points, confidence=confidence, flying_pixel_jump=0.0, out=out))
    assert (n, measured) == (H * W - 3, H * W - 2)
    np.testing.assert_array_equal(out[:n], 1.0)
    np.testing.assert_array_equal(out[H * W : H * W + n], 0.0)
    assert (out[n : H * W] == -7.0).all()  # nothing written past the count


def _window_args(n: int = 6, **change):
    args = {
        "x": np.linspace(0.5, 1.0, n, dtype=np.float32), "z": np.zeros(n, np.float32), "window_m": 1.0,
        "pixel_m": 0.01, "image": np.zeros((100, 100), np.uint8), "points_out": np.empty(2 * n, np.float32),
    }  # fmt: skip
    args.update(change)
    return list(args.values())


@pytest.mark.parametrize(
    ("change", "error", "message"),
    [
        ({"x": np.zeros(6)}, TypeError, "x must be a float32 array, got format 'd'"),
        ({"z": (0.0,) * 6}, TypeError, "z must be a C-contiguous float32 array, got tuple"),
        ({"z": np.zeros(5, np.float32)}, ValueError, "x and z must hold the same number"),
        ({"x": np.zeros(0, np.float32), "z": np.zeros(0, np.float32)}, ValueError, r"\(>= 1\)"),
        ({"image": np.zeros((100, 99), np.uint8)}, ValueError, "image must be a square 2-D uint8 array"),
        ({"image": np.zeros((10, 10), np.float32)}, TypeError, "image must be a uint8 array"),
        ({"points_out": np.empty(11, np.float32)}, ValueError, "points_out must hold 2 \\* N = 12"),
        ({"window_m": 0.0}, ValueError, "window_m and pixel_m must be finite and > 0"),
        ({"pixel_m": float("nan")}, ValueError, "window_m and pixel_m must be finite and > 0"),
    ],
)
def test_window_rows_refuses_bad_input_by_name(change, error, message) -> None:
    with pytest.raises(error, match=message):
        window_rows(*_window_args(**change))


def test_window_rows_keeps_the_window_and_draws_its_image() -> None:
    x = np.array([0.5, 0.6, 1.2, 1.6], np.float32)  # the last lies beyond the 1 m window
    z = np.array([0.2, 0.25, 0.2, 0.0], np.float32)
    image = np.zeros((100, 100), np.uint8)
    points = np.empty(8, np.float32)
    k, x_min, z_min, x_far = window_rows(x, z, 1.0, 0.01, image, points)
    assert (k, x_min, x_far) == (3, pytest.approx(0.5), pytest.approx(1.2))
    assert z_min == pytest.approx(0.2)  # the far point's lower z is outside the window and sets nothing
    np.testing.assert_array_equal(points[: 2 * k].reshape(-1, 2)[:, 0], x[:3])
    assert sorted(zip(*np.nonzero(image), strict=True)) == [(0, 0), (0, 70), (5, 10)]
