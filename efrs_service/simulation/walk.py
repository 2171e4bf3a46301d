"""Simulated walks: what a knee-mounted pico flexx and its Xsens IMU report while a person walks.

`simulate_walk(scenario(name, rng), seed)` renders every frame (ray cast, `raycast.py`) along a
gait (`gait.py`) over a terrain profile (`terrain.py`) and returns frames, 100 Hz IMU samples,
per-frame truth and the transitions. `iter_walk` yields the same walk step by step.

Conventions:
- Frames are in the Royale camera frame (x right, y down, z optical axis); invalid pixels have
  confidence 0 and xyz 0. IMU quaternions (w, x, y, z) rotate sensor vectors into ENU.
  R_enu_imu = R_enu_cam @ mount.T, mount = R_imu_cam (columns = camera axes in the IMU frame).
- The walk heads along `heading_deg`, counter-clockwise from east (random per walk unless given).
- Clocks: sim time t = 0 at the first frame. Camera device time = camera epoch + t; IMU device
  time = camera epoch + a constant offset of a few seconds + t; host time = host epoch + t + receive
  latency (camera 5-15 ms, IMU 1-3 ms). The epochs are in `meta`.
- Truth label: in the ground frame (x = optical axis projected on the horizontal, z up, origin
  at the camera), among the noise-free visible points with |y| < 0.1 m the nearest in x starts
  the window, which spans WINDOW_M (1.0 m, the config's `geometry.window_m`) along the walking
  distance from that point's s. The label is the class covering most of the window; `pure` if
  one class covers >= 90 % of it.
- Transitions: where the terrain class changes (the first riser of a flight, the start of a
  ramp, ...), with the deadline the gait sets the prosthesis (`gait_events.py`: the toe-off that
  starts the swing onto stairs or a ramp, the heel contact on level ground after them) and the
  time the camera passes the change (`time_s`, which the frame truth's `next_transition` and the
  training labels count from). The walk's heel contacts and toe-offs are in `gait_events`.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import DEFAULT_CAMERA_TO_IMU
from efrs_service.perception.classes import NUM_CLASSES, Terrain
from efrs_service.simulation.conditions import WalkConditions
from efrs_service.simulation.gait import (
    GaitParams,
    Trajectory,
    attitude_error,
    build_trajectory,
    camera_rotation,
    imu_motion,
    matrix_to_quaternion,
    rot_z,
)
from efrs_service.simulation.gait_events import MODEL as GAIT_EVENT_MODEL
from efrs_service.simulation.gait_events import GaitEvent, deadline, gait_events
from efrs_service.simulation.raycast import (
    IDEAL,
    INDOOR,
    MAX_RANGE_M,
    OUTDOOR,
    PICO_FLEXX,
    CameraPose,
    Intrinsics,
    NoiseModel,
    RayHits,
    frame_from_hits,
    raycast,
    render_frame,
)
from efrs_service.simulation.terrain import TerrainProfile, TerrainSegment, builtin_segments, tread_plane_distance

__all__ = [
    "DEFAULT_MOUNT",
    "SCENARIO_NAMES",
    "FrameTruth",
    "SimulatedWalk",
    "TerrainSegment",
    "Transition",
    "WalkPlan",
    "WalkScenario",
    "WalkStep",
    "iter_walk",
    "render_frame",
    "render_static",
    "scenario",
    "simulate_walk",
]

DEFAULT_MOUNT = np.array(DEFAULT_CAMERA_TO_IMU, dtype=float)
SCENARIO_NAMES = ("level", "level_stairs_up_level_ramp_down", "ramp_up_level_stairs_down", "random",
                  "on_level_ground", "on_up_stairs", "on_down_stairs", "on_up_ramp", "on_down_ramp")  # fmt: skip
ENVIRONMENT_FPS = {"indoor": 25.0, "outdoor": 15.0}
IMU_RATE_HZ = 100.0
SLAB_HALF_WIDTH_M = 0.1
# The truth's window must be the one the pipeline crops (`geometry.window_m`, the paper's 1.0 m):
# labels of another window would score or train a CNN on what it never sees. `check_truth_window`
# guards the tools that compare the two (a longer window was tried: models/README.md, "A 1.5 m window").
WINDOW_M = 1.0
PURE_FRACTION = 0.9
_MAX_WALK_S = 3600.0
Environment = Literal["indoor", "outdoor"]


def check_mount(mount: np.ndarray | None) -> np.ndarray:
    m = DEFAULT_MOUNT if mount is None else np.asarray(mount, dtype=float)
    if m.shape != (3, 3) or not np.allclose(m @ m.T, np.eye(3), atol=1e-6) or np.linalg.det(m) < 0:
        raise ValueError(f"mount must be a 3x3 rotation matrix (R_imu_cam), got {m.tolist()}")
    return m


@dataclass(frozen=True)
class WalkScenario:
    name: str
    segments: tuple[TerrainSegment, ...]
    environment: Environment = "indoor"
    fps: float = 25.0
    walls_m: tuple[float | None, float | None] = (0.8, 0.8)  # (left, right) from the walking line

    def __post_init__(self) -> None:
        object.__setattr__(self, "segments", tuple(self.segments))
        object.__setattr__(self, "walls_m", tuple(self.walls_m))
        if not self.segments or not all(isinstance(s, TerrainSegment) for s in self.segments):
            raise ValueError(f"scenario {self.name!r}: segments must be a non-empty tuple of TerrainSegment")
        if self.environment not in ENVIRONMENT_FPS:
            raise ValueError(f"scenario {self.name!r}: environment must be indoor or outdoor, got {self.environment!r}")
        if not (0 < self.fps <= 60):
            raise ValueError(f"scenario {self.name!r}: fps must lie in (0, 60], got {self.fps!r}")
        if len(self.walls_m) != 2:
            raise ValueError(f"scenario {self.name!r}: walls_m must be (left, right)")

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "environment": self.environment,
            "fps": self.fps,
            "walls_m": list(self.walls_m),
            "segments": [
                {"kind": s.kind.label, "length_m": s.length_m, "slope_deg": s.slope_deg,
                 "tread_m": s.tread_m, "riser_m": s.riser_m, "tread_slope_deg": s.tread_slope_deg}
                for s in self.segments
            ],
        }

    @classmethod
    def from_dict(cls, d: dict) -> WalkScenario:
        segments = tuple(
            TerrainSegment(Terrain[s["kind"].upper()], s["length_m"], s["slope_deg"], s["tread_m"], s["riser_m"],
                           s.get("tread_slope_deg", 0.0))
            for s in d["segments"]
        )
        return cls(d["name"], segments, d["environment"], float(d["fps"]), tuple(d["walls_m"]))


def scenario(
    name: str,
    rng: np.random.Generator | None = None,
    *,
    environment: Environment | None = None,
    fps: float | None = None,
) -> WalkScenario:
    """A built-in scenario (`SCENARIO_NAMES`); a suffix `_indoor` / `_outdoor` picks the environment.
    Indoor: 25 fps, walls on both sides, building-code stairs; outdoor: 15 fps, noisier, shallower
    and deeper stairs, walls on either side at random."""
    base, env = name, environment
    for suffix in ("_indoor", "_outdoor"):
        if name.endswith(suffix):
            base, env = name[: -len(suffix)], env or suffix[1:]
    env = env or "indoor"
    if base not in SCENARIO_NAMES:
        raise ValueError(f"unknown scenario {name!r}; built-ins: {', '.join(SCENARIO_NAMES)} (+ _indoor/_outdoor)")
    if env not in ENVIRONMENT_FPS:
        raise ValueError(f"environment must be indoor or outdoor, got {env!r}")
    rng = rng if rng is not None else np.random.default_rng(0)
    segments = builtin_segments(base, rng, env)
    if env == "indoor":
        walls: tuple[float | None, float | None] = (float(rng.uniform(0.6, 1.0)), float(rng.uniform(0.6, 1.0)))
    else:
        walls = tuple(float(rng.uniform(0.6, 1.0)) if rng.random() < 0.5 else None for _ in range(2))  # type: ignore[assignment]
    return WalkScenario(name, tuple(segments), env, float(fps or ENVIRONMENT_FPS[env]), walls)


@dataclass(frozen=True)
class Transition:
    time_s: float  # the camera passes distance_m
    distance_m: float
    from_class: Terrain
    to_class: Terrain
    # The gait event by which the prosthesis must have switched; None in recordings made before
    # the simulator wrote them (their readers derive them again from the walk's gait).
    deadline_s: float | None = None
    deadline_event: str | None = None  # "toe_off" or "heel_contact"
    deadline_leg: str | None = None  # "camera" (the prosthesis) or "other"

    def to_dict(self) -> dict:
        return {"time_s": self.time_s, "distance_m": self.distance_m,
                "from_class": self.from_class.label, "to_class": self.to_class.label,
                "deadline_s": self.deadline_s, "deadline_event": self.deadline_event,
                "deadline_leg": self.deadline_leg}

    @classmethod
    def from_dict(cls, d: dict) -> Transition:
        deadline_s = d.get("deadline_s")
        return cls(float(d["time_s"]), float(d["distance_m"]),
                   Terrain[d["from_class"].upper()], Terrain[d["to_class"].upper()],
                   float(deadline_s) if deadline_s is not None else None, d.get("deadline_event"),
                   d.get("deadline_leg"))


@dataclass(frozen=True)
class FrameTruth:
    t_s: float
    label: Terrain
    pure: bool
    window_start_s: float
    window_end_s: float
    slope_deg: float | None  # ramps (signed, + uphill) and level ground (0); None for stairs
    stair_width_m: float | None
    stair_height_m: float | None
    next_transition: int | None  # index into the walk's transitions of the next one ahead
    class_fractions: tuple[float, ...] = ()  # share of the window per class, in Terrain order
    # Share of the window's slab points (what the camera actually sees of it) on each class: the
    # window's far part can be hidden, e.g. a landing above the camera or treads below an edge.
    visible_fractions: tuple[float, ...] = ()
    window_visible: bool = True  # False: no slab point in view, window starts at the foot
    window_start_x_m: float = 0.0  # x_min: how far ahead of the camera (ground frame) the window starts
    camera_s_m: float = 0.0
    camera_height_m: float = 0.0  # above the surface directly below the camera
    pitch_deg: float = 0.0  # optical axis below the horizon
    roll_deg: float = 0.0
    yaw_deg: float = 0.0  # relative to the walking direction
    # The next change of terrain class ahead of the camera (issue 14's truth): how far along the
    # walk, to which class, and in how long the camera passes it (None past the walk's end).
    change_ahead_m: float | None = None
    change_to: Terrain | None = None
    time_to_change_s: float | None = None
    view_end_x_m: float | None = None  # the farthest visible slab point ahead (ground frame)

    def to_dict(self) -> dict:
        d = dict(self.__dict__)
        d["label"] = self.label.label
        d["change_to"] = self.change_to.label if self.change_to is not None else None
        d["class_fractions"] = list(self.class_fractions)
        d["visible_fractions"] = list(self.visible_fractions)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FrameTruth:
        d = dict(d)
        d["label"] = Terrain[d["label"].upper()]
        d["change_to"] = Terrain[d["change_to"].upper()] if d.get("change_to") else None
        d["class_fractions"] = tuple(d.get("class_fractions", ()))
        d["visible_fractions"] = tuple(d.get("visible_fractions", ()))
        return cls(**d)


@dataclass
class WalkStep:
    frame: DepthFrame
    truth: FrameTruth
    imu: tuple[ImuSample, ...]  # samples received after the previous frame, up to this one


@dataclass
class SimulatedWalk:
    scenario: WalkScenario
    frames: list[DepthFrame]
    imu: list[ImuSample]
    truths: list[FrameTruth]
    transitions: list[Transition]
    mount: np.ndarray
    meta: dict = field(default_factory=dict)
    gait_events: list[GaitEvent] = field(default_factory=list)


def _transitions(profile: TerrainProfile, traj: Trajectory, events: list[GaitEvent], t_last: float
                 ) -> list[Transition]:  # fmt: skip
    """The class changes whose deadline falls within the frames (0 to t_last)."""
    out = []
    real = [p for p in profile.placed if 0 <= p.index < len(profile.segments)]
    for before, after in itertools.pairwise(real):
        if before.kind == after.kind:
            continue
        t = traj.time_at_distance(after.start_s)
        due = deadline(events, after.start_s, after.kind)
        if t is not None and due is not None and 0.0 <= due.t_s <= t_last:
            out.append(Transition(t, after.start_s, before.kind, after.kind, due.t_s, due.event.kind, due.event.leg))
    return out


@dataclass(frozen=True)
class ClassChange:
    """Where the terrain's class changes along the walk (lead-in and run-out included)."""

    s_m: float
    to_class: Terrain
    time_s: float | None  # the camera passes s_m; None if it never does within the walk


