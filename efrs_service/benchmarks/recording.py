"""Recording cost: CPU ms and file kB per depth frame, written as the live service does.

Frames come from the walk simulator when it is available, otherwise from `synthetic_frame`
(a ToF-like view of level ground with 1 % range noise, the harder case for compression).
The Foxglove-viewable channels' cost (`recording.viewable.*`) is what they add to the same
frames and IMU samples written without them, at the default decimation.
"""

from __future__ import annotations

import itertools
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from drivers.types import PICO_FLEXX_HEIGHT, PICO_FLEXX_WIDTH, DepthFrame, ImuSample
from efrs_service.benchmarks.timing import BenchResult
from efrs_service.config import PipelineConfig, ViewableChannelsConfig
from efrs_service.recording import RecordingWriter
from efrs_service.recording.viewable import ViewableChannels

FRAME_PERIOD_NS = 22_222_222  # 45 fps
IMU_PERIOD_NS = 10_000_000  # 100 Hz


def synthetic_frame(
    index: int, rng: np.random.Generator, noise: float = 0.01, tilt_deg: float = 35.0,
    height_m: float = 0.5, host_offset_ns: int = 1_000_000_000,
) -> DepthFrame:
    """A pinhole view of level ground `height_m` below the camera, pitched down `tilt_deg`
    (swinging by +-10 deg over the frames), range noise `noise` (relative), beyond 3.9 m invalid."""
    h, w = PICO_FLEXX_HEIGHT, PICO_FLEXX_WIDTH
    focal = (w / 2) / math.tan(math.radians(31.0))
    rows, cols = np.mgrid[0:h, 0:w]
    rx = (cols - (w - 1) / 2) / focal
    ry = (rows - (h - 1) / 2) / focal
    tilt = math.radians(tilt_deg + 10.0 * math.sin(index / 10.0))
    down = ry * math.cos(tilt) + math.sin(tilt)
    z = np.where(down > 1e-3, height_m / np.maximum(down, 1e-3), 5.0)
    z = np.minimum(z, 4.0) * (1.0 + noise * rng.standard_normal((h, w)))
    conf = np.where(z < 3.9, 255, 0).astype(np.uint8)
    z = np.where(conf > 0, z, 0.0)
    points = np.stack([z * rx, z * ry, z], axis=-1).astype(np.float32)
    t = index * FRAME_PERIOD_NS
    return DepthFrame(device_time_ns=t, host_time_ns=host_offset_ns + t + 3_000_000, points=points,
                      confidence=conf, sequence=index)


def _scenes(count: int) -> list[tuple[str, list[DepthFrame]]]:
    """The first `count` frames of an indoor and an outdoor simulated walk (falls back to
    `synthetic_frame` without the simulator)."""
    try:
        from efrs_service.simulation.walk import WalkPlan, scenario
    except ImportError:
        rng = np.random.default_rng(0)
        return [("synthetic", [synthetic_frame(i, rng) for i in range(count)])]
    scenes = []
    for env in ("indoor", "outdoor"):
        plan = WalkPlan(scenario(f"level_stairs_up_level_ramp_down_{env}", np.random.default_rng(0)), 0)
        frames = []
        for step in plan.steps():
            frames.append(step.frame)
            if len(frames) >= count:
                break
        scenes.append((f"walk_{env}", frames))
    return scenes


def _measure(scene: str, frames: list[DepthFrame]) -> list[BenchResult]:
    cpu_ms = np.empty(len(frames))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        with RecordingWriter(path, source="bench") as writer:
            for i, frame in enumerate(frames):
                t0 = time.process_time_ns()
                writer.write_depth(frame)
                # The IMU samples that arrive between two frames at 100 Hz / 45 fps.
                for k in range(2):
                    t = frame.device_time_ns + k * IMU_PERIOD_NS
                    writer.write_imu(ImuSample(t, frame.host_time_ns + k * IMU_PERIOD_NS,
                                               (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 9.81), (0.0, 0.0, 0.0), i))
                cpu_ms[i] = (time.process_time_ns() - t0) / 1e6
        kb_per_frame = path.stat().st_size / len(frames) / 1e3
    mean = float(np.mean(cpu_ms))
    return [
        BenchResult(f"recording.cpu_per_frame.{scene}", "ms", float(np.median(cpu_ms)),
                    float(np.percentile(cpu_ms, 99)), len(frames), "mean <= 5 ms CPU per frame",
                    mean <= 5.0, {"mean_ms": round(mean, 3)}),
        BenchResult(f"recording.file_per_frame.{scene}", "kB", kb_per_frame, kb_per_frame, len(frames),
                    "<= 60 kB per frame", kb_per_frame <= 60.0),
    ]


Sensors = list[tuple[tuple[ImuSample, ...], DepthFrame]]


