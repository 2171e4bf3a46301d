"""Unit-quaternion helpers, (w, x, y, z) order as the Xsens MTi reports them.

Small and local on purpose: the pipeline needs normalise, slerp, composition and an angle,
nothing a full rotation library would add.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from drivers.quaternion import Quat, multiply
from drivers.quaternion import conjugate as conjugate  # re-exported: part of this module's API

_EPS = 1e-12


def normalise(q: Sequence[float]) -> Quat:
    """`q` scaled to unit length; a zero or non-finite quaternion is a ValueError."""
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n) or n < _EPS:
        raise ValueError(f"cannot normalise quaternion {tuple(q)!r}: zero or non-finite norm")
    return (w / n, x / n, y / n, z / n)


def dot(a: Sequence[float], b: Sequence[float]) -> float:
    return float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])


def same_hemisphere(q: Sequence[float], reference: Sequence[float]) -> Quat:
    """`q` or `-q`, whichever is nearer `reference`: both are the same rotation, and slerp
    between quaternions in opposite hemispheres takes the long way round."""
    if dot(q, reference) < 0.0:
        return (-q[0], -q[1], -q[2], -q[3])
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def slerp(a: Sequence[float], b: Sequence[float], t: float) -> Quat:
    """Spherical interpolation from `a` (t=0) to `b` (t=1); t outside [0, 1] extrapolates
    along the same great circle. Inputs need not be in the same hemisphere."""
    a = normalise(a)
    b = same_hemisphere(normalise(b), a)
    cos_theta = min(1.0, dot(a, b))
    theta = math.acos(cos_theta)
    if theta < 1e-6:
        # Nearly equal: the sin ratio is 0/0; linear blend is exact to first order.
        return normalise(tuple(ai + t * (bi - ai) for ai, bi in zip(a, b, strict=True)))
    s = math.sin(theta)
    wa = math.sin((1.0 - t) * theta) / s
    wb = math.sin(t * theta) / s
    return normalise(tuple(wa * ai + wb * bi for ai, bi in zip(a, b, strict=True)))


def from_rotation_vector(v: Sequence[float]) -> Quat:
    """Quaternion of a rotation by |v| radians about v."""
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if angle < _EPS:
        return (1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2])
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), v[0] * s, v[1] * s, v[2] * s)


def integrate_body_rate(q: Sequence[float], rate_rad_s: Sequence[float], dt_s: float) -> Quat:
    """`q` advanced by a constant body-frame angular rate for `dt_s` (negative: backwards)."""
    step = from_rotation_vector([r * dt_s for r in rate_rad_s])
    return normalise(multiply(q, step))


def angle_between(a: Sequence[float], b: Sequence[float]) -> float:
    """Rotation angle in radians taking `a` to `b` (0..pi)."""
    c = abs(dot(normalise(a), normalise(b)))
    return 2.0 * math.acos(min(1.0, c))


def to_matrix(q: Sequence[float]) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion (rotates sensor vectors into the earth frame)."""
    w, x, y, z = normalise(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
