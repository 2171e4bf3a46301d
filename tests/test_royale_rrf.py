"""Royale recordings (.rrf) as an input: the roypy fake plays a file as the SDK does, the driver's open,
listener and copy code plays it (drivers/royale/rrf.py), `efrs process FILE.rrf` and the `rrf` source
run the pipeline on it with a companion IMU, a level stand-in or none; without the SDK, or with a bad
file, a clear message and exit 2.

The .rrf files here are the fake's own format (fakes/roypy_fake/_rrf_file.py), never pmd's."""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from drivers.royale import ENV_VAR, RrfError
from drivers.royale.rrf import RrfPlayer
from drivers.sensor import SensorFinishedError
from efrs_service.cli import main
from efrs_service.config import Config, PipelineConfig, RrfSource, ServiceConfig, parse_config
from efrs_service.recording import RecordingReader
from efrs_service.sensing.factory import SensorSetupError, open_sensors
from fakes.roypy_fake import make_roypy, tilted_plane, write_fake_rrf

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "fakes" / "recordings" / "indoor_level_stairs_up_level_ramp_down.mcap"
WALK_FRAMES = 40
SMALL_LENS = {"cx": 15.5, "cy": 11.5, "fx": 30.0, "fy": 30.0, "p1": 0.0, "p2": 0.0, "k1": 0.0, "k2": 0.0, "k3": 0.0}
T0_US = 1_767_225_700_000_000  # 2026-01-01, in Royale's us since 1970
# What the estimates' timing depends on: the .rrf's timestamps are the frames' receipts, the recording's
# device times their exposures, so only these may differ between the two.
TIMED = {"frame_device_time_ns", "frame_host_time_ns", "timings_ms", "transition_distance_m",
         "transition_distance_sd_m", "time_to_transition_s", "time_to_transition_sd_s", "walking_speed_mps",
         "flight_age_s"}  # fmt: skip


