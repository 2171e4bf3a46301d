"""Augmentations for what real data brings and the simulators may not: missing points, extra
noise, partial windows, and attitude (pitch / roll) errors of a few degrees.

Two levels, so each kind of data is disturbed where the disturbance really happens:
- side-view points (paper database): `augment_points`, then the pipeline's own window and image;
- sensor data (walks): `drop_pixels` on the depth frame and `tilt_imu` on the IMU samples, then
  the whole pipeline.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.sensing import quaternion as quat


@dataclass(frozen=True)
class AugmentParams:
    max_tilt_deg: float = 4.0  # pitch and roll error, uniform in +-this
    max_dropout: float = 0.5  # fraction of points removed at random
    hole_probability: float = 0.3  # chance of one missing stretch of the profile (dark or shiny patch)
    max_hole_m: float = 0.25
    max_extra_noise_m: float = 0.006  # Gaussian sigma added on top of the data's own noise
    partial_probability: float = 0.3  # chance the window is cut short (the far part not seen)
    min_partial_m: float = 0.4

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def augment_points(xz: np.ndarray, rng: np.random.Generator, params: AugmentParams) -> np.ndarray:
    """A disturbed copy of (N, 2) side-view points (ground frame, x ahead, z up)."""
    pts = np.asarray(xz, dtype=np.float64)
    if pts.shape[0] == 0:
        return pts.astype(np.float32)
    # A pitch error rotates the side view; a roll error tilts the slab sideways, which in the
    # side view mostly thickens the profile (points at +-y shift in z by y * sin(roll)).
    pitch = math.radians(rng.uniform(-params.max_tilt_deg, params.max_tilt_deg))
    roll = math.radians(rng.uniform(-params.max_tilt_deg, params.max_tilt_deg))
    c, s = math.cos(pitch), math.sin(pitch)
    x0 = pts[:, 0].min()
    x, z = pts[:, 0] - x0, pts[:, 1]
    pts = np.column_stack((x0 + c * x - s * z, s * x + c * z))
    pts[:, 1] += rng.uniform(-0.1, 0.1, pts.shape[0]) * math.sin(roll)
    pts += rng.normal(0.0, rng.uniform(0.0, params.max_extra_noise_m), pts.shape)
    keep = rng.random(pts.shape[0]) >= rng.uniform(0.0, params.max_dropout)
    if rng.random() < params.hole_probability:
        start = rng.uniform(pts[:, 0].min(), pts[:, 0].max())
        keep &= ~((pts[:, 0] >= start) & (pts[:, 0] < start + rng.uniform(0.05, params.max_hole_m)))
    if rng.random() < params.partial_probability:
        keep &= pts[:, 0] < pts[:, 0].min() + rng.uniform(params.min_partial_m, 1.0)
    out = pts[keep]
    # Never return nothing: an empty window is a different case (too few points), not a class.
    return (out if out.shape[0] >= 20 else pts).astype(np.float32)


def drop_pixels(frame: DepthFrame, rng: np.random.Generator, params: AugmentParams) -> DepthFrame:
    """The frame with a random share of pixels and one random block marked invalid."""
    confidence = frame.confidence.copy()
    confidence[rng.random(confidence.shape) < rng.uniform(0.0, params.max_dropout)] = 0
    if rng.random() < params.hole_probability:
        h, w = confidence.shape
        bh, bw = int(rng.integers(h // 10, h // 3)), int(rng.integers(w // 10, w // 3))
        r0, c0 = int(rng.integers(0, h - bh)), int(rng.integers(0, w - bw))
        confidence[r0 : r0 + bh, c0 : c0 + bw] = 0
    return dataclasses.replace(frame, confidence=confidence)


def tilt_imu(sample: ImuSample, east_deg: float, north_deg: float) -> ImuSample:
    """The sample with its attitude off by small rotations about the earth's east and north axes
    (for a walk heading east these are a roll and a pitch error; other headings mix the two)."""
    error = quat.multiply(
        quat.from_rotation_vector((math.radians(east_deg), 0.0, 0.0)),
        quat.from_rotation_vector((0.0, math.radians(north_deg), 0.0)),
    )
    return dataclasses.replace(sample, quaternion=quat.normalise(quat.multiply(error, sample.quaternion)))
