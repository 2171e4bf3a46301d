"""Accuracy, confusion, switch delay, lead time, spurious switches and feature errors.

Definitions (the paper leaves some implicit; these are ours, used everywhere in the report):
- Accuracy: share of valid frames whose class equals the truth; "pure" frames are those whose
  1 m window is >= 90 % one class (the targets are stated on those).
- Switch: for each change of the true class (a -> b) at frame k, the switch frame is the first
  frame j, from 1 s before k (not before the previous change), from which the output is b for
  `SETTLE_FRAMES` frames in a row (or until the next change). Switch delay = j - k; the delay a
  filter adds is its j minus the raw argmax's j for the same change.
- Lead time (Fig. 13): for each transition (the moment the foot reaches it), the first stable
  correct output is the first frame after the previous transition from which the filtered class
  is the new class without a break up to the transition moment; lead time = transition time
  minus that frame's time. Not the new class at the transition moment: missed (no lead time).
- First sight (a ceiling on lead time): for each transition, the time from the first frame after
  the previous transition in which the new class covers >= 10 % of the window's points in view
  (simulator truth) to the transition. No causal system fed these windows can hold the new class
  longer than that; below 0.6 s the view, not the classifier, limits the lead time.
- Label ceiling: the anticipating labels `efrs train` uses by default (the class of the next
  transition once it covers >= 20 % of a mixed window) fed to the HMM as if a classifier were sure
  of them (p = 0.999). What the filter makes of a perfect classifier of those labels.
- Spurious switch: a change of the output to a class that, within +-0.5 s, neither is the true
  class of any frame nor covers at least 10 % of any frame's window (when the truth gives the
  window's class shares). Switching early to the terrain coming into the window is the point of
  looking ahead; switching to a class nowhere near is the error.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from efrs_service.evaluation.sequences import LabelledSequence
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES, Terrain
from efrs_service.perception.filters import CausalMedianFilter, HmmForwardFilter, centred_median, run_filter
from efrs_service.training.dataset import DataRecipe

SETTLE_FRAMES = 5
SPURIOUS_WINDOW_S = 0.5
IN_VIEW_FRACTION = 0.1
EARLY_SEARCH_S = 1.0
# The true class itself run through the same measures: the ceiling a perfect classifier of the
# window majority would reach (its lead time is what the window's reach allows).
TRUTH = "truth (window majority)"
ANTICIPATE_SHARE = DataRecipe.anticipate_fraction  # the share `efrs train`'s default labels use
LABEL_CONFIDENCE = 0.999
LABELS = f"training labels ({ANTICIPATE_SHARE:.0%} ahead) through the hmm"


def confusion(truth: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """(5, 5) counts, rows = true class, columns = predicted."""
    m = np.zeros((NUM_CLASSES, NUM_CLASSES), dtype=np.int64)
    np.add.at(m, (np.asarray(truth, np.int64), np.asarray(predicted, np.int64)), 1)
    return m


def per_class_accuracy(m: np.ndarray) -> dict[str, float | None]:
    totals = m.sum(axis=1)
    return {name: (float(m[i, i] / totals[i]) if totals[i] else None) for i, name in enumerate(CLASS_NAMES)}


def accuracy(truth: np.ndarray, predicted: np.ndarray) -> float | None:
    return float(np.mean(truth == predicted)) if len(truth) else None


def pure_accuracy(rows: list[tuple[LabelledSequence, np.ndarray]]) -> dict[str, Any]:
    """Over the pure frames of (sequence, output) pairs: their count, the accuracy, per class, and
    the lowest class with its accuracy."""
    label = np.concatenate([s.label[s.pure] for s, _ in rows]) if rows else np.zeros(0, np.int64)
    out = np.concatenate([o[s.pure] for s, o in rows]) if rows else np.zeros(0, np.int64)
    per_class = {name: float(np.mean(out[label == c] == c)) for c, name in enumerate(CLASS_NAMES) if (label == c).any()}
    return {"pure_frames": len(label), "accuracy": float(np.mean(out == label)) if len(label) else None,
            "per_class": per_class,
            "lowest_class": min(per_class.items(), key=lambda kv: kv[1]) if per_class else None}  # fmt: skip


@dataclass(frozen=True)
class FilterSpec:
    name: str
    nominal_delay_frames: float
    online: bool


def filter_outputs(seq: LabelledSequence, hmm: HmmForwardFilter) -> dict[str, np.ndarray]:
    """Each compared filter's class sequence for one sequence (each from a fresh state)."""
    raw = seq.raw
    out = {"raw": raw}
    for w in (7, 11):
        out[f"median_causal_{w}"] = run_filter(CausalMedianFilter(w), seq.probabilities)
        out[f"median_centred_{w}"] = centred_median(raw.tolist(), w) if len(raw) else raw
    out[hmm.name] = run_filter(hmm, seq.probabilities, seq.window_far_m, seq.camera_pitch_deg)
    out[TRUTH] = seq.label
    out[LABELS] = run_filter(hmm, _sure_of(anticipating_labels(seq)), seq.window_far_m, seq.camera_pitch_deg)
    return out


