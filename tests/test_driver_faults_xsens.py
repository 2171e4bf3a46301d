"""Xsens driver faults: stale vs. restart thresholds, recovery after a replug, non-volatile writes, resync."""

from __future__ import annotations

import os
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.types import SensorState
from drivers.xsens import XsensImu
from drivers.xsens.framing import FrameSplitter, build_frame
from drivers.xsens.mtdata2 import encode_mtdata2
from fakes.xsens import MtiEmulator

LONG = pytest.mark.skipif(
    not os.environ.get("EFRS_LONG_TESTS"), reason="long outage variant: set EFRS_LONG_TESTS=1 to run it"
)
SLACK_S = 0.06  # the acquisition thread's 20 ms read timeout, this test's polling and scheduling
RECOVERY_S = 2.0


@pytest.fixture
def emulator():
    with MtiEmulator() as emu:
        yield emu


def wait_until(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.005)


def watch_states(imu: XsensImu, until_s: float, stop_at: SensorState) -> list[tuple[int, SensorState, int]]:
    """(time, state, host time of the newest sample) every ~1 ms until `stop_at` is seen or `until_s` passes."""
    seen = []
    deadline = time.monotonic() + until_s
    while time.monotonic() < deadline:
        state = imu.status.state
        seen.append((time.monotonic_ns(), state, imu.read_latest().host_time_ns))
        if state is stop_at:
            break
        time.sleep(0.001)
    return seen


# -- 2. stale after a few sample periods, restart only after the stall timeout -------------------


@pytest.mark.parametrize(("rate_hz", "stale_after_s"), [(100, None), (50, None), (100, 0.2)])
def test_stall_is_flagged_stale_within_a_few_periods_and_restarted_only_after_the_timeout(
    emulator, rate_hz, stale_after_s
):
    stall_timeout_s = 0.6
    expected_stale_s = 3 / rate_hz if stale_after_s is None else stale_after_s
    with XsensImu(emulator.port, rate_hz=rate_hz, stall_timeout_s=stall_timeout_s, stale_after_s=stale_after_s) as imu:
        imu.wait_next(1.0)
        time.sleep(0.2)
        assert imu.status.state is SensorState.STREAMING  # a steady stream is never flagged
        emulator.stall(stall_timeout_s + 0.4)
        seen = watch_states(imu, stall_timeout_s + 0.5, SensorState.RECONNECTING)
        last_sample_ns = seen[-1][2]
        first_stale = next(t for t, s, _ in seen if s is SensorState.STALE)
        first_reconnecting = next(t for t, s, _ in seen if s is SensorState.RECONNECTING)
        states_between = {s for t, s, _ in seen if first_stale <= t < first_reconnecting}
        stale_after = (first_stale - last_sample_ns) / 1e9
        reconnect_after = (first_reconnecting - last_sample_ns) / 1e9
        assert expected_stale_s <= stale_after <= expected_stale_s + SLACK_S, stale_after
        assert states_between == {SensorState.STALE}  # stale the whole time until the restart
        assert stall_timeout_s <= reconnect_after <= stall_timeout_s + 0.15, reconnect_after
        assert "no frame from the IMU" in imu.status.last_error
        wait_until(lambda: imu.status.reconnects == 1, 3.0, "restart after the stall")
        imu.wait_next(1.0)
        assert imu.status.extra["stale_events"] >= 1


def test_a_short_gap_is_stale_then_streaming_again_without_a_restart(emulator):
    with XsensImu(emulator.port, stall_timeout_s=1.0) as imu:
        imu.wait_next(1.0)
        emulator.stall(0.3)
        wait_until(lambda: imu.status.state is SensorState.STALE, 0.2, "stale")
        with pytest.raises(TimeoutError, match="old"):
            imu.read_latest(max_age_s=0.03)  # stale means older than 3 periods
        assert "no IMU sample for" in imu.status.last_error
        wait_until(lambda: imu.status.state is SensorState.STREAMING, 1.0, "streaming again")
        imu.read_latest(max_age_s=0.05)
        status = imu.status
    assert status.reconnects == 0 and status.extra["stale_events"] == 1


