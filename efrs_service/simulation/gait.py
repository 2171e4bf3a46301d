"""Gait of the simulated wearer: walking distance, camera height and knee attitude over time.

Model (all parameters drawn per walk in `GaitParams.sample`):

- Speed and cadence (gait cycles per second) follow the terrain a little ahead of the foot with a
  first-order lag: level ground 1.0-1.3 m/s at 0.9-1.05 Hz; ramps a little slower the steeper they
  are; stairs at 0.75-0.9 Hz with one cycle = two treads. Speed ripples at twice the cadence.
- Pitch (camera optical axis below the horizon) = mean 30-35 deg + 27-31 deg * sin(gait phase)
  plus a small second harmonic: about 60 deg of swing per cycle as in the paper.
- Roll and yaw wobble of 2-4 deg at the cadence; yaw is relative to the walking direction.
- The camera rides 0.45-0.55 m (+-2 cm at twice the cadence) above the profile smoothed over about
  one tread, so it climbs stairs smoothly instead of jumping at each riser.

Angles follow the walk frame W (s forward, u left, z up): R_W_body = Rz(yaw) Ry(pitch) Rx(roll),
body x forward, y left, z up; the camera looks along body x with its right = -y and down = -z.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from efrs_service.perception.classes import Terrain
from efrs_service.simulation.terrain import TerrainProfile

# Columns = camera x (right), y (down), z (optical axis) in the body frame (x fwd, y left, z up).
BODY_FROM_CAMERA = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
GRID_DT_S = 0.005
_LAG_S = 0.6
_ANTICIPATION_M = 0.3


def rot_x(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_y(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_z(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def camera_rotation(pitch_deg, roll_deg, yaw_deg) -> np.ndarray:
    """R_W_cam for pitch (down positive), roll (right side down positive) and yaw (left positive)."""
    body = rot_z(np.radians(yaw_deg)) @ rot_y(np.radians(pitch_deg)) @ rot_x(np.radians(roll_deg))
    return body @ BODY_FROM_CAMERA


def matrix_to_quaternion(r: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z) with w >= 0."""
    r = np.asarray(r, dtype=float)
    m = [[r[..., i, j] for j in range(3)] for i in range(3)]
    diag = np.stack(
        [
            1 + m[0][0] + m[1][1] + m[2][2],
            1 + m[0][0] - m[1][1] - m[2][2],
            1 - m[0][0] + m[1][1] - m[2][2],
            1 - m[0][0] - m[1][1] + m[2][2],
        ],
        -1,
    )
    # Divide by the largest component to stay well conditioned (Shepperd's method).
    k = 0.5 * np.sqrt(np.maximum(diag, 1e-300))
    candidates = np.stack(
        [
            np.stack([k[..., 0], (m[2][1] - m[1][2]), (m[0][2] - m[2][0]), (m[1][0] - m[0][1])], -1),
            np.stack([(m[2][1] - m[1][2]), k[..., 1], (m[0][1] + m[1][0]), (m[0][2] + m[2][0])], -1),
            np.stack([(m[0][2] - m[2][0]), (m[0][1] + m[1][0]), k[..., 2], (m[1][2] + m[2][1])], -1),
            np.stack([(m[1][0] - m[0][1]), (m[0][2] + m[2][0]), (m[1][2] + m[2][1]), k[..., 3]], -1),
        ],
        -2,
    )
    for i in range(4):
        others = [j for j in range(4) if j != i]
        candidates[..., i, others] /= 4 * k[..., i : i + 1]
    q = np.take_along_axis(candidates, np.argmax(diag, axis=-1)[..., None, None], axis=-2)[..., 0, :]
    q = np.where(q[..., :1] < 0, -q, q)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


