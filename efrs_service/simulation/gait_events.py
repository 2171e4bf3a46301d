"""Foot events of the simulated gait, and the deadline each terrain transition sets the prosthesis.

Model (chosen here; the gait in `gait.py` has a phase but no feet):

- Legs: "camera" is the instrumented (prosthetic) leg, "other" the contralateral one.
- Timing: heel contact of the camera leg at gait phase 0 (whole cycles), its toe-off at
  `TOE_OFF_PHASE` = 0.6 (the textbook 60 % stance / 40 % swing of level walking, kept on stairs
  and ramps, whose stance share differs by a few percent of a cycle: about one frame). The other
  leg runs half a cycle later: heel contact at 0.5, toe-off at 0.1.
- Foot position: the gait's walking distance s(t) stands for the body's progression. At heel
  contact the heel lands `HEEL_REACH` = half a step length ahead of it (symmetric double support:
  the trailing foot is as far behind), and the foot stays put until its toe-off. Step length =
  half the distance walked over the stride centred on the event, so on stairs it is the tread.
  `foot_s` is where that foot's heel rests (for a toe-off: the foot that leaves the ground).
- Deadline (paper Sec. V, after its refs. [16], [34]: toe-off onto stairs/ramps, heel contact
  off them): the prosthesis must have switched
  - onto stairs or a ramp (and stairs <-> ramp, or ramp -> other ramp, directly: the new terrain
    is not level, so the leg needs the new mode for the swing that reaches it): at the last
    toe-off, of either leg, before the first heel contact on the new terrain - the toe-off that
    starts the swing onto it;
  - off stairs or a ramp onto level ground: at the first heel contact on the level.
  Either leg counts: whichever leads, the prosthesis either swings onto the new terrain or
  carries the body while the other foot does, and the earlier deadline is the safe one.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np

from efrs_service.perception.classes import Terrain
from efrs_service.simulation.gait import GaitParams, Trajectory, build_trajectory
from efrs_service.simulation.terrain import TerrainProfile

log = logging.getLogger(__name__)

TOE_OFF_PHASE = 0.6
OTHER_LEG_OFFSET = 0.5
HEEL_REACH = 0.5  # step lengths ahead of the body at heel contact
_SAME_GAIT_S = 0.002  # re-integrating the same gait lands on the same grid: agreement to well below a frame
HEEL_CONTACT, TOE_OFF = "heel_contact", "toe_off"
EventKind = Literal["heel_contact", "toe_off"]
Leg = Literal["camera", "other"]
# Phase (fraction of a cycle) of each event of each leg, the camera leg's heel contact at 0.
_EVENT_PHASES: tuple[tuple[Leg, EventKind, float], ...] = (
    ("camera", HEEL_CONTACT, 0.0),
    ("camera", TOE_OFF, TOE_OFF_PHASE),
    ("other", HEEL_CONTACT, OTHER_LEG_OFFSET),
    ("other", TOE_OFF, (TOE_OFF_PHASE + OTHER_LEG_OFFSET) % 1.0),
)
MODEL = (f"heel contact of the camera leg at gait phase 0, toe-off at {TOE_OFF_PHASE}, the other leg half a cycle "
         f"later; heel lands {HEEL_REACH} step length ahead of the walking distance; deadline: last toe-off before "
         "the first heel contact on new stairs/ramp, first heel contact on new level ground")  # fmt: skip


@dataclass(frozen=True)
class GaitEvent:
    t_s: float
    leg: Leg
    kind: EventKind
    foot_s: float  # walking distance of the heel of the foot concerned

    def to_dict(self) -> dict:
        return {"t_s": self.t_s, "leg": self.leg, "kind": self.kind, "foot_s": self.foot_s}

    @classmethod
    def from_dict(cls, d: dict) -> GaitEvent:
        return cls(float(d["t_s"]), d["leg"], d["kind"], float(d["foot_s"]))


@dataclass(frozen=True)
class Deadline:
    t_s: float
    event: GaitEvent


def _step_length(traj: Trajectory, phase: float) -> float:
    lo, hi = max(phase - 0.5, float(traj.phase[0])), min(phase + 0.5, float(traj.phase[-1]))
    if hi <= lo:
        return 0.0
    # Near the ends of the walk the stride is cut short: scale what is left to a whole one.
    return float(np.interp(hi, traj.phase, traj.s) - np.interp(lo, traj.phase, traj.s)) / (2 * (hi - lo))


def gait_events(traj: Trajectory, t_end: float | None = None) -> list[GaitEvent]:
    """Heel contacts and toe-offs of both legs over the trajectory (up to t_end), in time order."""
    phase, t = traj.phase, traj.t
    found: list[tuple[float, Leg, EventKind, float]] = []
    for leg, kind, offset in _EVENT_PHASES:
        for k in range(int(np.ceil(phase[0] - offset)), int(np.floor(phase[-1] - offset)) + 1):
            p = k + offset
            found.append((float(np.interp(p, phase, t)), leg, kind, p))
    found.sort()
    planted: dict[str, float] = {}
    out = []
    for when, leg, kind, p in found:
        if t_end is not None and when > t_end:
            break
        s = float(np.interp(when, t, traj.s))
        step = _step_length(traj, p)
        if kind == HEEL_CONTACT:
            foot = s + HEEL_REACH * step
            planted[leg] = foot
        else:
            # A foot planted before the walk's start: where it would be after a stance at this step.
            stance_cycles = TOE_OFF_PHASE
            foot = planted.get(leg, s - (2 * stance_cycles - HEEL_REACH) * step)
        out.append(GaitEvent(when, leg, kind, foot))
    return out


def deadline(events: list[GaitEvent], start_s: float, to_class: Terrain) -> Deadline | None:
    """The gait event by which the prosthesis must be in the mode of `to_class`, the terrain that
    begins at walking distance `start_s` (see the module's rule); None if the walk has no such event."""
    contact = next((e for e in events if e.kind == HEEL_CONTACT and e.foot_s >= start_s), None)
    if contact is None:
        return None
    if to_class is Terrain.LEVEL_GROUND:
        return Deadline(contact.t_s, contact)
    toe_off = next((e for e in reversed(events) if e.kind == TOE_OFF and e.t_s < contact.t_s), None)
    return Deadline(toe_off.t_s, toe_off) if toe_off is not None else None


def trajectory_from_walk_meta(scenario: dict, meta: dict) -> Trajectory:
    """The gait of a recorded simulated walk, integrated again from its scenario and the gait
    parameters in its meta: for recordings made before the simulator wrote gait events."""
    from efrs_service.simulation.walk import WalkScenario

    sc = WalkScenario.from_dict(scenario)
    profile = TerrainProfile(sc.segments)  # the gait follows segment kinds only: no unevenness needed
    params = GaitParams(**meta["gait"])
    duration = float(meta["duration_s"])
    # Same integration as WalkPlan's (t from -0.5 s on a fixed grid), so the same s(t) and phase.
    return build_trajectory(profile, params, t_start=-0.5, stop_s=profile.end_s, stop_t=duration + 1.0, tail_s=0.5)


def derive_deadlines(transitions: list[Any], scenario: dict, meta: dict) -> tuple[list[Any], list[GaitEvent]]:
    """Transitions (`walk.Transition`) of a walk saved without deadlines, given them from its gait
    integrated again, with that gait's events. Unchanged, and no events, when the walk's meta cannot
    give the gait or the gait found does not pass the transitions when the walk said it did: those
    transitions then have no deadline and the evaluation says so instead of scoring them."""
    if all(tr.deadline_s is not None for tr in transitions):
        return transitions, []
    try:
        traj = trajectory_from_walk_meta(scenario, meta)
    except (KeyError, TypeError, ValueError) as exc:
        log.warning("walk without gait events, and its meta cannot give the gait (%s): no deadlines", exc)
        return transitions, []
    events = gait_events(traj, float(meta["duration_s"]))
    out = []
    for tr in transitions:
        passed = traj.time_at_distance(tr.distance_m)
        due = deadline(events, tr.distance_m, tr.to_class)
        if passed is None or abs(passed - tr.time_s) > _SAME_GAIT_S or due is None:
            log.warning("walk without gait events: the gait integrated again does not reproduce the transition "
                        "at %.2f s (passes it at %s s); it has no deadline", tr.time_s, passed)
            out.append(tr)
            continue
        out.append(replace(tr, deadline_s=due.t_s, deadline_event=due.event.kind, deadline_leg=due.event.leg))
    return out, events
