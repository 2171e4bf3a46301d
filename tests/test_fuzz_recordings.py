"""Damaged and foreign recordings, fuzzed, through everything that reads one: RecordingReader,
`efrs process`, the replay source behind the service; and a recordings directory laid with traps
for the API's listing. Each ends in a clear error naming the file, or in recovery with a warning,
within a bound: never a hang, never a traceback."""

from __future__ import annotations

import logging
import os
import random
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from drivers.sensor import SensorClosedError, SensorFinishedError
from drivers.types import DepthFrame, ImuSample, SensorState
from efrs_service.benchmarks.recording import synthetic_frame
from efrs_service.cli import main
from efrs_service.config import Config, ReplaySource, ServiceConfig
from efrs_service.recording import RecordingError, RecordingReader, RecordingWriter, codec
from efrs_service.sensing.factory import SensorSetupError, open_sensors
from efrs_service.service.app import create_app
from tests.fuzz_support import (
    FOREIGN_KINDS,
    UNIX_OFFSET_NS,
    bounded,
    budget,
    flipped,
    foreign_mcap,
    small_recording,
)
from tests.test_service_api import BUNDLED, wait_for

TOKEN = "fuzz-recordings-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BOUND_S = 20.0  # any one read, command or replay; a small file takes milliseconds


@dataclass(frozen=True)
class Case:
    name: str
    data: bytes | None  # None: a directory where the file should be


@pytest.fixture(scope="module")
def original(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, list[DepthFrame | ImuSample]]:
    path = small_recording(tmp_path_factory.mktemp("original") / "walk.mcap")
    with RecordingReader(path) as reader:
        return path.read_bytes(), list(reader.sensor_stream())


def _records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """(offset, opcode, length) of each top-level MCAP record."""
    at = 8
    while at + 9 <= len(data):
        opcode, length = data[at], struct.unpack_from("<Q", data, at + 1)[0]
        yield at, opcode, length
        at += 9 + length


def _chunk_length_overflow(data: bytes) -> bytes:
    """The second chunk's inner data length set past any index, its footer cut (so the file is
    read record by record): the read that follows overflowed (OverflowError, not a McapError)."""
    chunk = [at for at, opcode, _ in _records(data) if opcode == 0x06][1]
    inner = chunk + 9 + 8 + 8 + 8 + 4
    inner += 4 + struct.unpack_from("<I", data, inner)[0]  # the compression name
    damaged = bytearray(data)
    struct.pack_into("<Q", damaged, inner, 2**64 - 1)
    return bytes(damaged[:-1])


def declaring(frame: bytes, size: int) -> bytes:
    """The zstd frame with its header claiming `size` bytes of content (an 8-byte size field
    written over what followed): what a flipped bit in that header can do."""
    descriptor = frame[4]
    at = 5 if descriptor & 0x20 else 6  # single segment: no window descriptor
    damaged = bytearray(frame)
    damaged[4] = 0xC0 | (descriptor & 0x3F)
    struct.pack_into("<Q", damaged, at, size)
    return bytes(damaged)


def _chunk_declaring_terabytes(data: bytes) -> bytes:
    """The second chunk's zstd frame claims 32 TiB: zstandard tried to allocate it (MemoryError)."""
    chunk = [at for at, opcode, _ in _records(data) if opcode == 0x06][1]
    inner = chunk + 9 + 8 + 8 + 8 + 4
    frame = inner + 4 + struct.unpack_from("<I", data, inner)[0] + 8
    end = frame + struct.unpack_from("<Q", data, frame - 8)[0]
    return data[:frame] + declaring(data[frame:end], 2**45) + data[end:]


