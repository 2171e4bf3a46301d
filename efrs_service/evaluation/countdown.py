"""Issue 14's figures: how far and how soon the next terrain change is, against the simulator's truth.

- Distance error while the change is 0.3-1.5 m ahead; time-to-transition error from 1.5 s to
  0.3 s out. Both over frames whose change lies within the view's reach, and both with the
  share of those frames that carry a value at all.
- Silence: the share of pure frames with no change within reach that report no distance.

"Within reach": no farther than the farthest slab point of the last `REACH_S` seconds. A knee
camera's view swings with the gait, from half a metre to four, so a change seen at the far end
of one swing and tracked through the next is in view in any sense that matters to a controller;
a change the camera has not yet reached with any frame is not.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from efrs_service.evaluation.sequences import LabelledSequence
from efrs_service.perception.classes import CLASS_NAMES

REACH_S = 1.0
DISTANCE_RANGE_M = (0.3, 1.5)
TIME_RANGE_S = (0.3, 1.5)
TARGET_DISTANCE_MEDIAN_M, TARGET_DISTANCE_P90_M = 0.05, 0.10
TARGET_TIME_MEDIAN_S, TARGET_TIME_P90_S = 0.10, 0.15
TARGET_SILENT = 0.99


def reach(t_s: np.ndarray, view_end_m: np.ndarray, window_s: float = REACH_S) -> np.ndarray:
    """The farthest slab point of the last `window_s` seconds, per frame (NaN views count as 0)."""
    view = np.nan_to_num(view_end_m, nan=0.0)
    out = np.empty_like(view)
    start = 0
    for i, t in enumerate(t_s):
        while t_s[start] < t - window_s:
            start += 1
        out[i] = view[start : i + 1].max()
    return out


def _errors(values: list[np.ndarray], sds: list[np.ndarray] | None = None) -> dict[str, Any]:
    """|error| median and p90, the median signed error, and (with `sds`) the shares of errors
    within 1 and 2 of their own published sds (a calibrated sd: about 68 % and 95 %)."""
    e = np.abs(np.concatenate(values)) if values else np.zeros(0)
    if not e.size:
        return {"count": 0, "median": None, "p90": None, "bias": None, "within_1sd": None, "within_2sd": None}
    signed = np.concatenate(values)
    out = {"count": int(e.size), "median": float(np.median(e)), "p90": float(np.percentile(e, 90)),
           "bias": float(np.median(signed)), "within_1sd": None, "within_2sd": None}  # fmt: skip
    if sds is not None:
        sd = np.concatenate(sds)
        out["within_1sd"], out["within_2sd"] = float(np.mean(e <= sd)), float(np.mean(e <= 2 * sd))
    return out


def _label(value: float) -> str:
    return CLASS_NAMES[int(value)] if value >= 0 else "none"


def countdown_metrics(sequences: list[LabelledSequence]) -> dict[str, Any] | None:
    """The figures over `sequences` (None if none carries the countdown and its truth)."""
    # Recordings made before the simulator wrote the change's truth carry none: they are not scored.
    usable = [s for s in sequences if s.countdown is not None and s.change_truth is not None and len(s.t_s)
              and np.isfinite(s.change_truth[:, 3]).any()]  # fmt: skip
    if not usable:
        return None
    distance_errors: list[np.ndarray] = []
    time_errors: list[np.ndarray] = []
    distance_sds: list[np.ndarray] = []
    time_sds: list[np.ndarray] = []
    distance_frames = time_frames = class_right = silent = no_change = 0
    by_kind: dict[str, dict[str, list]] = {}
    for seq in usable:
        est, truth = seq.countdown, seq.change_truth
        assert est is not None and truth is not None
        true_m, true_to, true_s = truth[:, 0], truth[:, 1], truth[:, 2]
        within = np.isfinite(true_m) & (true_m <= reach(seq.t_s, truth[:, 3]))
        in_distance = within & (true_m >= DISTANCE_RANGE_M[0]) & (true_m <= DISTANCE_RANGE_M[1])
        reported = np.isfinite(est[:, 0])
        distance_frames += int(in_distance.sum())
        hit = in_distance & reported
        distance_errors.append(est[hit, 0] - true_m[hit])
        distance_sds.append(est[hit, 1])
        class_right += int((est[hit, 2] == true_to[hit]).sum())
        in_time = within & np.isfinite(true_s) & (true_s >= TIME_RANGE_S[0]) & (true_s <= TIME_RANGE_S[1])
        time_frames += int(in_time.sum())
        timed = in_time & np.isfinite(est[:, 3])
        time_errors.append(est[timed, 3] - true_s[timed])
        time_sds.append(est[timed, 4])
        quiet = seq.pure & ~within
        no_change += int(quiet.sum())
        silent += int((quiet & ~reported).sum())
        for i in np.flatnonzero(in_distance):
            kind = f"to {_label(true_to[i])}"
            row = by_kind.setdefault(kind, {"frames": [], "distance": [], "time": []})
            row["frames"].append(1)
            if reported[i]:
                row["distance"].append(est[i, 0] - true_m[i])
            if in_time[i] and np.isfinite(est[i, 3]):
                row["time"].append(est[i, 3] - true_s[i])
    distance = _errors(distance_errors, distance_sds)
    time = _errors(time_errors, time_sds)
    kinds = {
        kind: {"frames": len(row["frames"]), "distance_given": len(row["distance"]) / len(row["frames"]),
               "distance": _errors([np.asarray(row["distance"], float)]), "time": _errors([np.asarray(row["time"], float)])}
        for kind, row in sorted(by_kind.items())
    }  # fmt: skip
    return {
        "sequences": len(usable),
        "distance": {**distance, "frames": distance_frames,
                     "given": distance["count"] / distance_frames if distance_frames else None,
                     "class_right": class_right / distance["count"] if distance["count"] else None},
        "time": {**time, "frames": time_frames, "given": time["count"] / time_frames if time_frames else None},
        "silent": {"frames": no_change, "share": silent / no_change if no_change else None},
        "by_change": kinds,
    }  # fmt: skip


def with_changes(sequences: list[LabelledSequence], count: int) -> list[LabelledSequence]:
    """Up to `count` sequences whose truth has a change in the distance range, for the figure."""
    chosen = []
    for seq in sequences:
        if seq.change_truth is not None and len(seq.t_s) and np.nanmin(seq.change_truth[:, 0], initial=np.inf) < 1.5:
            chosen.append(seq)
        if len(chosen) == count:
            break
    return chosen


def targets(section: dict[str, Any], where: str) -> list[dict[str, Any]]:
    d, t, quiet = section["distance"], section["time"], section["silent"]

    def at_most(value: float | None, bound: float) -> bool:
        return value is not None and value <= bound

    return [
        {"target": f"countdown ({where}): distance error median <= {TARGET_DISTANCE_MEDIAN_M} m, 0.3-1.5 m ahead",
         "value": f"{d['median']:.3f} m" if d["median"] is not None else "none", "passed": at_most(d["median"], TARGET_DISTANCE_MEDIAN_M)},
        {"target": f"countdown ({where}): distance error p90 <= {TARGET_DISTANCE_P90_M} m",
         "value": f"{d['p90']:.3f} m" if d["p90"] is not None else "none", "passed": at_most(d["p90"], TARGET_DISTANCE_P90_M)},
        {"target": f"countdown ({where}): time error median <= {TARGET_TIME_MEDIAN_S} s, 1.5-0.3 s out",
         "value": f"{t['median']:.3f} s" if t["median"] is not None else "none", "passed": at_most(t["median"], TARGET_TIME_MEDIAN_S)},
        {"target": f"countdown ({where}): time error p90 <= {TARGET_TIME_P90_S} s",
         "value": f"{t['p90']:.3f} s" if t["p90"] is not None else "none", "passed": at_most(t["p90"], TARGET_TIME_P90_S)},
        {"target": f"countdown ({where}): no distance on pure frames with no change in reach >= {TARGET_SILENT:.0%}",
         "value": f"{quiet['share']:.2%}" if quiet["share"] is not None else "none", "passed": quiet["share"] is not None and quiet["share"] >= TARGET_SILENT},
    ]  # fmt: skip
