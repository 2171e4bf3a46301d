"""Gait events of the walk simulator, the deadlines they set, and lead time measured to them."""

from __future__ import annotations

import itertools
import logging

import numpy as np
import pytest

from efrs_service.evaluation import metrics as M
from efrs_service.evaluation.report import failing_transitions
from efrs_service.evaluation.sequences import LabelledSequence, TransitionTruth, load_sequences, save_sequences
from efrs_service.perception.classes import NUM_CLASSES, Terrain
from efrs_service.simulation.gait import GaitParams, build_trajectory
from efrs_service.simulation.gait_events import (
    HEEL_CONTACT,
    TOE_OFF,
    TOE_OFF_PHASE,
    deadline,
    derive_deadlines,
    gait_events,
)
from efrs_service.simulation.terrain import TerrainProfile, TerrainSegment
from efrs_service.simulation.walk import WalkPlan, WalkScenario

LEVEL, UP_STAIRS, UP_RAMP = Terrain.LEVEL_GROUND, Terrain.UP_STAIRS, Terrain.UP_RAMP
RISER_S = 3.0  # the first riser of the hand-made flight
STAIRS = (TerrainSegment(LEVEL, RISER_S), TerrainSegment(UP_STAIRS, 6 * 0.3, tread_m=0.3, riser_m=0.17),
          TerrainSegment(LEVEL, 3.0))  # fmt: skip
TOP_S = RISER_S + 6 * 0.3


def trajectory(segments, params: GaitParams | None = None):
    profile = TerrainProfile(segments)
    return build_trajectory(profile, params or GaitParams(), t_start=-0.5, stop_s=profile.end_s, stop_t=60.0,
                            tail_s=0.5)  # fmt: skip


@pytest.fixture(scope="module")
def stairs_walk():
    traj = trajectory(STAIRS)
    return traj, gait_events(traj)


def test_events_alternate_legs_in_time_order(stairs_walk) -> None:
    traj, events = stairs_walk
    assert [e.t_s for e in events] == sorted(e.t_s for e in events) and len(events) > 20
    contacts = [e for e in events if e.kind == HEEL_CONTACT]
    offs = [e for e in events if e.kind == TOE_OFF]
    assert all(a.leg != b.leg for a, b in itertools.pairwise(contacts))
    assert all(a.leg != b.leg for a, b in itertools.pairwise(offs))
    for leg in ("camera", "other"):
        kinds = [e.kind for e in events if e.leg == leg]
        assert all(a != b for a, b in itertools.pairwise(kinds)), leg  # contact, toe-off, contact, ...
    # Each heel contact lands further along, and a foot leaves from where it landed.
    assert all(b.foot_s > a.foot_s for a, b in itertools.pairwise(contacts))
    landed: dict[str, float] = {}
    for e in events:
        if e.kind == HEEL_CONTACT:
            landed[e.leg] = e.foot_s
        elif e.leg in landed:
            assert e.foot_s == landed[e.leg]
    # On the level lead-in: stance = 60 % of the cycle, the other leg half a cycle behind, the
    # heel half a step ahead of the body, a step half the distance of a stride.
    p = GaitParams()
    cycle = 1 / p.level_cadence_hz
    cam = [e for e in contacts if e.leg == "camera" and 0.5 < e.t_s < 2.0]
    assert np.diff([e.t_s for e in cam]) == pytest.approx(cycle, rel=0.02)
    off = next(e for e in offs if e.leg == "camera" and e.t_s > cam[0].t_s)
    assert (off.t_s - cam[0].t_s) / cycle == pytest.approx(TOE_OFF_PHASE, rel=0.02)
    other = next(e for e in contacts if e.leg == "other" and e.t_s > cam[0].t_s)
    assert (other.t_s - cam[0].t_s) / cycle == pytest.approx(0.5, rel=0.02)
    step = p.level_speed_mps * cycle / 2
    assert other.foot_s - cam[0].foot_s == pytest.approx(step, rel=0.1)
    assert cam[0].foot_s - traj.distance_at(np.array([cam[0].t_s]))[0] == pytest.approx(step / 2, rel=0.1)


def test_onto_stairs_the_deadline_is_the_last_toe_off_before_the_first_riser(stairs_walk) -> None:
    traj, events = stairs_walk
    due = deadline(events, RISER_S, UP_STAIRS)
    assert due is not None and due.event.kind == TOE_OFF
    first_on = next(e for e in events if e.kind == HEEL_CONTACT and e.foot_s >= RISER_S)
    # The foot that leaves the level is the one that lands on the first tread, next of its contacts.
    assert due.event.foot_s < RISER_S and due.event.leg == first_on.leg
    assert not any(e.kind == TOE_OFF and due.t_s < e.t_s < first_on.t_s for e in events)
    assert all(e.foot_s < RISER_S for e in events if e.kind == HEEL_CONTACT and e.t_s < due.t_s)
    # It lies before the swinging foot crosses the riser, and before the camera does (the old measure).
    crossing = due.t_s + (RISER_S - due.event.foot_s) / (first_on.foot_s - due.event.foot_s) * (first_on.t_s - due.t_s)
    assert due.t_s < crossing < first_on.t_s
    camera_at_riser = traj.time_at_distance(RISER_S)
    assert 0.1 < camera_at_riser - due.t_s < 1.0


