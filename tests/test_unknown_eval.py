"""`efrs evaluate --scenes`' arithmetic: the per-scene table, unknown on pure frames, and the lead
an unknown answer may cost, on hand-made sequences."""

from __future__ import annotations

import numpy as np

from efrs_service.evaluation.sequences import LabelledSequence, TransitionTruth
from efrs_service.evaluation.unknown_scenes import lead_lost, pure_unknown, scene_table
from efrs_service.perception.classes import Terrain

LEVEL, UP = int(Terrain.LEVEL_GROUND), int(Terrain.UP_STAIRS)


def sequence(online: list[int], unknown: list[bool], label: list[int], deadline_s: float) -> LabelledSequence:
    n = len(online)
    nan = np.full(n, np.nan)
    return LabelledSequence(
        "hand", "indoor", 10.0, np.arange(n) / 10.0, np.full((n, 5), 0.2, np.float32), np.asarray(online),
        np.asarray(label), np.ones(n, bool), nan, nan, nan, nan, nan, nan,
        transitions=[TransitionTruth(deadline_s, LEVEL, UP, deadline_s, "toe_off")], unknown=np.asarray(unknown),
    )  # fmt: skip


def test_scene_table_scores_blocked_frames_and_leaves_the_rest_aside() -> None:
    rows = [(0.8, "out_of_distribution", "up_stairs"), (0.6, None, "up_stairs"), (0.3, "no_floor", "level_ground"),
            (None, None, "level_ground"), (0.0, None, "level_ground")]  # fmt: skip
    [row] = scene_table([{"kind": "wall", "rows": rows}], 0.5)
    assert row["frames"] == 2 and row["unknown"] == 0.5
    assert row["entering_frames"] == 1 and row["entering_unknown"] == 1.0 and row["past_frames"] == 1
    assert row["reasons"] == {"out_of_distribution": 1} and row["answers"] == {"unknown": 1, "up_stairs": 1}


def test_unknown_on_pure_frames_and_the_lead_it_costs() -> None:
    online = [LEVEL] * 5 + [UP] * 15
    label = [LEVEL] * 10 + [UP] * 10
    held = sequence(online, [False] * 20, label, 1.5)
    assert pure_unknown([held]) == {"pure_frames": 20, "unknown": 0, "share": 0.0}
    assert lead_lost([held]) == []
    # Unknown on three frames after the switch: the published switch starts later, 0.3 s of lead lost.
    late = sequence(online, [False] * 5 + [True] * 3 + [False] * 12, label, 1.5)
    assert pure_unknown([late])["unknown"] == 3
    [lost] = lead_lost([late])
    assert lost["lead_s"] == 1.0 and lost["published_lead_s"] == 0.7
    # Unknown before the switch costs nothing.
    early = sequence(online, [False, True, True] + [False] * 17, label, 1.5)
    assert lead_lost([early]) == []
