"""Stage 5, slope of the road (eq. 4): least-squares line of the window's (x, z) points."""

from __future__ import annotations

import math

import numpy as np


def slope_deg(points_xz: np.ndarray) -> float | None:
    """Angle of the fitted line in degrees, positive uphill; None when x does not vary."""
    n = points_xz.shape[0]
    if n < 2:
        return None
    # One float64 copy with x and z as contiguous rows; centred in place, then two dot products.
    xz = np.array(points_xz.T, dtype=np.float64, order="C")
    x, z = xz[0], xz[1]
    x -= x.sum() / n
    sxx = float(x @ x)
    if sxx < 1e-9:
        return None
    z -= z.sum() / n
    return math.degrees(math.atan(float(x @ z) / sxx))
