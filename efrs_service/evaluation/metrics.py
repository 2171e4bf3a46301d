"""Accuracy, confusion, switch delay, lead time, spurious switches and feature errors.

Definitions (the paper leaves some implicit; these are ours, used everywhere in the report):
- Accuracy: share of valid frames whose class equals the truth; "pure" frames are those whose
  1 m window is >= 90 % one class (the targets are stated on those).
- Switch: for each change of the true class (a -> b) at frame k, the switch frame is the first
  frame j, from 1 s before k (not before the previous change), from which the output is b for
  `SETTLE_FRAMES` frames in a row (or until the next change). Switch delay = j - k; the delay a
  filter adds is its j minus the raw argmax's j for the same change.
- Deadline (paper Sec. V): the gait event by which the prosthesis must have switched, from the
  walk's truth (`simulation/gait_events.py`): the toe-off that starts the swing onto stairs or a
  ramp, the first heel contact on level ground after them. Transitions without one (a recording
  whose gait could not be recovered) are counted as unscored, not scored.
- Lead time (Fig. 13): the switch is the first frame after the previous transition's deadline
  from which the filtered class is the new class without a break up to this deadline; lead time
  = deadline minus the switch's time. Not the new class at the deadline: missed (no lead time).
- First sight (a ceiling on lead time): how long before the deadline the new class first covers
  >= 10 % of the window's points in view (simulator truth), searched from the previous deadline
  (holding the new class earlier would miss the previous transition); 0 if only at the deadline
  or never. No causal system fed these windows can hold the new class longer than that.
  Eligible transitions, on which the lead target is stated, are first in view >= 0.8 s before.
- Sight to switch: switch time minus first-sight time, for detected transitions: how long the
  classifier and filter take to commit once the terrain is in view (negative: committed earlier).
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

from efrs_service.evaluation.sequences import LabelledSequence, TransitionTruth
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES, Terrain
from efrs_service.perception.filters import CausalMedianFilter, HmmForwardFilter, centred_median, run_filter
from efrs_service.training.dataset import DataRecipe

SETTLE_FRAMES = 5
SPURIOUS_WINDOW_S = 0.5
IN_VIEW_FRACTION = 0.1
EARLY_SEARCH_S = 1.0
ELIGIBLE_SIGHT_S = 0.8  # in view this long before the deadline: the lead target applies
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


def without_countdown(hmm: HmmForwardFilter) -> HmmForwardFilter | None:
    """The same HMM not told of the changes the countdown tracks, so neither hinted nor held by
    them (None if it is not anyway)."""
    if not hmm.uses_countdown:
        return None
    return hmm.replaced(change_prior=0.0, hold_frames=0)


def filter_outputs(seq: LabelledSequence, hmm: HmmForwardFilter) -> dict[str, np.ndarray]:
    """Each compared filter's class sequence for one sequence (each from a fresh state)."""
    raw = seq.raw
    out = {"raw": raw}
    for w in (7, 11):
        out[f"median_causal_{w}"] = run_filter(CausalMedianFilter(w), seq.probabilities)
        out[f"median_centred_{w}"] = centred_median(raw.tolist(), w) if len(raw) else raw
    out[hmm.name] = run_filter(hmm, seq.probabilities, seq.window_far_m, seq.camera_pitch_deg, seq.countdown)
    if (plain := without_countdown(hmm)) is not None:
        out[plain.name] = run_filter(plain, seq.probabilities, seq.window_far_m, seq.camera_pitch_deg)
    out[TRUTH] = seq.label
    out[LABELS] = run_filter(hmm, _sure_of(anticipating_labels(seq)), seq.window_far_m, seq.camera_pitch_deg,
                             seq.countdown)  # fmt: skip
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


