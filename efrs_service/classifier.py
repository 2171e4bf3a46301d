"""Classifiers: a binary window image in, five class probabilities out.

`GeometricStandInClassifier` is a STAND-IN until the trained CNN ships: hand-written rules on
the image's occupied pixels, good enough to exercise the pipeline end to end, not a product.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from efrs_service.classes import NUM_CLASSES, Terrain
from efrs_service.slope import slope_deg
from efrs_service.stairs import estimate_stairs, horizontal_lines

Classifier = Callable[[np.ndarray], np.ndarray]


class GeometricStandInClassifier:
    """Stand-in rules: two strong horizontal bands -> stairs, else the fitted slope decides."""

    def __init__(self, pixel_m: float, ramp_threshold_deg: float = 3.0, riser_min_m: float = 0.06) -> None:
        self.pixel_m = pixel_m
        self.ramp_threshold_deg = ramp_threshold_deg
        self.riser_min_m = riser_min_m

    def __call__(self, image: np.ndarray) -> np.ndarray:
        rows, cols = np.nonzero(image)
        probabilities = np.full(NUM_CLASSES, 0.02, dtype=np.float32)
        if rows.size < 10:
            probabilities[Terrain.LEVEL_GROUND] = 0.92
            return probabilities
        xz = np.column_stack((cols, rows)).astype(np.float64) * self.pixel_m
        band = 0.75 * self.pixel_m  # two pixel rows
        lines = horizontal_lines(xz, band, 3)
        # Stairs are mostly flat treads: a few horizontal bands hold most of the pixels, and
        # neighbouring bands are a riser apart. A ramp spreads its pixels over many bands.
        coverage = sum(line.inliers for line in lines) / rows.size
        stairs = estimate_stairs(xz, band, 10, min_riser_m=self.riser_min_m, min_tread_m=0.1)
        if coverage >= 0.5 and stairs is not None:
            near, far = sorted(stairs.lines, key=lambda line: line.x_max)
            label = Terrain.UP_STAIRS if far.z_median > near.z_median else Terrain.DOWN_STAIRS
        else:
            angle = slope_deg(xz) or 0.0
            if angle > self.ramp_threshold_deg:
                label = Terrain.UP_RAMP
            elif angle < -self.ramp_threshold_deg:
                label = Terrain.DOWN_RAMP
            else:
                label = Terrain.LEVEL_GROUND
        probabilities[label] = 0.92
        return probabilities
