"""Bad frames and samples from the drivers, fed to the processing loop (hand-driven sensors, a fake
clock): non-finite points, wrong shapes and dtypes, broken quaternions, time going backwards.
Each gives an invalid message with a reason, or is passed over; nothing escapes run_once, and
the next good frame is processed as valid."""

from __future__ import annotations

import dataclasses
import logging
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from drivers.types import DepthFrame, ImuSample
from efrs_service.service.message import EstimateMessage, Reason
from tests.fuzz_support import budget
from tests.test_service_loop import LEVEL_FRAME, MS, Rig

H, W = LEVEL_FRAME.points.shape[:2]
POINTS = LEVEL_FRAME.points


def _points(points: Any) -> Callable[[DepthFrame], DepthFrame]:
    return lambda f: dataclasses.replace(f, points=points)


def _rows(value: float, rows: slice = slice(60, 80)) -> np.ndarray:
    points = POINTS.copy()
    points[rows] = value
    return points


def _columns_nan() -> np.ndarray:
    points = POINTS.copy()
    points[:, ::2] = np.nan
    return points


# What a careless or broken driver could hand up, and what must come of it.
# "valid": the bad pixels drop out and the rest still gives an estimate; "invalid": a message
# that says why; the frame is always taken, never a crash.
BAD_FRAMES: dict[str, tuple[Callable[[DepthFrame], DepthFrame], str]] = {
    "nan-every-other-column": (_points(_columns_nan()), "valid"),
    "nan-everywhere": (_points(np.full_like(POINTS, np.nan)), "invalid"),
    "inf-rows": (_points(_rows(np.inf)), "valid"),
    "minus-inf-rows": (_points(_rows(-np.inf)), "valid"),
    "inf-everywhere": (_points(np.full_like(POINTS, np.inf)), "invalid"),
    "huge-values": (_points(POINTS * np.float32(1e30)), "invalid"),
    "zeros-with-confidence": (_points(np.zeros_like(POINTS)), "invalid"),
    "two-dimensional": (_points(POINTS[..., 2].copy()), "invalid"),
    "four-channels": (_points(np.concatenate([POINTS, POINTS[..., :1]], axis=2)), "invalid"),
    "flattened": (_points(POINTS.reshape(-1, 3)), "invalid"),
    "empty": (_points(np.zeros((0, 0, 3), np.float32)), "invalid"),
    "confidence-shape": (lambda f: dataclasses.replace(f, confidence=f.confidence[:10]), "invalid"),
    "confidence-float": (lambda f: dataclasses.replace(f, confidence=f.confidence.astype(np.float64)), "invalid"),
    "float64": (_points(POINTS.astype(np.float64)), "invalid"),
    "float16": (_points(POINTS.astype(np.float16)), "invalid"),
    "int16-millimetres": (_points((POINTS * 1000).astype(np.int16)), "invalid"),
    "object": (_points(POINTS.astype(object)), "invalid"),
    "complex": (_points(POINTS.astype(np.complex64)), "invalid"),
    "a-list": (_points(POINTS[:4, :4].tolist()), "invalid"),
    "none": (_points(None), "invalid"),
    "non-contiguous": (_points(np.asfortranarray(POINTS)), "valid"),
}


def _quaternion(q: Any) -> Callable[[ImuSample], ImuSample]:
    return lambda s: dataclasses.replace(s, quaternion=q)


BAD_SAMPLES: dict[str, Callable[[ImuSample], ImuSample]] = {
    "norm-zero": _quaternion((0.0, 0.0, 0.0, 0.0)),
    "nan": _quaternion((float("nan"),) * 4),
    "one-nan": _quaternion((1.0, float("nan"), 0.0, 0.0)),
    "inf": _quaternion((float("inf"), 0.0, 0.0, 0.0)),
    "tiny": _quaternion((1e-300, 0.0, 0.0, 0.0)),
    "overflowing-norm": _quaternion((1e300, 1e300, 0.0, 0.0)),
    "three-components": _quaternion((1.0, 0.0, 0.0)),
}


def settled() -> Rig:
    """A rig whose loop has been publishing valid estimates for a while."""
    rig = Rig()
    rig.walk(200)
    assert rig.published[-1].valid
    return rig