def filter_specs(hmm: HmmForwardFilter) -> list[FilterSpec]:
    plain = without_countdown(hmm)
    return [FilterSpec("raw", 0.0, True), FilterSpec("median_causal_7", 3.0, True),
            FilterSpec("median_causal_11", 5.0, True), FilterSpec("median_centred_7", 0.0, False),
            FilterSpec("median_centred_11", 0.0, False), FilterSpec(hmm.name, hmm.delay_frames, True),
            *([FilterSpec(plain.name, plain.delay_frames, True)] if plain is not None else []),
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


def round_s(value: float | None) -> float | None:
    return None if value is None else round(float(value), 3)


@dataclass
class LeadTime:
    """One transition scored against its deadline (times in s, rounded to the millisecond)."""

    sequence: str
    deadline_s: float
    from_class: str
    to_class: str
    lead_s: float | None  # None: missed (not the new class at the deadline)
    first_sight_s: float | None = None  # how long before the deadline first in view; None: unknown
    sight_to_switch_s: float | None = None
    deadline_event: str = ""

    @property
    def eligible(self) -> bool:
        return self.first_sight_s is not None and self.first_sight_s >= ELIGIBLE_SIGHT_S

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def _scored(seq: LabelledSequence) -> list[tuple[TransitionTruth, float]]:
    """(transition, the previous deadline) for the transitions that have a deadline."""
    out, previous = [], -np.inf
    for tr in seq.transitions:
        if tr.deadline_s is None:
            continue
        out.append((tr, previous))
        previous = tr.deadline_s
    return out


def unscored(seq: LabelledSequence) -> int:
    return sum(1 for tr in seq.transitions if tr.deadline_s is None)


def switch_time(seq: LabelledSequence, output: np.ndarray, to_class: int, after_s: float,
                deadline_s: float) -> float | None:  # fmt: skip
    """Time of the first frame after `after_s` from which the output is `to_class` without a break
    up to the deadline; None when it is not that class at the deadline."""
    inside = np.flatnonzero((seq.t_s > after_s) & (seq.t_s <= deadline_s))
    if not inside.size or output[inside[-1]] != to_class:
        return None
    other = np.flatnonzero(output[inside] != to_class)
    return float(seq.t_s[inside[other[-1] + 1 if other.size else 0]])


def first_sight(seq: LabelledSequence, to_class: int, after_s: float, deadline_s: float) -> float | None:
    """How long before the deadline `to_class` first came into view after `after_s` (module
    definition); 0 if not before the deadline, None where the truth has no visible shares."""
    visible = seq.visible_fractions
    if visible is None or len(visible) != len(seq.t_s) or not np.isfinite(visible).any():
        return None
    inside = np.flatnonzero((seq.t_s > after_s) & (seq.t_s <= deadline_s))
    seen = inside[np.nan_to_num(visible[inside, to_class]) >= IN_VIEW_FRACTION]
    return float(deadline_s - seq.t_s[seen[0]]) if seen.size else 0.0


def lead_times(seq: LabelledSequence, output: np.ndarray) -> list[LeadTime]:
    """Every transition with a deadline: lead, first sight and sight to switch (module definitions)."""
    out = []
    for tr, previous in _scored(seq):
        deadline_s = float(tr.deadline_s)  # type: ignore[arg-type]
        switch = switch_time(seq, output, tr.to_class, previous, deadline_s)
        sight = first_sight(seq, tr.to_class, previous, deadline_s)
        lead = None if switch is None else deadline_s - switch
        to_switch = None if switch is None or sight is None else switch - (deadline_s - sight)
        out.append(LeadTime(seq.name, round_s(deadline_s), CLASS_NAMES[tr.from_class], CLASS_NAMES[tr.to_class],
                            round_s(lead), round_s(sight), round_s(to_switch), tr.deadline_event))  # type: ignore[arg-type]
    return out


def first_sight_leads(seq: LabelledSequence) -> list[float | None]:
    """Per transition with a deadline: how long before it the new class first came into view."""
    return [first_sight(seq, tr.to_class, previous, float(tr.deadline_s))  # type: ignore[arg-type]
            for tr, previous in _scored(seq)]  # fmt: skip


def _median(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return round_s(float(np.median(known))) if known else None


def lead_by_kind(leads: list[LeadTime]) -> dict[str, dict[str, Any]]:
    """Per kind of transition (from -> to): count, missed, median first sight, lead and sight to switch."""
    kinds: dict[str, list[LeadTime]] = {}
    for x in leads:
        kinds.setdefault(f"{x.from_class} -> {x.to_class}", []).append(x)
    return {kind: {"transitions": len(rows), "missed": sum(1 for x in rows if x.lead_s is None),
                   "first_sight_median_s": _median([x.first_sight_s for x in rows]),
                   "lead_median_s": _median([x.lead_s for x in rows]),
                   "lead_min_s": min((x.lead_s for x in rows if x.lead_s is not None), default=None),
                   "sight_to_switch_median_s": _median([x.sight_to_switch_s for x in rows])}
            for kind, rows in sorted(kinds.items())}  # fmt: skip


def lead_summary(leads: list[LeadTime], target_s: float) -> dict[str, Any]:
    """The lead-time figures the targets are stated on, over scored transitions."""
    detected = [x.lead_s for x in leads if x.lead_s is not None]
    eligible = [x for x in leads if x.eligible]
    to_switch = [x.sight_to_switch_s for x in leads if x.sight_to_switch_s is not None]
    return {
        "transitions": len(leads), "detected": len(detected),
        "min_lead_s": min(detected) if detected else None,
        "median_lead_s": round_s(float(np.median(detected))) if detected else None,
        "mean_lead_s": round_s(float(np.mean(detected))) if detected else None,
        "lead_at_target": sum(1 for x in detected if x >= target_s),
        "eligible": len(eligible),
        "sight_unknown": sum(1 for x in leads if x.first_sight_s is None),
        "eligible_at_target": sum(1 for x in eligible if x.lead_s is not None and x.lead_s >= target_s),
        "sight_to_switch_p95_s": round_s(float(np.percentile(to_switch, 95))) if to_switch else None,
        "sight_to_switch_median_s": round_s(float(np.median(to_switch))) if to_switch else None,
    }  # fmt: skip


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