def test_off_stairs_the_deadline_is_the_first_heel_contact_on_the_level(stairs_walk) -> None:
    _, events = stairs_walk
    due = deadline(events, TOP_S, LEVEL)
    assert due is not None and due.event.kind == HEEL_CONTACT and due.event.foot_s >= TOP_S
    before = [e for e in events if e.kind == HEEL_CONTACT and e.t_s < due.t_s]
    assert before and before[-1].foot_s < TOP_S  # the contact before it is still on the flight
    # Stairs straight onto a ramp: the toe-off rule, the new terrain not being level.
    assert deadline(events, TOP_S, UP_RAMP).event.kind == TOE_OFF  # type: ignore[union-attr]
    assert deadline(events, 1000.0, LEVEL) is None


def test_walk_transitions_carry_their_deadlines() -> None:
    plan = WalkPlan(WalkScenario("hand", STAIRS, fps=10.0), 3, noise=False)
    first, top = plan.transitions
    assert (first.deadline_event, top.deadline_event) == ("toe_off", "heel_contact")
    assert first.deadline_s == deadline(plan.gait_events, RISER_S, UP_STAIRS).t_s  # type: ignore[union-attr]
    assert first.deadline_s < first.time_s  # before the camera passes the riser
    assert all(e.t_s <= plan.frame_times[-1] for e in plan.gait_events)
    # A walk saved before gait events: the same deadlines from its gait integrated again.
    old = [type(tr)(tr.time_s, tr.distance_m, tr.from_class, tr.to_class) for tr in plan.transitions]
    derived, events = derive_deadlines(old, plan.scenario.to_dict(), plan.meta)
    assert [tr.deadline_s for tr in derived] == pytest.approx([tr.deadline_s for tr in plan.transitions], abs=1e-9)
    assert [tr.deadline_event for tr in derived] == ["toe_off", "heel_contact"] and len(events) > 10


def test_old_walk_whose_gait_does_not_match_gets_no_deadline(caplog) -> None:
    plan = WalkPlan(WalkScenario("hand", STAIRS, fps=10.0), 3, noise=False)
    tr = plan.transitions[0]
    wrong = [type(tr)(tr.time_s + 0.5, tr.distance_m, tr.from_class, tr.to_class)]
    with caplog.at_level(logging.WARNING):
        derived, _ = derive_deadlines(wrong, plan.scenario.to_dict(), plan.meta)
    assert derived[0].deadline_s is None and "no deadline" in caplog.text


def test_bundled_recordings_get_deadlines() -> None:
    from pathlib import Path

    from efrs_service.offline.inputs import open_input

    for path in sorted((Path(__file__).parents[1] / "fakes" / "recordings").glob("*.mcap")):
        stream = open_input(path)
        assert stream.transitions, path
        for tr in stream.transitions:
            assert tr.deadline_s is not None and tr.deadline_s < tr.time_s + 0.5, (path, tr)
            assert tr.deadline_event == ("heel_contact" if tr.to_class is LEVEL else "toe_off")


FPS = 25.0
L, US = int(LEVEL), int(UP_STAIRS)


def sequence(output: list[int], deadline_frame: float, sight_frame: int | None = None) -> LabelledSequence:
    n = len(output)
    p = np.full((n, NUM_CLASSES), 0.01, np.float32)
    p[np.arange(n), output] = 0.96
    label = np.array([L] * 60 + [US] * (n - 60))
    visible = None
    if sight_frame is not None:
        visible = np.zeros((n, NUM_CLASSES))
        visible[:, L] = 1.0
        visible[sight_frame:, US] = 0.3
    return LabelledSequence(
        "hand", "indoor", FPS, np.arange(n) / FPS, p, np.asarray(output), label, np.ones(n, bool),
        *(np.full(n, np.nan) for _ in range(6)), [TransitionTruth(70 / FPS, L, US, deadline_frame / FPS, "toe_off")],
        frames=n, visible_fractions=visible,
    )  # fmt: skip


