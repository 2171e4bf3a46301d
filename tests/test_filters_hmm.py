"""The causal HMM decision filter: what it suppresses, how fast it follows, and its bad input."""

from __future__ import annotations

import numpy as np
import pytest

from efrs_service.config import FilterConfig, parse_config
from efrs_service.perception.classes import NUM_CLASSES, Terrain
from efrs_service.perception.filters import (
    SETTLE_EVIDENCE_FRAMES,
    CausalMedianFilter,
    HmmForwardFilter,
    RawArgmax,
    centred_median,
    run_filter,
)
from efrs_service.perception.pipeline import build_filter


def onehot(labels: list[int], confidence: float = 0.99) -> np.ndarray:
    p = np.full((len(labels), NUM_CLASSES), (1.0 - confidence) / (NUM_CLASSES - 1))
    p[np.arange(len(labels)), labels] = confidence
    return p


def test_isolated_confident_error_is_suppressed() -> None:
    labels = [0] * 30 + [3] + [0] * 30
    out = run_filter(HmmForwardFilter(), onehot(labels, 0.999))
    assert np.all(out == 0)
    # The paper's causal median also removes it, the raw argmax does not.
    assert np.all(run_filter(CausalMedianFilter(7), onehot(labels)) == 0)
    assert run_filter(RawArgmax(), onehot(labels))[30] == 3


def test_consistent_change_is_followed_within_one_frame() -> None:
    labels = [0] * 40 + [1] * 20
    out = run_filter(HmmForwardFilter(), onehot(labels))
    first = int(np.flatnonzero(out == 1)[0])
    assert first - 40 <= 1
    assert np.all(out[first:] == 1)
    # The causal median 7 needs 3 more frames; that is the delay the HMM removes.
    median_first = int(np.flatnonzero(run_filter(CausalMedianFilter(7), onehot(labels)) == 1)[0])
    assert median_first - 40 == 3


def test_uncertain_frames_do_not_flip_a_confident_history() -> None:
    p = onehot([2] * 30)
    wobble = np.full(NUM_CLASSES, 0.1)
    wobble[4] = 0.6  # a weak vote for another class, three times in a row
    seq = np.vstack([p, wobble, wobble, wobble, onehot([2] * 5)])
    # The floor sets how much doubt a history absorbs: 0.02 holds through three weak votes,
    # the default 0.005 (tuned on validation walks for speed) through one.
    assert np.all(run_filter(HmmForwardFilter(0.02, 0.02), seq) == 2)
    assert np.all(run_filter(HmmForwardFilter(), np.vstack([p, wobble, onehot([2] * 5)])) == 2)
    assert run_filter(RawArgmax(), seq)[30] == 4


def test_delay_frames_is_measured_from_the_parameters() -> None:
    assert HmmForwardFilter(0.02, 0.02).delay_frames == 1.0
    assert HmmForwardFilter(0.005, 0.1).delay_frames == 2.0
    assert HmmForwardFilter(0.05, 0.005).delay_frames == 0.0


def test_reset_forgets_the_history() -> None:
    f = HmmForwardFilter()
    for p in onehot([1] * 50):
        f.update(p)
    f.reset()
    assert f.belief is None
    assert f.update(onehot([3])[0]) == 3


def test_belief_is_a_distribution() -> None:
    f = HmmForwardFilter()
    rng = np.random.default_rng(0)
    for _ in range(200):
        f.update(rng.dirichlet(np.ones(NUM_CLASSES)))
        b = f.belief
        assert b is not None and b.shape == (NUM_CLASSES,)
        assert np.all(b >= 0) and b.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("bad", [np.zeros(4), np.array([np.nan, 0, 0, 0, 1.0]), np.ones((5, 1))])
def test_bad_probabilities_are_rejected(bad) -> None:
    with pytest.raises(ValueError, match="expected 5 finite class probabilities"):
        HmmForwardFilter().update(bad)


@pytest.mark.parametrize(("switch", "floor"), [(0.0, 0.02), (0.5, 0.02), (0.02, 0.0), (0.02, 1.5)])
def test_bad_parameters_are_rejected(switch, floor) -> None:
    with pytest.raises(ValueError, match="must lie in"):
        HmmForwardFilter(switch, floor)