def run_bad(rig: Rig) -> tuple[EstimateMessage | None, list[str]]:
    """One iteration on whatever bad input is queued, with warnings as the service has them
    (printed, not raised); what numpy warned about is returned for the tests that ask."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        message = rig.loop.run_once(0.0)
    return message, [str(w.message) for w in caught]


def assert_recovers(rig: Rig, ms: float = 300) -> None:
    published = len(rig.published)
    rig.walk(ms)
    fresh = rig.published[published:]
    assert fresh and fresh[-1].valid, [(m.valid, m.reason) for m in fresh[-3:]]


def assert_explained(message: EstimateMessage | None) -> EstimateMessage:
    assert message is not None, "the frame was taken but nothing was published"
    assert message.valid or message.reason is not None, message
    if not message.valid:
        assert message.mode is None and message.confidence is None
    return message


@pytest.mark.parametrize("name", list(BAD_FRAMES))
def test_a_bad_frame_gives_an_explained_message_and_the_loop_goes_on(
    name: str, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.CRITICAL, logger="efrs_service.service.loop")  # the traceback it logs is expected
    damage, expected = BAD_FRAMES[name]
    rig = settled()
    rig.clock.advance(25)
    rig.imu_sample()
    frame = rig.frame()
    rig.camera.frames[-1] = damage(frame)
    message = assert_explained(run_bad(rig)[0])
    assert message.capture_host_ns == frame.host_time_ns
    assert message.valid == (expected == "valid"), (message.valid, message.reason)
    assert_recovers(rig)


def _frame_after_broken_quaternion(name: str, caplog: pytest.LogCaptureFixture):
    """A settled rig whose newest IMU sample is broken as `name` says, and a frame after it."""
    caplog.set_level(logging.CRITICAL, logger="efrs_service.service.loop")
    rig = settled()
    rig.clock.advance(5)
    rig.imu.samples[-1:] = [BAD_SAMPLES[name](rig.imu_sample())]
    rig.clock.advance(1)
    rig.frame()
    return rig


@pytest.mark.parametrize("name", list(BAD_SAMPLES))
def test_a_broken_quaternion_gives_an_invalid_message_and_the_loop_goes_on(
    name: str, caplog: pytest.LogCaptureFixture
) -> None:
    rig = _frame_after_broken_quaternion(name, caplog)
    message = assert_explained(run_bad(rig)[0])
    assert not message.valid
    assert_recovers(rig)


@pytest.mark.parametrize("name", ["norm-zero", "nan", "three-components"])
def test_a_broken_quaternion_is_a_bad_orientation_not_an_internal_error(
    name: str, caplog: pytest.LogCaptureFixture
) -> None:
    rig = _frame_after_broken_quaternion(name, caplog)
    message, _ = run_bad(rig)
    assert message is not None and message.reason is Reason.BAD_ORIENTATION and rig.loop.stats.errors == 0


def test_infinite_points_are_dropped_without_floating_point_warnings() -> None:
    # numpy's "invalid value" warnings would make such frames internal_errors under -W error
    # (this suite) and spam the log of a service that prints them
    rig = settled()
    rig.clock.advance(25)
    rig.imu_sample()
    frame = rig.frame()
    rig.camera.frames[-1] = BAD_FRAMES["inf-rows"][0](frame)
    message, caught = run_bad(rig)
    assert message is not None and message.valid
    assert caught == []


def test_a_frame_whose_device_time_goes_back_is_processed_and_the_loop_goes_on() -> None:
    rig = settled()
    rig.clock.advance(25)
    rig.imu_sample()
    frame = rig.frame()
    rig.camera.frames[-1] = dataclasses.replace(frame, device_time_ns=frame.device_time_ns - 1_000 * MS)
    assert_explained(run_bad(rig)[0])
    assert_recovers(rig)


@pytest.mark.parametrize("back_ms", [1, 25, 1_000, 10**6])
def test_a_frame_whose_host_time_goes_back_is_passed_over_then_named_stale(back_ms: int) -> None:
    rig = settled()
    processed = rig.loop.stats.processed
    rig.clock.advance(25)
    frame = rig.frame()
    rig.camera.frames[-1] = dataclasses.replace(frame, host_time_ns=frame.host_time_ns - 25 * MS - back_ms * MS)
    assert run_bad(rig)[0] is None and rig.loop.stats.processed == processed  # not newer than the last one
    # only old frames from now on: the loop says the camera is stale before max_age, and goes on when one comes
    stale = None
    for _ in range(120):
        rig.clock.advance(1)
        rig.imu_sample()
        stale = stale or rig.loop.run_once(0.0)
    assert stale is not None and not stale.valid and stale.reason is Reason.CAMERA_STALE
    assert_recovers(rig)


@pytest.mark.parametrize("change", ["device-back", "host-back", "device-far-ahead", "host-far-ahead"])
def test_an_imu_sample_whose_time_jumps_gives_an_explained_message(change: str) -> None:
    rig = settled()
    rig.clock.advance(5)
    sample = rig.imu_sample()
    jumped = {
        "device-back": dataclasses.replace(sample, device_time_ns=sample.device_time_ns - 1_000 * MS),
        "host-back": dataclasses.replace(sample, host_time_ns=sample.host_time_ns - 1_000 * MS),
        "device-far-ahead": dataclasses.replace(sample, device_time_ns=2**62),
        "host-far-ahead": dataclasses.replace(sample, host_time_ns=2**62),
    }[change]
    rig.imu.samples[-1] = jumped
    rig.clock.advance(1)
    rig.frame()
    assert_explained(run_bad(rig)[0])
    assert_recovers(rig)


SHAPES = st.sampled_from([(H, W, 3), (H, W, 3), (12, 16, 3), (H, W), (H, W, 4), (0, W, 3), (1, 1, 3)])
DTYPES = st.sampled_from([np.float32, np.float32, np.float64, np.int16, np.uint8])
VALUES = st.floats(allow_nan=True, allow_infinity=True, width=32) | st.sampled_from([0.0, 0.5, 1.5, 4.0, -1.0])


@st.composite
def frames(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray]:
    shape, dtype = draw(SHAPES), draw(DTYPES)
    # mostly the real scene with scattered damage: a wholly random frame only exercises the first check
    if draw(st.booleans()) and shape == (H, W, 3) and np.issubdtype(dtype, np.floating):
        points = POINTS.astype(dtype)
        damage = draw(hnp.arrays(np.float32, (8,), elements=VALUES))
        rows = draw(st.lists(st.integers(0, H - 1), min_size=8, max_size=8))
        for row, value in zip(rows, damage, strict=True):
            points[row, :, draw(st.integers(0, 2))] = value
    else:
        elements = VALUES if np.issubdtype(dtype, np.floating) else st.integers(0, 200)
        points = draw(hnp.arrays(dtype, shape, elements=elements, fill=elements))
    conf_shape = draw(st.sampled_from([points.shape[:2], (H, W), (3,)]))
    confidence = draw(hnp.arrays(np.uint8, conf_shape, elements=st.sampled_from([0, 255]), fill=st.just(255)))
    return points, confidence


_SHARED: list[Rig] = []


@settings(max_examples=budget(40, 500), deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])  # fmt: skip
@given(frames())
def test_random_frames_never_escape_run_once_and_the_next_good_frame_is_valid(
    frame: tuple[np.ndarray, np.ndarray],
) -> None:
    points, confidence = frame
    # one rig for all examples: each must leave the loop able to go on, which is the point
    rig = _SHARED[0] if _SHARED else _SHARED.append(settled()) or _SHARED[0]
    loop_log = logging.getLogger("efrs_service.service.loop")
    loop_log.setLevel(logging.CRITICAL)  # the tracebacks of frames that fail are expected
    try:
        rig.clock.advance(25)
        rig.imu_sample()
        good = rig.frame()
        rig.camera.frames[-1] = dataclasses.replace(good, points=points, confidence=confidence)
        message = assert_explained(run_bad(rig)[0])
        assert message.capture_host_ns == good.host_time_ns
        assert_recovers(rig, 100)
    finally:
        loop_log.setLevel(logging.NOTSET)
