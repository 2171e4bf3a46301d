"""Frame/IMU pairing: quaternion helpers, clock offsets, the two methods, measured error."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from drivers.types import DepthFrame, ImuSample
from efrs_service.benchmarks.sync import CAMERA_LINK, Link, SwingModel, sync_errors_deg
from efrs_service.config import ConfigError, SyncConfig, parse_config
from efrs_service.sensing import quaternion as quat
from efrs_service.sensing.sync import (
    ClockOffsetEstimator,
    ImuHistory,
    Synchroniser,
    interpolate_at,
    pair_interpolated,
    pair_latest,
)

MS = 1_000_000
_PTS = np.zeros((1, 1, 3), np.float32)
_CONF = np.zeros((1, 1), np.uint8)


def _yaw(deg: float) -> tuple[float, float, float, float]:
    a = math.radians(deg) / 2
    return (math.cos(a), 0.0, 0.0, math.sin(a))


def _frame(device_ns: int, host_ns: int) -> DepthFrame:
    return DepthFrame(device_ns, host_ns, _PTS, _CONF)


def _spin_history(rate_deg_s: float, n: int = 50, period_ms: int = 10, latency_ms: int = 2,
                  with_rate: bool = True) -> ImuHistory:
    """A sensor yawing at a constant rate; IMU clock = host clock, fixed latency."""
    h = ImuHistory()
    for i in range(n):
        t = i * period_ms * MS
        rate = (0.0, 0.0, math.radians(rate_deg_s)) if with_rate else None
        h.add(ImuSample(t, t + latency_ms * MS, _yaw(rate_deg_s * t / 1e9), None, rate, i))
    return h


def test_quaternion_helpers() -> None:
    a, b = _yaw(0.0), _yaw(90.0)
    assert math.degrees(quat.angle_between(quat.slerp(a, b, 0.5), _yaw(45.0))) < 1e-9
    assert math.degrees(quat.angle_between(quat.slerp(a, b, 1.5), _yaw(135.0))) < 1e-9
    # -b is the same rotation: slerp must not take the long way round.
    neg = tuple(-c for c in b)
    assert math.degrees(quat.angle_between(quat.slerp(a, neg, 0.5), _yaw(45.0))) < 1e-9
    assert math.degrees(quat.angle_between(quat.slerp(a, a, 0.3), a)) < 1e-9
    q = quat.integrate_body_rate(_yaw(10.0), (0.0, 0.0, math.radians(200.0)), 0.05)
    assert math.degrees(quat.angle_between(q, _yaw(20.0))) < 1e-9
    assert np.allclose(quat.to_matrix(_yaw(90.0)) @ [1, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="cannot normalise"):
        quat.normalise((0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="cannot normalise"):
        quat.normalise((math.nan, 0.0, 0.0, 1.0))


def test_clock_offset_tracks_the_fastest_receipt_and_drift() -> None:
    rng = np.random.default_rng(0)
    est = ClockOffsetEstimator(window_s=2.0)
    assert est.offset_ns is None
    with pytest.raises(RuntimeError, match="unknown"):
        est.to_host(0)
    for i in range(1000):  # 10 s at 100 Hz, device clock 100 ppm fast, offset -5 s
        true = 10**9 + i * 10 * MS
        device = round(true * (1 + 100e-6)) - 5 * 10**9
        host = true + 3 * MS + round(rng.exponential(2.0) * MS)
        est.update(device, host)
    expected = (true + 3 * MS) - (round(true * (1 + 100e-6)) - 5 * 10**9)
    # Within a fraction of a millisecond of the minimum latency despite 2 ms jitter and drift.
    assert abs(est.offset_ns - expected) < 0.3 * MS
    # A device clock reset (jumps back by minutes) restarts the estimate at once.
    est.update(1000, true + 20 * MS)
    assert est.offset_ns == true + 20 * MS - 1000


def test_history_orders_trims_and_is_thread_safe() -> None:
    h = ImuHistory(capacity=100)
    h.add(ImuSample(10, 11, _yaw(0)))
    h.add(ImuSample(10, 12, _yaw(5)))  # duplicate time: dropped
    h.add(ImuSample(5, 13, _yaw(5)))  # reordered: dropped
    assert len(h) == 1
    h.clear()

    def feed(base: int) -> None:
        for i in range(300):
            h.add(ImuSample(base + i, base + i, _yaw(0)))

    threads = [threading.Thread(target=feed, args=(k * 10_000,), name=f"feed{k}") for k in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=10)
    assert 100 <= len(h) <= 200
    samples = h.received_by(10**9)
    assert [s.device_time_ns for s in samples] == sorted(s.device_time_ns for s in samples)
    with pytest.raises(ValueError, match="capacity"):
        ImuHistory(1)


def test_pair_latest_is_the_papers_method() -> None:
    h = _spin_history(100.0)
    # Frame received at 203 ms: the newest sample received by then was taken at 200 ms.
    got = pair_latest(_frame(0, 203 * MS), h, 50 * MS)
    assert got is not None and got.device_time_ns == 200 * MS
    # Nothing received within 50 ms of a late frame: stale.
    assert pair_latest(_frame(0, 600 * MS), h, 50 * MS) is None
    assert pair_latest(_frame(0, 1 * MS), h, 50 * MS) is None


def test_pair_interpolated_recovers_the_orientation_at_exposure() -> None:
    rate = 200.0
    h = _spin_history(rate)
    cam, imu = ClockOffsetEstimator(), ClockOffsetEstimator()
    for s in h.received_by(10**12):
        imu.update(s.device_time_ns, s.host_time_ns)
    # Camera clock = host + 7 s, latency 15 ms; exposure at 203.7 ms.
    exposure = 203_700_000
    cam.update(exposure + 7 * 10**9, exposure + 15 * MS)
    frame = _frame(exposure + 7 * 10**9, exposure + 15 * MS)
    got = pair_interpolated(frame, h, 50 * MS, cam, imu, camera_latency_ns=15 * MS, imu_latency_ns=2 * MS)
    assert got is not None
    err = math.degrees(quat.angle_between(got.quaternion, _yaw(rate * exposure / 1e9)))
    assert err < 1e-6
    latest = pair_latest(frame, h, 50 * MS)
    assert latest is not None
    assert math.degrees(quat.angle_between(latest.quaternion, _yaw(rate * exposure / 1e9))) > 1.0


def test_pair_interpolated_is_causal_extrapolates_and_goes_stale() -> None:
    rate = 150.0
    h = _spin_history(rate, n=30)  # samples up to 290 ms, received 2 ms later
    # Target 295 ms, after the last sample: extrapolated with its rate of turn.
    got = interpolate_at(h.received_by(10**12), 295 * MS, 50 * MS)
    assert got is not None
    assert math.degrees(quat.angle_between(got.quaternion, _yaw(rate * 0.295))) < 1e-6
    # Without a gyro the last two samples' great circle is continued instead.
    h2 = _spin_history(rate, n=30, with_rate=False)
    got = interpolate_at(h2.received_by(10**12), 295 * MS, 50 * MS)
    assert got is not None and math.degrees(quat.angle_between(got.quaternion, _yaw(rate * 0.295))) < 1e-6
    # Too far past the last sample: stale, not a guess.
    assert interpolate_at(h.received_by(10**12), 341 * MS, 50 * MS) is None
    # Before the history: nothing.
    assert interpolate_at(h.received_by(10**12), -1, 50 * MS) is None
    # Samples received after the frame are not used, even if they are in the history.
    cam, imu = ClockOffsetEstimator(), ClockOffsetEstimator()
    imu.update(0, 2 * MS)
    cam.update(0, 0)
    early = _frame(100 * MS, 100 * MS)  # received at 100 ms: samples up to 90 ms were in
    got = pair_interpolated(early, h, 50 * MS, cam, imu, imu_latency_ns=2 * MS)
    assert got is not None and got.rate_of_turn is not None
    assert got.device_time_ns == 100 * MS  # extrapolated from the 90 ms sample
    # A dropout longer than the maximum age between the bracketing samples: stale.
    gap = ImuHistory()
    gap.add(ImuSample(0, 0, _yaw(0)))
    gap.add(ImuSample(200 * MS, 200 * MS, _yaw(30)))
    assert interpolate_at(gap.received_by(10**12), 100 * MS, 50 * MS) is None


def test_synchroniser_follows_the_config() -> None:
    cfg = parse_config({"pipeline": {"sync": {"method": "latest", "imu_max_age_ms": 30}}}).pipeline.sync
    assert cfg.method == "latest"
    assert SyncConfig().method == "slerp"
    with pytest.raises(ConfigError, match="method"):
        parse_config({"pipeline": {"sync": {"method": "nearest"}}})
    for method in ("latest", "slerp"):
        sync = Synchroniser(SyncConfig(method=method))
        assert sync.pair(_frame(0, 5 * MS)) is None  # no IMU yet: stale
        for s in _spin_history(90.0).received_by(10**12):
            sync.add_imu(s)
        assert sync.pair(_frame(300 * MS, 305 * MS)) is not None
        assert sync.pair(_frame(900 * MS, 905 * MS)) is None  # IMU went quiet 400 ms ago
        assert (sync.stats.frames, sync.stats.paired, sync.stats.stale) == (3, 1, 2)


def test_measured_sync_error_slerp_beats_the_papers_pairing() -> None:
    model = SwingModel()
    assert 180.0 <= model.peak_rate_deg_s() <= 260.0  # the knee's swing, as the issue states
    slow_camera = Link(CAMERA_LINK.offset_ns, CAMERA_LINK.drift_ppm, 30.0, CAMERA_LINK.jitter_ms)
    latest, _ = sync_errors_deg("latest", duration_s=6.0, seed=1, camera_link=slow_camera)
    slerp, unpaired_slerp = sync_errors_deg("slerp", duration_s=6.0, seed=1, camera_link=slow_camera)
    assert len(latest) > 200 and len(slerp) > 200
    assert unpaired_slerp == 0
    # With the links' latencies calibrated, interpolation leaves IMU noise (~0.1 deg), while
    # the newest sample lags the exposure by the camera's latency.
    assert np.median(slerp) < 0.2 and np.percentile(slerp, 99) < 0.5
    assert np.median(latest) > 5 * np.median(slerp)
    assert np.percentile(latest, 99) > 3.0


def test_sync_error_on_simulated_walks() -> None:
    from efrs_service.benchmarks.sync import walk_sync_errors_deg

    latest = np.concatenate([walk_sync_errors_deg("latest", seed=s, duration_s=6.0)[0] for s in (0, 1)])
    slerp, unpaired, peak = walk_sync_errors_deg("slerp", seed=1, duration_s=6.0, calibrated=True)
    assert peak > 150.0 and unpaired == 0
    # The simulator's clocks have unknown offsets and jittery latencies; with its fixed
    # latencies calibrated, interpolation is exact to a fraction of a tenth of a degree.
    assert np.median(slerp) < 0.05 and np.percentile(slerp, 99) < 0.2
    assert np.percentile(latest, 99) > 5 * np.percentile(slerp, 99)
    uncalibrated, _, _ = walk_sync_errors_deg("slerp", seed=1, duration_s=6.0)
    assert np.percentile(uncalibrated, 99) < np.percentile(latest, 99)


@pytest.mark.parametrize("device_step_ms", [-500, -200, +300])
def test_pairing_recovers_at_once_when_the_imu_clock_pauses_or_steps(device_step_ms: int) -> None:
    """An IMU whose clock paused through a stall (or stepped back after a reboot behind the same
    port) pairs again within a few samples, not after the 10 s offset window (a fault test found it)."""
    sync = Synchroniser(SyncConfig())
    host = 1_000 * MS
    device = 50_000 * MS
    paired_after: list[bool] = []
    for i in range(300):  # 3 s at 100 Hz, with a 45 fps camera
        if i == 150:
            host += 500 * MS  # the link was silent for half a second
            device += (500 + device_step_ms) * MS if device_step_ms > 0 else device_step_ms * MS
        host += 10 * MS
        device += 10 * MS
        sync.add_imu(ImuSample(device, host + 2 * MS, _yaw(0.1 * i)))
        if i % 2 == 0:
            frame = _frame(host + 123_456 * MS, host + 6 * MS)  # the camera keeps its own clock, any offset
            paired = sync.pair(frame) is not None
            if i > 150:
                paired_after.append(paired)
    assert all(paired_after[3:]), paired_after[:12]


def test_a_clock_step_below_the_jump_threshold_is_followed_within_half_a_second() -> None:
    """A replay paused for ~0.1 s steps the host - device offset by about that, too little for a
    jump: the minimum over the window would keep the old offset for its whole 10 s and place every
    sample 70 ms early (stale). Receipts all above the minimum by > 20 ms for 0.5 s move it."""
    rng = np.random.default_rng(1)
    est = ClockOffsetEstimator()
    host = 10**9
    for _ in range(500):
        host += 10 * MS
        est.update(host - 3 * MS - round(rng.exponential(2.0) * MS) - 4 * 10**9, host)
    before = est.offset_ns
    step = 70 * MS  # no latency spike can carry it past the 100 ms jump
    followed_after = None
    for i in range(200):
        host += 10 * MS
        est.update(host - 3 * MS - round(rng.exponential(2.0) * MS) - 4 * 10**9 - step, host)
        if followed_after is None and est.offset_ns - before > step - 5 * MS:
            followed_after = (i + 1) * 10 * MS
    assert followed_after is not None and followed_after <= 600 * MS, followed_after
    assert abs(est.offset_ns - (before + step)) < 8 * MS
    # Jitter alone never moves it: 20 s of receipts with exponential latency (mean 4 ms) keep the
    # offset at the smallest latency, within a millisecond of zero, never near the mean.
    quiet = ClockOffsetEstimator()
    for i in range(2000):
        quiet.update(i * 10 * MS - round(rng.exponential(4.0) * MS), i * 10 * MS)
        if i > 100:
            assert 0 <= quiet.offset_ns < 1 * MS, (i, quiet.offset_ns)