def test_config_builds_the_hmm_by_default_and_checks_ranges() -> None:
    assert FilterConfig().kind == "hmm"
    f = build_filter(FilterConfig())
    assert isinstance(f, HmmForwardFilter) and (f.switch_probability, f.min_likelihood, f.burst_start) == (0.012, 0.002, 0.0005)
    custom = parse_config({"pipeline": {"filter": {"hmm_switch_probability": 0.05, "hmm_min_likelihood": 0.1}}})
    built = build_filter(custom.pipeline.filter)
    assert (built.switch_probability, built.min_likelihood) == (0.05, 0.1)
    from efrs_service.config import ConfigError

    with pytest.raises(ConfigError, match="hmm_switch_probability"):
        parse_config({"pipeline": {"filter": {"hmm_switch_probability": 0.7}}})
    with pytest.raises(ValueError, match="cannot run online"):
        build_filter(FilterConfig(kind="median_centred"))


def test_noisy_sequence_hmm_beats_raw_and_the_causal_median() -> None:
    rng = np.random.default_rng(3)
    truth = np.repeat([0, 1, 0, 3, 0, 2, 0, 4], 60)
    noisy = truth.copy()
    flips = rng.random(truth.size) < 0.08
    noisy[flips] = rng.integers(0, NUM_CLASSES, flips.sum())
    probs = onehot(noisy.tolist(), 0.9)
    hmm = run_filter(HmmForwardFilter(), probs)
    raw_acc = np.mean(noisy == truth)
    assert np.mean(hmm == truth) > raw_acc + 0.04
    causal = run_filter(CausalMedianFilter(7), probs)
    assert np.mean(hmm == truth) > np.mean(causal == truth)
    # Offline, the centred median has no delay at all; online the HMM pays about one frame per change.
    centred = centred_median(noisy.tolist(), 7)
    changes = np.count_nonzero(np.diff(truth))
    assert np.sum(hmm != truth) <= np.sum(centred != truth) + 2 * changes
    assert set(np.unique(hmm)) <= {int(t) for t in Terrain}


def test_windows_ending_at_the_feet_do_not_undo_a_change_seen_ahead() -> None:
    # The gait swings the camera down every cycle: its window then ends ~0.5 m ahead and shows
    # the terrain underfoot, while the change seen further ahead is still coming.
    far_look, near_look = 1.6, 0.5
    labels = [0] * 30 + [3] * 6 + [0] * 8 + [3] * 6
    reach = [far_look] * 36 + [near_look] * 8 + [far_look] * 6
    probs = onehot(labels, 0.999)
    plain = run_filter(HmmForwardFilter(0.02, 0.005), probs, np.array(reach))
    weighted = run_filter(HmmForwardFilter(0.02, 0.005, 0.8, 1.2), probs, np.array(reach))
    assert np.all(plain[37:44] == 0)  # every frame counts: the dip flips it back (after one frame)
    assert weighted[31] == 3 and np.all(weighted[31:] == 3)  # held through the dip


def test_evidence_weight_ramps_between_blind_and_full_reach() -> None:
    f = HmmForwardFilter(0.02, 0.005, 0.8, 1.2)
    assert f.evidence_weight(0.5) == 0.0
    assert f.evidence_weight(1.0) == pytest.approx(0.5)
    assert f.evidence_weight(2.0) == 1.0
    assert f.evidence_weight(None) == 1.0  # unknown reach: the frame counts fully
    assert HmmForwardFilter().evidence_weight(0.1) == 1.0  # weighting off by parameters
    # Once a belief has settled, a frame with no weight leaves it where the prior puts it.
    for _ in range(int(SETTLE_EVIDENCE_FRAMES)):
        f.update(onehot([2])[0], 2.0)
    before = f.belief
    f.update(onehot([4], 0.999)[0], 0.3)
    after = f.belief
    assert before is not None and after is not None
    assert int(np.argmax(after)) == 2 and after[4] < 0.05


