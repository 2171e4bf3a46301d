"""Orientation error of the two frame/IMU pairings on a simulated knee swing.

The knee-mounted sensor pitches like a shank in gait (peak rate ~200 deg/s) with some roll
and yaw; an MTi reports it at 100 Hz and the camera at 45 fps, each over its own clock
(offset and 50 ppm drift) with its own transport latency and jitter. The error is the angle
between the orientation paired with a frame and the true orientation at that frame's
exposure. Both methods see only what had been received when the frame arrived.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.benchmarks.timing import BenchResult
from efrs_service.config import SyncConfig
from efrs_service.perception.step import paired_frames
from efrs_service.sensing import quaternion as quat
from efrs_service.sensing.sync import Synchroniser

_EMPTY_POINTS = np.zeros((1, 1, 3), np.float32)
_EMPTY_CONF = np.zeros((1, 1), np.uint8)


@dataclass(frozen=True)
class SwingModel:
    stride_s: float = 1.1
    pitch_amplitude_deg: float = 32.0  # fundamental: 2*pi*32/1.1 = 183 deg/s peak
    harmonic_deg: float = 4.0
    roll_amplitude_deg: float = 4.0
    yaw_amplitude_deg: float = 6.0

    def quaternion(self, t_s: float) -> tuple[float, float, float, float]:
        w = 2.0 * math.pi / self.stride_s
        pitch = math.radians(self.pitch_amplitude_deg * math.sin(w * t_s)
                             + self.harmonic_deg * math.sin(2 * w * t_s + 0.7))
        roll = math.radians(self.roll_amplitude_deg * math.sin(w * t_s + 1.3))
        yaw = math.radians(self.yaw_amplitude_deg * math.sin(0.5 * w * t_s))
        qz = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        qy = (math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0)
        qx = (math.cos(roll / 2), math.sin(roll / 2), 0.0, 0.0)
        return quat.multiply(qz, quat.multiply(qy, qx))

    def body_rate(self, t_s: float, dt_s: float = 1e-4) -> tuple[float, float, float]:
        """Body-frame angular rate (rad/s), as a gyro reports it."""
        a, b = self.quaternion(t_s - dt_s), self.quaternion(t_s + dt_s)
        d = quat.multiply(quat.conjugate(a), quat.same_hemisphere(b, a))
        angle = quat.angle_between(a, b)
        n = math.sqrt(d[1] ** 2 + d[2] ** 2 + d[3] ** 2)
        if n < 1e-15:
            return (0.0, 0.0, 0.0)
        k = angle / (2 * dt_s) / n
        return (d[1] * k, d[2] * k, d[3] * k)

    def peak_rate_deg_s(self) -> float:
        ts = np.linspace(0.0, 2 * self.stride_s, 2000)
        return max(math.degrees(math.sqrt(sum(c * c for c in self.body_rate(float(t))))) for t in ts)


@dataclass(frozen=True)
class Link:
    """One device's clock against the host and its delivery latency."""

    offset_ns: int
    drift_ppm: float
    latency_ms: float
    jitter_ms: float

    def device_time(self, true_ns: int) -> int:
        return round(true_ns * (1 + self.drift_ppm * 1e-6)) + self.offset_ns

    def receipt(self, true_ns: int, rng: np.random.Generator) -> int:
        return true_ns + round((self.latency_ms + rng.exponential(self.jitter_ms)) * 1e6)


IMU_LINK = Link(offset_ns=-3_141_592_653, drift_ppm=50.0, latency_ms=2.0, jitter_ms=1.0)
# Royale stamps frames near exposure; USB delivery of a processed frame takes longer.
CAMERA_LINK = Link(offset_ns=1_700_000_000_000_000_000, drift_ppm=-20.0, latency_ms=12.0, jitter_ms=4.0)


def sync_errors_deg(
    method: str, duration_s: float = 20.0, seed: int = 0, imu_rate_hz: float = 100.0,
    frame_rate_hz: float = 45.0, model: SwingModel | None = None, imu_max_age_ms: float = 50.0,
    camera_link: Link = CAMERA_LINK, imu_link: Link = IMU_LINK, calibrated: bool = True,
) -> tuple[np.ndarray, int]:
    """(errors in degrees of the paired frames, count of frames paired with nothing).

    `calibrated`: the synchroniser is told each link's fixed latency (slerp only uses it)."""
    model = model or SwingModel()
    rng = np.random.default_rng(seed)
    imu_noise = math.radians(0.05)
    events: list[tuple[int, int, object, int]] = []  # (host receipt, order, item, true exposure ns)
    start_ns = 1_000_000_000
    n_imu = int(duration_s * imu_rate_hz)
    for i in range(n_imu):
        t = start_ns + round(i * 1e9 / imu_rate_hz)
        q = model.quaternion(t / 1e9)
        noise = quat.from_rotation_vector(tuple(rng.normal(0.0, imu_noise, 3)))
        sample = ImuSample(imu_link.device_time(t), imu_link.receipt(t, rng), quat.multiply(q, noise),
                           None, model.body_rate(t / 1e9), i % 65536)
        events.append((sample.host_time_ns, 0, sample, t))
    n_frames = int(duration_s * frame_rate_hz)
    for i in range(n_frames):
        t = start_ns + 50_000_000 + round(i * 1e9 / frame_rate_hz)
        frame = DepthFrame(camera_link.device_time(t), camera_link.receipt(t, rng), _EMPTY_POINTS, _EMPTY_CONF, i)
        events.append((frame.host_time_ns, 1, frame, t))
    events.sort(key=lambda e: (e[0], e[1]))
    config = SyncConfig(
        method=method,  # type: ignore[arg-type]
        imu_max_age_ms=imu_max_age_ms,
        camera_latency_ms=camera_link.latency_ms if calibrated else 0.0,
        imu_latency_ms=imu_link.latency_ms if calibrated else 0.0,
    )
    sync = Synchroniser(config)
    errors: list[float] = []
    unpaired = 0
    warmup_ns = start_ns + 1_000_000_000  # let the clock estimates see a second of traffic
    true_times = {id(item): true_ns for _host, kind, item, true_ns in events if kind == 1}
    for frame, paired in paired_frames((item for _host, _kind, item, _t in events), sync):  # type: ignore[misc]
        true_ns = true_times[id(frame)]
        if true_ns < warmup_ns:
            continue
        if paired is None:
            unpaired += 1
            continue
        errors.append(math.degrees(quat.angle_between(paired.quaternion, model.quaternion(true_ns / 1e9))))
    return np.asarray(errors), unpaired


