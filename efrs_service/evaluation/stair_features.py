"""How often the stair features are given on stair frames, and how close (issue 12 part 5:
riser height in >= 95 % of pure stair frames, tread width in >= 80 %, errors no worse).

Width is refused where a tread's end is out of view and height where two treads are not in
view: the shares below count those refusals, the errors only what was given."""

from __future__ import annotations

from typing import Any

import numpy as np

from efrs_service.evaluation.sequences import LabelledSequence
from efrs_service.perception.classes import Terrain

TARGET_HEIGHT_GIVEN = 0.95
TARGET_WIDTH_GIVEN = 0.80
_STAIRS = (Terrain.UP_STAIRS.value, Terrain.DOWN_STAIRS.value)


def _errors(estimated: list[np.ndarray], true: list[np.ndarray]) -> dict[str, Any]:
    est, ref = np.concatenate(estimated), np.abs(np.concatenate(true))
    given = np.isfinite(est) & np.isfinite(ref) & (ref > 0)
    error = np.abs(np.abs(est[given]) - ref[given]) / ref[given]
    return {"given": float(given.mean()) if given.size else None,
            "error_median": float(np.median(error)) if error.size else None,
            "error_p90": float(np.percentile(error, 90)) if error.size else None}  # fmt: skip


def stair_features(sequences: list[LabelledSequence]) -> dict[str, Any] | None:
    """Over the pure stair frames of `sequences`: the share with a riser height and with a tread
    width, and their relative errors (median, p90); None without stair frames."""
    masks = [s.pure & np.isin(s.label, _STAIRS) for s in sequences]
    frames = int(sum(int(m.sum()) for m in masks))
    if not frames:
        return None
    height = _errors([s.est_height[m] for s, m in zip(sequences, masks, strict=True)],
                     [s.true_height[m] for s, m in zip(sequences, masks, strict=True)])  # fmt: skip
    width = _errors([s.est_width[m] for s, m in zip(sequences, masks, strict=True)],
                    [s.true_width[m] for s, m in zip(sequences, masks, strict=True)])  # fmt: skip
    return {"frames": frames, "height": height, "width": width}


def targets(name: str, features: dict[str, Any]) -> list[dict[str, Any]]:
    h, w = features["height"], features["width"]
    return [
        {"target": f"stair frames ({name}): riser height given in >= {TARGET_HEIGHT_GIVEN:.0%}",
         "value": f"{100 * (h['given'] or 0):.1f} % of {features['frames']} (error median "
                  f"{100 * (h['error_median'] or 0):.1f} %, p90 {100 * (h['error_p90'] or 0):.1f} %)",
         "passed": (h["given"] or 0) >= TARGET_HEIGHT_GIVEN},
        {"target": f"stair frames ({name}): tread width given in >= {TARGET_WIDTH_GIVEN:.0%}",
         "value": f"{100 * (w['given'] or 0):.1f} % (error median {100 * (w['error_median'] or 0):.1f} %, "
                  f"p90 {100 * (w['error_p90'] or 0):.1f} %)",
         "passed": (w["given"] or 0) >= TARGET_WIDTH_GIVEN},
    ]  # fmt: skip