def test_stale_threshold_must_be_shorter_than_the_stall_timeout():
    with pytest.raises(ValueError, match="stale_after_s"):
        XsensImu("/dev/null", stall_timeout_s=1.0, stale_after_s=1.0)
    with pytest.raises(ValueError, match="3 sample periods"):
        XsensImu("/dev/null", rate_hz=2, stall_timeout_s=1.0)  # 3 periods = 1.5 s


# -- 3. recovery within 2 s of a replug, whatever the outage; no needless non-volatile writes ----


def unplug_then_time_recovery(emulator: MtiEmulator, imu: XsensImu, outage_s: float) -> tuple[float, str]:
    """Seconds from the replug to the first new sample, and the last error during the outage."""
    imu.wait_next(1.0)
    emulator.unplug()
    wait_until(lambda: imu.status.state is SensorState.RECONNECTING, 2.0, "the unplug noticed")
    time.sleep(outage_s)
    outage_error = imu.status.last_error
    emulator.replug()
    replugged_ns = time.monotonic_ns()
    while True:
        sample = imu.wait_next(RECOVERY_S + 1.0)
        if sample.host_time_ns > replugged_ns:
            return (sample.host_time_ns - replugged_ns) / 1e9, outage_error


def test_replug_after_a_long_outage_streams_within_2s_whatever_the_backoff(emulator):
    # An 8 s backoff ceiling: only absence-probing, not the retry delay, can give recovery within 2 s.
    with XsensImu(emulator.port, reconnect_backoff_s=(0.1, 8.0)) as imu:
        recovery_s, outage_error = unplug_then_time_recovery(emulator, imu, 4.0)
        assert imu.status.state is SensorState.STREAMING and imu.status.reconnects == 1
    print(f"4 s unplug, backoff (0.1, 8.0): first sample {recovery_s:.3f} s after the replug")
    assert recovery_s <= RECOVERY_S
    assert "does not exist" in outage_error  # the missing node was noticed, not retried with backoff


@LONG
@pytest.mark.parametrize("outage_s", [4.0, 10.0, 20.0])
def test_replug_after_long_outages_with_the_default_backoff(emulator, outage_s):
    with XsensImu(emulator.port) as imu:
        recovery_s, _ = unplug_then_time_recovery(emulator, imu, outage_s)
    print(f"{outage_s:g} s unplug, default backoff: first sample {recovery_s:.3f} s after the replug")
    assert recovery_s <= RECOVERY_S


def test_reconnecting_to_an_already_configured_device_writes_no_settings(emulator):
    with XsensImu(emulator.port) as imu:  # factory defaults differ: one write
        imu.wait_next(1.0)
        assert emulator.output_configuration_writes == 1
        emulator.unplug()
        wait_until(lambda: imu.status.state is SensorState.RECONNECTING, 2.0, "the unplug noticed")
        emulator.replug()
        wait_until(lambda: imu.status.reconnects == 1, 3.0, "reconnect")
        imu.wait_next(1.0)
        assert emulator.output_configuration_writes == 1
        assert not imu.device.output_configuration_written
        emulator.reboot()  # a power dip: it resumes with its stored settings, nothing to write either
        wait_until(lambda: imu.read_latest().packet_counter < 10, 2.0, "packets after the reboot")
    with XsensImu(emulator.port) as imu:  # the next start of the service
        imu.wait_next(1.0)
        assert dict(imu.device.output_configuration)[0x2010] == 100
    assert emulator.output_configuration_writes == 1


def test_a_different_unit_or_other_outputs_get_exactly_one_write(emulator):
    with XsensImu(emulator.port) as imu:
        imu.wait_next(1.0)
        emulator.unplug()
        wait_until(lambda: imu.status.state is SensorState.RECONNECTING, 2.0, "the unplug noticed")
        emulator.replug(factory_settings=True)  # another unit comes back on this port
        wait_until(lambda: imu.status.reconnects == 1, 3.0, "reconnect")
        sample = imu.wait_next(1.0)
        assert sample.acceleration is not None and sample.rate_of_turn is not None  # configured again
        assert emulator.output_configuration_writes == 2
        assert imu.device.output_configuration_written
    for _ in range(2):  # other outputs asked of the same unit: written once, then found stored
        with XsensImu(emulator.port, outputs=("quaternion", "magnetic_field")) as imu:
            imu.wait_next(1.0)
    assert emulator.output_configuration_writes == 3


