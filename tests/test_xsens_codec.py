"""Xbus codec: frames, host messages and replies, MTData2 items in every precision and frame.

Expected bytes come from the protocol reference (shared/reference/xsens-xbus-protocol.md §2.2),
which were checked against Xsens' LLD; they are not produced by the code under test.
"""

from __future__ import annotations

import math
import struct

import pytest

from drivers.xsens import messages as m
from drivers.xsens.errors import MTData2Error, XbusFrameError
from drivers.xsens.framing import build_frame, parse_frame
from drivers.xsens.mtdata2 import (
    FLOAT32,
    FLOAT64,
    FP1220,
    FP1632,
    FRAMES,
    INT_ITEMS,
    REAL_ITEMS,
    UtcTime,
    decode_mtdata2,
    encode_item,
    encode_mtdata2,
)


def hx(text: str) -> bytes:
    return bytes.fromhex(text)


REFERENCE_HOST_FRAMES = [
    (m.req_did, "FA FF 00 00 01"),
    (m.goto_config, "FA FF 30 00 D1"),
    (m.goto_measurement, "FA FF 10 00 F1"),
    (m.wakeup_ack, "FA FF 3F 00 C2"),
    (m.reset, "FA FF 40 00 C1"),
    (m.req_product_code, "FA FF 1C 00 E5"),
    (m.req_hardware_version, "FA FF 1E 00 E3"),
    (m.req_fw_rev, "FA FF 12 00 EF"),
    (m.req_baudrate, "FA FF 18 00 E9"),
    (m.req_configuration, "FA FF 0C 00 F5"),
    (m.req_output_configuration, "FA FF C0 00 41"),
    (m.restore_factory_defaults, "FA FF 0E 00 F3"),
    (m.req_option_flags, "FA FF 48 00 B9"),
    (lambda: m.set_baudrate(115200), "FA FF 18 01 02 E6"),
    (lambda: m.set_baudrate(921600), "FA FF 18 01 80 68"),
    (lambda: m.set_option_flags(0x02, 0), "FA FF 48 08 00 00 00 02 00 00 00 00 AF"),
    (
        lambda: m.set_output_configuration(
            [(0x1020, 0xFFFF), (0x1060, 0xFFFF), (0x2010, 100), (0x4020, 100), (0x8020, 100), (0xC020, 100),
             (0xE020, 0xFFFF)]
        ),
        "FA FF C0 1C 10 20 FF FF 10 60 FF FF 20 10 00 64 40 20 00 64 80 20 00 64 C0 20 00 64 E0 20 FF FF EB",
    ),
]


@pytest.mark.parametrize(("encoder", "expected"), REFERENCE_HOST_FRAMES)
def test_host_messages_match_reference_bytes(encoder, expected):
    frame = encoder()
    assert frame == hx(expected)
    parsed = parse_frame(frame)
    assert build_frame(parsed.mid, parsed.data, parsed.bid) == frame


def test_reply_decoders_on_reference_frames():
    assert m.decode_device_id(parse_frame(hx("FA FF 01 04 03 88 00 01 70")).data) == 0x03880001
    code = parse_frame(hx("FA FF 1D 0B 4D 54 69 2D 33 2D 38 41 37 47 36 15"))
    assert code.mid == m.PRODUCT_CODE and m.decode_product_code(code.data) == "MTi-3-8A7G6"
    fw = parse_frame(hx("FA FF 13 0B 01 08 02 00 00 00 7B 00 00 01 C8 94"))
    assert m.FirmwareRevision.decode(fw.data) == m.FirmwareRevision(1, 8, 2, 123, 456)
    assert m.decode_hardware_version(parse_frame(hx("FA FF 1F 02 02 00 DE")).data) == (2, 0)
    assert m.baud_from_code(parse_frame(hx("FA FF 19 01 02 E5")).data[0]) == 115200
    err = m.decode_error(parse_frame(hx("FA FF 42 01 21 9D")).data)
    assert err.code == 0x21 and "INVALIDPARAM" in str(err)
    assert m.encode_error(0x04) == hx("FA FF 42 01 04 BA")
    ack = parse_frame(
        hx("FA FF C1 1C 10 20 FF FF 10 60 FF FF 20 10 00 64 40 20 00 64 80 20 00 64 C0 20 00 64 E0 20 FF FF EA")
    )
    assert m.decode_output_configuration(ack.data)[2] == (0x2010, 100)
    for mid in (m.WAKEUP, m.WAKEUP_ACK, m.GOTO_CONFIG_ACK, m.GOTO_MEASUREMENT_ACK, m.RESET_ACK):
        assert parse_frame(build_frame(mid)).mid == mid
    assert build_frame(m.WAKEUP) == hx("FA FF 3E 00 C3")
    assert build_frame(m.GOTO_MEASUREMENT_ACK) == hx("FA FF 11 00 F0")