def test_lead_is_from_the_switch_that_holds_until_the_deadline() -> None:
    held = sequence([L] * 30 + [US] * 70, deadline_frame=60, sight_frame=20)
    (lead,) = M.lead_times(held, held.online)
    assert lead.lead_s == pytest.approx(30 / FPS) and lead.first_sight_s == pytest.approx(40 / FPS)
    assert lead.sight_to_switch_s == pytest.approx(10 / FPS) and lead.eligible
    assert lead.deadline_s == pytest.approx(60 / FPS) and lead.deadline_event == "toe_off"
    # Switches, flickers back, switches again: the lead counts from the switch that holds.
    flicker = sequence([L] * 30 + [US] * 10 + [L] * 2 + [US] * 58, deadline_frame=60, sight_frame=20)
    (lead,) = M.lead_times(flicker, flicker.online)
    assert lead.lead_s == pytest.approx(18 / FPS) and lead.sight_to_switch_s == pytest.approx(22 / FPS)
    # Back to the old class at the deadline itself: missed, though the new class came before and after.
    back = sequence([L] * 30 + [US] * 30 + [L] + [US] * 39, deadline_frame=60, sight_frame=20)
    (lead,) = M.lead_times(back, back.online)
    assert lead.lead_s is None and lead.sight_to_switch_s is None
    missed = sequence([L] * 100, deadline_frame=60, sight_frame=50)
    (lead,) = M.lead_times(missed, missed.online)
    assert lead.lead_s is None and lead.first_sight_s == pytest.approx(10 / FPS) and not lead.eligible


def test_lead_summary_and_failing_transitions() -> None:
    rows = [M.lead_times(s, s.online)[0] for s in (
        sequence([L] * 30 + [US] * 70, 60, sight_frame=20),  # lead 1.2 s, in view 1.6 s before
        sequence([L] * 50 + [US] * 50, 60, sight_frame=20),  # lead 0.4 s though in view 1.6 s: late
        sequence([L] * 55 + [US] * 45, 60, sight_frame=50),  # lead 0.2 s, in view only 0.4 s before
        sequence([L] * 100, 60, sight_frame=50),  # missed
    )]  # fmt: skip
    summary = M.lead_summary(rows, 0.6)
    assert (summary["transitions"], summary["detected"], summary["eligible"], summary["eligible_at_target"]) == (
        4, 3, 2, 1)
    assert summary["median_lead_s"] == pytest.approx(0.4) and summary["min_lead_s"] == pytest.approx(0.2)
    assert summary["sight_to_switch_p95_s"] == pytest.approx(np.percentile([0.4, 1.2, 0.2], 95), abs=1e-3)
    failing = failing_transitions([r.to_dict() for r in rows])
    assert [(f["lead_s"], f["counts"], f["reason"]) for f in failing] == [
        (pytest.approx(0.4), True, "classifier or filter late"), (pytest.approx(0.2), False, "new class in view too late"),
        (None, True, "missed")]  # fmt: skip
    # A recording whose truth has no visible shares: late or not, the view cannot say.
    unknown = M.lead_times(sequence([L] * 55 + [US] * 45, 60), sequence([L] * 55 + [US] * 45, 60).online)
    assert unknown[0].first_sight_s is None and M.lead_summary(unknown, 0.6)["sight_unknown"] == 1
    (row,) = failing_transitions([unknown[0].to_dict()])
    assert not row["counts"] and "unknown" in row["reason"]


def test_transitions_without_a_deadline_are_not_scored(tmp_path) -> None:
    seq = sequence([L] * 30 + [US] * 70, deadline_frame=60)
    seq.transitions = [*seq.transitions, TransitionTruth(3.5, US, L)]
    assert len(M.lead_times(seq, seq.online)) == 1 and M.unscored(seq) == 1
    (back,) = load_sequences(save_sequences([seq], tmp_path / "s.npz"))
    assert back.transitions == seq.transitions
    # Saved before deadlines (three columns): nothing to score.
    with np.load(tmp_path / "s.npz") as data:
        arrays = dict(data)
    arrays["0/transitions"] = arrays["0/transitions"][:, :3]
    np.savez_compressed(tmp_path / "old.npz", **arrays)
    (old,) = load_sequences(tmp_path / "old.npz")
    assert [tr.deadline_s for tr in old.transitions] == [None, None] and M.lead_times(old, old.online) == []


def test_lead_by_kind_of_transition() -> None:
    rows = [M.lead_times(s, s.online)[0] for s in (sequence([L] * 30 + [US] * 70, 60, sight_frame=20),
                                                    sequence([L] * 100, 60, sight_frame=50))]  # fmt: skip
    (kind,) = M.lead_by_kind(rows).items()
    assert kind[0] == "level_ground -> up_stairs"
    assert kind[1]["transitions"] == 2 and kind[1]["missed"] == 1 and kind[1]["lead_median_s"] == pytest.approx(1.2)
    assert kind[1]["first_sight_median_s"] == pytest.approx((1.6 + 0.4) / 2)