def check_truth_window(window_m: float) -> None:
    """Raises ValueError unless the pipeline's window is the one the simulator's truth labels."""
    if not math.isclose(window_m, WINDOW_M, rel_tol=1e-9):
        raise ValueError(f"pipeline.geometry.window_m is {window_m:g} m, but the simulator labels its truth "
                         f"over windows of {WINDOW_M:g} m (simulation/walk.py WINDOW_M): simulated walks "
                         "cannot score or train a pipeline that crops another window")


def class_changes(profile: TerrainProfile, traj: Trajectory) -> tuple[ClassChange, ...]:
    return tuple(ClassChange(after.start_s, after.kind, traj.time_at_distance(after.start_s))
                 for before, after in itertools.pairwise(profile.placed) if before.kind != after.kind)  # fmt: skip


def frame_truth(
    hits: RayHits,
    pose: CameraPose,
    profile: TerrainProfile,
    t_s: float,
    transition_times: list[float],
    *,
    max_range_m: float = MAX_RANGE_M,
    changes: tuple[ClassChange, ...] = (),
) -> FrameTruth:
    visible = hits.range_m <= max_range_m
    pts = hits.points_walk[visible]
    axis = pose.rotation[:, 2]
    yaw = math.atan2(axis[1], axis[0])
    rel_s, rel_u = pts[:, 0] - pose.position[0], pts[:, 1] - pose.position[1]
    x = math.cos(yaw) * rel_s + math.sin(yaw) * rel_u
    y = -math.sin(yaw) * rel_s + math.cos(yaw) * rel_u
    slab = np.abs(y) < SLAB_HALF_WIDTH_M
    in_view = bool(slab.any())
    nearest = int(np.argmin(np.where(slab, x, np.inf))) if in_view else -1
    start = float(pts[nearest, 0]) if in_view else float(pose.position[0])
    x_min = float(x[nearest]) if in_view else 0.0
    fractions, seg = profile.coverage(start, start + WINDOW_M)
    window_s = pts[slab, 0]
    window_s = window_s[(window_s >= start) & (window_s < start + WINDOW_M)]
    seen = np.bincount(profile.kinds_at(window_s), minlength=NUM_CLASSES).astype(float)
    visible = seen / seen.sum() if seen.sum() else seen
    label = Terrain(int(np.argmax(fractions)))
    slope = width = height = None
    if seg is not None and seg.kind.is_stairs:
        width, height = seg.tread_m, tread_plane_distance(seg)
    elif seg is not None:
        slope = seg.slope_deg
    nxt = bisect.bisect_right(transition_times, t_s)
    pitch = math.degrees(math.asin(float(np.clip(-axis[2], -1, 1))))
    roll = math.degrees(math.atan2(-pose.rotation[2, 0], -pose.rotation[2, 1]))
    z_below = max(float(profile.height_at(pose.position[0], side)[0]) for side in ("left", "right"))
    camera_s = float(pose.position[0])
    ahead = next((c for c in changes if c.s_m > camera_s), None)
    return FrameTruth(
        t_s=t_s, label=label, pure=bool(fractions.max() >= PURE_FRACTION),
        window_start_s=start, window_end_s=start + WINDOW_M,
        slope_deg=slope, stair_width_m=width, stair_height_m=height,
        next_transition=nxt if nxt < len(transition_times) else None,
        class_fractions=tuple(float(f) for f in fractions), visible_fractions=tuple(float(f) for f in visible),
        window_visible=in_view, window_start_x_m=x_min,
        camera_s_m=float(pose.position[0]), camera_height_m=float(pose.position[2]) - z_below,
        pitch_deg=pitch, roll_deg=roll, yaw_deg=math.degrees(yaw),
        change_ahead_m=ahead.s_m - camera_s if ahead is not None else None,
        change_to=ahead.to_class if ahead is not None else None,
        time_to_change_s=ahead.time_s - t_s if ahead is not None and ahead.time_s is not None else None,
        view_end_x_m=float(x[slab].max()) if in_view else None,
    )