def test_a_start_looking_at_the_feet_counts_its_evidence_until_a_belief_has_settled() -> None:
    """Issue 12: randomised walks that start with the knee swung down published level ground, the
    uniform start's argmax, for their first frames, and one frame's class through the swing."""
    hmm = HmmForwardFilter(0.02, 0.005, weighting="pitch", full_pitch_deg=40.0, blind_pitch_deg=55.0)
    ramp = np.array([0.01, 0.01, 0.01, 0.01, 0.96])
    assert hmm.update(ramp, None, 75.0) == 4  # not level ground: the frame counted
    hmm.reset()
    wrong_first = [hmm.update(np.array([0.01, 0.01, 0.01, 0.96, 0.01]), None, 45.0)]
    wrong_first += [hmm.update(ramp, None, 75.0) for _ in range(int(SETTLE_EVIDENCE_FRAMES) + 3)]
    assert wrong_first[0] == 3 and wrong_first[-1] == 4  # one frame's word is not held through the swing
    before = hmm.belief
    assert hmm.update(np.array([0.96, 0.01, 0.01, 0.01, 0.01]), None, 75.0) == 4  # settled: tempered again
    assert np.allclose(hmm.belief, before @ hmm._transition, atol=1e-9)


def test_unknown_reach_in_a_sequence_counts_fully() -> None:
    labels = [0] * 20 + [1] * 10
    reach = np.full(30, np.nan)
    out = run_filter(HmmForwardFilter(0.02, 0.005, 0.8, 1.2), onehot(labels), reach)
    assert out[-1] == 1


@pytest.mark.parametrize(("blind", "full"), [(-0.1, 1.0), (1.5, 1.0)])
def test_bad_reach_parameters_are_rejected(blind, full) -> None:
    with pytest.raises(ValueError, match="blind_reach_m"):
        HmmForwardFilter(0.02, 0.005, blind, full)
    from efrs_service.config import ConfigError

    if blind >= 0:
        with pytest.raises(ConfigError, match="hmm_blind_reach_m"):
            parse_config({"pipeline": {"filter": {"hmm_blind_reach_m": blind, "hmm_full_reach_m": full}}})


def test_the_pitch_weighting_mutes_frames_looking_at_the_feet_and_nothing_else() -> None:
    """Issue 12: the camera's pitch by the IMU says when it looks at the feet, whatever the terrain;
    the window's reach also ends short at the first riser of stairs underfoot."""
    hmm = HmmForwardFilter(0.02, 0.005, weighting="pitch", full_pitch_deg=45.0, blind_pitch_deg=60.0)
    assert hmm.name == "hmm_0.02_0.005_pitch_45_60"
    assert hmm.evidence_weight(0.3, 30.0) == 1.0  # a short window seen from a level camera counts fully
    assert hmm.evidence_weight(3.0, 60.0) == 0.0 and hmm.evidence_weight(3.0, 52.5) == pytest.approx(0.5)
    assert hmm.evidence_weight(0.3, None) == 1.0 and hmm.evidence_weight(0.3, float("nan")) == 1.0
    level, stairs = np.array([0.96, 0.01, 0.01, 0.01, 0.01]), np.array([0.01, 0.96, 0.01, 0.01, 0.01])
    for _ in range(30):
        hmm.update(level, 2.0, 30.0)
    before = hmm.belief
    for _ in range(10):  # looking at the feet: stairs there say nothing of the terrain ahead
        assert hmm.update(stairs, 0.4, 70.0) == 0
    assert np.allclose(hmm.belief, before @ np.linalg.matrix_power(hmm._transition, 10), atol=1e-9)
    # The same stairs seen with the camera level, even in a window that ends at a riser, switch it.
    assert [hmm.update(stairs, 0.4, 35.0) for _ in range(3)][-1] == 1
    reach = HmmForwardFilter(0.02, 0.005, 0.8, 1.2)
    assert reach.weighting == "reach" and reach.evidence_weight(0.4, 35.0) == 0.0


def test_bad_pitch_weighting_parameters_are_refused() -> None:
    with pytest.raises(ValueError, match="full_pitch_deg < blind_pitch_deg"):
        HmmForwardFilter(weighting="pitch", full_pitch_deg=60.0, blind_pitch_deg=45.0)
    with pytest.raises(ValueError, match="weighting must be"):
        HmmForwardFilter(weighting="gait")
    with pytest.raises(ValueError, match="needs full_reach_m"):
        HmmForwardFilter(weighting="reach")


def test_the_shipped_config_weights_by_pitch() -> None:
    from efrs_service.config import load_config
    from efrs_service.perception.pipeline import build_hmm

    hmm = build_hmm(load_config().pipeline.filter)
    assert hmm.weighting == "pitch" and (hmm.full_pitch_deg, hmm.blind_pitch_deg) == (40.0, 55.0)


