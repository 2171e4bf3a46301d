"""Ray casting a pinhole pico flexx against a `TerrainProfile`, and the ToF error model.

Rendering happens in the walk frame W: s along the walking direction, u to the left, z up.
Because the terrain is extruded sideways, a ray meets the surface where its (s, z) projection
meets the 2D profile. Seen from the camera, the visible part of a height profile is where the
angle from straight down reaches a new maximum while sweeping outwards, so each ray finds its
piece by a binary search on that running maximum and is then intersected exactly: cost is
O(rays * log(vertices)), independent of how finely the ground is modelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from drivers.types import PICO_FLEXX_HEIGHT, PICO_FLEXX_WIDTH, DepthFrame
from efrs_service.simulation.obstacles import intersect_boxes
from efrs_service.simulation.terrain import TerrainProfile

MAX_RANGE_M = 4.0
_SWEEP_MARGIN_M = 0.3


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def pico_flexx(cls, fov_h_deg: float = 62.0, fov_v_deg: float = 45.0) -> Intrinsics:
        return cls.from_fov(PICO_FLEXX_WIDTH, PICO_FLEXX_HEIGHT, fov_h_deg, fov_v_deg)

    @classmethod
    def from_fov(cls, width: int, height: int, fov_h_deg: float, fov_v_deg: float) -> Intrinsics:
        """A pinhole camera of `width` x `height` pixels and this field of view, centred."""
        fx = (width / 2) / math.tan(math.radians(fov_h_deg) / 2)
        fy = (height / 2) / math.tan(math.radians(fov_v_deg) / 2)
        return cls(width, height, fx, fy, width / 2, height / 2)

    def ray_table(self) -> np.ndarray:
        """(H, W, 3) ray directions in the camera frame with z = 1 (read-only, cached)."""
        return _ray_table(self)


@lru_cache(maxsize=4)
def _ray_table(k: Intrinsics) -> np.ndarray:
    cols = (np.arange(k.width) + 0.5 - k.cx) / k.fx
    rows = (np.arange(k.height) + 0.5 - k.cy) / k.fy
    table = np.empty((k.height, k.width, 3))
    table[..., 0] = cols[None, :]
    table[..., 1] = rows[:, None]
    table[..., 2] = 1.0
    table.setflags(write=False)
    return table


PICO_FLEXX = Intrinsics.pico_flexx()


@dataclass(frozen=True)
class CameraPose:
    """Camera centre (s, u, z) in the walk frame and R_walk_cam (columns = camera axes in W)."""

    position: np.ndarray
    rotation: np.ndarray


@dataclass(frozen=True)
class NoiseModel:
    """Errors of the simulated ToF camera; `IDEAL` has none."""

    range_sigma_frac: float = 0.01  # sigma of the range error as a fraction of range
    range_sigma_floor_m: float = 0.001
    dropout_prob: float = 0.005  # random invalid pixels
    far_dropout_prob: float = 0.0  # extra dropout at max range, growing with range squared
    flying_prob: float = 0.5  # chance that a pixel on a depth edge is a mixed (flying) pixel
    edge_jump_rel: float = 0.05  # relative range jump between neighbours that makes an edge
    min_cos_incidence: float = 0.03  # grazing returns below this are too weak: invalid
    unevenness_m: float = 0.002  # amplitude of the bumps on level ground and ramps
    attitude_error_deg: float = 0.5  # amplitude of the IMU's slowly varying attitude error
    gyro_sigma_rad_s: float = 0.005
    accel_sigma_m_s2: float = 0.05

    @property
    def is_ideal(self) -> bool:
        return not (
            self.range_sigma_frac or self.range_sigma_floor_m or self.dropout_prob
            or self.far_dropout_prob or self.flying_prob or self.min_cos_incidence
        )

    def to_dict(self) -> dict:
        return dict(self.__dict__)


IDEAL = NoiseModel(0.0, 0.0, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 0.0, 0.0)
INDOOR = NoiseModel()
OUTDOOR = NoiseModel(
    range_sigma_frac=0.015, dropout_prob=0.02, far_dropout_prob=0.15, flying_prob=0.6, unevenness_m=0.005
)


@dataclass
class RayHits:
    """Noise-free result of casting every pixel's ray (flattened, row-major)."""

    t: np.ndarray  # ray parameter = depth z in the camera frame; inf where nothing is hit
    range_m: np.ndarray  # distance from the camera centre; inf where nothing is hit
    cos_incidence: np.ndarray
    points_walk: np.ndarray  # (N, 3) hit points in the walk frame (garbage where t is inf)
    directions_walk: np.ndarray  # (N, 3) ray directions in the walk frame (camera z = 1 scale)


