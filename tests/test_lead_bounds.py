"""The ceiling of each lead target: pure frames any output meeting it must get wrong."""

from __future__ import annotations

import numpy as np
import pytest

from efrs_service.evaluation import metrics as M
from efrs_service.evaluation.lead_bounds import hold_cost, lead_bounds
from efrs_service.evaluation.sequences import LabelledSequence, TransitionTruth
from efrs_service.perception.classes import NUM_CLASSES, Terrain

FPS = 10.0
L, US = int(Terrain.LEVEL_GROUND), int(Terrain.UP_STAIRS)


def walk(labels: list[int], pure: list[bool], sight_frame: int, deadline_frame: int) -> LabelledSequence:
    """Level ground then up stairs; the stairs first in view (>= 10 % of the points) at `sight_frame`."""
    n = len(labels)
    visible = np.zeros((n, NUM_CLASSES))
    visible[:, L] = 1.0
    visible[sight_frame:, US] = 0.5
    p = np.full((n, NUM_CLASSES), 0.01, np.float32)
    p[np.arange(n), labels] = 0.96
    deadline = deadline_frame / FPS
    return LabelledSequence(
        "hand", "indoor", FPS, np.arange(n) / FPS, p, np.asarray(labels), np.asarray(labels), np.asarray(pure),
        *(np.full(n, np.nan) for _ in range(6)), [TransitionTruth(deadline, L, US, deadline)], frames=n,
        visible_fractions=visible,
    )  # fmt: skip


def test_hold_cost_counts_pure_old_class_frames_from_the_switch_to_the_deadline() -> None:
    labels = [L] * 30 + [US] * 10
    pure = [True] * 20 + [False] * 5 + [True] * 5 + [False] * 5 + [True] * 5  # knee down at 25-29
    seq = walk(labels, pure, sight_frame=10, deadline_frame=32)
    tr = seq.transitions[0]
    # Held 0.6 s: frames 26-32; 26-29 are pure level ground.
    assert hold_cost(seq, tr, 0.6) == 4
    # Held 1.5 s: frames 17-32, so 17-19 and all of 25-29.
    assert hold_cost(seq, tr, 1.5) == 3 + 5
    # Held for no time: only the deadline frame, which shows the stairs.
    assert hold_cost(seq, tr, 0.0) == 0


def test_bounds_are_ceilings_on_pure_accuracy_that_an_output_meeting_them_attains() -> None:
    labels = [L] * 30 + [US] * 10
    pure = [True] * 20 + [False] * 5 + [True] * 5 + [False] * 5 + [True] * 5
    seq = walk(labels, pure, sight_frame=10, deadline_frame=32)
    eligible, median, sight = lead_bounds([seq], 0.6, 1.0, 0.2)
    assert (eligible.least_pure_errors, median.least_pure_errors) == (4, 5)
    # From 0.2 s after first sight (frame 12) to the deadline: 12-19 and 25-29 are pure level ground.
    assert sight.least_pure_errors == 8 + 5
    assert sight.accuracy_ceiling == pytest.approx(1 - 13 / sum(pure))
    # The output that holds the stairs from frame 12 meets every lead target and scores exactly that.
    output = np.array(labels)
    output[12:] = US
    (lead,) = M.lead_times(seq, output)
    assert lead.lead_s == pytest.approx(2.0) and lead.sight_to_switch_s == pytest.approx(0.2)
    correct = (output == seq.label)[seq.pure].mean()
    assert correct == pytest.approx(sight.accuracy_ceiling)


def test_the_cheapest_transitions_carry_the_median_and_p95_bounds() -> None:
    # One walk whose old class is in view up to the deadline, one where the window is mixed throughout.
    costly = walk([L] * 30 + [US] * 10, [True] * 40, sight_frame=10, deadline_frame=32)
    free = walk([L] * 30 + [US] * 10, [True] * 10 + [False] * 30, sight_frame=10, deadline_frame=32)
    _, median, sight = lead_bounds([costly, free, free], 0.6, 1.0, 0.2)
    assert median.transitions_needed == 2 and median.least_pure_errors == 0
    assert sight.transitions_needed == 3 and sight.least_pure_errors == 30 - 12
    assert lead_bounds([costly], 0.6, 1.0, 0.2)[0].least_pure_errors == 30 - 26


def test_the_report_puts_each_ceiling_beside_its_own_target() -> None:
    from efrs_service.evaluation.report import _lead_targets

    seq = walk([L] * 30 + [US] * 10, [True] * 40, sight_frame=10, deadline_frame=32)
    bounds = [b.to_dict() for b in lead_bounds([seq], 0.6, 1.0, 0.2)]
    assert [b["kind"] for b in bounds] == ["eligible_lead", "median_lead", "sight_to_switch"]
    online = {"transitions": 1, "detected": 1, "eligible": 1, "eligible_at_target": 0, "min_lead_s": 0.1,
              "median_lead_s": 0.1, "sight_to_switch_p95_s": 2.0, "sight_to_switch_median_s": 2.0}  # fmt: skip
    # Listed in another order, each still lands on its own target.
    rows = _lead_targets(online, [], bounds[::-1])
    sight = next(r for r in rows if r["target"].startswith("first sight"))
    eligible = next(r for r in rows if r["target"].startswith("lead >="))
    ceiling = f"{100 * bounds[2]['accuracy_ceiling']:.2f} %"
    assert sight["value"].endswith(f"pure frames <= {ceiling}") and ceiling not in eligible["value"]
    assert all("any output" not in r["value"] for r in _lead_targets(online, [], []))
