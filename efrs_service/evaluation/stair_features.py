"""How often the stair features are given on stair frames, and how close (issue 12 part 5:
riser height in >= 95 % of pure stair frames, tread width in >= 80 %, errors no worse).

Width is refused where a tread's end is out of view and height where two treads are not in
view: the shares below count those refusals, the errors only what was given. Two sets: what each
frame measured itself (`height`, `width`), and the flight's values (`flight_height`,
`flight_width`: the median of the flight's recent measurements, perception/flight.py), which is
what a controller steps by; the targets are counted on the latter where the sequences carry it."""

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
    def errors(estimated: str, true: str) -> dict[str, Any]:
        pairs = list(zip(sequences, masks, strict=True))
        return _errors([getattr(s, estimated)[m] for s, m in pairs], [getattr(s, true)[m] for s, m in pairs])

    out = {"frames": frames, "height": errors("est_height", "true_height"), "width": errors("est_width", "true_width")}
    if all(getattr(s, "est_flight_height", None) is not None for s in sequences):
        out["flight_height"] = errors("est_flight_height", "true_height")
        out["flight_width"] = errors("est_flight_width", "true_width")
    return out


def _given(values: dict[str, Any], frames: int | None = None) -> str:
    of = f" of {frames}" if frames is not None else ""
    return (f"{100 * (values['given'] or 0):.1f} %{of} (error median {100 * (values['error_median'] or 0):.1f} %, "
            f"p90 {100 * (values['error_p90'] or 0):.1f} %)")  # fmt: skip


def targets(name: str, features: dict[str, Any]) -> list[dict[str, Any]]:
    """The coverage targets on the flight's values where present (the frame's own beside them)."""
    rows = []
    for feature, label, target in (("height", "riser height", TARGET_HEIGHT_GIVEN),
                                   ("width", "tread width", TARGET_WIDTH_GIVEN)):  # fmt: skip
        frame, flight = features[feature], features.get(f"flight_{feature}")
        scored = flight if flight is not None else frame
        frames = features["frames"] if feature == "height" else None
        value = (f"flight: {_given(flight, frames)}; the frame's own: {_given(frame)}" if flight is not None
                 else _given(frame, frames))  # fmt: skip
        rows.append({"target": f"stair frames ({name}): {label} given in >= {target:.0%}", "value": value,
                     "passed": (scored["given"] or 0) >= target})  # fmt: skip
    return rows