def test_round_trips_of_reply_payloads():
    assert m.decode_device_id(m.encode_device_id(0x03880001)) == 0x03880001
    assert m.decode_device_id(bytes(4) + (0x0A80_1234).to_bytes(4, "big")) == 0x0A80_1234  # MTi-600 form
    fw = m.FirmwareRevision(1, 2, 3, 99, 12345)
    assert m.FirmwareRevision.decode(fw.encode()) == fw
    assert m.FirmwareRevision.decode(b"\x01\x02\x03") == m.FirmwareRevision(1, 2, 3)
    conf = m.DeviceConfiguration(0x03880001, 1152, 0, 0, 0, 0, b"20240102", b"12345600", 1, 0x03880001, 38, 0, 0)
    raw = conf.encode()
    assert len(raw) == 118 and raw[98:102] == hx("03 88 00 01") and raw[102:104] == hx("00 26")
    assert m.DeviceConfiguration.decode(raw) == conf
    entries = [(0x2010, 100), (0x1020, 0xFFFF)]
    assert m.decode_output_configuration(m.encode_output_configuration(entries)) == entries
    for code, bps in m.BAUD_CODES.items():
        assert m.baud_from_code(code) == bps
        assert m.BAUD_CODES[m.baud_code(bps)] == bps


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: m.decode_device_id(b"\x01\x02"), "DeviceID of 2 bytes"),
        (lambda: m.FirmwareRevision.decode(b"\x01"), "FirmwareRev of 1 bytes"),
        (lambda: m.DeviceConfiguration.decode(bytes(117)), "Configuration of 117 bytes"),
        (lambda: m.decode_output_configuration(b"\x00\x01\x02"), "not a list of 4-byte entries"),
        (lambda: m.decode_product_code(b"\xff\xfe"), "not ASCII"),
        (lambda: m.decode_error(b""), "without an error code"),
        (lambda: m.baud_from_code(0x55), "0x55 is not defined"),
        (lambda: m.encode_output_configuration([(0x2010, 100)] * 33), "at most 32"),
        (lambda: m.baud_code(12345), "12345 bps has no Xbus baud code"),
    ],
)
def test_bad_reply_payloads_are_named(call, message):
    with pytest.raises((XbusFrameError, ValueError), match=message):
        call()


def test_extended_length_frames():
    data = bytes(range(256)) * 2  # 512 bytes
    frame = build_frame(0x36, data)
    assert frame[:6] == hx("FA FF 36 FF 02 00") and len(frame) == 512 + 7
    assert parse_frame(frame).data == data
    assert build_frame(0x36, bytes(255))[:6] == hx("FA FF 36 FF 00 FF")
    assert build_frame(0x36, bytes(254))[:4] == hx("FA FF 36 FE")
    with pytest.raises(XbusFrameError, match="exceeds"):
        build_frame(0x36, bytes(2049))


@pytest.mark.parametrize(
    ("raw", "message"),
    [
        ("FA FF 30 00 D2", "bad checksum"),
        ("FB FF 30 00 D1", "not the preamble"),
        ("FA FF 30 01 D1", "declares 1 data bytes"),
        ("FA FF 30", "shorter"),
        ("FA FF 36 FF 00 10 00", "extended length 16"),
    ],
)
def test_parse_frame_rejects(raw, message):
    with pytest.raises(XbusFrameError, match=message):
        parse_frame(hx(raw))


def test_lld_mtdata2_example():
    frame = parse_frame(
        hx(
            "FA FF 36 31 10 20 02 DF C5 10 60 04 00 45 9D A0 40 20 0C BE DC 9A FA 3F 54 9F 37 41 1C BB 70 "
            "80 20 0C BB AA 5C 80 3B 8C 55 01 BB 81 33 00 E0 20 04 00 00 00 81 45"
        )
    )
    p = decode_mtdata2(frame.data)
    assert p.packet_counter == 57285 and p.sample_time_fine == 4562336 and p.status_word == 0x81
    assert p.acceleration == pytest.approx((-0.43087, 0.83055, 9.79576), abs=1e-5)
    assert p.rate_of_turn == pytest.approx((-0.005199, 0.004283, -0.003943), abs=1e-6)


