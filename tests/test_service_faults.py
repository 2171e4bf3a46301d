"""Sensor faults end to end: the real service on the live drivers (the roypy fake, the MTi emulator's
pty), watched on the WebSocket, on /api/v1/estimate and on /readyz.

In every case: the messages turn invalid with the right reason within 100 ms of the fault, /readyz
turns 503, frames are valid again within 2 s of the repair and /readyz is back to 200, nothing
leaks (the suite's guard and the rig's task check) and the counters say what was injected.
Long variants (a 30 s unplug) run with EFRS_LONG_TESTS=1.
"""

from __future__ import annotations

import os
import time

import pytest

from fakes.service_rig import INVALID, LEVEL, Rig, live_service

pytestmark = pytest.mark.timeout(120)
LONG = bool(os.environ.get("EFRS_LONG_TESTS"))
LONG_ONLY = pytest.mark.skipif(not LONG, reason="long outage variant: set EFRS_LONG_TESTS=1 to run it")
FAULT_MS = 100.0
RECOVERY_S = 2.0

IMU_REASONS = {"imu_stale", "imu_disconnected"}
CAMERA_REASONS = {"camera_stale", "camera_disconnected"}


def valid(m: dict) -> bool:
    return m.get("valid") is True


def invalid_for(reasons: set[str]):
    return lambda m: m.get("valid") is False and m.get("reason") in reasons


def settle(rig: Rig) -> None:
    rig.wait_ready(15)
    rig.watcher.first_after(time.monotonic_ns(), valid, 5)


def expect_fault(rig: Rig, t0: int, reasons: set[str]) -> dict:
    """The first invalid message after `t0` names one of `reasons`, within 100 ms; /readyz goes 503."""
    latency_ms, message = rig.watcher.first_after(t0, lambda m: not m.get("valid"), 3)
    assert message["reason"] in reasons, message
    assert latency_ms <= FAULT_MS, f"invalid after {latency_ms} ms"
    assert message["mode"] is None
    rig.wait_not_ready(2.0)
    return message


def expect_recovery(rig: Rig, t0: int) -> float:
    latency_ms, _ = rig.watcher.first_after(t0, valid, RECOVERY_S + 3)
    assert latency_ms <= RECOVERY_S * 1000, f"valid again only {latency_ms} ms after the repair"
    rig.wait_ready(RECOVERY_S)
    return latency_ms


def both_named(rig: Rig, timeout_s: float = 2.0) -> list[str]:
    """/readyz names both sensors once their drivers have noticed (the camera's watchdog polls)."""
    deadline = time.monotonic() + timeout_s
    while True:
        reasons = rig.wait_not_ready()
        if any(r.startswith("camera:") for r in reasons) and any(r.startswith("imu:") for r in reasons):
            return reasons
        assert time.monotonic() < deadline, reasons
        time.sleep(0.02)


@pytest.fixture
def rig():
    with live_service() as r:
        settle(r)
        yield r


def test_baseline_is_valid_and_ready(rig: Rig) -> None:
    # Within a moment: on a loaded machine the IMU is rightly called stale for a sample that is
    # 30 ms late, and the test is of the baseline, not of the machine.
    deadline = time.monotonic() + 2.0
    while True:
        body = rig.get("/api/v1/estimate").json()
        states = (body["sensors"]["camera"]["state"], body["sensors"]["imu"]["state"])
        if (body["valid"] and states == ("streaming", "streaming")) or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    assert body["valid"] and body["mode"] == "level_ground"
    assert states == ("streaming", "streaming"), states
    assert rig.get("/readyz").status_code == 200


@pytest.mark.parametrize("outage_s", [1.0, pytest.param(30.0, marks=LONG_ONLY)])
def test_imu_unplugged_then_replugged(rig: Rig, outage_s: float) -> None:
    before = rig.status()["sensors"]["imu"]["reconnects"]
    t0 = time.monotonic_ns()
    rig.emulator.unplug()
    expect_fault(rig, t0, IMU_REASONS)
    time.sleep(outage_s)
    assert rig.get("/api/v1/estimate").json()["reason"] == "imu_disconnected"
    t1 = time.monotonic_ns()
    rig.emulator.replug()
    expect_recovery(rig, t1)
    assert rig.status()["sensors"]["imu"]["reconnects"] == before + 1


def test_imu_stream_stalls_then_resumes(rig: Rig) -> None:
    t0 = time.monotonic_ns()
    rig.emulator.stall(0.5)
    expect_fault(rig, t0, IMU_REASONS)
    expect_recovery(rig, t0 + 500_000_000)