def walk_sync_errors_deg(
    method: str, scenario_name: str = "level_stairs_up_level_ramp_down", seed: int = 0,
    duration_s: float = 20.0, noise: bool = False, calibrated: bool = False,
) -> tuple[np.ndarray, int, float]:
    """The same measure on the walk simulator's gait and clocks, without rendering frames:
    (errors in degrees, frames paired with nothing, peak body rate deg/s). Truth is the IMU
    orientation at each frame's exposure without the IMU's attitude error; `noise` adds that
    error to what the IMU reports. `calibrated` tells the synchroniser the simulator's fastest
    receipts (camera 5 ms, IMU 1 ms)."""
    from efrs_service.simulation.gait import matrix_to_quaternion, rot_z
    from efrs_service.simulation.walk import WalkPlan, scenario

    plan = WalkPlan(scenario(scenario_name, np.random.default_rng(seed)), seed, duration_s=duration_s, noise=noise)
    truth_r = rot_z(np.radians(plan.heading_deg)) @ plan.trajectory.rotation_at(plan.frame_times) @ plan.mount.T
    truth = matrix_to_quaternion(truth_r)
    events: list[tuple[int, int, int]] = [(int(h), 0, j) for j, h in enumerate(plan.imu_host_ns)]
    events += [(int(h), 1, k) for k, h in enumerate(plan.frame_host_ns)]
    events.sort()
    config = SyncConfig(
        method=method,  # type: ignore[arg-type]
        camera_latency_ms=5.0 if calibrated else 0.0,
        imu_latency_ms=1.0 if calibrated else 0.0,
    )
    sync = Synchroniser(config)
    errors: list[float] = []
    unpaired = 0

    def items() -> Iterator[DepthFrame | ImuSample]:
        for _host, kind, index in events:
            if kind == 0:
                yield plan.imu_sample(index)
            else:
                t_ns = round(plan.frame_times[index] * 1e9)
                yield DepthFrame(plan.camera_epoch_ns + t_ns, int(plan.frame_host_ns[index]), _EMPTY_POINTS,
                                 _EMPTY_CONF, index)

    for frame, paired in paired_frames(items(), sync):
        index = frame.sequence
        if plan.frame_times[index] < 1.0:
            continue  # clock estimates warming up
        if paired is None:
            unpaired += 1
            continue
        errors.append(math.degrees(quat.angle_between(paired.quaternion, tuple(truth[index]))))
    gyro = np.degrees(np.linalg.norm(np.asarray(plan.imu_gyro), axis=1))
    return np.asarray(errors), unpaired, float(gyro.max())


def _result(name: str, errors: np.ndarray, extra: dict[str, float | str]) -> BenchResult:
    return BenchResult(name, "deg", float(np.median(errors)), float(np.percentile(errors, 99)), len(errors),
                       None, None, {"max_deg": round(float(errors.max()), 3), **extra})


def run(quick: bool) -> list[BenchResult]:
    duration = 10.0 if quick else 60.0
    model = SwingModel()
    peak = round(model.peak_rate_deg_s(), 1)
    results = []
    for cam_latency in (CAMERA_LINK.latency_ms, 30.0):
        link = Link(CAMERA_LINK.offset_ns, CAMERA_LINK.drift_ppm, cam_latency, CAMERA_LINK.jitter_ms)
        for method, calibrated, label in (
            ("latest", False, "latest_paper"),
            ("slerp", False, "slerp_uncalibrated"),
            ("slerp", True, "slerp_calibrated"),
        ):
            errors, unpaired = sync_errors_deg(method, duration_s=duration, model=model, camera_link=link,
                                               calibrated=calibrated)
            results.append(_result(f"sync.swing.{label}.cam{cam_latency:g}ms", errors,
                                   {"unpaired": unpaired, "peak_rate_deg_s": peak}))
    # Each seed draws a new phase of the IMU samples against the frames, which decides how
    # close the newest sample happens to be: pool several.
    seeds = range(2) if quick else range(8)
    walk_s = 15.0 if quick else 30.0
    for method, calibrated, noise, label in (
        ("latest", False, False, "latest_paper"),
        ("slerp", False, False, "slerp_uncalibrated"),
        ("slerp", True, False, "slerp_calibrated"),
        ("latest", False, True, "latest_paper.with_imu_error"),
        ("slerp", False, True, "slerp_uncalibrated.with_imu_error"),
    ):
        runs = [walk_sync_errors_deg(method, seed=seed, duration_s=walk_s, noise=noise, calibrated=calibrated)
                for seed in seeds]
        errors = np.concatenate([r[0] for r in runs])
        unpaired = sum(r[1] for r in runs)
        walk_peak = max(r[2] for r in runs)
        results.append(_result(f"sync.walk.{label}", errors,
                               {"unpaired": unpaired, "peak_rate_deg_s": round(walk_peak, 1)}))
    return results
