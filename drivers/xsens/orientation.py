"""Orientation helpers: Xsens local-frame conversions and matrix/Euler -> quaternion (w, x, y, z).

Xsens orientation is q_LS: it rotates sensor-frame vectors into the local frame L. The service uses
L = ENU. With q_(NED<-ENU) = (0, √½, √½, 0) and q_(NWU<-ENU) = (√½, 0, 0, -√½) (protocol ref §5.4),
q_ENU_S = conj(q_(L<-ENU)) ⊗ q_L_S.
"""

from __future__ import annotations

import math

from drivers.quaternion import Quat, conjugate, multiply

_H = math.sqrt(0.5)
# q_(L<-ENU) for each local frame the device can report in.
LOCAL_FROM_ENU: dict[str, Quat] = {"ENU": (1.0, 0.0, 0.0, 0.0), "NED": (0.0, _H, _H, 0.0), "NWU": (_H, 0.0, 0.0, -_H)}


def normalize(q: tuple[float, ...]) -> Quat:
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if not n > 1e-9 or not math.isfinite(n):
        raise ValueError(f"quaternion {q} has no direction (norm {n})")
    return (q[0] / n, q[1] / n, q[2] / n, q[3] / n)


def to_enu(q: tuple[float, ...], frame: str) -> Quat:
    """q_L_S in local frame `frame` -> q_ENU_S, normalised."""
    q = normalize(q)
    if frame == "ENU":
        return q
    return multiply(conjugate(LOCAL_FROM_ENU[frame]), q)


def from_enu(q: Quat, frame: str) -> Quat:
    """q_ENU_S -> q_L_S in local frame `frame` (what a device set to that frame reports)."""
    return q if frame == "ENU" else multiply(LOCAL_FROM_ENU[frame], q)


def rotate(q: Quat, v: tuple[float, float, float]) -> tuple[float, float, float]:
    """q ⊗ v ⊗ q*: a vector in S expressed in L when q = q_LS."""
    _, x, y, z = multiply(multiply(q, (0.0, *v)), conjugate(q))
    return (x, y, z)


def matrix_from_quaternion(q: Quat) -> tuple[tuple[float, float, float], ...]:
    w, x, y, z = q
    return (
        (w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (w * y + x * z)),
        (2 * (w * z + x * y), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z),
    )


def quaternion_from_column_major(m: tuple[float, ...]) -> Quat:
    """RotationMatrix wire order a..i is column-major: a=R11, b=R21, c=R31, d=R12 ... i=R33."""
    r11, r21, r31, r12, r22, r32, r13, r23, r33 = m
    trace = r11 + r22 + r33
    # Shepperd: divide by the largest of the four candidates for numerical stability.
    if trace > 0:
        s = 2.0 * math.sqrt(trace + 1.0)
        q = (0.25 * s, (r32 - r23) / s, (r13 - r31) / s, (r21 - r12) / s)
    elif r11 > r22 and r11 > r33:
        s = 2.0 * math.sqrt(max(1.0 + r11 - r22 - r33, 1e-12))
        q = ((r32 - r23) / s, 0.25 * s, (r12 + r21) / s, (r13 + r31) / s)
    elif r22 > r33:
        s = 2.0 * math.sqrt(max(1.0 + r22 - r11 - r33, 1e-12))
        q = ((r13 - r31) / s, (r12 + r21) / s, 0.25 * s, (r23 + r32) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + r33 - r11 - r22, 1e-12))
        q = ((r21 - r12) / s, (r13 + r31) / s, (r23 + r32) / s, 0.25 * s)
    return normalize(q)


def column_major_from_quaternion(q: Quat) -> tuple[float, ...]:
    r = matrix_from_quaternion(q)
    return tuple(r[row][col] for col in range(3) for row in range(3))


def quaternion_from_euler_deg(roll: float, pitch: float, yaw: float) -> Quat:
    """Xsens Euler angles: aerospace Z-Y'-X'' sequence, R_LS = Rz(yaw)·Ry(pitch)·Rx(roll)."""
    hr, hp, hy = (math.radians(a) / 2.0 for a in (roll, pitch, yaw))
    qx = (math.cos(hr), math.sin(hr), 0.0, 0.0)
    qy = (math.cos(hp), 0.0, math.sin(hp), 0.0)
    qz = (math.cos(hy), 0.0, 0.0, math.sin(hy))
    return multiply(multiply(qz, qy), qx)


def euler_deg_from_quaternion(q: Quat) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (y * z + w * x), w * w - x * x - y * y + z * z)
    pitch = -math.asin(max(-1.0, min(1.0, 2 * (x * z - w * y))))
    yaw = math.atan2(2 * (x * y + w * z), w * w + x * x - y * y - z * z)
    return (math.degrees(roll), math.degrees(pitch), math.degrees(yaw))