def damaged_cases(data: bytes, flips: int, seed: int = 20261215) -> list[Case]:
    n = len(data)
    cases = [Case("empty", b""), Case("directory", None), Case("text", b"hello, not a recording\n"),
             Case("magic-only", data[:8]), Case("chunk-length-overflow", _chunk_length_overflow(data)),
             Case("chunk-declares-32-tib", _chunk_declaring_terabytes(data))]  # fmt: skip
    for at in (4, 9, 40, 200, 1_000, n // 4, n // 2, 3 * n // 4, n - 2_000, n - 200, n - 9, n - 1):
        cases.append(Case(f"truncated-at-{at}", data[:at]))
    rnd = random.Random(seed)
    summary = max(at for at, opcode, _ in _records(data) if opcode == 0x06)  # after the last chunk
    for i in range(flips):
        # most bytes are chunk data; aim a share of the flips at the header, the metadata and the summary
        region = rnd.choice(["anywhere", "anywhere", "start", "summary"])
        lo, hi = {"anywhere": (0, n), "start": (0, 600), "summary": (summary, n)}[region]
        bit = rnd.randrange(lo * 8, hi * 8)
        cases.append(Case(f"flip-{i}-{region}-bit-{bit}", flipped(data, bit)))
    for _ in range(max(2, flips // 8)):
        garbled = bytearray(data)
        at = rnd.randrange(n - 64)
        garbled[at : at + 16] = rnd.randbytes(16)
        cases.append(Case(f"garbled-16-bytes-at-{at}", bytes(garbled)))
    return cases


def write_case(directory: Path, case: Case) -> Path:
    path = directory / f"{case.name}.mcap"
    if case.data is None:
        path.mkdir()
    else:
        path.write_bytes(case.data)
    return path


def _key(item: DepthFrame | ImuSample) -> tuple[str, int, int]:
    return (type(item).__name__, item.host_time_ns, item.device_time_ns)


def _same(a: DepthFrame | ImuSample, b: DepthFrame | ImuSample) -> bool:
    if isinstance(a, DepthFrame) and isinstance(b, DepthFrame):
        return np.array_equal(a.points, b.points) and np.array_equal(a.confidence, b.confidence)
    return a == b


def read_everything(path: Path) -> tuple[RecordingReader, list[DepthFrame | ImuSample]]:
    reader = RecordingReader(path)
    items = list(reader.sensor_stream())
    reader.metadata(), reader.estimates(), reader.truths(), reader.transitions(), reader.time_range_ns()
    return reader, items


def check_read(path: Path, original: list[DepthFrame | ImuSample], caplog: pytest.LogCaptureFixture) -> str:
    """One damaged file through the reader: an error naming it, or what was read is true."""
    caplog.clear()
    try:
        reader, items = bounded(lambda: read_everything(path), BOUND_S, f"reading {path.name}")  # type: ignore[misc]
    except RecordingError as exc:
        assert str(path) in str(exc), exc
        return "refused"
    by_key = {_key(item): item for item in original}
    # CRC-checked: whatever comes out is what was recorded, in order; a recovered file may hold less
    assert all(_key(item) in by_key and _same(item, by_key[_key(item)]) for item in items), path.name
    assert [_key(i) for i in items] == sorted((_key(i) for i in items), key=lambda k: (k[1], k[0] != "ImuSample"))
    if reader.recovered:
        warned = [r for r in caplog.records if r.levelno == logging.WARNING and str(path) in r.getMessage()]
        assert warned, f"{path.name}: recovered without a warning"
        return "recovered"
    assert len(items) == len(original), f"{path.name}: read as healthy but {len(items)} of {len(original)} items"
    return "intact"


def test_the_reader_refuses_or_recovers_every_damaged_file(tmp_path: Path, original, caplog) -> None:
    data, items = original
    outcomes: dict[str, list[str]] = {}
    for case in damaged_cases(data, budget(120, 3_000)):
        outcome = check_read(write_case(tmp_path, case), items, caplog)
        outcomes.setdefault(outcome, []).append(case.name)
    print({k: len(v) for k, v in outcomes.items()})
    # the damage is real: most of it must be caught, not read past
    assert len(outcomes.get("refused", [])) + len(outcomes.get("recovered", [])) > len(outcomes.get("intact", []))
    assert "chunk-length-overflow" in outcomes.get("recovered", [])  # regression: OverflowError escaped
    assert "chunk-declares-32-tib" in outcomes.get("refused", [])  # regression: MemoryError escaped


def test_a_depth_message_declaring_terabytes_is_refused_naming_the_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # CRCs pass (the writer computes them over the damage): only the decoder can notice
    real = codec.encode_depth

    def encode(*args: object, **kwargs: object) -> bytes:
        payload = real(*args, **kwargs)  # type: ignore[arg-type]
        return payload[: codec.DEPTH_HEADER.size] + declaring(payload[codec.DEPTH_HEADER.size :], 2**45)

    monkeypatch.setattr(codec, "encode_depth", encode)
    path = small_recording(tmp_path / "walk.mcap")
    monkeypatch.undo()
    with pytest.raises(RecordingError, match="bad /efrs/depth message") as err:
        bounded(lambda: read_everything(path), BOUND_S, "reading")
    assert str(path) in str(err.value)


@pytest.mark.parametrize("kind", FOREIGN_KINDS)
def test_the_reader_refuses_a_foreign_mcap_naming_it(tmp_path: Path, kind: str) -> None:
    path = foreign_mcap(tmp_path / f"{kind}.mcap", kind)
    with pytest.raises(RecordingError) as err:
        bounded(lambda: read_everything(path), BOUND_S, kind)
    assert str(path) in str(err.value)


def run_process(path: Path, out: Path) -> tuple[int, str]:
    """`efrs process` in this process (its own parser, exit code and messages), stderr captured."""
    import contextlib
    import io

    stderr = io.StringIO()
    with contextlib.redirect_stderr(stderr):
        code = main(["process", str(path), "--out", str(out)])
    return code, stderr.getvalue()


def test_efrs_process_exits_cleanly_on_every_damaged_or_foreign_file(tmp_path: Path, original, caplog) -> None:
    data, items = original
    frames = sum(isinstance(i, DepthFrame) for i in items)
    cases = damaged_cases(data, budget(24, 600))
    paths = [write_case(tmp_path, case) for case in cases]
    paths += [foreign_mcap(tmp_path / f"foreign-{kind}.mcap", kind) for kind in FOREIGN_KINDS]
    codes: dict[int, int] = {}
    for path in paths:
        caplog.clear()
        out = tmp_path / "out.jsonl"
        result = bounded(lambda p=path, o=out: run_process(p, o), BOUND_S, f"efrs process {path.name}")
        code, err = result  # type: ignore[misc]
        codes[code] = codes.get(code, 0) + 1
        assert code in (0, 2), (path.name, code, err)
        assert "Traceback" not in err
        if code == 2:
            assert str(path) in err, (path.name, err)
        else:
            written = out.read_text().splitlines()
            assert len(written) <= frames, path.name
            # fewer frames than recorded only from a file that was recovered, and said so
            recovered = any("not closed properly" in r.getMessage() for r in caplog.records)
            assert recovered or len(written) == frames, (path.name, len(written))
    assert codes.get(2, 0) > 0 and codes.get(0, 0) > 0, codes


@pytest.mark.timeout(120)
@pytest.mark.parametrize("how", ["flipped-mid-file", "foreign", "directory"])
def test_the_real_efrs_process_command_says_what_is_wrong(tmp_path: Path, original, how: str) -> None:
    data, _ = original
    if how == "flipped-mid-file":  # a chunk past the first: found part-way, after output has begun
        chunks = [at for at, opcode, _ in _records(data) if opcode == 0x06]
        path = tmp_path / "walk.mcap"
        path.write_bytes(flipped(data, (chunks[3] + 200) * 8))
    elif how == "foreign":
        path = foreign_mcap(tmp_path / "bag.mcap", "ros")
    else:
        path = tmp_path / "walk.mcap"
        path.mkdir()
    result = subprocess.run([sys.executable, "-m", "efrs_service", "process", str(path), "--out", str(tmp_path / "o")],
                            capture_output=True, text=True, timeout=60, cwd=tmp_path)  # fmt: skip
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert str(path) in result.stderr
    if how == "flipped-mid-file":
        assert "crc" in result.stderr.lower() and "stopped after" in result.stderr
    if how == "directory":
        assert "is a directory" in result.stderr  # not "no such file": it is there, and the wrong kind


def drive_replay(path: Path, loop: bool) -> str:
    """The service's replay source on `path`: it refuses to open, or plays out, or fails and says
    so in its status, while wait_next keeps to the contract's exceptions."""
    try:
        pair = open_sensors(ReplaySource(path=path, timing="fast", loop=loop))
    except SensorSetupError as exc:
        assert str(path) in str(exc), exc
        return "refused"
    outcome = "played"
    try:
        pair.camera.connect()
        pair.imu.connect()
        deadline = time.monotonic() + 8.0
        pending = {"camera": pair.camera, "imu": pair.imu}
        while pending and time.monotonic() < deadline:
            for name, sensor in list(pending.items()):
                try:
                    sensor.wait_next(0.2)
                    if loop and sensor.status.frames > 200:  # a lap or more: the loop plays on
                        del pending[name]
                except SensorFinishedError:
                    del pending[name]
                except (TimeoutError, SensorClosedError):
                    status = sensor.status
                    if status.state is SensorState.FAILED:
                        assert status.last_error and str(path) in status.last_error, status
                        outcome = "failed"
                        del pending[name]
        assert not pending, f"{path.name}: {sorted(pending)} neither finished nor failed within 8 s"
    finally:
        pair.close()
    return outcome


def test_the_replay_source_refuses_plays_or_fails_every_damaged_file(tmp_path: Path, original, caplog) -> None:
    data, _ = original
    caplog.set_level(logging.CRITICAL, logger="fakes.replay")
    outcomes: dict[str, int] = {}
    cases = damaged_cases(data, budget(16, 400))
    paths = [write_case(tmp_path, case) for case in cases]
    paths += [foreign_mcap(tmp_path / f"foreign-{kind}.mcap", kind) for kind in FOREIGN_KINDS]
    for i, path in enumerate(paths):
        loop = i % 4 == 0  # a looped replay must not spin on a file it cannot read
        outcome = bounded(lambda p=path, lp=loop: drive_replay(p, lp), BOUND_S, f"replay {path.name}")
        outcomes[str(outcome)] = outcomes.get(str(outcome), 0) + 1
    print(outcomes)
    assert outcomes.get("refused", 0) > 0 and outcomes.get("played", 0) > 0, outcomes


@pytest.fixture
def recordings_client(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """An app on the bundled replay whose recordings directory each test lays out first."""
    monkeypatch.delenv("EFRS_API_TOKEN", raising=False)
    clients: list[TestClient] = []

    def start(directory: Path) -> TestClient:
        config = Config(source=ReplaySource(path=BUNDLED, loop=True),
                        service=ServiceConfig(api_token=TOKEN, recordings_dir=directory))  # fmt: skip
        client = TestClient(create_app(config))
        client.__enter__()
        clients.append(client)
        wait_for(lambda: client.get("/api/v1/estimate").json()["valid"], 10, "a first valid estimate")
        return client

    yield start
    for client in clients:
        client.__exit__(None, None, None)


def _outside(tmp_path: Path) -> Path:
    secret = tmp_path / "outside" / "secret.mcap"
    secret.parent.mkdir()
    secret.write_bytes(b"not for the API " * 100)
    return secret


@pytest.mark.parametrize("layout", ["a-file", "dir-named-mcap", "symlink-out", "dangling-symlink", "fifo",
                                    "unreadable-file"])  # fmt: skip
def test_listing_a_trapped_recordings_directory_neither_crashes_nor_reaches_outside(tmp_path: Path, recordings_client,
                                                                                    layout: str) -> None:  # fmt: skip
    secret = _outside(tmp_path)
    directory = tmp_path / "recordings"
    if layout == "a-file":
        directory.write_text("I am not a directory")
    else:
        directory.mkdir()
        trap = directory / "x.mcap"
        {"dir-named-mcap": lambda: trap.mkdir(), "symlink-out": lambda: trap.symlink_to(secret),
         "dangling-symlink": lambda: trap.symlink_to(tmp_path / "nowhere.mcap"), "fifo": lambda: os.mkfifo(trap),
         "unreadable-file": lambda: (trap.write_bytes(b"x" * 7), trap.chmod(0))}[layout]()  # fmt: skip
        (directory / "real.mcap").write_bytes(b"r" * 11)
    before = secret.read_bytes()
    client = recordings_client(directory)
    response = client.get("/api/v1/recordings")
    assert response.status_code == 200, response.text
    files = response.json()["files"]
    assert all(f["bytes"] != len(before) for f in files), files  # the outside file is never described
    expected = {"a-file": [], "unreadable-file": ["real", "x"]}.get(layout, ["real"])
    assert sorted(f["name"] for f in files) == expected
    # a recording named like the trap is refused with a JSON reason, and nothing outside is touched
    started = client.post("/api/v1/recordings", json={"name": "x"}, headers=AUTH)
    assert 400 <= started.status_code < 500, (started.status_code, started.text)
    assert started.json()["detail"]
    assert secret.read_bytes() == before
    assert sorted(p.name for p in secret.parent.iterdir()) == ["secret.mcap"]
    if layout == "fifo":
        assert (directory / "x.mcap").is_fifo()  # not opened: a FIFO would have blocked the request


def test_a_recording_that_starts_is_listed_even_in_a_symlinked_directory(tmp_path: Path, recordings_client) -> None:
    target = tmp_path / "big-disk"
    target.mkdir()
    directory = tmp_path / "recordings"
    directory.symlink_to(target, target_is_directory=True)
    client = recordings_client(directory)
    started = client.post("/api/v1/recordings", json={"name": "walk"}, headers=AUTH)
    if started.status_code == 201:
        assert client.delete("/api/v1/recordings/current", headers=AUTH).status_code == 200
        assert [f["name"] for f in client.get("/api/v1/recordings").json()["files"]] == ["walk"]
    else:  # refusing a symlinked directory outright would be consistent too
        assert started.status_code in (400, 409) and not any(target.iterdir())


def test_a_recordings_dir_that_is_a_file_is_reported_as_such(tmp_path: Path, recordings_client) -> None:
    directory = tmp_path / "recordings"
    directory.write_text("I am not a directory")
    response = recordings_client(directory).post("/api/v1/recordings", json={"name": "x"}, headers=AUTH)
    assert response.status_code >= 400 and "not a directory" in response.json()["detail"]


def test_efrs_process_on_a_recording_of_a_zero_quaternion_marks_frames_invalid(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = [synthetic_frame(i, rng) for i in range(4)]
    t0 = frames[0].host_time_ns - 20_000_000
    path = tmp_path / "zero-quaternion.mcap"
    with RecordingWriter(path, unix_offset_ns=UNIX_OFFSET_NS, source="fuzz") as writer:
        for i in range(20):
            writer.write_imu(ImuSample(i * 10_000_000, t0 + i * 10_000_000 + 1_000_000, (0.0, 0.0, 0.0, 0.0),
                                       packet_counter=i))  # fmt: skip
        for frame in frames:
            writer.write_depth(frame)
    code, err = run_process(path, tmp_path / "out.jsonl")
    assert code == 0, err
    lines = (tmp_path / "out.jsonl").read_text().splitlines()
    assert len(lines) == len(frames) and all('"bad_orientation"' in line for line in lines)


def test_efrs_demo_on_a_replay_that_is_not_a_recording_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    recording = tmp_path / "walk.mcap"
    recording.write_text("not a recording")
    config = tmp_path / "config.yaml"
    config.write_text(f"source:\n  kind: replay\n  path: {recording}\n")
    assert main(["--config", str(config), "demo"]) == 2
    assert str(recording) in capsys.readouterr().err
