"""The MTi emulator seen by an independent host: raw pyserial and byte strings from the protocol
reference (§2.2), with a parser written here rather than the driver's codec."""

from __future__ import annotations

import itertools
import math
import os
import struct
import time

import pytest
import serial

from fakes.xsens import GaitMotion, MtiEmulator, RecordedMotion


def hx(text: str) -> bytes:
    return bytes.fromhex(text)


class Host:
    def __init__(self, port: str, baudrate: int = 115200) -> None:
        self.ser = serial.Serial(port, baudrate, timeout=0.02)
        self.buf = b""

    def close(self) -> None:
        self.ser.close()

    def frames(self, duration_s: float):
        deadline = time.monotonic() + duration_s
        while time.monotonic() < deadline:
            self.buf += self.ser.read(self.ser.in_waiting or 1)
            while True:
                i = self.buf.find(b"\xfa")
                if i < 0:
                    self.buf = b""
                    break
                self.buf = self.buf[i:]
                if len(self.buf) < 4 or len(self.buf) < self.buf[3] + 5:
                    break
                frame = self.buf[: self.buf[3] + 5]
                if sum(frame[1:]) % 256:
                    self.buf = self.buf[1:]
                    continue
                self.buf = self.buf[len(frame) :]
                yield frame

    def ask(self, request: str, reply_mid: int, timeout_s: float = 1.0) -> bytes:
        self.ser.write(hx(request))
        for frame in self.frames(timeout_s):
            if frame[2] in (reply_mid, 0x42):
                return frame
        raise AssertionError(f"no reply MID 0x{reply_mid:02X} to {request}")


@pytest.fixture
def host_and_emulator():
    with MtiEmulator() as emu:
        host = Host(emu.port)
        try:
            yield host, emu
        finally:
            host.close()


MTI3_SET_OUTPUT = "FA FF C0 1C 10 20 FF FF 10 60 FF FF 20 10 00 64 40 20 00 64 80 20 00 64 C0 20 00 64 E0 20 FF FF EB"
MTI3_ACK = "FA FF C1 1C 10 20 FF FF 10 60 FF FF 20 10 00 64 40 20 00 64 80 20 00 64 C0 20 00 64 E0 20 FF FF EA"


def test_documented_config_exchange_byte_for_byte(host_and_emulator):
    host, _ = host_and_emulator
    assert host.ask("FA FF 40 00 C1", 0x41) == hx("FA FF 41 00 C0")  # Reset -> ResetAck
    assert next(f for f in host.frames(1.0) if f[2] == 0x3E) == hx("FA FF 3E 00 C3")  # then WakeUp
    host.ser.write(hx("FA FF 3F 00 C2"))  # WakeUpAck within 500 ms -> Config
    assert not [f for f in host.frames(0.7) if f[2] == 0x36]  # so no data streams
    assert host.ask("FA FF 30 00 D1", 0x31) == hx("FA FF 31 00 D0")
    assert host.ask("FA FF 00 00 01", 0x01) == hx("FA FF 01 04 03 88 00 01 70")
    assert host.ask("FA FF 1C 00 E5", 0x1D) == hx("FA FF 1D 0B 4D 54 69 2D 33 2D 38 41 37 47 36 15")
    assert host.ask("FA FF 12 00 EF", 0x13) == hx("FA FF 13 0B 01 08 02 00 00 00 7B 00 00 01 C8 94")
    assert host.ask("FA FF 1E 00 E3", 0x1F) == hx("FA FF 1F 02 02 00 DE")
    assert host.ask("FA FF 18 00 E9", 0x19) == hx("FA FF 19 01 02 E5")
    assert host.ask("FA FF 48 00 B9", 0x49) == hx("FA FF 49 04 00 00 00 00 B4")
    assert host.ask(MTI3_SET_OUTPUT, 0xC1) == hx(MTI3_ACK)
    assert host.ask("FA FF C0 00 41", 0xC1) == hx(MTI3_ACK)
    conf = host.ask("FA FF 0C 00 F5", 0x0D)
    assert conf[3] == 118
    data = conf[4:-1]
    assert data[0:4] == hx("03 88 00 01") and data[98:102] == hx("03 88 00 01") and data[96:98] == hx("00 01")
    # MTData2 length: 3-byte headers plus U2, U4, 4 x f32, 3 x 3 x f32, U4.
    assert struct.unpack(">H", data[102:104])[0] == 6 * 3 + 2 + 4 + 16 + 36 + 4 + 3
    assert host.ask("FA FF 7E 00 83", 0x7F) == hx("FA FF 42 01 04 BA")  # unknown message
    assert host.ask("FA FF C0 03 10 20 FF 0F", 0xC1) == hx("FA FF 42 01 21 9D")  # not 4-byte entries
    assert host.ask("FA FF 18 01 55 93", 0x19) == hx("FA FF 42 01 20 9E")  # no such baud code