def anticipating_labels(seq: LabelledSequence, share: float = ANTICIPATE_SHARE) -> np.ndarray:
    """The training label of each frame: in a window of two classes, the class of the next transition
    once it covers `share` of the window; else (and without class shares) the window's majority."""
    labels = seq.label.copy()
    fractions = seq.fractions
    if fractions is None or len(fractions) != len(labels) or not seq.transitions:
        return labels
    times = np.array([tr.time_s for tr in seq.transitions])
    ahead_index = np.searchsorted(times, seq.t_s, side="right")  # the next transition strictly after t
    has_next = ahead_index < len(times)
    ahead = np.array([tr.to_class for tr in seq.transitions] + [0])[ahead_index]
    share_ahead = np.nan_to_num(fractions[np.arange(len(labels)), ahead])
    take = has_next & ~seq.pure & (share_ahead >= share)
    labels[take] = ahead[take]
    return labels


def _sure_of(labels: np.ndarray) -> np.ndarray:
    probabilities = np.full((len(labels), NUM_CLASSES), (1.0 - LABEL_CONFIDENCE) / (NUM_CLASSES - 1), np.float32)
    probabilities[np.arange(len(labels)), labels] = LABEL_CONFIDENCE
    return probabilities


def forced_pure_errors(seq: LabelledSequence, lead_s: float) -> int:
    """Pure frames within `lead_s` before a transition whose class is not the new one: any output
    that holds every new class for `lead_s` gets these wrong, and no other pure frame need be."""
    count = 0
    for tr in seq.transitions:
        last = (seq.t_s > tr.time_s - lead_s) & (seq.t_s <= tr.time_s)
        count += int(np.sum(last & seq.pure & (seq.label != tr.to_class)))
    return count


def filter_specs(hmm: HmmForwardFilter) -> list[FilterSpec]:
    return [FilterSpec("raw", 0.0, True), FilterSpec("median_causal_7", 3.0, True),
            FilterSpec("median_causal_11", 5.0, True), FilterSpec("median_centred_7", 0.0, False),
            FilterSpec("median_centred_11", 0.0, False), FilterSpec(hmm.name, hmm.delay_frames, True),
            FilterSpec(TRUTH, 0.0, False), FilterSpec(LABELS, 0.0, False)]  # fmt: skip


def _changes(label: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.diff(label) != 0) + 1


def switch_frames(seq: LabelledSequence, output: np.ndarray) -> list[tuple[int, int | None]]:
    """(frame of the true change, switch frame or None) for every change of the true class."""
    label = seq.label
    changes = _changes(label)
    bounds = np.concatenate(([0], changes, [len(label)]))
    early = max(1, round(EARLY_SEARCH_S * (seq.fps or 25.0)))
    result = []
    for n, k in enumerate(changes):
        target = label[k]
        lo, hi = max(int(bounds[n]), int(k) - early), int(bounds[n + 2])
        found = None
        for j in range(lo, hi):
            end = min(j + SETTLE_FRAMES, hi)
            if np.all(output[j:end] == target):
                found = j
                break
        result.append((int(k), found))
    return result


