"""What any output at all must get wrong on pure frames to meet each lead-time target.

The lead targets and the pure-frame accuracy targets are scored on the same frames. To hold a new
class for L seconds before its deadline, an output must give that class on every frame of those
L seconds, and any of them that is a pure window of another class (the knee swung down and the
window shows only the old terrain) then counts as an error. Summed over the cheapest transitions
a target can be met with, that is a lower bound on the errors of any output, the simulator's
truth included: a measured ceiling on the pure-frame accuracy of an output meeting that target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from efrs_service.evaluation import metrics as M
from efrs_service.evaluation.sequences import LabelledSequence, TransitionTruth

SIGHT_TO_SWITCH_SHARE = 0.95  # the target is on the p95


def hold_cost(seq: LabelledSequence, tr: TransitionTruth, lead_s: float) -> int:
    """Pure frames of another class from the last frame at or before `deadline - lead_s` up to the
    deadline: what an output holding `tr.to_class` for `lead_s` must get wrong there."""
    deadline = float(tr.deadline_s)  # type: ignore[arg-type]
    before = np.flatnonzero(seq.t_s <= deadline - max(lead_s, 0.0) + 1e-9)
    start = seq.t_s[before[-1]] if before.size else -np.inf
    held = (seq.t_s >= start) & (seq.t_s <= deadline)
    return int(np.sum(held & seq.pure & (seq.label != tr.to_class)))


def forced_pure_errors(seq: LabelledSequence, lead_s: float) -> int:
    """Pure frames any output that holds every scored new class for `lead_s` before its deadline
    must get wrong (`hold_cost` summed over the transitions)."""
    return sum(hold_cost(seq, tr, lead_s) for tr, _ in M._scored(seq))


@dataclass(frozen=True)
class LeadBound:
    kind: str  # which target: "eligible_lead", "median_lead" or "sight_to_switch"
    target: str
    transitions_needed: int
    least_pure_errors: int
    pure_frames: int

    @property
    def accuracy_ceiling(self) -> float | None:
        return 1.0 - self.least_pure_errors / self.pure_frames if self.pure_frames else None

    def to_dict(self) -> dict:
        return {"kind": self.kind, "target": self.target, "transitions_needed": self.transitions_needed,
                "least_pure_errors": self.least_pure_errors, "pure_frames": self.pure_frames,
                "accuracy_ceiling": self.accuracy_ceiling}  # fmt: skip


def _cheapest(costs: list[int], needed: int) -> int:
    return int(sum(sorted(costs)[:needed]))


def lead_bounds(sequences: list[LabelledSequence], lead_s: float, median_lead_s: float,
                sight_to_switch_s: float) -> list[LeadBound]:  # fmt: skip
    """Per lead target: the least pure-frame errors of any output that meets it (module docstring).
    Eligible lead: every eligible transition held `lead_s`. Median lead: the cheapest half of all
    scored transitions held `median_lead_s`. Sight to switch: the cheapest 95 % of those with a
    known first sight held from `sight_to_switch_s` after it."""
    pure = int(sum(int(s.pure.sum()) for s in sequences))
    eligible, median, sight = [], [], []
    for seq in sequences:
        for tr, previous in M._scored(seq):
            seen = M.first_sight(seq, tr.to_class, previous, float(tr.deadline_s))  # type: ignore[arg-type]
            median.append(hold_cost(seq, tr, median_lead_s))
            if seen is None:
                continue
            sight.append(hold_cost(seq, tr, seen - sight_to_switch_s))
            if seen >= M.ELIGIBLE_SIGHT_S:
                eligible.append(hold_cost(seq, tr, lead_s))
    needed_median = (len(median) + 1) // 2
    needed_sight = math.ceil(SIGHT_TO_SWITCH_SHARE * len(sight))
    return [
        LeadBound("eligible_lead", f"lead >= {lead_s:g} s on every eligible transition", len(eligible), sum(eligible), pure),
        LeadBound("median_lead", f"median lead >= {median_lead_s:g} s", needed_median, _cheapest(median, needed_median), pure),
        LeadBound("sight_to_switch", f"first sight to switch, p95 <= {sight_to_switch_s:g} s", needed_sight,
                  _cheapest(sight, needed_sight), pure),
    ]  # fmt: skip