def test_measurement_stream_decoded_by_hand(host_and_emulator):
    host, _ = host_and_emulator
    assert host.ask("FA FF 30 00 D1", 0x31) == hx("FA FF 31 00 D0")
    host.ask(MTI3_SET_OUTPUT, 0xC1)
    assert host.ask("FA FF 10 00 F1", 0x11) == hx("FA FF 11 00 F0")
    packets = [f for f in host.frames(1.0) if f[2] == 0x36]
    assert 90 <= len(packets) <= 110
    counters, stfs = [], []
    for frame in packets:
        data, i, items = frame[4:-1], 0, {}
        while i < len(data):
            xdi, size = struct.unpack_from(">HB", data, i)
            items[xdi] = data[i + 3 : i + 3 + size]
            i += 3 + size
        assert set(items) == {0x1020, 0x1060, 0x2010, 0x4020, 0x8020, 0xC020, 0xE020}
        counters.append(struct.unpack(">H", items[0x1020])[0])
        stfs.append(struct.unpack(">I", items[0x1060])[0])
        q = struct.unpack(">4f", items[0x2010])
        assert math.isclose(math.hypot(*q), 1.0, rel_tol=1e-6)
        assert math.isclose(math.hypot(*struct.unpack(">3f", items[0x4020])), 9.81, rel_tol=1e-4)
        assert struct.unpack(">I", items[0xE020])[0] == 0x03
    assert counters == list(range(counters[0], counters[0] + len(counters)))
    assert {b - a for a, b in itertools.pairwise(stfs)} == {100}  # 10 kHz ticks at 100 Hz
    assert host.ask("FA FF 0C 00 F5", 0x0D) == hx("FA FF 42 01 04 BA")  # Config-only request while measuring
    assert host.ask("FA FF 30 00 D1", 0x31) == hx("FA FF 31 00 D0")
    list(host.frames(0.1))
    assert not [f for f in host.frames(0.3) if f[2] == 0x36]


def test_without_wakeup_ack_the_device_starts_measuring(host_and_emulator):
    host, _ = host_and_emulator
    host.ask("FA FF 40 00 C1", 0x41)
    t0 = time.monotonic()
    first = next(f for f in host.frames(2.0) if f[2] == 0x36)
    assert time.monotonic() - t0 >= 0.45  # the 500 ms WakeUp window passed first
    assert first[4:6] == hx("10 20")  # the stored (factory) configuration starts with PacketCounter


def test_stand_alone_bus_id_is_answered_with_the_same_id(host_and_emulator):
    host, _ = host_and_emulator
    host.ask("FA FF 30 00 D1", 0x31)
    assert host.ask("FA 01 00 00 FF", 0x01) == hx("FA 01 01 04 03 88 00 01 6E")


def test_new_baud_rate_applies_after_reset_only(host_and_emulator):
    host, emu = host_and_emulator
    host.ask("FA FF 30 00 D1", 0x31)
    assert host.ask("FA FF 18 01 80 68", 0x19) == hx("FA FF 19 00 E8")
    assert host.ask("FA FF 30 00 D1", 0x31) == hx("FA FF 31 00 D0")  # still 115200 until Reset
    host.ask("FA FF 40 00 C1", 0x41)
    host.ser.write(hx("FA FF 30 00 D1"))
    assert not list(host.frames(0.3))  # at the old speed the line is noise
    host.close()
    fast = Host(emu.port, 921600)
    try:
        assert fast.ask("FA FF 30 00 D1", 0x31) == hx("FA FF 31 00 D0")
    finally:
        fast.close()


def test_invalid_and_filterless_products_refuse_orientation():
    with MtiEmulator(product_code="MTi-1-8A1G6") as emu:
        host = Host(emu.port)
        try:
            host.ask("FA FF 30 00 D1", 0x31)
            assert host.ask(MTI3_SET_OUTPUT, 0xC1) == hx("FA FF 42 01 21 9D")
        finally:
            host.close()


def test_stop_removes_the_port_and_unplug_breaks_the_host_read():
    emu = MtiEmulator().start()
    host = Host(emu.port)
    emu.unplug()
    assert not os.path.exists(emu.port)
    with pytest.raises(serial.SerialException):
        for _ in range(50):
            host.ser.read(1)
    host.close()
    emu.replug()
    assert os.path.exists(emu.port)
    emu.stop()
    emu.stop()
    assert not os.path.exists(emu.port)


def test_gait_motion_swings_pitch_and_recordings_loop():
    gait = GaitMotion()
    pitches = [gait.euler_deg(k / 100)[1] for k in range(100)]
    assert 50.0 <= max(pitches) - min(pitches) <= 70.0
    q1, q2 = (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)
    rec = RecordedMotion([q1, q2], rate_hz=10)
    assert [rec(t) for t in (0.0, 0.1, 0.2)] == [q1, q2, q1]
    with pytest.raises(ValueError, match="at least one"):
        RecordedMotion([], 10)