class WalkPlan:
    """Everything about a walk except the rendered frames: profile, gait, clocks, IMU, transitions.

    `steps()` renders the frames lazily, so long walks need not sit in memory.
    """

    def __init__(
        self,
        scenario: WalkScenario,
        seed: int,
        *,
        duration_s: float | None = None,
        mount: np.ndarray | None = None,
        noise: bool = True,
        heading_deg: float | None = None,
        conditions: WalkConditions | None = None,
    ) -> None:
        if duration_s is not None and not (0 < duration_s <= _MAX_WALK_S):
            raise ValueError(f"duration_s must lie in (0, {_MAX_WALK_S:g}] s, got {duration_s!r}")
        self.scenario, self.seed = scenario, int(seed)
        self.conditions = conditions or WalkConditions()
        # The true mount: the given one (the config's) seated off by the conditions' error.
        self.mount = self.conditions.seat(check_mount(mount))
        self.noise: NoiseModel = self.conditions.noise(
            (OUTDOOR if scenario.environment == "outdoor" else INDOOR) if noise else IDEAL)  # fmt: skip
        r_terrain, r_gait, r_clock, r_imu = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4))
        self.profile = TerrainProfile(
            self.conditions.slope_treads(scenario.segments), walls_m=scenario.walls_m, unevenness_m=self.noise.unevenness_m, rng=r_terrain
        )
        self.gait = self.conditions.gait(GaitParams.sample(r_gait))
        drawn_heading = float(r_clock.uniform(0.0, 360.0))
        self.heading_deg = float(heading_deg) % 360.0 if heading_deg is not None else drawn_heading
        self.camera_epoch_ns = int(r_clock.integers(10**10, 10**12))
        self.imu_offset_ns = int(r_clock.integers(-5 * 10**9, 5 * 10**9))
        self.host_epoch_ns = int(r_clock.integers(10**9, 10**11))
        stop_t = duration_s if duration_s is not None else _MAX_WALK_S
        self.trajectory = build_trajectory(
            self.profile, self.gait, t_start=-0.5, stop_s=self.profile.end_s, stop_t=stop_t, tail_s=0.5
        )
        t_arrive = self.trajectory.time_at_distance(self.profile.end_s)
        t_end = min(stop_t, t_arrive) if t_arrive is not None else stop_t
        period = 1.0 / scenario.fps
        n_frames = math.floor(t_end / period + 1e-9) + 1
        if duration_s is not None and (n_frames - 1) * period >= duration_s - 1e-9:
            n_frames -= 1
        self.frame_times = np.arange(max(n_frames, 1)) * period
        self.frame_latency_ns = r_clock.integers(5_000_000, 15_000_001, size=len(self.frame_times))
        t_imu0 = -0.1 - float(r_clock.uniform(0.0, 1.0 / IMU_RATE_HZ))
        n_imu = math.floor((self.frame_times[-1] + 0.02 - t_imu0) * IMU_RATE_HZ) + 1
        self.imu_times = t_imu0 + np.arange(n_imu) / IMU_RATE_HZ
        self.imu_latency_ns = r_clock.integers(1_000_000, 3_000_001, size=n_imu)
        self.imu_quaternions, self.imu_accel, self.imu_gyro = imu_motion(
            self.trajectory, self.imu_times, heading_deg=self.heading_deg, mount=self.mount,
            attitude_error_deg=self.noise.attitude_error_deg, gyro_sigma=self.noise.gyro_sigma_rad_s,
            accel_sigma=self.noise.accel_sigma_m_s2, rng=r_imu,
        )
        self.gait_events = gait_events(self.trajectory, float(self.frame_times[-1]))
        self.transitions = _transitions(self.profile, self.trajectory, self.gait_events, float(self.frame_times[-1]))
        self._transition_times = [tr.time_s for tr in self.transitions]
        self.changes = class_changes(self.profile, self.trajectory)
        self.frame_host_ns = self._host_ns(self.frame_times) + self.frame_latency_ns
        self.imu_host_ns = self._host_ns(self.imu_times) + self.imu_latency_ns

    def _host_ns(self, t: np.ndarray) -> np.ndarray:
        return self.host_epoch_ns + np.rint(t * 1e9).astype(np.int64)

    @property
    def meta(self) -> dict:
        k = PICO_FLEXX
        return {
            "seed": self.seed, "scenario": self.scenario.name, "environment": self.scenario.environment,
            "fps": self.scenario.fps, "heading_deg": self.heading_deg, "imu_rate_hz": IMU_RATE_HZ,
            "camera_clock_epoch_ns": self.camera_epoch_ns,
            "imu_clock_epoch_ns": self.camera_epoch_ns + self.imu_offset_ns,
            "host_clock_epoch_ns": self.host_epoch_ns,
            "duration_s": float(self.frame_times[-1]), "profile_end_s": self.profile.end_s,
            "intrinsics": {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy},
            "max_range_m": MAX_RANGE_M, "noise": self.noise.to_dict(), "gait": self.gait.to_dict(),
            "walls_m": list(self.profile.walls_m), "segments": [p.to_dict() for p in self.profile.placed],
            "gait_event_model": GAIT_EVENT_MODEL,
            "conditions": self.conditions.to_dict(),
        }

    def imu_sample(self, j: int) -> ImuSample:
        t_ns = round(self.imu_times[j] * 1e9)
        return ImuSample(
            device_time_ns=self.camera_epoch_ns + self.imu_offset_ns + t_ns,
            host_time_ns=int(self.imu_host_ns[j]),
            quaternion=tuple(float(v) for v in self.imu_quaternions[j]),  # type: ignore[arg-type]
            acceleration=tuple(float(v) for v in self.imu_accel[j]),  # type: ignore[arg-type]
            rate_of_turn=tuple(float(v) for v in self.imu_gyro[j]),  # type: ignore[arg-type]
            packet_counter=j % 65536,
        )

    def pose(self, t_s: float) -> CameraPose:
        t = np.array([t_s])
        return CameraPose(self.trajectory.position_at(t)[0], self.trajectory.rotation_at(t)[0])

    def render(self, k: int, intrinsics: Intrinsics = PICO_FLEXX) -> tuple[DepthFrame, FrameTruth]:
        """Frame `k` and its truth; `intrinsics`: another camera on the same pose (the scaling bench)."""
        t = float(self.frame_times[k])
        pose = self.pose(t)
        hits = raycast(self.profile, pose, intrinsics)
        rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(1000, k)))
        frame = frame_from_hits(
            hits, rng, self.noise, intrinsics=intrinsics, device_time_ns=self.camera_epoch_ns + round(t * 1e9),
            host_time_ns=int(self.frame_host_ns[k]), sequence=k,
        )
        return frame, frame_truth(hits, pose, self.profile, t, self._transition_times, changes=self.changes)

    def steps(self) -> Iterator[WalkStep]:
        j = 0
        for k in range(len(self.frame_times)):
            frame, truth = self.render(k)
            first = j
            while j < len(self.imu_times) and self.imu_host_ns[j] <= self.frame_host_ns[k]:
                j += 1
            yield WalkStep(frame, truth, tuple(self.imu_sample(i) for i in range(first, j)))