def _walk_sensors(count: int) -> list[tuple[str, Sensors]]:
    """The first `count` frames of the indoor (25 fps) and outdoor (15 fps) walks with their IMU
    samples, and synthetic level ground (45 fps) with an IMU pitched as its camera is."""
    scenes: list[tuple[str, Sensors]] = []
    try:
        from efrs_service.simulation.walk import WalkPlan, scenario
    except ImportError:
        pass
    else:
        for env in ("indoor", "outdoor"):
            plan = WalkPlan(scenario(f"level_stairs_up_level_ramp_down_{env}", np.random.default_rng(0)), 0)
            steps = itertools.islice(plan.steps(), count)
            scenes.append((f"walk_{env}", [(step.imu, step.frame) for step in steps]))
    rng = np.random.default_rng(0)
    synthetic: Sensors = []
    for i in range(count):
        frame = synthetic_frame(i, rng)
        # The default mount looks along the IMU's x: pitching the camera down turns the IMU about its y.
        half = math.radians(35.0 + 10.0 * math.sin(i / 10.0)) / 2
        quaternion = (math.cos(half), 0.0, math.sin(half), 0.0)
        imu = tuple(ImuSample(frame.device_time_ns - k * IMU_PERIOD_NS, frame.host_time_ns - (2 + 10 * k) * 1_000_000,
                              quaternion, packet_counter=2 * i + k) for k in (1, 0))  # fmt: skip
        synthetic.append((imu, frame))
    scenes.append(("synthetic_1pct_noise", synthetic))
    return scenes


def _write_both(sensors: Sensors, viewable: ViewableChannels) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Each frame (its IMU samples, then the frame) into a plain recording and into one with the
    viewable channels, one right after the other, so that a load on the machine hits both alike:
    the CPU ms of each, per frame, and each file's kB per frame."""
    cpu_ms = np.empty((2, len(sensors)))
    with tempfile.TemporaryDirectory() as tmp:
        paths = (Path(tmp) / "plain.mcap", Path(tmp) / "viewable.mcap")
        with RecordingWriter(paths[0], source="bench") as plain, \
                RecordingWriter(paths[1], source="bench", viewable=viewable) as with_viewable:  # fmt: skip
            for i, (imu, frame) in enumerate(sensors):
                for k, writer in enumerate((plain, with_viewable)):
                    t0 = time.process_time_ns()
                    for sample in imu:
                        writer.write_imu(sample)
                    writer.write_depth(frame)
                    cpu_ms[k, i] = (time.process_time_ns() - t0) / 1e6
        plain_kb, with_kb = (path.stat().st_size / len(sensors) / 1e3 for path in paths)
    return cpu_ms[0], cpu_ms[1], plain_kb, with_kb


def _encode_ms(sensors: Sensors, viewable: ViewableChannels) -> np.ndarray:
    """CPU ms of each frame's viewable messages, for the frames that carry them (no writing)."""
    out = []
    for imu, frame in sensors:
        for sample in imu:
            viewable.add_imu(sample)
        t0 = time.process_time_ns()
        if viewable.frame_messages(frame, frame.host_time_ns):
            out.append((time.process_time_ns() - t0) / 1e6)
    return np.array(out)


def _measure_viewable(scene: str, sensors: Sensors) -> list[BenchResult]:
    config, pipeline = ViewableChannelsConfig(), PipelineConfig()
    plain_ms, with_ms, plain_kb, with_kb = _write_both(sensors, ViewableChannels(config, pipeline))
    encode_ms = _encode_ms(sensors, ViewableChannels(config, pipeline))
    extra_ms = with_ms - plain_ms
    mean_ms = float(extra_ms.mean())
    extra_kb = with_kb - plain_kb
    decimation = f"{config.cloud_rate_hz:g} Hz, stride {config.cloud_stride}"
    return [
        BenchResult(f"recording.viewable.cpu_per_frame.{scene}", "ms", float(np.median(extra_ms)),
                    float(np.percentile(extra_ms, 99)), len(sensors), "mean <= 2 ms CPU extra per frame",
                    mean_ms <= 2.0, {"mean_ms": round(mean_ms, 3), "decimation": decimation}),
        BenchResult(f"recording.viewable.encode.{scene}", "ms", float(np.median(encode_ms)),
                    float(np.percentile(encode_ms, 99)), len(encode_ms),
                    "median <= 2 ms CPU for a frame that carries them (before compression)",
                    float(np.median(encode_ms)) <= 2.0, {"share_of_frames": round(len(encode_ms) / len(sensors), 3)}),
        BenchResult(f"recording.viewable.file_per_frame.{scene}", "kB", extra_kb, extra_kb, len(sensors),
                    "<= 30 kB extra per frame", extra_kb <= 30.0,
                    {"without_kB": round(plain_kb, 1), "with_kB": round(with_kb, 1), "decimation": decimation}),
    ]


def run(quick: bool) -> list[BenchResult]:
    count = 40 if quick else 300
    results: list[BenchResult] = []
    for scene, frames in _scenes(count):
        results.extend(_measure(scene, frames))
    rng = np.random.default_rng(0)
    results.extend(_measure("synthetic_1pct_noise", [synthetic_frame(i, rng) for i in range(count)]))
    for scene, sensors in _walk_sensors(count):
        results.extend(_measure_viewable(scene, sensors))
    return results
