"""Distance and time to the next terrain change (issue 14), tracked over frames.

Each frame's profile edges (`change_point.py`) are read against the terrain underfoot: from level
ground the next change is the first riser or slope break; from a flight it is the last riser,
where a landing runs on; from a ramp, the break back to level or a flight's first riser. That
edge is tracked in a constant-velocity Kalman filter on its distance ahead, so it is followed
between the frames that see it (a knee camera's view swings with the gait, and a change below
the view's near edge is still coming). The filter's velocity is the camera's own speed along
the ground; it carries over from one change to the next, and a time is given only once it has
settled. The terrain underfoot becomes the change's class when the camera passes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from efrs_service.config import CountdownConfig
from efrs_service.perception.change_point import Edge, EdgeKind, Profile
from efrs_service.perception.classes import Terrain

FLIGHT_GAP_M = 0.55  # the next riser of a flight lies within a tread (<= 0.45 m) of the last
LANDING_M = 0.55  # a level run this long after a riser is a landing, not a tread
# How far each kind of edge lies from the truth, per frame (robust sd at 0.3-1 m and 1-2 m on the
# tuning walks: a riser's face 0.4-0.5 cm, a nosing 1.3-2.2 cm, a slope break 1.5-2.2 cm).
_EDGE_SD_M = {EdgeKind.STEP_UP: (0.004, 0.002), EdgeKind.STEP_DOWN: (0.01, 0.008), EdgeKind.BREAK: (0.012, 0.008)}
_SPEED_PRIOR_MPS, _SPEED_PRIOR_SD = 1.0, 0.5
_VIEW_MARGIN_M = 0.2
_NEW_TERRAIN_SPEED_SD = 0.3


@dataclass(frozen=True)
class Countdown:
    """What a controller needs to plan the step onto the next terrain; None where unknown."""

    distance_m: float | None = None
    distance_sd_m: float | None = None
    to_class: Terrain | None = None
    time_s: float | None = None
    time_sd_s: float | None = None
    speed_mps: float | None = None

    def estimate_fields(self) -> dict[str, float | str | None]:
        """The Estimate's (and the message's) names for these values."""
        return {"transition_distance_m": self.distance_m, "transition_distance_sd_m": self.distance_sd_m,
                "transition_to": self.to_class.label if self.to_class is not None else None,
                "time_to_transition_s": self.time_s, "time_to_transition_sd_s": self.time_sd_s,
                "walking_speed_mps": self.speed_mps}  # fmt: skip


def _ramp_class(slope_deg: float, min_deg: float) -> Terrain:
    if slope_deg >= min_deg:
        return Terrain.UP_RAMP
    if slope_deg <= -min_deg:
        return Terrain.DOWN_RAMP
    return Terrain.LEVEL_GROUND


def _flight_end(edges: tuple[Edge, ...], far_m: float, rising: bool, min_deg: float) -> tuple[Edge, Terrain] | None:
    """On a flight: its last riser, where a landing (or a ramp) runs on for LANDING_M."""
    kind = EdgeKind.STEP_UP if rising else EdgeKind.STEP_DOWN
    for i, edge in enumerate(edges):
        if edge.kind is not kind:
            if edge.kind is EdgeKind.BREAK:
                continue
            return None  # the flight turns the other way: not a change this tracker reads
        following = next((e for e in edges[i + 1 :] if e.kind is not EdgeKind.BREAK), None)
        run_end = following.x_m if following is not None else far_m
        if run_end - edge.x_m >= LANDING_M and (following is None or following.kind is not kind
                                                or following.x_m - edge.x_m > FLIGHT_GAP_M):  # fmt: skip
            return edge, _ramp_class(edge.slope_after_deg, min_deg)
    return None


def next_change(profile: Profile, underfoot: Terrain, min_break_deg: float) -> tuple[Edge, Terrain] | None:
    """The first edge at which the terrain stops being `underfoot`, and the class beyond it."""
    edges = profile.edges
    if underfoot.is_stairs:
        return _flight_end(edges, profile.far_m, underfoot is Terrain.UP_STAIRS, min_break_deg)
    for i, edge in enumerate(edges):
        if edge.kind is EdgeKind.BREAK:
            turn = edge.slope_after_deg - edge.slope_before_deg
            if underfoot is Terrain.LEVEL_GROUND:
                return edge, Terrain.UP_RAMP if turn > 0 else Terrain.DOWN_RAMP
            # On a ramp, a break that levels it out; a break steeper the same way is the same ramp.
            if (underfoot is Terrain.UP_RAMP) == (turn < 0):
                return edge, _ramp_class(edge.slope_after_deg, min_break_deg)
            continue
        rising = edge.kind is EdgeKind.STEP_UP
        following = next((e for e in edges[i + 1 :] if e.kind is not EdgeKind.BREAK), None)
        if following is not None and following.kind is edge.kind and following.x_m - edge.x_m <= FLIGHT_GAP_M:
            return edge, Terrain.UP_STAIRS if rising else Terrain.DOWN_STAIRS
        if following is None and profile.far_m - edge.x_m < FLIGHT_GAP_M:
            return edge, Terrain.UP_STAIRS if rising else Terrain.DOWN_STAIRS  # the flight runs out of view
        # One step and then a run on: a curb, which changes no class.
    return None


class _Track:
    """One change ahead: state (distance m, closing speed m/s) and its covariance."""

    def __init__(self, distance_m: float, sd_m: float, to_class: Terrain, speed: float, speed_sd: float,
                 t_s: float) -> None:  # fmt: skip
        self.x = np.array([distance_m, speed])
        self.p = np.diag([sd_m**2, speed_sd**2])
        self.to_class = to_class
        self.t_s = t_s
        self.last_seen_s = t_s
        self.hits = 1

    def predict(self, t_s: float, accel_sd: float) -> None:
        dt = t_s - self.t_s
        if dt <= 0:
            return
        f = np.array([[1.0, -dt], [0.0, 1.0]])
        q = accel_sd**2 * np.array([[dt**4 / 4, -(dt**3) / 2], [-(dt**3) / 2, dt**2]])
        self.x = f @ self.x
        self.p = f @ self.p @ f.T + q
        self.t_s = t_s

    def gate(self, distance_m: float, sd_m: float) -> float:
        """The measurement's distance from the prediction in standard deviations."""
        return abs(distance_m - self.x[0]) / math.sqrt(self.p[0, 0] + sd_m**2)

    def correct(self, distance_m: float, sd_m: float, t_s: float) -> None:
        s = self.p[0, 0] + sd_m**2
        k = self.p[:, 0] / s
        self.x = self.x + k * (distance_m - self.x[0])
        self.p = self.p - np.outer(k, self.p[0, :])
        self.last_seen_s = t_s
        self.hits += 1


