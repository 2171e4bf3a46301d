"""Stair feature coverage in `efrs evaluate`: refusals count against the share given, and the
errors are of what was given."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from efrs_service.evaluation.stair_features import stair_features, targets
from efrs_service.perception.classes import Terrain

NAN = float("nan")


def sequence(labels, pure, est_h, true_h, est_w, true_w) -> SimpleNamespace:
    return SimpleNamespace(label=np.array(labels), pure=np.array(pure), est_height=np.array(est_h, dtype=float),
                           true_height=np.array(true_h, dtype=float), est_width=np.array(est_w, dtype=float),
                           true_width=np.array(true_w, dtype=float))  # fmt: skip


def test_coverage_counts_refusals_and_errors_only_what_was_given() -> None:
    up, down, level = Terrain.UP_STAIRS.value, Terrain.DOWN_STAIRS.value, Terrain.LEVEL_GROUND.value
    seq = sequence(
        [up, up, down, down, level, up],
        [True, True, True, True, True, False],  # the last frame's window is not one class: not counted
        [0.17, NAN, -0.16, 0.20, NAN, 0.5],  # down stairs may carry a signed height
        [0.17, 0.17, -0.16, -0.16, NAN, 0.17],
        [0.30, NAN, NAN, 0.27, NAN, 1.0],
        [0.30, 0.30, 0.30, 0.30, NAN, 0.30],
    )
    features = stair_features([seq])
    assert features["frames"] == 4
    assert features["height"]["given"] == pytest.approx(0.75)
    assert features["width"]["given"] == pytest.approx(0.5)
    assert features["height"]["error_median"] == pytest.approx(0.0)
    assert features["width"]["error_p90"] == pytest.approx(0.09, abs=0.001)
    rows = targets("walks", features)
    assert [r["passed"] for r in rows] == [False, False]
    assert "75.0 % of 4" in rows[0]["value"]


def test_no_stair_frames_is_no_section() -> None:
    seq = sequence([Terrain.LEVEL_GROUND.value], [True], [NAN], [NAN], [NAN], [NAN])
    assert stair_features([seq]) is None