@dataclass(frozen=True)
class GaitParams:
    level_speed_mps: float = 1.15
    level_cadence_hz: float = 0.98
    stair_cadence_hz: float = 0.82
    pitch_mean_deg: float = 32.0
    pitch_amp_deg: float = 29.0
    pitch_h2_frac: float = 0.12
    pitch_h2_phase: float = 0.5
    roll_amp_deg: float = 3.0
    roll_phase: float = 1.0
    yaw_amp_deg: float = 3.0
    yaw_phase: float = 2.0
    height_m: float = 0.5
    height_amp_m: float = 0.02
    height_phase: float = 0.3
    lateral_m: float = 0.0
    sway_m: float = 0.02
    sway_phase: float = 1.5
    speed_ripple: float = 0.08
    phase0: float = 0.0

    @classmethod
    def sample(cls, rng: np.random.Generator) -> GaitParams:
        u = rng.uniform
        return cls(
            level_speed_mps=u(1.0, 1.3),
            level_cadence_hz=u(0.9, 1.05),
            stair_cadence_hz=u(0.75, 0.9),
            pitch_mean_deg=u(30.0, 35.0),
            pitch_amp_deg=u(27.0, 31.0),
            pitch_h2_frac=u(0.05, 0.15),
            pitch_h2_phase=u(0, 2 * np.pi),
            roll_amp_deg=u(2.0, 4.0),
            roll_phase=u(0, 2 * np.pi),
            yaw_amp_deg=u(2.0, 4.0),
            yaw_phase=u(0, 2 * np.pi),
            height_m=u(0.45, 0.55),
            height_amp_m=u(0.01, 0.03),
            height_phase=u(0, 2 * np.pi),
            lateral_m=u(-0.1, 0.1),
            sway_m=u(0.01, 0.03),
            sway_phase=u(0, 2 * np.pi),
            speed_ripple=u(0.04, 0.1),
            phase0=u(0.0, 1.0),
        )

    def to_dict(self) -> dict:
        return asdict(self)

    def targets(self, kind: Terrain, slope_deg: float | None, tread_m: float | None) -> tuple[float, float]:
        """(speed m/s, cadence Hz) the wearer settles to on this kind of terrain."""
        if kind.is_stairs:
            assert tread_m is not None
            return 2.0 * tread_m * self.stair_cadence_hz, self.stair_cadence_hz
        steep = abs(slope_deg or 0.0)
        return self.level_speed_mps * (1 - 0.015 * steep), self.level_cadence_hz * (1 - 0.008 * steep)


