"""The callback's copy of a DepthData into a DepthFrame, for every wrapper build the reference names."""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from drivers.royale.convert import DepthConverter
from fakes.roypy_fake import depth_data, tilted_plane

H, W = 171, 224


def _scene():
    points, conf = tilted_plane(W, H, invalid_fraction=0.1, seed=3)
    assert (points[conf == 0] != 0).any()  # the fake leaves junk behind invalid pixels
    return points, conf


@pytest.mark.parametrize(
    ("flavour", "path"), [("4.11", True), ("5.12", True), ("4.11-nonumpy", False), ("3.21", False)]
)
def test_every_wrapper_gives_the_same_frame(flavour, path, caplog):
    points, conf = _scene()
    converter = DepthConverter()
    caplog.set_level(logging.WARNING)
    host = time.monotonic_ns()
    frame = converter.convert(
        depth_data(flavour, points, conf, time_stamp_us=1_700_000_000_123_456), sequence=7, host_time_ns=host
    )
    assert converter.uses_numpy is path
    assert frame.points.shape == (H, W, 3) and frame.points.dtype == np.float32
    assert frame.confidence.shape == (H, W) and frame.confidence.dtype == np.uint8
    assert frame.points.flags.c_contiguous
    valid = conf != 0
    np.testing.assert_array_equal(frame.confidence, conf)
    np.testing.assert_array_equal(frame.points[valid], points[valid])
    assert not frame.points[~valid].any()
    assert frame.sequence == 7 and frame.host_time_ns == host
    if flavour == "3.21":
        assert frame.device_time_ns == 0  # an opaque SWIG object there: no made-up time
        assert "timeStamp" in caplog.text
    else:
        assert frame.device_time_ns == 1_700_000_000_123_456_000  # microseconds -> ns
    if not path:
        assert "per point" in caplog.text


def test_fallback_is_probed_once(caplog):
    points, conf = _scene()
    converter = DepthConverter()
    caplog.set_level(logging.WARNING)
    for _ in range(2):
        converter.convert(depth_data("4.11-nonumpy", points, conf), sequence=1, host_time_ns=0)
    assert caplog.text.count("per point") == 1


def test_non_finite_points_become_invalid():
    points = np.ones((H, W, 3), np.float32)
    points[5, 6, 2] = np.nan
    points[7, 8, 0] = np.inf
    conf = np.full((H, W), 255, np.uint8)
    frame = DepthConverter().convert(depth_data("4.11", points, conf), sequence=1, host_time_ns=0)
    assert frame.confidence[5, 6] == 0 and frame.confidence[7, 8] == 0
    assert not frame.points[5, 6].any() and not frame.points[7, 8].any()
    assert np.isfinite(frame.points).all()
    assert int((frame.confidence == 255).sum()) == H * W - 2


def test_royale5_unit_confidence_is_rescaled():
    """Royale 5's point cloud states confidence in [0, 1]; a 5-channel npoints() in that scale is rescaled."""

    class Unit:
        width, height, timeStamp = W, H, 1

        def npoints(self):
            arr = np.zeros((H, W, 5))
            arr[..., 2] = 1.0
            arr[..., 4] = 1.0
            arr[0, 0, 4] = 0.0
            return arr

    frame = DepthConverter().convert(Unit(), sequence=1, host_time_ns=0)
    assert frame.confidence[0, 0] == 0 and frame.confidence[1, 1] == 255
    assert frame.points[0, 0, 2] == 0 and frame.points[1, 1, 2] == 1.0


@pytest.mark.parametrize("shape", [(H, W, 4), (H - 1, W, 6), (H * W, 6)])
def test_wrong_npoints_shape_is_a_clear_error(shape):
    class Odd:
        width, height, timeStamp = W, H, 1

        def npoints(self):
            return np.zeros(shape)

    with pytest.raises(ValueError, match=r"npoints\(\) gave shape"):
        DepthConverter().convert(Odd(), sequence=1, host_time_ns=0)


def test_point_count_mismatch_is_a_clear_error():
    points, conf = _scene()
    data = depth_data("3.21", points, conf)

    class Short:
        width, height, timeStamp = W, H, 1

        def getNumPoints(self):
            return data.getNumPoints() - 1

    with pytest.raises(ValueError, match="points for a 224x171 frame"):
        DepthConverter().convert(Short(), sequence=1, host_time_ns=0)