# -- 4. a stray header with a long length delays no frame ------------------------------------------


def _frame(k: int) -> bytes:
    payload = encode_mtdata2(
        [(0x1020, k), (0x1060, 100 * k + 7), (0x2010, (1.0, 0.0, 0.0, 0.0)),
         (0x4020, (0.0, 0.0, 9.81)), (0x8020, (0.01, 0.02, -0.03))]
    )  # fmt: skip
    return build_frame(0x36, payload)


FRAMES = [_frame(k) for k in range(24)]
assert all(0xFA not in f[1:] for f in FRAMES)  # so the stray is the only bogus candidate in a stream

stray_st = st.builds(
    lambda bid, mid, length, tail: bytes((0xFA, bid, mid, 0xFF, length >> 8, length & 0xFF)) + tail,
    st.sampled_from([0xFF, 0x01]),
    st.integers(0, 255).filter(lambda b: b != 0xFA),
    st.integers(255, 2048).filter(lambda n: 0xFA not in (n >> 8, n & 0xFF)),
    st.binary(max_size=8).filter(lambda b: 0xFA not in b),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.integers(2, len(FRAMES)),
    st.lists(st.tuples(st.integers(0, len(FRAMES)), stray_st), min_size=1, max_size=3),
    st.lists(st.integers(1, 200), max_size=60),
)
def test_a_stray_long_header_delays_no_frame_past_the_feed_that_completes_it(n_frames, strays, chunk_sizes):
    frames = FRAMES[:n_frames]
    before: dict[int, list[bytes]] = {}
    for index, stray in strays:
        before.setdefault(min(index, n_frames), []).append(stray)
    stream = bytearray()
    ends = []
    for i, frame in enumerate(frames):
        stream += b"".join(before.get(i, []))
        stream += frame
        ends.append(len(stream))
    stream += b"".join(before.get(n_frames, []))

    splitter = FrameSplitter()
    got: list[tuple[bytes, int]] = []  # (frame, stream offset after the feed that returned it)
    feed_ends: list[int] = []
    sizes = iter(chunk_sizes)
    while not feed_ends or feed_ends[-1] < len(stream):
        offset = feed_ends[-1] if feed_ends else 0
        chunk = bytes(stream[offset : offset + next(sizes, 1)])  # byte by byte once the sizes run out
        feed_ends.append(offset + len(chunk))
        got += [(build_frame(f.mid, f.data, f.bid), feed_ends[-1]) for f in splitter.feed(chunk)]

    assert [raw for raw, _ in got] == frames  # every intact frame, in order, nothing made up
    for (raw, fed), end in zip(got, ends, strict=True):
        completing_feed = next(o for o in feed_ends if o >= end)
        assert fed == completing_feed, f"frame {raw[4:6].hex()} held back {fed - end} bytes past its end"


def test_stray_header_byte_by_byte_counts_and_no_delay():
    stray = bytes((0xFA, 0xFF, 0x36, 0xFF, 0x08, 0x00))  # claims 2048 bytes
    stream = FRAMES[0] + stray + b"".join(FRAMES[1:])
    splitter = FrameSplitter()
    emitted_at = [i + 1 for i, b in enumerate(stream) for _ in splitter.feed(bytes((b,)))]
    ends = [len(FRAMES[0])] + [len(FRAMES[0]) + len(stray) + sum(map(len, FRAMES[1 : k + 1])) for k in range(1, 24)]
    assert emitted_at == ends  # each frame at its own last byte: zero bytes of delay
    assert splitter.counters.superseded == 1 and splitter.counters.frames == 24
    assert splitter.pending == 0
