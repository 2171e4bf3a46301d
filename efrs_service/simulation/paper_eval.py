"""Feature errors on the paper database with the true class given (the paper's Section V.B test)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from efrs_service.perception.classes import Terrain
from efrs_service.perception.slope import slope_deg
from efrs_service.perception.stairs import estimate_stairs
from efrs_service.simulation.paper_db import PaperSample, sample_window


@dataclass
class FeatureErrors:
    """Percentage errors (|estimate - truth| / |truth| * 100) per feature and class."""

    errors: dict[str, list[float]] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)

    def add(self, key: str, estimate: float | None, truth: float) -> None:
        if estimate is None:
            self.failures[key] = self.failures.get(key, 0) + 1
            return
        self.errors.setdefault(key, []).append(abs(estimate - truth) / abs(truth) * 100.0)

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for key, values in sorted(self.errors.items()):
            v = np.asarray(values)
            out[key] = {
                "max_pct": float(v.max()),
                "median_pct": float(np.median(v)),
                "p90_pct": float(np.percentile(v, 90)),
                "count": len(values),
                "failures": self.failures.get(key, 0),
            }
        return out


def evaluate_paper_features(
    samples: Iterable[PaperSample], inlier_distance_m: float, min_line_points: int, window_m: float = 1.0
) -> FeatureErrors:
    result = FeatureErrors()
    for sample in samples:
        window = sample_window(sample, window_m)
        if sample.label in (Terrain.UP_RAMP, Terrain.DOWN_RAMP):
            result.add(f"slope_{sample.label.label}", slope_deg(window.points), sample.slope_deg)
        elif sample.label.is_stairs:
            stairs = estimate_stairs(window.points, inlier_distance_m, min_line_points, camera_at_origin=False)
            result.add(f"width_{sample.label.label}", None if stairs is None else stairs.width_m, sample.stair_width_m)
            result.add(f"height_{sample.label.label}", None if stairs is None else stairs.height_m, sample.stair_height_m)
    return result