def _weak_change(frames_before: int = 40, frames_after: int = 30, p_new: float = 0.6) -> np.ndarray:
    """Level ground held surely, then a CNN that says up stairs, but not surely."""
    before = onehot([0] * frames_before, 0.96)
    after = np.full((frames_after, 5), (1.0 - p_new) / 4)
    after[:, 1] = p_new
    after[:, 0] = (1.0 - p_new) / 4 + 0.05
    after /= after.sum(axis=1, keepdims=True)
    return np.vstack([before, after])


def _countdown(n: int, to_class: int, distance_m: float, from_frame: int = 0) -> np.ndarray:
    cd = np.full((n, 5), np.nan)
    cd[:, 2] = -1
    cd[from_frame:, 0], cd[from_frame:, 2] = distance_m, to_class
    return cd


def test_a_change_tracked_ahead_lets_weak_evidence_switch_sooner() -> None:
    probs = _weak_change()
    hinted = HmmForwardFilter(0.02, 0.005, change_prior=0.2, change_within_m=1.6)
    plain_out = run_filter(HmmForwardFilter(0.02, 0.005), probs)
    hinted_out = run_filter(hinted, probs, countdown=_countdown(len(probs), 1, 1.2, from_frame=30))
    first = lambda out: int(np.flatnonzero(out == 1)[0])  # noqa: E731
    # p = 0.6 against 0.15: the hint's prior of 0.2 needs two such frames, a belief of 0.99 four.
    assert first(hinted_out) == 41
    assert first(plain_out) == 43
    assert "ahead_0.2_1.6" in hinted.name


def test_the_hint_alone_never_switches_and_a_far_change_is_no_hint() -> None:
    hinted = HmmForwardFilter(0.02, 0.005, change_prior=0.45, change_within_m=1.6)
    sure_level = onehot([0] * 60, 0.96)
    assert np.all(run_filter(hinted, sure_level, countdown=_countdown(60, 1, 0.5)) == 0)
    probs = _weak_change()
    far = run_filter(hinted, probs, countdown=_countdown(len(probs), 1, 2.5))
    assert np.array_equal(far, run_filter(HmmForwardFilter(0.02, 0.005), probs))
    # A hint for the class it already believes in changes nothing either.
    same = run_filter(hinted, probs, countdown=_countdown(len(probs), 0, 0.5))
    assert np.array_equal(same, run_filter(HmmForwardFilter(0.02, 0.005), probs))


def test_the_hint_is_the_change_tracked_at_the_frame_before() -> None:
    from efrs_service.perception.filters import Coming, coming_changes

    cd = _countdown(4, 3, 1.0, from_frame=1)
    cd[3, 0] = np.nan
    assert coming_changes(cd, 4) == [None, None, Coming(3, 1.0), Coming(3, 1.0)]
    assert coming_changes(None, 3) == [None, None, None]
    assert coming_changes(np.zeros((2, 5)), 3) == [None, None, None]  # not this sequence's


@pytest.mark.parametrize(("prior", "within"), [(0.5, 1.0), (-0.1, 1.0), (0.2, -1.0)])
def test_a_hint_that_could_switch_alone_is_refused(prior: float, within: float) -> None:
    with pytest.raises(ValueError, match="change_prior"):
        HmmForwardFilter(change_prior=prior, change_within_m=within)


BURST = {"burst_start": 0.0005, "burst_continue": 0.5, "burst_likelihood": 0.8}


def test_after_a_burst_of_confident_errors_the_old_class_is_back_at_once() -> None:
    probs = np.vstack([onehot([0] * 50, 0.95), onehot([2] * 3, 0.98), onehot([0] * 10, 0.95)])
    bursty = run_filter(HmmForwardFilter(0.012, 0.002, **BURST), probs)
    plain = run_filter(HmmForwardFilter(0.012, 0.002), probs)
    assert bursty[53] == 0 and np.all(bursty[53:] == 0)  # the first frame after the run
    assert plain[53] == 2 and np.all(plain[54:] == 0)  # a chain of classes needs one more


def test_with_bursts_a_real_change_is_still_followed_within_a_frame_or_two() -> None:
    hmm = HmmForwardFilter(0.012, 0.002, **BURST)
    out = run_filter(hmm, np.vstack([onehot([0] * 50, 0.95), onehot([2] * 20, 0.98)]))
    assert out[51] == 2 and np.all(out[51:] == 2)
    assert hmm.delay_frames == 1.0
    assert hmm.belief.shape == (NUM_CLASSES,) and hmm.belief.sum() == pytest.approx(1.0)
    assert "burst_0.0005_0.5_0.8" in hmm.name


