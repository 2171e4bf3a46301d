"""Stage 5, slope of the road (eq. 4): least-squares line of the window's (x, z) points.

Compiled (`_shape.line_slope`): two passes over the window's rows, where numpy's form (a float64
copy of the window, centred in place, two dot products) cost ~3x as much on a 10 000-point
window. Same sums in another order: equal to ~1e-12 degrees (tests/test_shape_compiled.py).
"""

from __future__ import annotations

import numpy as np

from efrs_service.perception._shape import line_slope


def slope_deg(points_xz: np.ndarray) -> float | None:
    """Angle of the fitted line in degrees, positive uphill; None when x does not vary."""
    return line_slope(points_xz[:, 0], points_xz[:, 1])
