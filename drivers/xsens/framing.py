"""Xbus framing: build, parse and split `FA BID MID LEN [EXTLEN] DATA CS` frames. Pure; no I/O."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from drivers.xsens.errors import XbusFrameError

PREAMBLE = 0xFA
BID_MASTER = 0xFF  # what the host sends and what the MT uses for its own messages
BID_STANDALONE = 0x01  # a stand-alone MT also answers this address, and replies with it
MAX_STANDARD_LENGTH = 254
EXTENDED_LENGTH_MARK = 0xFF
MIN_EXTENDED_LENGTH = 255
MAX_EXTENDED_LENGTH = 2048
MAX_FRAME_SIZE = MAX_EXTENDED_LENGTH + 7
MID_MTDATA2 = 0x36


class XbusFrame(NamedTuple):
    mid: int
    data: bytes
    bid: int = BID_MASTER


def checksum(body: bytes | bytearray | memoryview) -> int:
    """The CS byte for `body` = every byte after the preamble up to (not including) CS."""
    return -sum(body) & 0xFF


def build_frame(mid: int, data: bytes = b"", bid: int = BID_MASTER) -> bytes:
    if not 0 <= mid <= 0xFF or not 0 <= bid <= 0xFF:
        raise XbusFrameError(f"MID 0x{mid:X} / BID 0x{bid:X} must each fit in one byte")
    n = len(data)
    if n <= MAX_STANDARD_LENGTH:
        body = bytes((bid, mid, n)) + data
    elif n <= MAX_EXTENDED_LENGTH:
        body = bytes((bid, mid, EXTENDED_LENGTH_MARK, n >> 8, n & 0xFF)) + data
    else:
        raise XbusFrameError(f"payload of {n} bytes exceeds the Xbus maximum of {MAX_EXTENDED_LENGTH}")
    return b"\xfa" + body + bytes((checksum(body),))


def parse_frame(raw: bytes | bytearray) -> XbusFrame:
    """Exactly one frame, strictly checked (preamble, length form, size, checksum)."""
    if len(raw) < 5:
        raise XbusFrameError(f"{len(raw)} bytes is shorter than the smallest frame (5)")
    if raw[0] != PREAMBLE:
        raise XbusFrameError(f"first byte 0x{raw[0]:02X} is not the preamble 0xFA")
    length = raw[3]
    header = 4
    if length == EXTENDED_LENGTH_MARK:
        if len(raw) < 7:
            raise XbusFrameError("extended-length frame shorter than its header")
        length = raw[4] << 8 | raw[5]
        header = 6
        if not MIN_EXTENDED_LENGTH <= length <= MAX_EXTENDED_LENGTH:
            raise XbusFrameError(f"extended length {length} outside {MIN_EXTENDED_LENGTH}..{MAX_EXTENDED_LENGTH}")
    if len(raw) != header + length + 1:
        raise XbusFrameError(f"frame declares {length} data bytes ({header + length + 1} in all), got {len(raw)}")
    if sum(raw[1:]) & 0xFF:
        raise XbusFrameError(f"bad checksum 0x{raw[-1]:02X} (expected 0x{checksum(raw[1:-1]):02X})")
    return XbusFrame(raw[2], bytes(raw[header:-1]), raw[1])


def mtdata2_tiles(data: bytes | bytearray) -> bool:
    """True if `data` is exactly a sequence of `XDI(2) SIZE(1) payload` packets, as MTData2 must be."""
    i = 0
    n = len(data)
    while i < n:
        if i + 3 > n:
            return False
        i += 3 + data[i + 2]
    return i == n


@dataclass(slots=True)
class SplitterCounters:
    frames: int = 0
    garbage_bytes: int = 0  # skipped while hunting for a preamble
    header_errors: int = 0  # preamble followed by a bus id no MT uses
    length_errors: int = 0  # extended length outside 255..2048
    checksum_errors: int = 0
    malformed: int = 0  # checksum fine but an MTData2 payload that does not tile into packets
    superseded: int = 0  # given up because a complete frame that starts inside it ended first


_VALID, _INCOMPLETE, _BAD_HEADER, _BAD_LENGTH, _BAD_CHECKSUM, _MALFORMED = range(6)


class FrameSplitter:
    """Incremental splitter: feed bytes in any chunking, get complete frames back.

    Any rejected candidate (bad bus id, impossible length, bad checksum, MTData2 that does not
    tile) costs only its preamble byte, so a real frame that starts inside it is still found.
    Of overlapping candidates the one that completes first wins: a stray header claiming a long
    length is given up as soon as a valid frame inside its claimed span is complete, so it delays
    nothing. That rule depends only on the bytes, never on how they were chunked.
    The buffer never holds more than one incomplete candidate frame plus the newest chunk.
    """

    def __init__(self, bids: tuple[int, ...] = (BID_MASTER, BID_STANDALONE)) -> None:
        self._buf = bytearray()
        self._bids = frozenset(bids)
        self.counters = SplitterCounters()

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buf)

    def reset(self) -> None:
        self._buf.clear()

    def feed(self, chunk: bytes | bytearray) -> list[XbusFrame]:
        buf = self._buf
        buf += chunk
        out: list[XbusFrame] = []
        c = self.counters
        n = len(buf)
        pos = 0
        skip_until = -1  # candidates before this lost to a frame that completes earlier
        while True:
            start = buf.find(PREAMBLE, pos)
            if start < 0:
                c.garbage_bytes += n - pos
                pos = n
                break
            c.garbage_bytes += start - pos
            pos = start
            verdict, header, end = self._judge(buf, pos, n)
            if verdict == _BAD_HEADER:
                c.header_errors += 1
            elif verdict == _BAD_LENGTH:
                c.length_errors += 1
            elif verdict == _BAD_CHECKSUM:
                c.checksum_errors += 1
            elif verdict == _MALFORMED:
                c.malformed += 1
            elif pos < skip_until:
                c.superseded += 1
            else:
                earlier = self._earliest_inside(buf, pos + 1, end if verdict == _VALID else n + 1, n)
                if earlier >= 0:
                    skip_until = earlier
                    c.superseded += 1
                elif verdict == _INCOMPLETE:
                    break
                else:
                    out.append(XbusFrame(buf[pos + 2], bytes(buf[pos + header : end - 1]), buf[pos + 1]))
                    c.frames += 1
                    pos = end
                    continue
            pos += 1
        del buf[:pos]
        return out

    def _judge(self, buf: bytearray, pos: int, n: int) -> tuple[int, int, int]:
        """(verdict, header size, end) of the candidate whose preamble is at `pos`."""
        if n - pos < 4:
            return _INCOMPLETE, 0, 0
        if buf[pos + 1] not in self._bids:
            return _BAD_HEADER, 0, 0
        length = buf[pos + 3]
        header = 4
        if length == EXTENDED_LENGTH_MARK:
            if n - pos < 6:
                return _INCOMPLETE, 0, 0
            length = buf[pos + 4] << 8 | buf[pos + 5]
            header = 6
            if not MIN_EXTENDED_LENGTH <= length <= MAX_EXTENDED_LENGTH:
                return _BAD_LENGTH, 0, 0
        end = pos + header + length + 1
        if end > n:
            return _INCOMPLETE, header, end
        if sum(buf[pos + 1 : end]) & 0xFF:
            return _BAD_CHECKSUM, header, end
        if buf[pos + 2] == MID_MTDATA2 and not mtdata2_tiles(buf[pos + header : end - 1]):
            return _MALFORMED, header, end
        return _VALID, header, end

    def _earliest_inside(self, buf: bytearray, lo: int, bound: int, n: int) -> int:
        """Start of the valid frame at or after `lo` that ends first, if it ends before `bound`; else -1.
        Ties go to the earlier start, as they do for the candidate that asked."""
        best, best_end = -1, bound
        q = buf.find(PREAMBLE, lo)
        while q >= 0 and q + 5 < best_end:  # the shortest frame is 5 bytes
            verdict, _, end = self._judge(buf, q, n)
            if verdict == _VALID and end < best_end:
                best, best_end = q, end
            q = buf.find(PREAMBLE, q + 1)
        return best