def test_the_hint_raises_a_class_over_both_its_modes() -> None:
    hinted = HmmForwardFilter(0.012, 0.002, **BURST, change_prior=0.2, change_within_m=1.6)
    probs = _weak_change()
    out = run_filter(hinted, probs, countdown=_countdown(len(probs), 1, 1.0, from_frame=30))
    plain = run_filter(HmmForwardFilter(0.012, 0.002, **BURST), probs)
    first = lambda o: int(np.flatnonzero(o == 1)[0])  # noqa: E731
    assert first(out) < first(plain)
    assert np.all(run_filter(hinted, onehot([0] * 60, 0.96), countdown=_countdown(60, 1, 0.5)) == 0)


@pytest.mark.parametrize("bad", [{"burst_start": 0.5}, {"burst_start": 0.01, "burst_continue": 1.0},
                                 {"burst_start": 0.01, "burst_likelihood": 0.0}])  # fmt: skip
def test_bad_burst_parameters_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError, match="burst"):
        HmmForwardFilter(**bad)


def test_a_replaced_hmm_keeps_every_other_parameter() -> None:
    hmm = HmmForwardFilter(0.012, 0.002, 0.8, 1.2, weighting="pitch", full_pitch_deg=40, blind_pitch_deg=55,
                           change_prior=0.2, change_within_m=1.6, **BURST)  # fmt: skip
    same = hmm.replaced()
    assert same.name == hmm.name and same is not hmm
    probs = np.vstack([onehot([0] * 20, 0.95), onehot([2] * 3, 0.98), onehot([1] * 10, 0.9)])
    pitch = np.linspace(20, 60, len(probs))
    assert np.array_equal(run_filter(same, probs, None, pitch), run_filter(hmm, probs, None, pitch))
    assert hmm.replaced(change_prior=0.0).name == "hmm_0.012_0.002_pitch_40_55_burst_0.0005_0.5_0.8"
    with pytest.raises(TypeError, match="not a parameter"):
        hmm.replaced(switch=0.1)


HOLD = {"hold_within_m": 1.0, "hold_within_s": 2.0, "hold_frames": 24}


def _swing(n_up: int = 6, n_down: int = 8) -> np.ndarray:
    """Level ground, the stairs seen ahead while the knee is up, then its swing down shows only level."""
    return np.vstack([onehot([0] * 40, 0.97), onehot([1] * n_up, 0.99), onehot([0] * n_down, 0.98),
                      onehot([1] * 10, 0.99)])  # fmt: skip


def _timed(countdown: np.ndarray, time_s: float) -> np.ndarray:
    countdown = countdown.copy()
    countdown[countdown[:, 2] >= 0, 3] = time_s
    return countdown


def test_the_class_tracked_ahead_is_held_through_the_knee_swing_down() -> None:
    probs = _swing()
    cd = _timed(_countdown(len(probs), 1, 0.8, from_frame=35), 1.0)
    held = run_filter(HmmForwardFilter(0.012, 0.002, **BURST, **HOLD), probs, countdown=cd)
    plain = run_filter(HmmForwardFilter(0.012, 0.002, **BURST), probs, countdown=cd)
    switched = int(np.flatnonzero(held == 1)[0])
    assert switched == int(np.flatnonzero(plain == 1)[0]) <= 41  # the hold does not switch: the CNN does
    assert np.all(held[switched:] == 1)
    assert np.any(plain[46:54] == 0)  # without it, the swing down switches back
    assert "hold_1_2_24" in HmmForwardFilter(**HOLD).name


@pytest.mark.parametrize(("distance_m", "time_s"), [(1.5, 1.0), (0.8, 3.0), (0.8, np.nan)])
def test_nothing_is_held_for_a_change_too_far_too_late_or_at_an_unknown_speed(distance_m: float, time_s: float) -> None:
    probs = _swing()
    cd = _timed(_countdown(len(probs), 1, distance_m, from_frame=35), time_s)
    held = run_filter(HmmForwardFilter(0.012, 0.002, **BURST, **HOLD), probs, countdown=cd)
    assert np.array_equal(held, run_filter(HmmForwardFilter(0.012, 0.002, **BURST), probs, countdown=cd))


