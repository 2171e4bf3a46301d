"""XsensImu against the MTi emulator on a real pty: start-up, 100 Hz stream, faults, unplug, errors."""

from __future__ import annotations

import itertools
import math
import os
import select
import socket
import struct
import threading
import time
import tty

import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.sensor import SensorClosedError
from drivers.types import SensorState
from drivers.xsens import (
    XsensConfigurationError,
    XsensConnectionError,
    XsensDeviceError,
    XsensImu,
    XsensTimeoutError,
)
from drivers.xsens import messages as m
from drivers.xsens.framing import XbusFrame
from fakes.xsens import MtiEmulator, RecordedMotion


@pytest.fixture
def emulator():
    with MtiEmulator() as emu:
        yield emu


def wait_until(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def counters(imu: XsensImu) -> set[int]:
    return {s.packet_counter for s in imu.history()}


def test_startup_sequence_then_100hz_for_3s_without_gaps(emulator):
    with XsensImu(emulator.port, history_s=5.0) as imu:
        received = list(emulator.received)
        mids = [f.mid for f in received]
        # WakeUpAck is absent: pyserial's open flushed the WakeUp, so GoToConfig claimed the device.
        assert mids[-8:] == [m.GOTO_CONFIG, m.REQ_DID, m.REQ_PRODUCT_CODE, m.REQ_FW_REV, m.REQ_CONFIGURATION,
                             m.OUTPUT_CONFIGURATION, m.OUTPUT_CONFIGURATION, m.GOTO_MEASUREMENT]  # fmt: skip
        # The stored configuration is read (no data) before the factory default is replaced (data).
        assert received[-3].data == b"" and received[-2].data != b""
        assert emulator.output_configuration_writes == 1 and imu.device.output_configuration_written
        assert imu.device.product_code == "MTi-3-8A7G6" and imu.device.device_id == 0x03880001
        assert imu.device.configuration.device_id == 0x03880001
        assert dict(imu.device.output_configuration)[0x2010] == 100
        first = imu.wait_next(1.0)
        t0 = time.monotonic_ns()
        time.sleep(3.0)
        sent = emulator.intact_counters(since_ns=t0, until_ns=time.monotonic_ns() - 50_000_000)
        samples = [s for s in imu.history() if s.packet_counter >= first.packet_counter]
        status = imu.status
    assert len(samples) >= 280
    host_span = (samples[-1].host_time_ns - samples[0].host_time_ns) / 1e9
    device_span = (samples[-1].device_time_ns - samples[0].device_time_ns) / 1e9
    assert abs(host_span - device_span) < 0.1  # 100 Hz in host time too: nothing queued up
    pcs = [s.packet_counter for s in samples]
    assert pcs == list(range(pcs[0], pcs[0] + len(pcs)))
    steps = {b.device_time_ns - a.device_time_ns for a, b in itertools.pairwise(samples)}
    assert steps == {10_000_000}  # SampleTimeFine: 100 ticks of 100 µs per packet
    assert all(b.host_time_ns >= a.host_time_ns for a, b in itertools.pairwise(samples))
    assert len(sent) > 280 and set(sent) <= set(pcs)
    for s in samples:
        assert math.isclose(sum(c * c for c in s.quaternion), 1.0, rel_tol=1e-6)
        assert math.isclose(math.dist(s.acceleration, (0, 0, 0)), 9.81, rel_tol=1e-3)
        assert len(s.rate_of_turn) == 3
    assert status.state is SensorState.STREAMING and status.source == f"xsens:{emulator.port}"
    assert status.extra["gaps"] == 0 and status.extra["checksum_errors"] == 0 and status.frames >= len(samples)
    # The rate the status page and the message's sensors.imu.rate_hz show, measured on receipt.
    assert 90.0 <= status.extra["fps"] <= 110.0, status.extra["fps"]


@pytest.mark.parametrize(
    ("fault", "lost"),
    [("garbage", 0), ("checksum", 3), ("truncated", 3)],
)
def test_each_fault_loses_no_intact_message(emulator, fault, lost):
    with XsensImu(emulator.port) as imu:
        imu.wait_next(1.0)
        t0 = time.monotonic_ns()
        for _ in range(3):
            if fault == "garbage":
                emulator.inject_garbage(200)
            elif fault == "checksum":
                emulator.corrupt_checksums(1)
            else:
                emulator.truncate_messages(1)
            time.sleep(0.15)
        time.sleep(0.2)
        sent_intact = set(emulator.intact_counters(since_ns=t0, until_ns=time.monotonic_ns() - 50_000_000))
        got = counters(imu)
        status = imu.status
    assert sent_intact and sent_intact <= got
    assert status.extra["lost_packets"] == lost and status.extra["gaps"] == lost
    if fault == "garbage":
        assert status.extra["garbage_bytes"] > 0
    else:
        assert status.extra["checksum_errors"] + status.extra["malformed"] >= 3
    assert status.extra["internal_errors"] == 0 and status.state is SensorState.STREAMING


def test_garbage_flood_never_stops_acquisition(emulator):
    with XsensImu(emulator.port) as imu:
        imu.wait_next(1.0)
        emulator.inject_garbage(bytes(range(256)) * 8 + b"\xfa\xff\x36\xff\xff\xff" + b"\xfa" * 300)
        emulator.inject_garbage(4000)
        imu.wait_next(1.0)
        time.sleep(0.3)
        latest = imu.read_latest(max_age_s=0.1)
        status = imu.status
    assert latest.packet_counter is not None
    assert status.extra["internal_errors"] == 0 and status.state is SensorState.STREAMING


def test_stall_goes_stale_then_the_driver_restarts_the_device(emulator):
    with XsensImu(emulator.port, stall_timeout_s=0.3) as imu:
        imu.wait_next(1.0)
        emulator.stall(0.9)
        time.sleep(0.45)
        with pytest.raises(TimeoutError, match="old"):
            imu.read_latest(max_age_s=0.1)
        assert imu.status.state in (SensorState.STALE, SensorState.RECONNECTING)
        assert imu.status.extra["fps"] == 0.0  # a stalled IMU never shows its old rate
        wait_until(lambda: imu.status.reconnects == 1, 5.0, "restart after the stall")
        sample = imu.wait_next(1.0)
        assert imu.read_latest(max_age_s=0.1).packet_counter == sample.packet_counter
        assert "no frame from the IMU" in imu.status.last_error


def test_unplug_and_replug_recovers_automatically(emulator):
    with XsensImu(emulator.port, reconnect_backoff_s=(0.05, 0.2)) as imu:
        imu.wait_next(1.0)
        emulator.unplug()
        wait_until(lambda: imu.status.state is SensorState.RECONNECTING, 2.0, "disconnect noticed")
        time.sleep(0.3)
        with pytest.raises(TimeoutError):
            imu.read_latest(max_age_s=0.1)
        assert "cannot open IMU port" in imu.status.last_error  # retries hit the missing device node
        emulator.replug()
        wait_until(lambda: imu.status.reconnects == 1, 5.0, "reconnect")
        sample = imu.wait_next(1.0)
        assert imu.status.state is SensorState.STREAMING
        assert all(s.host_time_ns >= sample.host_time_ns - 1_000_000_000 for s in imu.history())


def test_device_reboot_mid_stream_is_followed(emulator):
    with XsensImu(emulator.port) as imu:
        imu.wait_next(1.0)
        emulator.reboot()  # WakeUp, then (no ack) Measurement with the stored output configuration
        wait_until(lambda: imu.read_latest().packet_counter < 10, 2.0, "packets after the reboot")
        assert imu.status.state is SensorState.STREAMING


def test_sample_time_fine_wrap_is_unwrapped():
    start = (1 << 32) - 30 * 100  # wraps 0.3 s into the stream
    with MtiEmulator(start_sample_time_fine=start) as emu, XsensImu(emu.port) as imu:
        imu.wait_next(1.0)
        time.sleep(0.6)
        samples = imu.history()
    times = [s.device_time_ns for s in samples]
    assert times[-1] > (1 << 32) * 100_000  # past the wrap, still increasing
    assert {b - a for a, b in itertools.pairwise(times)} == {10_000_000}


@pytest.mark.parametrize(("frame", "precision"), [("NED", "fp1632"), ("NWU", "fp1220"), ("ENU", "float64")])
def test_local_frame_output_is_converted_to_enu(frame, precision):
    q_enu = (math.cos(0.3), 0.0, 0.0, math.sin(0.3))  # heading only
    with MtiEmulator(motion=RecordedMotion([q_enu], 100)) as emu, XsensImu(
        emu.port, frame=frame, precision=precision, outputs=("rotation_matrix", "acceleration")
    ) as imu:
        sample = imu.wait_next(1.0)
        xdis = dict(imu.device.output_configuration)
    assert 0x2020 | {"ENU": 0, "NED": 4, "NWU": 8}[frame] | {"fp1632": 2, "fp1220": 1, "float64": 3}[precision] in xdis
    assert abs(sum(a * b for a, b in zip(sample.quaternion, q_enu, strict=True))) == pytest.approx(1.0, abs=1e-5)


def test_device_error_reply_is_surfaced_with_its_code():
    # An MTi-1 is an IMU: it has no orientation filter and refuses Quaternion output.
    with MtiEmulator(product_code="MTi-1-8A1G6", device_id=0x01880001) as emu:
        imu = XsensImu(emu.port)
        with pytest.raises(XsensDeviceError, match=r"SetOutputConfiguration refused.*0x21 XRV_INVALIDPARAM") as err:
            imu.connect()
        assert err.value.code == 0x21 and emu.port in str(err.value)
        assert imu.status.state is SensorState.FAILED
        imu.close()


def test_rate_the_device_cannot_do_is_caught_from_the_ack(emulator):
    with pytest.raises(XsensConfigurationError, match=r"quaternion\[float32,ENU\] at 100 Hz \(asked 200 Hz\)"):
        XsensImu(emulator.port, rate_hz=200).connect()


def test_request_without_reply_times_out_naming_port_and_request(emulator):
    emulator._HANDLERS = {**MtiEmulator._HANDLERS, m.REQ_PRODUCT_CODE: lambda self, frame: None}
    with pytest.raises(XsensTimeoutError, match=r"no reply to ReqProductCode within 0.2 s") as err:
        XsensImu(emulator.port, request_timeout_s=0.2).connect()
    assert emulator.port in str(err.value)


def test_silent_port_times_out_on_goto_config():
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        path = os.ttyname(slave)
        with pytest.raises(XsensTimeoutError, match=r"no GoToConfigAck after .* attempts") as err:
            XsensImu(path, config_timeout_s=0.5).connect()
        assert path in str(err.value) and "115200" in str(err.value)
    finally:
        os.close(master)
        os.close(slave)


def test_missing_and_busy_ports_fail_clearly_at_startup(emulator):
    with pytest.raises(XsensConnectionError, match="cannot open IMU port '/dev/ttyNOSUCHXSENS'"):
        XsensImu("/dev/ttyNOSUCHXSENS").connect()
    with serial.Serial(emulator.port, exclusive=True), pytest.raises(
        XsensConnectionError, match=r"cannot open IMU port.*lock"
    ):
        XsensImu(emulator.port).connect()


def test_consumers_and_close_semantics(emulator):
    imu = XsensImu(emulator.port)
    with pytest.raises(TimeoutError, match="no IMU sample yet"):
        imu.read_latest()
    imu.close()  # before connect: harmless
    imu.connect()
    try:
        a = imu.wait_next(1.0)
        b = imu.wait_next(1.0)
        assert b.packet_counter == (a.packet_counter + 1) & 0xFFFF
        assert imu.read_latest(max_age_s=0.5).host_time_ns >= b.host_time_ns
    finally:
        t0 = time.monotonic()
        imu.close()
        imu.close()
        assert time.monotonic() - t0 < 0.5
    assert imu.status.state is SensorState.CLOSED
    with pytest.raises(SensorClosedError, match="not connected"):
        imu.wait_next(0.05)


def test_bad_arguments_are_rejected_before_any_io():
    with pytest.raises(ValueError, match="unknown IMU outputs"):
        XsensImu("/dev/null", outputs=("quaternion", "gps"))
    with pytest.raises(ValueError, match="orientation output"):
        XsensImu("/dev/null", outputs=("acceleration",))
    with pytest.raises(ValueError, match="precision"):
        XsensImu("/dev/null", precision="float16")


_ITEM_SIZES = {0x1020: 2, 0x1060: 4, 0x2010: 16, 0x2012: 24, 0x2021: 36, 0x2033: 24, 0x4020: 12, 0x8020: 12,
               0x7010: 5, 0xE020: 4}  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(sorted(_ITEM_SIZES)), st.randoms()), max_size=8), st.binary(max_size=40))