# --- files -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The bundled walk's first frames as .rrf files (their companion: the recording itself) stamped with
    their Unix receipt (walk) or, as Royale stamps a frame, their capture (walk_capture: the exposure on
    the host's clock, as the recording's clock offsets give it); a level plane seen 30 degrees down, a
    small one, and configs."""
    out = tmp_path_factory.mktemp("rrf")
    reader = RecordingReader(BUNDLED)
    offset = reader.unix_offset_ns
    frames = list(itertools.islice(reader.frames(), WALK_FRAMES))
    write_fake_rrf(out / "walk.rrf", ((f.points, f.confidence, (f.host_time_ns + offset) // 1000) for f in frames))
    camera_offset = min(f.host_time_ns - f.device_time_ns for f in reader.frames())
    write_fake_rrf(out / "walk_capture.rrf", ((f.points, f.confidence, (f.device_time_ns + camera_offset + offset) // 1000)
                                              for f in frames))  # fmt: skip
    write_fake_rrf(out / "late.rrf", ((p, c, t + 3_600_000_000) for p, c, t in _read_walk(out / "walk.rrf", 5)))
    planes = [tilted_plane(pitch_down_deg=30.0, seed=i) for i in range(10)]
    write_fake_rrf(out / "plane.rrf", [(p, c, T0_US + i * 40_000) for i, (p, c) in enumerate(planes)])
    small = [tilted_plane(32, 24, lens=SMALL_LENS, seed=i) for i in range(60)]
    write_fake_rrf(out / "small.rrf", [(p, c, T0_US + i * 40_000) for i, (p, c) in enumerate(small)], lens=SMALL_LENS)
    write_fake_rrf(out / "tiny.rrf", [(p, c, T0_US + i * 40_000) for i, (p, c) in enumerate(small[:8])], lens=SMALL_LENS)
    s, c = math.sin(math.radians(30.0)), math.cos(math.radians(30.0))
    (out / "mount30.yaml").write_text(yaml.safe_dump({"pipeline": {"mount": {"camera_to_imu": [[0, -s, c], [-1, 0, 0], [0, -c, -s]]}}}))
    (out / "latest.yaml").write_text("pipeline:\n  sync:\n    method: latest\n")
    return {p.stem: p for p in out.iterdir()}


def _read_walk(path: Path, count: int) -> list[tuple[np.ndarray, np.ndarray, int]]:
    from fakes.roypy_fake import FakeRrfFile

    recording = FakeRrfFile.open(path)
    return [recording.read(i) for i in range(count)]


def _masked(points: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    out = points.copy()
    out[confidence == 0] = 0.0  # the driver's convention: invalid xyz reads 0
    return out


# --- roypy, found as the loader finds it --------------------------------------------------------------
@pytest.fixture
def use_roypy(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Any:
    """use_roypy(flavour): a folder whose roypy.py is the fake, as $EFRS_ROYPY_DIR; undone afterwards."""
    monkeypatch.setattr(sys, "path", list(sys.path))
    names = ("roypy", "roypypack", "roypypack.roypy")
    saved = {name: sys.modules.pop(name, None) for name in names}

    def use(flavour: str = "4.11") -> Path:
        folder = tmp_path / f"roypy-{flavour}"
        folder.mkdir(exist_ok=True)
        (folder / "roypy.py").write_text(textwrap.dedent(f"""
            import sys
            from fakes.roypy_fake import make_roypy
            sys.modules[__name__] = make_roypy({flavour!r})
            """))  # fmt: skip
        monkeypatch.setenv(ENV_VAR, str(folder))
        return folder

    yield use
    module = sys.modules.pop("roypy", None)
    bus = getattr(module, "fake_bus", None)
    if bus is not None:
        bus.shutdown()
        assert bus.violations == [], bus.violations
    for name, old in saved.items():
        if old is not None:
            sys.modules[name] = old


@pytest.fixture
def fake() -> Any:
    modules: list[Any] = []

    def make(flavour: str = "4.11") -> Any:
        modules.append(make_roypy(flavour))
        return modules[-1]

    yield make
    for module in modules:
        module.fake_bus.shutdown()
        assert module.fake_bus.violations == [], module.fake_bus.violations


def _collect(roypy: Any, cam: Any) -> tuple[list[tuple[float, int, np.ndarray]], Any]:
    got: list[tuple[float, int, np.ndarray]] = []

    class Listener(roypy.IDepthDataListener):
        def onNewData(self, data: Any) -> None:
            z = np.array([data.getZ(i) for i in range(data.getNumPoints())], dtype=np.float32)
            got.append((time.monotonic(), data.timeStamp, z))

    listener = Listener()
    cam.registerDataListener(listener)
    return got, listener


def _wait_for(condition: Any, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


# --- the fake plays a file as Royale does --------------------------------------------------------------
def test_fake_plays_a_file_through_the_normal_listener_at_its_recorded_rate(fake: Any, files: dict[str, Path]) -> None:
    roypy = fake("4.11")
    cam = roypy.CameraManager().createCamera(str(files["small"]))
    assert cam.initialize() == 0
    assert (cam.getId(), cam.getCameraName(), cam.getMaxSensorWidth(), cam.getMaxSensorHeight()) == (
        "0005-4804-0050-1916", "PICOFLEXX", 32, 24)  # fmt: skip
    assert cam.getCurrentUseCase() == "MODE_9_25FPS_450" and cam.getLensParameters() == SMALL_LENS
    got, _listener = _collect(roypy, cam)
    cam.startCapture()
    _wait_for(lambda: len(got) >= 6)
    cam.stopCapture()
    stamps = [g[1] for g in got[:6]]
    assert stamps == [T0_US + i * 40_000 for i in range(6)]  # the recorded timeStamp, in us
    assert got[5][0] - got[0][0] >= 5 * 0.040 * 0.9  # paced by the recording's timestamps
    points, _, _ = _read_walk(files["small"], 1)[0]
    assert np.array_equal(got[0][2], points[..., 2].reshape(-1))


@pytest.mark.parametrize("flavour", ["4.11", "5.12"])
def test_fake_replay_controls(fake: Any, files: dict[str, Path], flavour: str) -> None:
    roypy = fake(flavour)
    cam = roypy.CameraManager().createCamera(str(files["small"]))
    cam.initialize()
    replay = cam.asReplay()
    assert (replay.frameCount(), replay.getFileVersion()) == (60, 1)
    got, _listener = _collect(roypy, cam)
    replay.useTimestamps(False)
    replay.seek(50)
    cam.startCapture()
    _wait_for(lambda: len(got) >= 10)
    time.sleep(0.1)
    assert [g[1] for g in got] == [T0_US + i * 40_000 for i in range(50, 60)]  # from the seek, then it ends
    assert replay.currentFrame() == 59
    replay.loop(True)
    _wait_for(lambda: len(got) >= 15)  # wrapped round to the start
    assert got[10][1] == T0_US
    replay.pause()
    time.sleep(0.05)
    held = len(got)
    time.sleep(0.15)
    assert len(got) == held
    replay.resume()
    _wait_for(lambda: len(got) > held + 3)
    cam.stopCapture()
    with pytest.raises(RuntimeError, match="out of specified range"):
        replay.seek(60)
    with pytest.raises(TypeError, match="bool"):
        replay.loop(1)


def test_fake_playback_refuses_exposure_changes_and_cameras_are_no_recordings(fake: Any, files: dict[str, Path]) -> None:
    roypy = fake("4.11")
    cam = roypy.CameraManager().createCamera(str(files["small"]))
    cam.initialize()
    for call in (lambda: cam.setExposureTime(100), lambda: cam.setExposureMode(roypy.ExposureMode_AUTOMATIC)):
        with pytest.raises(RuntimeError, match="does not make any sense here"):  # LOGIC_ERROR
            call()
    hw = roypy.fake_bus.add_camera()
    live = roypy.CameraManager().createCamera(hw.camera_id)
    with pytest.raises(SystemError):  # how pmd's sample tells a camera from a recording
        live.asReplay()
    old = fake("3.21").CameraManager().createCamera(str(files["small"]))
    assert not hasattr(old, "asReplay")  # Royale 3.21 has no replay controls
    old.initialize()
    assert old.getMaxSensorWidth() == 32


def test_fake_answers_bad_paths_as_the_reference_says(fake: Any, tmp_path: Path) -> None:
    manager = fake("4.11").CameraManager()
    assert manager.createCamera(str(tmp_path / "nothing.txt")) is None  # neither a camera nor a recording
    with pytest.raises(RuntimeError, match="Specified file was not found"):  # FILE_NOT_FOUND
        manager.createCamera(str(tmp_path / "missing.rrf")).initialize()
    for name, content in (("garbage.rrf", b"\x00" * 64), ("mcap.rrf", BUNDLED.read_bytes()[:4096]), ("empty.rrf", b"")):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(RuntimeError, match="different \\(recognisable\\) format"):  # WRONG_DATA_FORMAT_FOUND
            manager.createCamera(str(tmp_path / name)).initialize()


# --- the driver's player: the live open/listener/copy path on a recording ---------------------------------
@pytest.mark.parametrize("flavour", ["4.11", "4.11-nonumpy", "5.12", "3.21"])
def test_player_copies_every_frame_with_the_live_copy_path(fake: Any, files: dict[str, Path], flavour: str) -> None:
    roypy = fake(flavour)
    player = RrfPlayer(files["tiny"], roypy_module=roypy, idle_timeout_s=0.3)
    info = player.open()
    assert info.controls == (flavour != "3.21") and info.fps == 25 and (info.width, info.height) == (32, 24)
    frames = list(player.frames())
    expected = _read_walk(files["tiny"], 8)
    assert len(frames) == 8 and player.dropped == 0
    for frame, (points, confidence, stamp) in zip(frames, expected, strict=True):
        assert np.array_equal(frame.points, _masked(points, confidence)) and np.array_equal(frame.confidence, confidence)
        assert frame.device_time_ns == (0 if flavour == "3.21" else stamp * 1000)  # 3.21: no numeric timeStamp
    assert [f.sequence for f in frames] == list(range(1, len(frames) + 1))


def test_player_holds_the_sdk_back_for_a_slow_consumer_instead_of_dropping(fake: Any, files: dict[str, Path]) -> None:
    roypy = fake("4.11")
    player = RrfPlayer(files["small"], roypy_module=roypy)
    player.open()
    count = 0
    for _frame in player.frames():  # 60 frames, more than the queue holds: unpaced, only pause() saves them
        count += 1
        time.sleep(0.004)
    assert (count, player.received, player.dropped) == (60, 60, 0)


def test_player_says_when_the_sdk_stops_short_of_the_recording(fake: Any, files: dict[str, Path], tmp_path: Path) -> None:
    cut = tmp_path / "cut.rrf"
    data = files["small"].read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    player = RrfPlayer(cut, roypy_module=fake("4.11"), idle_timeout_s=0.3)
    player.open()
    got = []
    with pytest.raises(RrfError, match=r"cut\.rrf: the Royale SDK stopped after \d+ of the 60 frames"):
        for frame in player.frames():
            got.append(frame)
    assert 30 < len(got) < 60


def test_player_stops_when_asked(fake: Any, files: dict[str, Path]) -> None:
    stop = threading.Event()
    player = RrfPlayer(files["small"], roypy_module=fake("4.11"))
    player.open()
    frames = player.frames(stop)
    next(frames)
    stop.set()
    assert list(frames) == []
    assert player._session is None  # closed: capture stopped, listeners unregistered


# --- efrs process FILE.rrf ---------------------------------------------------------------------------------
def _process(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, list[dict[str, Any]], str]:
    out = Path(argv[argv.index("--out") + 1]) if "--out" in argv else None
    code = main(argv)
    err = capsys.readouterr().err
    lines = [json.loads(line) for line in out.read_text().splitlines()] if out is not None and out.exists() else []
    return code, lines, err


def test_process_rrf_with_its_companion_imu_matches_processing_the_recording(
    use_roypy: Any, files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    use_roypy("4.11")
    config = ["--config", str(files["latest"])]  # pairing by receipt, which the .rrf keeps to the microsecond
    code, rrf, err = _process([*config, "process", str(files["walk"]), "--imu", str(BUNDLED), "--out", str(tmp_path / "a")],
                              capsys)  # fmt: skip
    assert code == 0, err
    assert "IMU: companion recording" in err and f"processed {WALK_FRAMES} frames (0 invalid)" in err
    code, mcap, _ = _process([*config, "process", str(BUNDLED), "--out", str(tmp_path / "b")], capsys)
    assert code == 0 and len(rrf) == WALK_FRAMES
    for got, want in zip(rrf, mcap[:WALK_FRAMES], strict=True):
        assert {k: v for k, v in got.items() if k not in TIMED} == {k: v for k, v in want.items() if k not in TIMED}
        assert abs(got["frame_host_time_ns"] - want["frame_host_time_ns"]) < 1000  # us timestamps


def test_process_rrf_levels_frames_as_well_as_the_recording_does_under_the_default_sync(
    use_roypy: Any, files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    use_roypy("5.12")
    code, rrf, err = _process(["process", str(files["walk_capture"]), "--imu", str(BUNDLED), "--out", str(tmp_path / "a")],
                              capsys)  # fmt: skip
    assert code == 0, err
    _, mcap, _ = _process(["process", str(BUNDLED), "--out", str(tmp_path / "b")], capsys)
    truth = np.array([t["pitch_deg"] for t in RecordingReader(BUNDLED).truths()[:WALK_FRAMES]])
    assert np.ptp(truth) > 40  # the knee swings fast: an IMU off by 10 ms would be off by a degree or more
    rrf_error = np.abs(np.array([e["camera_pitch_deg"] for e in rrf]) - truth)
    mcap_error = np.abs(np.array([e["camera_pitch_deg"] for e in mcap[:WALK_FRAMES]]) - truth)
    assert rrf_error.max() < 0.5 and rrf_error.mean() < mcap_error.mean() + 0.05
    assert all(e["valid"] for e in rrf)
    assert [e["filtered_class"] for e in rrf] == [e["filtered_class"] for e in mcap[:WALK_FRAMES]]


def test_process_rrf_without_an_imu_marks_every_frame_stale_imu(
    use_roypy: Any, files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    use_roypy("4.11")
    code, lines, err = _process(["process", str(files["plane"]), "--out", str(tmp_path / "o")], capsys)
    assert code == 0, err
    assert len(lines) == 10 and {(e["valid"], e["reason"]) for e in lines} == {(False, "stale_imu")}
    assert "IMU: none" in err and "--assume-level" in err and "(IMU: none)" in err


@pytest.mark.parametrize("flavour", ["4.11", "3.21"])
def test_process_rrf_assuming_a_level_fixed_mount(
    use_roypy: Any, files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str], flavour: str
) -> None:
    use_roypy(flavour)
    code, lines, err = _process(["--config", str(files["mount30"]), "process", str(files["plane"]), "--assume-level",
                                 "--out", str(tmp_path / "o")], capsys)  # fmt: skip
    assert code == 0, err
    assert "assumed level" in err and "identity-orientation" in err
    assert len(lines) == 10 and all(e["valid"] and e["raw_class"] == "level_ground" for e in lines)
    assert all(abs(e["camera_pitch_deg"] - 30.0) < 0.01 for e in lines)  # only the mount tilts the camera
    steps = {b["frame_device_time_ns"] - a["frame_device_time_ns"] for a, b in itertools.pairwise(lines)}
    assert steps == {40_000_000}  # recorded timestamps, or (3.21) the use case's period


def test_process_rrf_companion_needs_timestamps(
    use_roypy: Any, files: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    use_roypy("3.21")
    code, _, err = _process(["process", str(files["walk"]), "--imu", str(BUNDLED)], capsys)
    assert code == 2 and "no numeric frame timestamps (Royale 3.x)" in err and str(files["walk"]) in err


def test_process_without_the_sdk_says_what_to_install(files: dict[str, Path], tmp_path: Path) -> None:
    env = {**os.environ, ENV_VAR: str(tmp_path)}  # a folder without roypy: found nowhere, as on a clean machine
    result = subprocess.run([sys.executable, "-m", "efrs_service", "process", str(files["plane"])], capture_output=True,
                            text=True, env=env, cwd=ROOT, timeout=60)  # fmt: skip
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    assert str(files["plane"]) in result.stderr and "pmd's Royale SDK" in result.stderr
    assert "roypypack" in result.stderr and ENV_VAR in result.stderr and "pmdtec.com" in result.stderr  # the loader's


@pytest.mark.parametrize(
    ("make", "fragment"),
    [
        (lambda d: d / "missing.rrf", "missing.rrf: no such file"),
        (lambda d: (d / "dir.rrf").mkdir() or d / "dir.rrf", "dir.rrf: is a directory"),
        (lambda d: (d / "renamed.rrf").write_bytes(BUNDLED.read_bytes()[:65536]) and d / "renamed.rrf",
         "renamed.rrf: the Royale SDK refused it as a recording: initialize(): A resource was expected"),
        (lambda d: (d / "empty.rrf").write_bytes(b"") or d / "empty.rrf", "empty.rrf: the Royale SDK refused it"),
    ],
    ids=["missing", "directory", "not-a-recording", "empty"],
)
def test_process_bad_rrf_names_the_file_and_what_is_wrong(
    use_roypy: Any, tmp_path: Path, capsys: pytest.CaptureFixture[str], make: Any, fragment: str
) -> None:
    use_roypy("4.11")
    code, _, err = _process(["process", str(make(tmp_path))], capsys)
    assert code == 2 and fragment in err and "Traceback" not in err


def test_process_bad_companions_name_the_file(
    use_roypy: Any, files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    use_roypy("4.11")
    code, _, err = _process(["process", str(files["late"]), "--imu", str(BUNDLED)], capsys)
    assert code == 2 and "after its companion IMU" in err and "same session" in err
    (tmp_path / "notes.mcap").write_text("not a recording")
    code, _, err = _process(["process", str(files["walk"]), "--imu", str(tmp_path / "notes.mcap")], capsys)
    assert code == 2 and "notes.mcap" in err and "not an EFRS recording" in err
    code, _, err = _process(["process", str(files["walk"]), "--imu", str(BUNDLED), "--assume-level"], capsys)
    assert code == 2 and "exclude each other" in err
    code, _, err = _process(["process", str(BUNDLED), "--assume-level"], capsys)
    assert code == 2 and "for a Royale recording (.rrf)" in err


def test_process_rrf_cut_short_says_how_far_it_got(
    use_roypy: Any, files: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    use_roypy("4.11")
    cut = tmp_path / "cut.rrf"
    data = files["plane"].read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    code, lines, err = _process(["process", str(cut), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "cut.rrf: the Royale SDK stopped after" in err and "stopped after" in err
    assert 0 < len(lines) < 10  # what was processed before stays


# --- the rrf source, through the factory the config drives ----------------------------------------------------
def test_rrf_source_plays_frames_and_companion_imu_at_the_recorded_pace(use_roypy: Any, files: dict[str, Path]) -> None:
    use_roypy("4.11")
    source = parse_config({"source": {"kind": "rrf", "path": str(files["walk"]), "imu": str(BUNDLED)}}).source
    assert isinstance(source, RrfSource) and source.timing == "realtime"
    pair = open_sensors(source)
    try:
        assert pair.kind == "rrf" and pair.description["camera"]["frames"] == WALK_FRAMES
        pair.imu.connect()
        started = time.monotonic()
        pair.camera.connect()
        seen = []  # a latest-value slot: a busy moment here may pass a frame over, as in the service
        with pytest.raises(SensorFinishedError):
            while True:
                seen.append(pair.camera.wait_next(5.0))
        elapsed = time.monotonic() - started
        imu = pair.imu.drain(0).samples
        status = pair.camera.status
    finally:
        pair.close()
    reader = RecordingReader(BUNDLED)
    recorded = [f.host_time_ns for f in itertools.islice(reader.frames(), WALK_FRAMES)]
    assert status.frames == WALK_FRAMES and len(seen) > WALK_FRAMES // 2
    assert status.source.startswith("rrf:") and status.extra["finished"]
    shifts = [f.host_time_ns - recorded[f.sequence - 1] for f in seen]
    assert max(shifts) - min(shifts) < 1000  # the recorded times, shifted by one constant (us timestamps)
    assert elapsed >= 0.9 * (recorded[-1] - recorded[0]) / 1e9  # realtime, not as fast as the SDK goes
    assert pair.imu.status.source.startswith("rrf-imu:") and len(imu) > 3 * WALK_FRAMES
    hosts = [s.host_time_ns for s in imu]
    assert hosts == sorted(hosts) and hosts[0] < seen[0].host_time_ns and hosts[-1] <= seen[-1].host_time_ns
    recorded_imu = list(reader.imu_samples())
    start = [s.device_time_ns for s in recorded_imu].index(imu[0].device_time_ns)
    run = recorded_imu[start : start + len(imu)]
    assert [s.device_time_ns for s in imu] == [s.device_time_ns for s in run]  # every companion sample, in order
    assert len({a.host_time_ns - b.host_time_ns for a, b in zip(imu, run, strict=True)}) == 1  # one shift for all


def test_rrf_source_loops_as_new_epochs_with_a_level_stand_in(use_roypy: Any, files: dict[str, Path]) -> None:
    use_roypy("5.12")
    pair = open_sensors(RrfSource(path=files["plane"], assume_level=True, timing="fast", loop=True))
    try:
        pair.camera.connect()
        pair.imu.connect()
        frames = []
        while len(frames) < 15:
            frame = pair.camera.wait_next(5.0)
            if not frames or frame.host_time_ns != frames[-1].host_time_ns:
                frames.append(frame)
        samples = pair.imu.drain(0).samples
        assert pair.clock is not None and pair.clock.loop and not pair.clock.finished
    finally:
        pair.close()
    epochs = [f.epoch for f in frames]
    assert epochs[0] == 0 and max(epochs) >= 1 and epochs == sorted(epochs)
    hosts = [f.host_time_ns for f in frames]
    assert all(b > a for a, b in itertools.pairwise(hosts))  # time goes on over the seam
    assert pair.imu.status.source == "assumed-level"
    assert samples and {s.quaternion for s in samples} == {(1.0, 0.0, 0.0, 0.0)}


def test_rrf_source_runs_the_service_loop(use_roypy: Any, files: dict[str, Path], tmp_path: Path) -> None:
    from efrs_service.service.runtime import ServiceRuntime

    use_roypy("4.11")
    mount = yaml.safe_load(files["mount30"].read_text())["pipeline"]
    config = Config(source=RrfSource(path=files["plane"], assume_level=True, loop=True),
                    pipeline=PipelineConfig.model_validate(mount),
                    service=ServiceConfig(recordings_dir=tmp_path / "recordings"))  # fmt: skip
    rt = ServiceRuntime(config)
    rt.start()
    try:
        _wait_for(lambda: rt.loop.stats.processed >= 8, 10.0)
        message = rt.loop.last_message
    finally:
        rt.stop()
    assert message is not None and message.valid
    assert rt.loop.stats.errors == 0 and rt.sensors.kind == "rrf"


def test_rrf_source_without_the_sdk_is_a_setup_error_and_serve_says_so(
    files: dict[str, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv(ENV_VAR, raising=False)
    monkeypatch.setitem(sys.modules, "roypy", None)  # import raises ImportError: nothing installed
    monkeypatch.setitem(sys.modules, "roypypack", None)
    with pytest.raises(SensorSetupError) as info:
        open_sensors(RrfSource(path=files["plane"]))
    message = str(info.value)
    assert str(files["plane"]) in message and "pmd's Royale SDK" in message
    assert "Searched:" in message and f"{ENV_VAR}: not set" in message  # the loader's search order
    config = tmp_path / "serve.yaml"
    config.write_text(yaml.safe_dump({"source": {"kind": "rrf", "path": str(files["plane"])}, "service": {"port": 0}}))
    assert main(["--config", str(config), "serve"]) == 2  # said before the server starts, not in its start-up
    err = capsys.readouterr().err
    assert "pmd's Royale SDK" in err and "Traceback" not in err


def test_rrf_source_bad_input(use_roypy: Any, files: dict[str, Path], tmp_path: Path) -> None:
    use_roypy("4.11")
    with pytest.raises(SensorSetupError, match=r"expected an \.rrf file, got '\.mcap'"):
        open_sensors(RrfSource(path=BUNDLED))
    with pytest.raises(SensorSetupError, match=r"missing\.rrf: no such file"):
        open_sensors(RrfSource(path=tmp_path / "missing.rrf"))
    with pytest.raises(SensorSetupError, match="companion IMU recording: no such file"):
        open_sensors(RrfSource(path=files["walk"], imu=tmp_path / "none.mcap"))
    with pytest.raises(SensorSetupError, match="realtime or fast"):
        open_sensors(RrfSource(path=files["walk"]), timing="stepped")