@dataclass
class Trajectory:
    """Walking distance and gait phase on a fine time grid; everything else follows from them."""

    params: GaitParams
    profile: TerrainProfile
    t: np.ndarray
    s: np.ndarray
    phase: np.ndarray  # gait cycles since the start (fractional)

    def distance_at(self, t: np.ndarray) -> np.ndarray:
        return np.interp(t, self.t, self.s)

    def time_at_distance(self, s: float) -> float | None:
        if s < self.s[0] or s > self.s[-1]:
            return None
        return float(np.interp(s, self.s, self.t))

    def angles_at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(pitch, roll, yaw) in degrees."""
        p = self.params
        w = 2 * np.pi * np.interp(t, self.t, self.phase)
        pitch = p.pitch_mean_deg + p.pitch_amp_deg * (np.sin(w) + p.pitch_h2_frac * np.sin(2 * w + p.pitch_h2_phase))
        roll = p.roll_amp_deg * np.sin(w + p.roll_phase)
        yaw = p.yaw_amp_deg * np.sin(w + p.yaw_phase) + 0.5 * np.sin(2 * np.pi * 0.07 * t)
        return pitch, roll, yaw

    def position_at(self, t: np.ndarray) -> np.ndarray:
        """(..., 3) camera centre in the walk frame."""
        p = self.params
        w = 2 * np.pi * np.interp(t, self.t, self.phase)
        s = self.distance_at(t)
        u = p.lateral_m + p.sway_m * np.sin(w + p.sway_phase)
        z = self.profile.smoothed_height(s) + p.height_m + p.height_amp_m * np.sin(2 * w + p.height_phase)
        return np.stack([s, u, z], axis=-1)

    def rotation_at(self, t: np.ndarray) -> np.ndarray:
        return camera_rotation(*self.angles_at(t))


def build_trajectory(
    profile: TerrainProfile, params: GaitParams, *, t_start: float, stop_s: float, stop_t: float, tail_s: float
) -> Trajectory:
    """Integrate the walk from t_start until it reaches stop_s or stop_t, plus tail_s seconds."""
    first = profile.segment_at(_ANTICIPATION_M)
    v, f = params.targets(first.kind, first.slope_deg, first.tread_m)
    t, s, phase = t_start, v * t_start, params.phase0 + f * t_start
    ts, ss, ps = [t], [s], [phase]
    stop_at: float | None = None
    limit = stop_t + tail_s + 1.0
    while t < limit:
        seg = profile.segment_at(s + _ANTICIPATION_M)
        v_target, f_target = params.targets(seg.kind, seg.slope_deg, seg.tread_m)
        v += (v_target - v) * GRID_DT_S / _LAG_S
        f += (f_target - f) * GRID_DT_S / _LAG_S
        s += v * (1 + params.speed_ripple * np.sin(4 * np.pi * phase)) * GRID_DT_S
        phase += f * GRID_DT_S
        t += GRID_DT_S
        ts.append(t)
        ss.append(s)
        ps.append(phase)
        if stop_at is None and (s >= stop_s or t >= stop_t):
            stop_at = t
            limit = t + tail_s
    return Trajectory(params, profile, np.array(ts), np.array(ss), np.array(ps))


GRAVITY_M_S2 = 9.81


def attitude_error(t: np.ndarray, amplitude_deg: float, rng: np.random.Generator) -> np.ndarray:
    """(..., 3, 3) slowly wandering rotation of at most `amplitude_deg` per axis, in the walk frame
    (so that the error does not depend on the heading of the walk)."""
    freq = rng.uniform(0.02, 0.2, size=3)
    phase = rng.uniform(0, 2 * np.pi, size=3)
    scale = rng.uniform(0.5, 1.0, size=3) * np.radians(amplitude_deg)
    ang = [scale[i] * np.sin(2 * np.pi * freq[i] * np.asarray(t, dtype=float) + phase[i]) for i in range(3)]
    return rot_z(ang[2]) @ rot_y(ang[1]) @ rot_x(ang[0])


def imu_motion(
    traj: Trajectory,
    t: np.ndarray,
    *,
    heading_deg: float,
    mount: np.ndarray,
    attitude_error_deg: float,
    gyro_sigma: float,
    accel_sigma: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What the IMU reports at times t (uniformly spaced): quaternions (w, x, y, z) sensor -> ENU,
    specific force (m/s^2) and rate of turn (rad/s), both in the sensor frame."""
    r_walk_imu = traj.rotation_at(t) @ mount.T
    error = attitude_error(t, attitude_error_deg, rng)
    r_enu_imu = rot_z(np.radians(heading_deg)) @ error @ r_walk_imu
    quaternions = matrix_to_quaternion(r_enu_imu)
    dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
    pos = traj.position_at(t)
    acc = np.gradient(np.gradient(pos, dt, axis=0), dt, axis=0) if len(t) >= 3 else np.zeros_like(pos)
    acc[:, 2] += GRAVITY_M_S2
    specific_force = np.einsum("nji,nj->ni", r_walk_imu, acc)
    rate = np.zeros_like(pos)
    if len(t) >= 2:
        step = np.einsum("nji,njk->nik", r_walk_imu[:-1], r_walk_imu[1:])
        skew = (step - np.swapaxes(step, 1, 2)) / 2
        rate[:-1] = np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], -1) / dt
        rate[-1] = rate[-2]
    specific_force += accel_sigma * rng.standard_normal(specific_force.shape)
    rate += gyro_sigma * rng.standard_normal(rate.shape)
    return quaternions, specific_force, rate