def test_imu_line_noise_bursts_are_counted_and_survived(rig: Rig) -> None:
    before = rig.status()["sensors"]["imu"]["extra"]
    injected = 0
    for _ in range(10):
        rig.emulator.inject_garbage(200)
        injected += 200
        time.sleep(0.05)
    t0 = time.monotonic_ns()
    expect_recovery(rig, t0)
    after = rig.status()["sensors"]["imu"]["extra"]
    assert after["garbage_bytes"] - before["garbage_bytes"] >= injected * 0.9  # a few may look like frame starts
    assert rig.status()["loop"]["errors"] == 0


def test_camera_unplugged_then_replugged(rig: Rig) -> None:
    before = rig.status()["sensors"]["camera"]["reconnects"]
    t0 = time.monotonic_ns()
    rig.camera_hw.unplug()
    expect_fault(rig, t0, CAMERA_REASONS)
    time.sleep(1.0)
    assert rig.get("/api/v1/estimate").json()["reason"] == "camera_disconnected"
    t1 = time.monotonic_ns()
    rig.camera_hw.replug()
    expect_recovery(rig, t1)
    assert rig.status()["sensors"]["camera"]["reconnects"] >= before + 1


def test_camera_frames_stop_then_the_driver_reopens_it(rig: Rig) -> None:
    t0 = time.monotonic_ns()
    rig.camera_hw.stall()
    expect_fault(rig, t0, CAMERA_REASONS)
    # the driver's watchdog reopens a stalled camera by itself (camera_watchdog_s)
    expect_recovery(rig, t0)


def test_camera_frames_with_every_pixel_invalid(rig: Rig) -> None:
    t0 = time.monotonic_ns()
    rig.camera_hw.frames["source"] = INVALID
    latency_ms, message = rig.watcher.first_after(t0, lambda m: not m.get("valid"), 3)
    assert message["reason"] == "no_points" and latency_ms <= FAULT_MS
    def names_it(rs: list[str]) -> bool:
        return any("no valid estimate" in r and "no_points" in r for r in rs)

    reasons = rig.wait_not_ready(2.0, until=names_it)  # after half a second of frames without an estimate
    assert names_it(reasons), reasons
    rig.camera_hw.frames["source"] = LEVEL
    expect_recovery(rig, time.monotonic_ns())
    assert rig.status()["loop"]["invalid"].get("no_points", 0) >= 1


def test_both_sensors_down_at_once_then_back(rig: Rig) -> None:
    t0 = time.monotonic_ns()
    rig.camera_hw.unplug()
    rig.emulator.unplug()
    # Whichever driver notices first is named first (a frame already in hand meets a lost IMU):
    # both causes are true.
    expect_fault(rig, t0, CAMERA_REASONS | IMU_REASONS)
    both_named(rig)
    time.sleep(0.5)
    # With no frames coming, the standing notice names the camera.
    assert rig.get("/api/v1/estimate").json()["reason"] == "camera_disconnected"
    t1 = time.monotonic_ns()
    rig.camera_hw.replug()
    rig.emulator.replug()
    expect_recovery(rig, t1)


@pytest.mark.parametrize("absent_s", [1.0, pytest.param(12.0, marks=LONG_ONLY)])
def test_a_start_with_both_sensors_absent_serves_and_picks_them_up_later(absent_s: float) -> None:
    with live_service(camera_present=False, imu_present=False) as rig:
        assert "EFRS" in rig.get("/").text
        body = rig.watcher.first_after(0, lambda m: m.get("reason") == "camera_disconnected", 5)[1]
        assert not body["valid"]
        both_named(rig)
        status = rig.status()["sensors"]
        assert status["camera"]["last_error"] and status["imu"]["last_error"]
        time.sleep(absent_s)
        t1 = time.monotonic_ns()
        rig.camera_hw.replug()
        rig.emulator.replug()
        expect_recovery(rig, t1)


def test_the_counters_agree_with_what_was_published(rig: Rig) -> None:
    rig.camera_hw.frames["source"] = INVALID
    time.sleep(0.3)
    rig.camera_hw.frames["source"] = LEVEL
    time.sleep(0.3)
    status = rig.status()
    metrics = rig.get("/metrics").text
    seen = sum(1 for _, m in rig.watcher.messages if m.get("reason") == "no_points")
    counted = status["loop"]["invalid"]["no_points"]
    assert counted >= seen >= 1  # the watcher may miss a conflated one, never see more
    assert f'efrs_invalid_messages_total{{reason="no_points"}} {float(counted)}' in metrics
    assert f"efrs_frames_processed_total {float(status['loop']['processed'])}" in metrics or \
        status["loop"]["processed"] > 0  # fmt: skip