def _sweep(dist: np.ndarray, height: np.ndarray, a: np.ndarray, dz: np.ndarray) -> tuple[np.ndarray, ...]:
    """Rays from the origin with horizontal part a >= 0 and vertical part dz against a polyline
    given by horizontal distance (non-decreasing from 0) and height relative to the camera."""
    theta_v = np.arctan2(dist, -height)
    record = np.maximum.accumulate(theta_v)
    idx = np.searchsorted(record, np.arctan2(a, -dz), side="left")
    hit = idx < len(record)
    idx = np.clip(idx, 1, len(record) - 1)
    a_s, a_z = dist[idx - 1], height[idx - 1]
    e_s, e_z = dist[idx] - a_s, height[idx] - a_z
    denom = a * e_z - dz * e_s
    ok = hit & (np.abs(denom) > 1e-15)
    t = np.full(a.shape, np.inf)
    t[ok] = (a_s[ok] * e_z[ok] - a_z[ok] * e_s[ok]) / denom[ok]
    t[~(t > 0)] = np.inf
    cos = np.abs(-e_z * a + e_s * dz) / np.maximum(np.hypot(e_s, e_z), 1e-15)
    return t, cos


def raycast(profile: TerrainProfile, pose: CameraPose, intrinsics: Intrinsics = PICO_FLEXX) -> RayHits:
    rays_cam = intrinsics.ray_table().reshape(-1, 3)
    norms = np.linalg.norm(rays_cam, axis=1)
    rot = np.asarray(pose.rotation, dtype=float)
    cs, cu, cz = (float(v) for v in pose.position)
    d = rays_cam @ rot.T
    ds, du, dz = d[:, 0], d[:, 1], d[:, 2]

    z_right = float(profile.height_at(cs, "right")[0])
    z_left = float(profile.height_at(cs, "left")[0])
    if cz <= max(z_left, z_right) + 0.01:
        raise ValueError(f"camera at s={cs:.3f} m, z={cz:.3f} m is not above the terrain (z={z_right:.3f} m)")
    reach = MAX_RANGE_M + _SWEEP_MARGIN_M
    t = np.full(len(d), np.inf)
    cos = np.zeros(len(d))

    fwd = ds >= 0
    i0 = int(np.searchsorted(profile.s, cs, side="right"))
    i1 = int(np.searchsorted(profile.s, cs + reach, side="right")) + 1
    dist = np.concatenate([[0.0], profile.s[i0:i1] - cs])
    height = np.concatenate([[z_right], profile.z[i0:i1]]) - cz
    t[fwd], cos[fwd] = _sweep(dist, height, ds[fwd], dz[fwd])

    back = ~fwd
    if back.any():
        j1 = int(np.searchsorted(profile.s, cs, side="left"))
        j0 = max(0, int(np.searchsorted(profile.s, cs - reach, side="left")) - 1)
        dist = np.concatenate([[0.0], cs - profile.s[j0:j1][::-1]])
        height = np.concatenate([[z_left], profile.z[j0:j1][::-1]]) - cz
        t[back], cos[back] = _sweep(dist, height, -ds[back], dz[back])

    left, right = profile.walls_m
    for wall_u, sign in ((left, 1.0), (right, -1.0)):
        if wall_u is None:
            continue
        towards = sign * du > 1e-12
        t_wall = np.full(len(d), np.inf)
        t_wall[towards] = (sign * wall_u - cu) / du[towards]
        closer = (t_wall > 0) & (t_wall < t)
        t[closer] = t_wall[closer]
        cos[closer] = np.abs(du[closer])
    if profile.obstacles:
        t_box, cos_box = intersect_boxes(np.array([cs, cu, cz]), d, profile.obstacles)
        closer = t_box < t
        t[closer] = t_box[closer]
        cos[closer] = cos_box[closer]
    cos = np.clip(cos / norms, 0.0, 1.0)
    with np.errstate(invalid="ignore"):
        points = pose.position[None, :] + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    return RayHits(t, t * norms, cos, points, d)