def iter_walk(
    scenario: WalkScenario,
    seed: int,
    *,
    duration_s: float | None = None,
    mount: np.ndarray | None = None,
    noise: bool = True,
    heading_deg: float | None = None,
    conditions: WalkConditions | None = None,
) -> Iterator[WalkStep]:
    """The walk of `simulate_walk`, one frame at a time (use `WalkPlan` for transitions and meta)."""
    plan = WalkPlan(scenario, seed, duration_s=duration_s, mount=mount, noise=noise, heading_deg=heading_deg,
                    conditions=conditions)  # fmt: skip
    return plan.steps()


def simulate_walk(
    scenario: WalkScenario,
    seed: int,
    *,
    duration_s: float | None = None,
    mount: np.ndarray | None = None,
    noise: bool = True,
    heading_deg: float | None = None,
    conditions: WalkConditions | None = None,
) -> SimulatedWalk:
    """Render a whole walk; deterministic for a seed. Stops at the profile's end or at duration_s.
    `noise=False`: exact depth, no dropouts or flying pixels, smooth ground, exact IMU attitude.
    `conditions`: gait, camera noise and mount error other than the simulator's own draws."""
    plan = WalkPlan(scenario, seed, duration_s=duration_s, mount=mount, noise=noise, heading_deg=heading_deg,
                    conditions=conditions)  # fmt: skip
    frames, imu, truths = [], [], []
    for step in plan.steps():
        frames.append(step.frame)
        truths.append(step.truth)
        imu.extend(step.imu)
    return SimulatedWalk(scenario, frames, imu, truths, list(plan.transitions), plan.mount.copy(), plan.meta,
                         list(plan.gait_events))  # fmt: skip


