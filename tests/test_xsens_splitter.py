"""The incremental Xbus splitter: any chunking, resynchronisation after garbage and corrupt frames."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from drivers.xsens.framing import MAX_FRAME_SIZE, FrameSplitter, XbusFrame, build_frame
from drivers.xsens.mtdata2 import encode_mtdata2

SETTINGS = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FLUSH = b"\x00" * MAX_FRAME_SIZE  # the line keeps carrying bytes; lets a long bogus length run out


def _mtdata2(counter: int, q: tuple[float, float, float, float]) -> bytes:
    return build_frame(0x36, encode_mtdata2([(0x1020, counter), (0x1060, 100 * counter), (0x2010, q)]))


frames_st = st.one_of(
    st.builds(
        build_frame,
        st.integers(0, 255).filter(lambda mid: mid != 0x36),
        st.binary(max_size=300),
        st.sampled_from([0xFF, 0x01]),
    ),
    st.builds(
        _mtdata2,
        st.integers(0, 0xFFFF),
        st.tuples(*[st.floats(-1, 1, width=32)] * 4),
    ),
)


@st.composite
def corruption(draw: st.DrawFn) -> bytes:
    kind = draw(st.sampled_from(["garbage", "truncated", "checksum", "flip", "length"]))
    if kind == "garbage":
        return draw(st.binary(min_size=1, max_size=80))
    frame = draw(frames_st)
    if kind == "truncated":
        return frame[: draw(st.integers(1, len(frame) - 1))]
    if kind == "checksum":
        return frame[:-1] + bytes(((frame[-1] + draw(st.integers(1, 255))) & 0xFF,))
    if kind == "flip":
        i = draw(st.integers(1, len(frame) - 1))
        return frame[:i] + bytes((frame[i] ^ (1 << draw(st.integers(0, 7))),)) + frame[i + 1 :]
    bad = draw(st.one_of(st.integers(0, 254), st.integers(2049, 0xFFFF)))
    return bytes((0xFA, 0xFF, 0x36, 0xFF, bad >> 8, bad & 0xFF)) + draw(st.binary(max_size=20))


@st.composite
def streams(draw: st.DrawFn) -> tuple[bytes, list[tuple[int, bytes]]]:
    """A byte stream and the intact frames in it, with their offsets."""
    stream = bytearray()
    intact: list[tuple[int, bytes]] = []
    for _ in range(draw(st.integers(1, 12))):
        if draw(st.booleans()):
            stream += draw(corruption())
        frame = draw(frames_st)
        intact.append((len(stream), frame))
        stream += frame
    return bytes(stream), intact


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    return [data[a:b] for a, b in zip([0, *points], [*points, len(data)], strict=True)]


def _raw(frame: XbusFrame) -> bytes:
    return build_frame(frame.mid, frame.data, frame.bid)


@SETTINGS
@given(st.binary(max_size=3000), st.lists(st.integers(0, 4000), max_size=20))
def test_random_bytes_never_raise_and_only_checked_frames_come_out(data, cuts):
    splitter = FrameSplitter()
    out = [f for chunk in _chunks(data, cuts) for f in splitter.feed(chunk)]
    for frame in out:
        assert _raw(frame) in data  # every frame emitted is a checksum-valid frame present in the input
    assert splitter.pending <= MAX_FRAME_SIZE + len(data)
    assert splitter.counters.frames == len(out)


# Found by CI: a truncated MTData2 frame whose claimed length ran into the next frame and whose
# checksum happened to pass swallowed the first of two identical intact frames.
_SWALLOWED = bytes.fromhex("faff361f1020020002106004000000c82010103e8000000000000000000000000000003e")
_TRUNCATED = bytes.fromhex("faff361f1020020002106004000000c82010103e")


@SETTINGS
@given(streams(), st.lists(st.integers(0, 10_000), max_size=40))
@example(sample=(_TRUNCATED + _SWALLOWED * 2, [(20, _SWALLOWED), (56, _SWALLOWED)]), cuts=[])
def test_every_intact_frame_is_found_in_any_chunking(sample, cuts):
    stream, intact = sample
    whole = FrameSplitter().feed(stream + FLUSH)
    splitter = FrameSplitter()
    chunked = [f for chunk in _chunks(stream + FLUSH, cuts) for f in splitter.feed(chunk)]
    assert chunked == whole  # the chunking never changes what is found

    found = [_raw(f) for f in chunked]
    expected = [frame for _, frame in intact]
    # Intact frames appear in order; extras can only be frames the corruption happened to form.
    # (A miss must not use up the rest of `found`: the next intact frame is looked for after the
    # last one matched, not after the end.)
    missing, pos = [], 0
    for off, frame in intact:
        try:
            pos = found.index(frame, pos) + 1
        except ValueError:
            missing.append((off, frame))
    extras = [raw for raw in found if raw not in expected]
    if extras:
        event("8-bit checksum accepted a frame formed by corruption")
    spans = []
    for raw in extras:
        start = stream.find(raw)
        assert start >= 0
        spans.append((start, start + len(raw)))
    for off, frame in missing:
        # The only way to lose an intact frame: a bogus frame that passed the checksum overlapped it.
        # Identical frames are interchangeable in the matching above: when a bogus frame swallows
        # the first of two, the second is matched to it and the second looks lost. Any copy counts.
        copies = [o for o, f in intact if f == frame]
        assert any(a < o + 1 and b > o for o in copies for a, b in spans), f"intact frame at {off} lost"


def test_byte_by_byte_and_counters_per_fault():
    good = [_mtdata2(k, (1.0, 0.0, 0.0, 0.0)) for k in range(5)]
    truncated = good[0][:10]
    bad_cs = good[1][:-1] + bytes(((good[1][-1] + 1) & 0xFF,))
    bad_len = bytes((0xFA, 0xFF, 0x36, 0xFF, 0x09, 0x00))
    bad_bid = bytes((0xFA, 0x00, 0x36, 0x00, 0xCA))
    garbage = b"\x11\x22\x33"
    stream = garbage + good[0] + truncated + good[1] + bad_cs + good[2] + bad_len + good[3] + bad_bid + good[4]
    splitter = FrameSplitter()
    out = [f for b in stream for f in splitter.feed(bytes((b,)))]
    assert [_raw(f) for f in out] == [good[0], good[1], good[2], good[3], good[4]]
    c = splitter.counters
    assert c.frames == 5 and c.length_errors == 1 and c.header_errors == 1
    assert c.checksum_errors >= 2  # the truncated frame and the corrupted one (plus any inner 0xFA)
    assert c.garbage_bytes >= len(garbage)


def test_extended_frame_split_across_chunks():
    frame = build_frame(0x36, encode_mtdata2([(0x1020, 1)]) + bytes((0x70, 0x10, 250)) + bytes(250) + b"\x70\x10\x00")
    splitter = FrameSplitter()
    assert splitter.feed(frame[:5]) == []
    assert splitter.feed(frame[5:200]) == []
    (got,) = splitter.feed(frame[200:])
    assert len(got.data) > 254 and _raw(got) == frame


def test_mtdata2_that_does_not_tile_is_rejected_even_with_a_good_checksum():
    frame = build_frame(0x36, bytes((0x10, 0x20, 0x05, 0x00)))  # claims 5 bytes, has 1
    splitter = FrameSplitter()
    assert splitter.feed(frame) == []
    assert splitter.counters.malformed == 1


@pytest.mark.parametrize("bid", [0xFF, 0x01])
def test_both_bus_ids_accepted(bid):
    (frame,) = FrameSplitter().feed(build_frame(0x01, b"\x03\x88\x00\x01", bid))
    assert frame.bid == bid and frame.data == b"\x03\x88\x00\x01"