def _neighbour_extremes(r: np.ndarray, jump_rel: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel: is it on a depth edge, the range across the edge, and does it border no return."""
    h, w = r.shape
    padded = np.pad(r, 1, mode="edge")
    best_jump = np.zeros((h, w))
    other = r.copy()
    borders_void = np.zeros((h, w), dtype=bool)
    finite = np.isfinite(r)
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nb = padded[dy : dy + h, dx : dx + w]
        nb_finite = np.isfinite(nb)
        borders_void |= finite & ~nb_finite
        both = finite & nb_finite
        with np.errstate(invalid="ignore"):
            jump = np.where(both, np.abs(nb - r) / np.minimum(nb, r), 0.0)
        better = jump > best_jump
        best_jump[better] = jump[better]
        other[better] = nb[better]
    return best_jump > jump_rel, other, borders_void


def frame_from_hits(
    hits: RayHits,
    rng: np.random.Generator | None,
    noise: NoiseModel = INDOOR,
    *,
    intrinsics: Intrinsics = PICO_FLEXX,
    max_range_m: float = MAX_RANGE_M,
    device_time_ns: int = 0,
    host_time_ns: int = 0,
    sequence: int = 0,
) -> DepthFrame:
    h, w = intrinsics.height, intrinsics.width
    r = hits.range_m.reshape(h, w).copy()
    cos = hits.cos_incidence.reshape(h, w)
    noisy = not noise.is_ideal
    if noisy and rng is None:
        raise ValueError("a noisy render needs an rng (numpy Generator)")
    flying = np.zeros((h, w), dtype=bool)
    valid = np.isfinite(r)
    if noisy:
        assert rng is not None
        edge, other, borders_void = _neighbour_extremes(r, noise.edge_jump_rel)
        flying = edge & (rng.random((h, w)) < noise.flying_prob)
        mix = rng.random((h, w))
        r[flying] += mix[flying] * (other[flying] - r[flying])
        valid &= ~(borders_void & (rng.random((h, w)) < 0.5 * noise.flying_prob))
        finite_r = np.where(valid, r, 0.0)
        sigma = noise.range_sigma_frac * finite_r + noise.range_sigma_floor_m
        r = np.where(valid, r + sigma * rng.standard_normal((h, w)), np.inf)
        drop = noise.dropout_prob + noise.far_dropout_prob * (finite_r / max_range_m) ** 2
        valid &= rng.random((h, w)) >= drop
        valid &= cos >= noise.min_cos_incidence
    valid &= (r > 0) & (r <= max_range_m)
    rays = intrinsics.ray_table()
    scale = np.where(valid, r, 0.0) / np.linalg.norm(rays, axis=2)
    points = (rays * scale[..., None]).astype(np.float32)
    points[~valid] = 0.0
    amplitude = np.sqrt(cos) * (1.0 - np.where(valid, r, 0.0) / (2 * max_range_m))
    confidence = np.clip(np.rint(40 + 215 * amplitude), 1, 255)
    confidence[flying] = np.maximum(confidence[flying] // 2, 1)
    confidence = np.where(valid, confidence, 0).astype(np.uint8)
    return DepthFrame(int(device_time_ns), int(host_time_ns), points, confidence, int(sequence))


def render_frame(
    profile: TerrainProfile,
    camera_pose: CameraPose,
    rng: np.random.Generator | None,
    *,
    noise: NoiseModel = INDOOR,
    intrinsics: Intrinsics = PICO_FLEXX,
    max_range_m: float = MAX_RANGE_M,
    device_time_ns: int = 0,
    host_time_ns: int = 0,
    sequence: int = 0,
) -> DepthFrame:
    """One depth frame of `profile` from `camera_pose`; `noise=IDEAL` (rng may be None) is exact."""
    hits = raycast(profile, camera_pose, intrinsics)
    return frame_from_hits(
        hits,
        rng,
        noise,
        intrinsics=intrinsics,
        max_range_m=max_range_m,
        device_time_ns=device_time_ns,
        host_time_ns=host_time_ns,
        sequence=sequence,
    )