def test_reference_orientation_frames():
    q = decode_mtdata2(
        parse_frame(
            hx(
                "FA FF 36 26 10 20 02 00 01 10 60 04 00 00 27 10 20 10 10 3F 35 04 F3 00 00 00 00 00 00 00 00 "
                "3F 35 04 F3 E0 20 04 00 00 00 03 AA"
            )
        ).data
    )
    assert q.quaternion == pytest.approx((math.sqrt(0.5), 0, 0, math.sqrt(0.5)), abs=1e-6)
    assert q.sample_time_fine == 10000 and q.status_word == 3 and q.frames["quaternion"] == "ENU"
    r = decode_mtdata2(
        parse_frame(
            hx(
                "FA FF 36 3B 10 20 02 00 01 20 20 24 00 00 00 00 3F 80 00 00 00 00 00 00 BF 80 00 00 00 00 00 00 "
                "00 00 00 00 00 00 00 00 00 00 00 00 3F 80 00 00 20 30 0C 00 00 00 00 00 00 00 00 42 B4 00 00 EA"
            )
        ).data
    )
    assert r.rotation_matrix == (0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # a..i, column-major
    assert r.euler_angles == (0.0, 0.0, 90.0)


@pytest.mark.parametrize(
    ("precision", "value", "payload"),
    [
        (FP1220, 1.0, "00 10 00 00"),
        (FP1220, -1.5, "FF E8 00 00"),
        (FP1632, 1.0, "00 00 00 00 00 01"),
        (FP1632, -1.5, "80 00 00 00 FF FE"),
        (FP1632, 9.81, "CF 5C 28 F6 00 09"),
    ],
)
def test_fixed_point_reference_values(precision, value, payload):
    item = encode_item(0x0810 | precision, value)
    assert item[3:] == hx(payload)
    assert decode_mtdata2(item).temperature == pytest.approx(value, abs=1e-6)


_TOLERANCE = {FLOAT32: 1e-5, FP1220: 2e-6, FP1632: 1e-9, FLOAT64: 1e-12}
_SAMPLE = (0.5, -0.25, 0.125, -0.8, 0.3, 0.2, -0.1, 0.9, -0.6)


@pytest.mark.parametrize("precision", [FLOAT32, FP1220, FP1632, FLOAT64])
@pytest.mark.parametrize("frame", list(FRAMES))
@pytest.mark.parametrize("base", list(REAL_ITEMS))
def test_real_items_round_trip_every_precision_and_frame(base, frame, precision):
    name, count = REAL_ITEMS[base]
    xdi = base | FRAMES[frame] | precision
    value = _SAMPLE[0] if count == 1 else _SAMPLE[:count]
    item = encode_item(xdi, value)
    assert struct.unpack(">H", item[:2])[0] == xdi and item[2] == count * {0: 4, 1: 4, 2: 6, 3: 8}[precision]
    packet = decode_mtdata2(item)
    assert getattr(packet, name) == pytest.approx(value, abs=_TOLERANCE[precision])
    assert packet.frames[name] == frame


def test_integer_items_round_trip():
    values = {"packet_counter": 65535, "sample_time_fine": 0xFFFFFFFF, "sample_time_coarse": 12,
              "status_byte": 0x83, "status_word": 0x01800007}  # fmt: skip
    items = [(xdi, values[name]) for xdi, (name, _) in INT_ITEMS.items()]
    utc = UtcTime(123456789, 2024, 2, 29, 23, 59, 58, 0x07)
    packet = decode_mtdata2(encode_mtdata2([*items, (0x1010, utc)]))
    for name, v in values.items():
        assert getattr(packet, name) == v
    assert packet.utc_time == utc
    assert len(encode_item(0x1010, utc)) == 3 + 12


def test_unknown_items_are_skipped_by_size():
    data = hx("70 10 05 01 02 03 04 05") + encode_item(0x1020, 7) + hx("10 21 02 AA BB")  # GNSS, counter, bad fmt
    packet = decode_mtdata2(data)
    assert packet.packet_counter == 7 and packet.unknown == [0x7010, 0x1021]


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ("10 20 02 00", "claims 2 bytes but only 1 remain"),
        ("10 20", "ends inside a packet header"),
        ("10 20 04 00 00 00 01", "has 4 bytes, expected 2"),
        ("20 10 0C" + " 00" * 12, "quaternion.*has 12 bytes, expected 16"),
    ],
)
def test_malformed_mtdata2_is_named(data, message):
    with pytest.raises(MTData2Error, match=message):
        decode_mtdata2(hx(data))


def test_encoder_rejects_out_of_range_and_wrong_arity():
    with pytest.raises(ValueError, match=r"12\.20"):
        encode_item(0x0811, 5000.0)
    with pytest.raises(ValueError, match=r"16\.32"):
        encode_item(0x0812, 40000.0)
    with pytest.raises(ValueError, match="takes 4 values"):
        encode_item(0x2010, (1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="no encoder"):
        encode_item(0x7010, b"")