def render_static(
    segments: tuple[TerrainSegment, ...] | list[TerrainSegment],
    camera_height_m: float,
    pitch_deg: float,
    roll_deg: float = 0.0,
    heading_deg: float = 0.0,
    distance_m: float = 0.0,
    noise: bool = False,
    seed: int = 0,
    *,
    yaw_deg: float = 0.0,
    walls_m: tuple[float | None, float | None] = (None, None),
    mount: np.ndarray | None = None,
    environment: Environment = "indoor",
) -> tuple[DepthFrame, ImuSample]:
    """One view of hand-made terrain: the camera `camera_height_m` above the surface at walking
    distance `distance_m`, pitched `pitch_deg` below the horizon, the walk heading `heading_deg`."""
    if not (0.05 <= camera_height_m <= 3.0):
        raise ValueError(f"camera_height_m must lie in [0.05, 3] m, got {camera_height_m!r}")
    m = check_mount(mount)
    model = (OUTDOOR if environment == "outdoor" else INDOOR) if noise else IDEAL
    rng = np.random.default_rng(seed)
    profile = TerrainProfile(segments, walls_m=walls_m, unevenness_m=model.unevenness_m, rng=rng)
    z = max(float(profile.height_at(distance_m, side)[0]) for side in ("left", "right")) + camera_height_m
    r_walk_cam = camera_rotation(pitch_deg, roll_deg, yaw_deg)
    pose = CameraPose(np.array([distance_m, 0.0, z]), r_walk_cam)
    frame = render_frame(profile, pose, rng, noise=model)
    error = attitude_error(np.zeros(1), model.attitude_error_deg, rng)[0]
    r_walk_imu = r_walk_cam @ m.T
    q = matrix_to_quaternion(rot_z(np.radians(heading_deg)) @ error @ r_walk_imu)
    gravity = r_walk_imu.T @ np.array([0.0, 0.0, 9.81])
    imu = ImuSample(0, 0, tuple(float(v) for v in q), tuple(float(v) for v in gravity), (0.0, 0.0, 0.0), 0)  # type: ignore[arg-type]
    return frame, imu