def test_the_hold_ends_after_its_frames_and_only_holds_the_class_tracked() -> None:
    # The old terrain for good after the switch: the hold gives way once its frames are spent.
    probs = _swing(n_down=60)
    cd = _timed(_countdown(len(probs), 1, 0.8, from_frame=35), 1.0)
    out = run_filter(HmmForwardFilter(0.012, 0.002, **BURST, hold_within_m=1.0, hold_within_s=2.0, hold_frames=10),
                     probs, countdown=cd)  # fmt: skip
    switched = int(np.flatnonzero(out == 1)[0])
    assert np.all(out[switched:switched + 10] == 1) and np.all(out[switched + 12:100] == 0)
    # A change to another class than the output's holds nothing.
    other = _timed(_countdown(len(probs), 3, 0.8, from_frame=35), 1.0)
    hmm = HmmForwardFilter(0.012, 0.002, **BURST, **HOLD)
    assert np.array_equal(run_filter(hmm, probs, countdown=other),
                          run_filter(HmmForwardFilter(0.012, 0.002, **BURST), probs, countdown=other))  # fmt: skip


def test_the_countdown_time_reaches_the_filter_and_bad_hold_parameters_are_refused() -> None:
    from efrs_service.perception.filters import Coming, coming_changes

    cd = _timed(_countdown(3, 2, 0.7, from_frame=0), 0.9)
    assert coming_changes(cd, 3)[1:] == [Coming(2, 0.7, 0.9), Coming(2, 0.7, 0.9)]
    assert coming_changes(cd[:, :3], 3)[1] == Coming(2, 0.7, None)
    with pytest.raises(ValueError, match="hold"):
        HmmForwardFilter(hold_within_m=-1.0)
    assert HmmForwardFilter(0.012, 0.002, **HOLD).replaced().name.endswith("_hold_1_2_24")


def test_the_shipped_config_holds_the_class_tracked_ahead() -> None:
    from efrs_service.config import load_config
    from efrs_service.perception.pipeline import build_hmm

    hmm = build_hmm(load_config().pipeline.filter)
    assert (hmm.hold_within_m, hmm.hold_within_s, hmm.hold_frames) == (1.0, 2.0, 24)
    assert FilterConfig().hmm_hold_frames == 24


def test_the_first_class_after_a_reset_is_no_switch_and_is_not_held() -> None:
    # A walk that starts with the CNN unsure, the countdown already tracking a change to that class.
    probs = np.vstack([onehot([1] * 2, 0.6), onehot([0] * 20, 0.98)])
    cd = _timed(_countdown(len(probs), 1, 0.8), 1.0)
    hmm = HmmForwardFilter(0.012, 0.002, **BURST, **HOLD)
    out = run_filter(hmm, probs, countdown=cd)
    assert out[0] == 1 and np.all(out[4:] == 0)
    assert np.array_equal(out, run_filter(HmmForwardFilter(0.012, 0.002, **BURST), probs, countdown=cd))


def test_the_smoother_sees_what_comes_after_a_frame() -> None:
    """The offline bound of the realistic model's no-class-below target: forward-backward over the
    same chain. A short confident error inside a run is outvoted by the frames after it, which the
    online filter cannot see yet; a real change is placed where it happens, not frames later."""
    hmm = HmmForwardFilter(0.02, 0.005)
    blip = onehot([0] * 30 + [3] * 2 + [0] * 30, 0.96)
    assert np.all(hmm.smoothed(blip) == 0)
    online = run_filter(hmm, blip)
    assert np.any(online[30:33] == 3)  # the online filter follows it for a moment
    change = onehot([0] * 30 + [1] * 30, 0.9)
    smoothed, online = hmm.smoothed(change), run_filter(hmm, change)
    assert np.all(smoothed[:30] == 0) and np.all(smoothed[30:] == 1)
    assert int(np.flatnonzero(online == 1)[0]) > 30
    # On the last frame nothing comes after it: the smoother says what the forward filter says.
    bursty = HmmForwardFilter(0.012, 0.002, burst_start=0.0005)
    rng = np.random.default_rng(3)
    noisy = rng.dirichlet(np.ones(5) * 0.3, size=80)
    for end in (1, 17, 80):
        assert bursty.smoothed(noisy[:end])[-1] == run_filter(bursty, noisy[:end])[-1]
    with pytest.raises(ValueError, match=r"\(N, 5\)"):
        hmm.smoothed(np.ones((4, 3)))
