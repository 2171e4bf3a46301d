"""Stage 5, slope of the road (eq. 4): least-squares line of the window's (x, z) points."""

from __future__ import annotations

import numpy as np


def slope_deg(points_xz: np.ndarray) -> float | None:
    """Angle of the fitted line in degrees, positive uphill; None when x does not vary."""
    if points_xz.shape[0] < 2:
        return None
    x = points_xz[:, 0].astype(np.float64)
    z = points_xz[:, 1].astype(np.float64)
    dx = x - x.mean()
    sxx = float(dx @ dx)
    if sxx < 1e-9:
        return None
    sxz = float(dx @ (z - z.mean()))
    return float(np.degrees(np.arctan(sxz / sxx)))
