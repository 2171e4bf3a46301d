"""The fake's own recording format, which its replay devices play: NOT pmd's RRF.

pmd's .rrf is proprietary and holds raw phase data that only Royale's processing turns into depth
(reference section 5), so nothing outside the SDK can write or read a real one. The fake plays files of
this format instead; tests give them an `.rrf` name, so the driver's checks see what users hand it.

Layout, little-endian:
    14 bytes  magic b"EFRS-FAKE-RRF\\n"
    u16       format version (1)
    u32       frame count, as the writer closed the file
    u32       header length, then that many bytes of UTF-8 JSON: camera_id, camera_name, use_case, fps,
              width, height, lens (a dict or null)
    per frame u32 length, then zlib(u64 timeStamp [us since 1970] + float32 xyz [H*W*3, m] + uint8
              confidence [H*W])
A file that breaks this is refused by the fake's initialize() (WRONG_DATA_FORMAT_FOUND), as Royale refuses
a recording it cannot read; a frame cut short stops the playback there ("Frame too small, recording is
possibly broken", the message of Royale's reader).
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fakes.roypy_fake import _status as st
from fakes.roypy_fake._scene import FAKE_LENS

MAGIC = b"EFRS-FAKE-RRF\n"
VERSION = 1
_FIXED = struct.Struct("<HII")  # version, frame count, header length
_LENGTH = struct.Struct("<I")
_STAMP = struct.Struct("<Q")
_MAX_HEADER = 1 << 16

RecordedFrame = tuple[np.ndarray, np.ndarray, int]  # points (H, W, 3), confidence (H, W), timeStamp in us


class FakeRrfError(Exception):
    """Why the fake's SDK cannot play a file; `status` is the CameraStatus it answers with."""

    def __init__(self, status: int, why: str) -> None:
        super().__init__(why)
        self.status = status


def write_fake_rrf(
    path: str | Path,
    frames: Iterable[RecordedFrame],
    *,
    fps: int = 25,
    use_case: str = "MODE_9_25FPS_450",
    camera_id: str = "0005-4804-0050-1916",
    camera_name: str = "PICOFLEXX",
    lens: dict[str, float] | None = FAKE_LENS,
) -> int:
    """Write `frames` to `path` in the fake's format; returns how many were written."""
    path = Path(path)
    header: dict[str, Any] | None = None
    count = 0
    with path.open("wb") as f:
        for points, confidence, stamp_us in frames:
            points = np.ascontiguousarray(points, dtype=np.float32)
            confidence = np.ascontiguousarray(confidence, dtype=np.uint8)
            if points.ndim != 3 or points.shape[2] != 3 or confidence.shape != points.shape[:2]:
                raise ValueError(f"frame {count}: points {points.shape} and confidence {confidence.shape} do not match")
            if header is None:
                header = {"camera_id": camera_id, "camera_name": camera_name, "use_case": use_case, "fps": int(fps),
                          "width": int(points.shape[1]), "height": int(points.shape[0]), "lens": lens}  # fmt: skip
                text = json.dumps(header).encode()
                f.write(MAGIC + _FIXED.pack(VERSION, 0, len(text)) + text)
            elif points.shape[:2] != (header["height"], header["width"]):
                raise ValueError(f"frame {count}: size {points.shape[:2]} differs from the first frame's")
            payload = zlib.compress(_STAMP.pack(int(stamp_us)) + points.tobytes() + confidence.tobytes(), 1)
            f.write(_LENGTH.pack(len(payload)) + payload)
            count += 1
        if header is None:
            raise ValueError("a fake recording needs at least one frame")
        f.seek(len(MAGIC))
        f.write(_FIXED.pack(VERSION, count, len(json.dumps(header).encode())))
    return count


@dataclass(frozen=True)
class FakeRrfFile:
    """A fake recording as the fake's initialize() finds it: its header and where each intact frame is."""

    path: Path
    version: int
    frame_count: int  # what the file claims
    header: dict[str, Any]
    offsets: tuple[int, ...]  # of the frames that are all there, in order

    @classmethod
    def open(cls, path: str | Path) -> FakeRrfFile:
        path = Path(path)
        try:
            with path.open("rb") as f:
                data = f.read(len(MAGIC) + _FIXED.size)
                if len(data) < len(MAGIC) + _FIXED.size or not data.startswith(MAGIC):
                    raise FakeRrfError(st.WRONG_DATA_FORMAT_FOUND, f"{path}: not a recording (no magic)")
                version, count, length = _FIXED.unpack_from(data, len(MAGIC))
                if version != VERSION:
                    raise FakeRrfError(st.WRONG_DATA_FORMAT_FOUND, f"{path}: Wrong recording version {version}")
                if length > _MAX_HEADER:
                    raise FakeRrfError(st.WRONG_DATA_FORMAT_FOUND, f"{path}: header of {length} bytes")
                header = _parse_header(f.read(length), path)
                offsets: list[int] = []
                while len(offsets) < count:
                    where = f.tell()
                    prefix = f.read(_LENGTH.size)
                    if len(prefix) < _LENGTH.size:
                        break
                    (size,) = _LENGTH.unpack(prefix)
                    if len(f.read(size)) < size:
                        break
                    offsets.append(where)
        except FileNotFoundError:
            raise FakeRrfError(st.FILE_NOT_FOUND, f"{path}: no such file") from None
        except (IsADirectoryError, PermissionError) as exc:
            raise FakeRrfError(st.FILE_NOT_FOUND, f"{path}: {exc.strerror}") from None
        return cls(path, version, count, header, tuple(offsets))

    def read(self, index: int) -> RecordedFrame:
        """Frame `index`; FakeRrfError when it is damaged or missing."""
        if not 0 <= index < len(self.offsets):
            raise FakeRrfError(st.RUNTIME_ERROR, "Frame too small, recording is possibly broken")
        height, width = self.header["height"], self.header["width"]
        with self.path.open("rb") as f:
            f.seek(self.offsets[index])
            (size,) = _LENGTH.unpack(f.read(_LENGTH.size))
            blob = f.read(size)
        try:
            raw = zlib.decompress(blob)
        except zlib.error:
            raise FakeRrfError(st.RUNTIME_ERROR, "Frame too small, recording is possibly broken") from None
        expected = _STAMP.size + height * width * 13
        if len(raw) != expected:
            raise FakeRrfError(st.RUNTIME_ERROR, "Frame too small, recording is possibly broken")
        (stamp,) = _STAMP.unpack_from(raw)
        points = np.frombuffer(raw, np.float32, height * width * 3, _STAMP.size).reshape(height, width, 3)
        confidence = np.frombuffer(raw, np.uint8, height * width, _STAMP.size + height * width * 12)
        return points, confidence.reshape(height, width), int(stamp)


def _parse_header(text: bytes, path: Path) -> dict[str, Any]:
    try:
        header = json.loads(text)
        ok = (isinstance(header, dict) and all(isinstance(header.get(k), str) for k in ("camera_id", "camera_name", "use_case"))
              and all(isinstance(header.get(k), int) and header[k] > 0 for k in ("fps", "width", "height")))  # fmt: skip
    except (UnicodeDecodeError, ValueError):
        ok = False
    if not ok:
        raise FakeRrfError(st.WRONG_DATA_FORMAT_FOUND, f"{path}: unreadable header")
    return header