@dataclass
class LeadTime:
    sequence: str
    time_s: float
    from_class: str
    to_class: str
    lead_s: float | None  # None: not detected by the transition moment

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def lead_times(seq: LabelledSequence, output: np.ndarray) -> list[LeadTime]:
    out = []
    previous = -np.inf
    for tr in seq.transitions:
        inside = np.flatnonzero((seq.t_s > previous) & (seq.t_s <= tr.time_s))
        lead = None
        if inside.size and output[inside[-1]] == tr.to_class:
            k = inside.size - 1
            while k > 0 and output[inside[k - 1]] == tr.to_class:
                k -= 1
            lead = float(tr.time_s - seq.t_s[inside[k]])
        out.append(LeadTime(seq.name, tr.time_s, CLASS_NAMES[tr.from_class], CLASS_NAMES[tr.to_class], lead))
        previous = tr.time_s
    return out


def first_sight_leads(seq: LabelledSequence) -> list[float | None]:
    """Per transition, its time minus the first frame since the previous one that shows the new
    class in view (see the module's definition); 0 where it never came into view before the
    transition, None where the truth has no visible shares."""
    visible = seq.visible_fractions
    if visible is None or len(visible) != len(seq.t_s) or not np.isfinite(visible).any():
        return [None] * len(seq.transitions)
    out: list[float | None] = []
    previous = -np.inf
    for tr in seq.transitions:
        inside = np.flatnonzero((seq.t_s > previous) & (seq.t_s <= tr.time_s))
        seen = inside[np.nan_to_num(visible[inside, tr.to_class]) >= IN_VIEW_FRACTION]
        out.append(float(tr.time_s - seq.t_s[seen[0]]) if seen.size else 0.0)
        previous = tr.time_s
    return out


def spurious_switches(seq: LabelledSequence, output: np.ndarray) -> list[float]:
    """Times of output changes to a class not in view within +-0.5 s (see the module's definition)."""
    times = []
    fractions = seq.fractions if seq.fractions is not None and len(seq.fractions) == len(seq.t_s) else None
    for j in _changes(output):
        near = np.abs(seq.t_s - seq.t_s[j]) <= SPURIOUS_WINDOW_S
        b = output[j]
        if b in set(seq.label[near].tolist()):
            continue
        if fractions is not None and np.nanmax(fractions[near, b], initial=0.0) >= IN_VIEW_FRACTION:
            continue
        times.append(float(seq.t_s[j]))
    return times


FEATURES = (
    ("slope_up_ramp", Terrain.UP_RAMP, "slope"),
    ("slope_down_ramp", Terrain.DOWN_RAMP, "slope"),
    ("width_up_stairs", Terrain.UP_STAIRS, "width"),
    ("height_up_stairs", Terrain.UP_STAIRS, "height"),
    ("width_down_stairs", Terrain.DOWN_STAIRS, "width"),
    ("height_down_stairs", Terrain.DOWN_STAIRS, "height"),
)


def feature_errors(seq: LabelledSequence) -> dict[str, dict[str, float | int | None]]:
    """Per feature: mean true value, mean / max percent error, over pure frames classified right."""
    out: dict[str, dict[str, float | int | None]] = {}
    for key, cls, feature in FEATURES:
        truth = getattr(seq, f"true_{feature}")
        est = getattr(seq, f"est_{feature}")
        rows = (seq.label == cls) & seq.pure & (seq.online == cls) & np.isfinite(truth) & (np.abs(truth) > 0)
        have = rows & np.isfinite(est)
        if feature != "slope":
            truth, est = np.abs(truth), np.abs(est)
        err = np.abs(est[have] - truth[have]) / np.abs(truth[have]) * 100.0
        out[key] = {
            "truth": float(np.mean(truth[rows])) if rows.any() else None,
            "mean_pct": float(err.mean()) if err.size else None,
            "max_pct": float(err.max()) if err.size else None,
            "frames": int(have.sum()),
            "missing": int((rows & ~np.isfinite(est)).sum()),
        }
    return out