def test_any_mtdata2_content_is_handled_without_escaping(items, tail):
    imu = XsensImu("loop://")  # never connected: only the frame handler runs
    data = b"".join(
        struct.pack(">HB", xdi, _ITEM_SIZES[xdi]) + rnd.randbytes(_ITEM_SIZES[xdi]) for xdi, rnd in items
    )
    for payload in (data, data + tail):
        imu._handle(XbusFrame(m.MTDATA2, payload), time.monotonic_ns())
    imu._handle(XbusFrame(m.ERROR, b""), 0)
    imu._handle(XbusFrame(m.ERROR, tail), 0)
    for sample in imu.history():
        assert math.isclose(sum(c * c for c in sample.quaternion), 1.0, rel_tol=1e-6)
        assert all(math.isfinite(v) for v in (sample.acceleration or ()) + (sample.rate_of_turn or ()))
    status = imu.status
    assert status.frames == len(imu.history()) and status.extra["internal_errors"] == 0


def test_loop_url_opens_and_an_echo_is_not_an_ack():
    with pytest.raises(XsensTimeoutError, match=r"loop://: no GoToConfigAck .*received: GoToConfig x"):
        XsensImu("loop://", config_timeout_s=0.3).connect()


def test_socket_url_reaches_the_device_through_a_tcp_bridge(emulator):
    # A serial-to-TCP bridge (ser2net-like) on 127.0.0.1 in front of the emulated MTi.
    server = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()

    def bridge() -> None:
        conn, _ = server.accept()
        with conn, serial.Serial(emulator.port, 115200, timeout=0) as port:
            fd = port.fileno()
            while not stop.is_set():
                ready, _, _ = select.select([conn, fd], [], [], 0.05)
                if conn in ready:
                    data = conn.recv(4096)
                    if not data:
                        return
                    port.write(data)
                if fd in ready:
                    conn.sendall(port.read(4096))

    thread = threading.Thread(target=bridge, name="tcp-bridge")
    thread.start()
    try:
        url = f"socket://127.0.0.1:{server.getsockname()[1]}"
        with XsensImu(url) as imu:
            assert imu.wait_next(1.0).packet_counter is not None
            assert imu.status.source == f"xsens:{url}" and imu.device.product_code == "MTi-3-8A7G6"
    finally:
        stop.set()
        thread.join(2.0)
        server.close()
