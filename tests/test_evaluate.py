"""Evaluation metrics on hand-made sequences, and `efrs evaluate` end to end on a short walk."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from efrs_service.cli import main
from efrs_service.evaluation import metrics as M
from efrs_service.evaluation.lead_bounds import forced_pure_errors
from efrs_service.evaluation.report import compare_filters
from efrs_service.evaluation.sequences import LabelledSequence, TransitionTruth
from efrs_service.perception.classes import NUM_CLASSES, Terrain
from efrs_service.perception.filters import HmmForwardFilter

FPS = 25.0
L, US, DS, UR, DR = (int(t) for t in Terrain)


def make_sequence(labels: list[int], predicted: list[int] | None = None, transitions=(), pure=None,
                  confidence: float = 0.99) -> LabelledSequence:
    n = len(labels)
    predicted = labels if predicted is None else predicted
    p = np.full((n, NUM_CLASSES), (1 - confidence) / (NUM_CLASSES - 1), np.float32)
    p[np.arange(n), predicted] = confidence
    return LabelledSequence(
        "hand", "indoor", FPS, np.arange(n) / FPS, p, np.asarray(predicted), np.asarray(labels),
        np.ones(n, bool) if pure is None else np.asarray(pure), *(np.full(n, np.nan) for _ in range(6)),
        [TransitionTruth(*t) if len(t) > 3 else TransitionTruth(*t, deadline_s=t[0]) for t in transitions],
        frames=n, online_filter="raw",
    )  # fmt: skip


def test_confusion_and_per_class_accuracy() -> None:
    m = M.confusion(np.array([0, 0, 1, 1, 3]), np.array([0, 1, 1, 1, 3]))
    assert m[0, 0] == 1 and m[0, 1] == 1 and m[1, 1] == 2 and m[3, 3] == 1 and m.sum() == 5
    acc = M.per_class_accuracy(m)
    assert acc["level_ground"] == 0.5 and acc["up_stairs"] == 1.0 and acc["down_stairs"] is None


def test_lead_time_is_from_first_stable_correct_output_to_the_deadline() -> None:
    # Truth switches at frame 50; the deadline is at frame 75 (3.0 s).
    labels = [L] * 50 + [US] * 50
    predicted = [L] * 40 + [US] * 3 + [L] * 2 + [US] * 55  # an early blip, then stable from frame 45
    seq = make_sequence(labels, predicted, transitions=[(75 / FPS, L, US)])
    (lead,) = M.lead_times(seq, seq.online)
    assert lead.lead_s == pytest.approx((75 - 45) / FPS)
    assert (lead.from_class, lead.to_class) == ("level_ground", "up_stairs")


def test_transition_missed_when_not_the_new_class_at_the_deadline() -> None:
    labels = [L] * 50 + [US] * 50
    predicted = [L] * 80 + [US] * 20
    seq = make_sequence(labels, predicted, transitions=[(75 / FPS, L, US)])
    assert M.lead_times(seq, seq.online)[0].lead_s is None


def test_switch_frames_and_spurious_switches() -> None:
    labels = [L] * 50 + [UR] * 50
    predicted = [L] * 20 + [DS] + [L] * 31 + [UR] * 48  # a spurious blip at 20, switch 2 frames late
    seq = make_sequence(labels, predicted)
    assert M.switch_frames(seq, seq.online) == [(50, 52)]
    assert M.spurious_switches(seq, seq.online) == [pytest.approx(20 / FPS)]
    # Switching to the new class a little early, while the truth changes nearby, is not spurious.
    early = make_sequence(labels, [L] * 45 + [UR] * 55)
    assert M.spurious_switches(early, early.online) == []
    assert M.switch_frames(early, early.online) == [(50, 45)]


def test_filter_comparison_rows() -> None:
    rng = np.random.default_rng(0)
    labels = [L] * 80 + [DR] * 80 + [L] * 80
    predicted = np.array(labels)
    noise = rng.random(len(labels)) < 0.05
    predicted[noise] = US
    seq = make_sequence(labels, predicted.tolist(), transitions=[(100 / FPS, L, DR), (180 / FPS, DR, L)])
    rows, details = compare_filters([seq], HmmForwardFilter())
    by = {r["filter"]: r for r in rows}
    assert set(by) >= {"raw", "median_causal_7", "median_causal_11", "median_centred_7", "median_centred_11",
                       "hmm_0.02_0.005", M.TRUTH}  # fmt: skip
    assert by[M.TRUTH]["accuracy_pure"] == 1.0 and by[M.TRUTH]["spurious_switches"] == 0
    assert by["raw"]["accuracy_pure"] == pytest.approx(1 - noise.mean())
    assert by["hmm_0.02_0.005"]["accuracy_pure"] > by["raw"]["accuracy_pure"]
    assert by["median_causal_7"]["added_delay_frames"] >= 2.5  # the causal median's (7 - 1) / 2 frames
    assert by["hmm_0.02_0.005"]["added_delay_frames"] <= 1.0
    assert by["raw"]["transitions"] == 2 and len(details["raw"]["lead_times"]) == 2


def test_feature_errors_only_count_frames_classified_right() -> None:
    seq = make_sequence([UR] * 10, [UR] * 5 + [L] * 5)
    seq.true_slope[:] = 10.0
    seq.est_slope[:] = 11.0
    seq.est_slope[5:] = 30.0  # wrong class: not counted
    row = M.feature_errors(seq)["slope_up_ramp"]
    assert row["frames"] == 5 and row["mean_pct"] == pytest.approx(10.0) and row["truth"] == pytest.approx(10.0)
    assert M.feature_errors(seq)["width_up_stairs"]["mean_pct"] is None


def test_evaluate_command_writes_report(tmp_path: Path, capsys) -> None:
    out = tmp_path / "eval"
    code = main(["evaluate", "--out", str(out), "--walks", "1", "--walk-duration", "8", "--workers", "1",
                 "--timelines", "1"])  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "paper database validation accuracy" in printed and "report:" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["paper_db"]["images"] == 2000 and summary["paper_db"]["accuracy"] == 1.0
    walks = summary["walks"]
    assert walks["valid_frames"] > 100 and walks["online_filter"].startswith("hmm")
    assert {r["filter"] for r in walks["filters"]} >= {"raw", "median_centred_7", walks["online_filter"]}
    for name in ("report.md", "confusion_paper_db.png", "confusion_walks_raw.png", "confusion_walks_filtered.png",
                 "filter_comparison.png", walks["timelines"][0]):
        assert (out / name).stat().st_size > 1000, name
    report = (out / "report.md").read_text()
    assert "## Targets" in report and "Tables III / IV" in report and "Lead time per transition" in report
    realistic = summary["realistic"]
    assert set(realistic["environments"]) == {"indoor", "outdoor"} and realistic["seeds"] == [100, 104]
    assert "Decision filters on the realistic classifier model" in report and "Report seeds 100-104" in report
    assert sum("realistic classifier" in t["target"] for t in summary["targets"]) == 4


def test_evaluate_command_bad_input(tmp_path: Path, capsys) -> None:
    assert main(["evaluate", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "o"), "--walks", "0",
                 "--no-paper"]) == 2  # fmt: skip
    assert "no such file" in capsys.readouterr().err
    assert main(["evaluate", "--out", str(tmp_path / "o"), "--walks", "0", "--no-paper"]) == 2
    assert "nothing to evaluate" in capsys.readouterr().err


def test_sequences_round_trip_through_npz(tmp_path: Path) -> None:
    from efrs_service.evaluation.sequences import load_sequences, save_sequences

    seq = make_sequence([L] * 5 + [US] * 5, transitions=[(0.3, L, US)])
    seq.true_width[5:] = 0.3
    (back,) = load_sequences(save_sequences([seq], tmp_path / "s.npz"))
    assert back.name == "hand" and back.fps == FPS and back.transitions == seq.transitions
    assert np.array_equal(back.label, seq.label) and np.allclose(back.probabilities, seq.probabilities)
    assert np.array_equal(back.true_width, seq.true_width, equal_nan=True)


def test_switching_to_terrain_coming_into_view_is_not_spurious() -> None:
    labels = [L] * 50 + [UR] * 50
    predicted = [L] * 30 + [UR] * 70  # 0.8 s before the window's majority changes
    seq = make_sequence(labels, predicted)
    assert M.spurious_switches(seq, seq.online) == [pytest.approx(30 / FPS)]
    fractions = np.zeros((100, NUM_CLASSES))
    fractions[:, L] = 1.0
    share = np.clip((np.arange(100) - 20) / 60, 0, 1)  # the ramp enters the window from frame 20
    fractions[:, UR], fractions[:, L] = share, 1 - share
    seq.fractions = fractions
    assert M.spurious_switches(seq, seq.online) == []
    # A switch to a class that is nowhere in view stays spurious.
    other = make_sequence(labels, [L] * 30 + [DS] * 5 + [L] * 15 + [UR] * 50)
    other.fractions = fractions
    assert M.spurious_switches(other, other.online) == [pytest.approx(30 / FPS)]


def test_first_sight_is_when_the_new_class_first_comes_into_view() -> None:
    labels = [L] * 50 + [US] * 50
    seq = make_sequence(labels, transitions=[(75 / FPS, L, US)])
    visible = np.zeros((100, NUM_CLASSES))
    visible[:, L] = 1.0
    visible[30:33, US] = 0.15  # a glimpse at frame 30, then out of view again
    visible[40:, US] = 0.6
    seq.visible_fractions = visible
    assert M.first_sight_leads(seq) == [pytest.approx((75 - 30) / FPS)]
    seq.visible_fractions = None
    assert M.first_sight_leads(seq) == [None]


def test_anticipating_labels_follow_the_training_labels() -> None:
    from efrs_service.training.dataset import DataRecipe

    assert DataRecipe().anticipate_fraction == M.ANTICIPATE_SHARE
    labels = [L] * 50 + [US] * 50
    pure = [True] * 30 + [False] * 40 + [True] * 30  # frames 30-69 hold both classes
    seq = make_sequence(labels, transitions=[(75 / FPS, L, US)], pure=pure)
    assert (M.anticipating_labels(seq) == seq.label).all()  # no class shares: the window majority
    fractions = np.zeros((100, NUM_CLASSES))
    share = np.clip((np.arange(100) - 30) / 40, 0, 1)  # the stairs fill the window from frame 30 to 70
    fractions[:, US], fractions[:, L] = share, 1 - share
    seq.fractions = fractions
    got = M.anticipating_labels(seq)
    first_ahead = int(np.flatnonzero(got == US)[0])
    assert first_ahead == 38  # share 8 / 40 = 0.2
    assert (got[:38] == L).all() and (got[38:] == US).all()
    # After the last transition there is no class ahead: the majority stays.
    seq.transitions = [TransitionTruth(0.5, DR, L)]
    assert (M.anticipating_labels(seq) == seq.label).all()


def test_forced_pure_errors_count_pure_old_frames_in_the_last_lead() -> None:
    labels = [L] * 50 + [US] * 50
    pure = np.ones(100, bool)
    pure[50:60] = False
    seq = make_sequence(labels, transitions=[(60.5 / FPS, L, US)], pure=pure)
    # A hold of 0.6 s starts at the last frame at or before 45.5 / FPS: frames 45-60, of which
    # 45-49 are pure level ground.
    assert forced_pure_errors(seq, 0.6) == 5
    seq.transitions = [TransitionTruth(75 / FPS, L, US, 75 / FPS)]
    assert forced_pure_errors(seq, 0.6) == 0


def test_filter_comparison_has_the_label_ceiling_row() -> None:
    labels = [L] * 60 + [UR] * 60
    seq = make_sequence(labels, [L] * 120, transitions=[(80 / FPS, L, UR)])  # a CNN that never sees the ramp
    rows, _ = compare_filters([seq], HmmForwardFilter())
    by = {r["filter"]: r for r in rows}
    assert by["raw"]["detected"] == 0
    assert by[M.LABELS]["detected"] == 1 and by[M.LABELS]["lead_at_target"] == 1
    assert by[M.LABELS]["online"] is False


def test_the_hmm_without_the_countdown_is_neither_hinted_nor_held() -> None:
    from efrs_service.config import load_config
    from efrs_service.perception.pipeline import build_hmm

    shipped = build_hmm(load_config().pipeline.filter)
    plain = M.without_countdown(shipped)
    assert plain is not None and plain.change_prior == 0.0 and plain.hold_frames == 0
    assert "_ahead_" not in plain.name and "_hold_" not in plain.name
    assert plain.switch_probability == shipped.switch_probability and plain.burst_start == shipped.burst_start
    assert M.without_countdown(plain) is None
    held_only = HmmForwardFilter(0.012, 0.002, hold_within_m=1.0, hold_within_s=2.0, hold_frames=24)
    assert M.without_countdown(held_only).name == "hmm_0.012_0.002"


def test_simulated_walks_refuse_a_window_their_truth_does_not_label(tmp_path: Path, capsys) -> None:
    # The simulator labels the paper's 1.0 m windows; a pipeline cropping 1.5 m would be scored,
    # and trained, against labels of a window it never sees.
    config = tmp_path / "config.yaml"
    config.write_text("pipeline:\n  geometry:\n    window_m: 1.5\n    pixel_m: 0.015\n")
    assert main(["--config", str(config), "evaluate", "--no-paper", "--walks", "1", "--out", str(tmp_path / "e")]) == 2
    err = capsys.readouterr().err
    assert "pipeline.geometry.window_m is 1.5 m, but the simulator labels its truth over windows of 1 m" in err
    assert not (tmp_path / "e").exists()
    assert main(["--config", str(config), "train", "--no-cache", "--out", str(tmp_path / "m.onnx")]) == 2
    assert "windows of 1 m" in capsys.readouterr().err
    assert not (tmp_path / "m.onnx").exists()


def test_a_recording_labelled_for_another_window_is_refused() -> None:
    from types import SimpleNamespace

    from efrs_service.config import PipelineConfig
    from efrs_service.evaluation.sequences import from_stream

    old = SimpleNamespace(path=Path("old.mcap"), truths=[{"t_s": 0.0, "window_start_s": 2.0, "window_end_s": 3.5}])
    with pytest.raises(ValueError, match=r"old\.mcap: its truth labels windows of 1\.5 m, but pipeline\.geometry\.window_m is 1 m"):
        from_stream(old, PipelineConfig(), pipeline=None)  # type: ignore[arg-type]