class CountdownTracker:
    """Per frame: the profile's edges in, the next change's distance and time out."""

    def __init__(self, config: CountdownConfig) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.underfoot: Terrain | None = None
        self._track: _Track | None = None
        # The last track's speed, its sd, when and on which terrain, for the next track.
        self._speed: tuple[float, float, float, Terrain | None] = (_SPEED_PRIOR_MPS, _SPEED_PRIOR_SD, 0.0, None)
        self._class_since: tuple[Terrain, float] | None = None
        self._no_track_since: float | None = None
        self._last_t_s: float | None = None

    @staticmethod
    def _measurement_sd(edge: Edge) -> float:
        base, per_m = _EDGE_SD_M[edge.kind]
        return base + per_m * edge.x_m

    def _resync(self, t_s: float, decided: Terrain | None) -> None:
        """The terrain underfoot from the filter's class, at the start and after a change was lost:
        once the class has held, and no change is being tracked, for `resync_s`."""
        if decided is None:
            return
        if self._class_since is None or self._class_since[0] is not decided:
            self._class_since = (decided, t_s)
        if self.underfoot is None:
            self.underfoot = decided
            return
        held = t_s - self._class_since[1]
        quiet = self._no_track_since is not None and t_s - self._no_track_since >= self.config.resync_s
        if decided is not self.underfoot and held >= self.config.resync_s and quiet:
            self.underfoot = decided

    def update(self, t_s: float, profile: Profile | None, decided: Terrain | None) -> Countdown:
        """`profile`: this frame's edges (None: nothing seen); `decided`: the filter's class (None
        while the terrain is unknown: then the underfoot is not resynchronised)."""
        cfg = self.config
        if self._last_t_s is not None and t_s < self._last_t_s:
            # The clock stepped back: a track predicted to its old time would never move or age
            # again, and report the same change as fresh frame after frame.
            self.reset()
        self._last_t_s = t_s
        track = self._track
        if track is not None:
            track.predict(t_s, cfg.accel_sd_mps2)
            # The camera passes the change (within the track's uncertainty): that terrain is underfoot.
            if track.x[0] <= math.sqrt(track.p[0, 0]):
                if track.hits >= cfg.confirm_hits:
                    self._keep_speed(track, self.underfoot)
                    self.underfoot = track.to_class
                track = self._track = None
        if track is None and self._no_track_since is None:
            self._no_track_since = t_s
        self._resync(t_s, decided)
        found = None
        if profile is not None and self.underfoot is not None:
            found = next_change(profile, self.underfoot, cfg.min_break_deg)
        in_view = (
            track is not None
            and profile is not None
            and (profile.near_m + _VIEW_MARGIN_M <= track.x[0] <= profile.far_m - _VIEW_MARGIN_M)
        )
        if found is not None:
            edge, to_class = found
            x_m, sd = edge.x_m, self._measurement_sd(edge)
            if track is not None and track.to_class is to_class and track.gate(x_m, sd) <= cfg.gate_sd:
                track.correct(x_m, sd, t_s)
            elif (
                track is None
                or track.hits < cfg.confirm_hits
                or (in_view and t_s - track.last_seen_s > cfg.replace_after_s)
            ):
                # A change below the view's near edge is still coming: nothing farther replaces it.
                if track is not None:
                    self._keep_speed(track, self.underfoot)
                track = self._track = _Track(x_m, sd, to_class, *self._speed_at(t_s), t_s)
                self._no_track_since = None
        if track is not None:
            seen_ago = t_s - track.last_seen_s
            # Well inside the view, an edge missed for long is no edge; at the view's ends it may
            # just be hard to see (a riser right below the knee, a slope break at the far end).
            if seen_ago > cfg.coast_s or (in_view and seen_ago > cfg.lost_in_view_s):
                self._keep_speed(track, self.underfoot)
                self._track = None
                self._no_track_since = t_s
                return Countdown(speed_mps=self._settled_speed(t_s))
        return self._report(track, t_s)

    def _keep_speed(self, track: _Track, terrain: Terrain | None) -> None:
        if track.hits >= self.config.confirm_hits:
            self._speed = (float(track.x[1]), math.sqrt(float(track.p[1, 1])), track.t_s, terrain)

    def _speed_at(self, t_s: float) -> tuple[float, float]:
        """The last track's speed for a new one. On the same terrain a walker keeps their pace, and
        its sd grows slowly; on another (stairs are walked at half the speed of level ground) it is
        a guess."""
        speed, sd, since, terrain = self._speed
        if terrain is not self.underfoot:
            sd = max(sd, _NEW_TERRAIN_SPEED_SD)
        grown = math.hypot(sd, self.config.speed_drift_mps2 * max(t_s - since, 0.0))
        return speed, min(grown, _SPEED_PRIOR_SD)

    def _settled_speed(self, t_s: float) -> float | None:
        speed, sd = self._speed_at(t_s)
        return speed if sd <= self.config.settled_speed_sd_mps else None

    def _report(self, track: _Track | None, t_s: float) -> Countdown:
        if track is None or track.hits < self.config.confirm_hits:
            return Countdown(speed_mps=self._settled_speed(t_s))
        cfg = self.config
        distance = max(float(track.x[0]), 0.0)
        filter_sd = math.sqrt(float(track.p[0, 0]))
        speed, speed_var = float(track.x[1]), float(track.p[1, 1])
        time = time_sd = None
        if math.sqrt(speed_var) <= cfg.settled_speed_sd_mps and speed >= cfg.min_speed_mps:
            time = distance / speed
            time_sd = math.hypot(math.sqrt(filter_sd**2 / speed**2 + distance**2 * speed_var / speed**4),
                                 cfg.time_model_sd * time)  # fmt: skip
        # What the filter cannot know (the pace changing ahead, levelling and range-scale errors)
        # is added in proportion, so that the sds a controller plans with cover the errors.
        distance_sd = math.hypot(filter_sd, cfg.distance_model_sd * distance)
        return Countdown(distance, distance_sd, track.to_class, time, time_sd,
                         speed if math.sqrt(speed_var) <= self.config.settled_speed_sd_mps else None)  # fmt: skip
