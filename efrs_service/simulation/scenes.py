"""Scenes no terrain class describes: a wall, a closed door, a box on the floor, a person's legs, a
curb. The wearer walks towards the thing on level ground and stops short of it.

A wall is no up stairs and a single curb is no flight: for these the pipeline should answer
`unknown`. The truth per frame is how much of the window lies beyond the obstacle's near face
(`blocked_share`); frames with half or more of the window blocked are the ones that must be
answered unknown, frames with none are level ground, and frames whose window starts past the
face (on top of a curb) see level ground and are not scored.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from efrs_service.perception.classes import Terrain
from efrs_service.simulation.conditions import WalkConditions
from efrs_service.simulation.obstacles import Box
from efrs_service.simulation.terrain import TerrainProfile, TerrainSegment
from efrs_service.simulation.walk import WINDOW_M, FrameTruth, WalkPlan, WalkScenario, WalkStep

SCENE_KINDS = ("wall", "closed_door", "box", "legs", "curb_up", "curb_down")
OBSTACLE_S = 3.0  # where the obstacle's near face stands on the walk
STOP_M = (0.3, 0.5)  # the camera stops this far (horizontally) short of the face
BLOCKED_SHARE = 0.5  # at least this share of the window beyond the face: the frame must be unknown
_FACE_TOLERANCE_M = -0.05  # with less than 5 cm of floor before the face the step is not in view


@dataclass(frozen=True)
class Scene:
    kind: str
    obstacles: tuple[Box, ...]
    curbs: tuple[tuple[float, float], ...]
    face_s: float
    stop_m: float
    description: str


def draw_scene(kind: str, rng: np.random.Generator) -> Scene:
    """One scene of `kind` (SCENE_KINDS) with its sizes drawn from rng."""
    face, u = OBSTACLE_S, rng.uniform
    stop = float(u(*STOP_M))
    if kind == "wall":
        return Scene(kind, (Box(face, face + 0.2, -4.0, 4.0, -0.1, 2.5),), (), face, stop, "a wall across the way")
    if kind == "closed_door":
        half = float(u(0.4, 0.5))
        offset = float(u(-0.2, 0.2))  # the wearer need not face the door's middle
        recess = float(u(0.03, 0.08))
        boxes = (Box(face, face + 0.15, offset + half, 4.0, -0.1, 2.5),
                 Box(face, face + 0.15, -4.0, offset - half, -0.1, 2.5),
                 Box(face + recess, face + recess + 0.05, offset - half, offset + half, 0.0, 2.0))  # fmt: skip
        return Scene(kind, boxes, (), face, stop, f"a closed door {2 * half:.2f} m wide, {recess:.2f} m recessed")
    if kind == "box":
        height, depth, width = float(u(0.1, 0.4)), float(u(0.3, 0.6)), float(u(0.3, 0.6))
        centre = float(u(-1, 1)) * (width / 2 - 0.12)
        box = Box(face, face + depth, centre - width / 2, centre + width / 2, 0.0, height)
        return Scene(kind, (box,), (), face, stop, f"a box {height:.2f} m high, {depth:.2f} m deep")
    if kind == "legs":
        leg, gap, height = float(u(0.11, 0.14)), float(u(0.06, 0.14)), float(u(0.8, 0.95))
        centre = float(u(-0.05, 0.05))
        boxes = tuple(Box(face, face + leg, centre + side * gap / 2 - (leg if side < 0 else 0.0),
                          centre + side * gap / 2 + (leg if side > 0 else 0.0), 0.0, height)
                      for side in (-1.0, 1.0))  # fmt: skip
        return Scene(kind, boxes, (), face, stop, f"a person's legs {gap:.2f} m apart")
    if kind in ("curb_up", "curb_down"):
        height = float(u(0.1, 0.2)) * (1.0 if kind == "curb_up" else -1.0)
        return Scene(kind, (), ((face, height),), face, stop, f"a curb of {height:+.2f} m")
    raise ValueError(f"unknown scene kind {kind!r}; kinds: {', '.join(SCENE_KINDS)}")


class ScenePlan(WalkPlan):
    """A level walk towards the scene's obstacle that ends `stop_m` short of its face."""

    def __init__(self, scene: Scene, seed: int, *, fps: float = 25.0, conditions: WalkConditions | None = None,
                 mount: np.ndarray | None = None) -> None:  # fmt: skip
        walk = WalkScenario(f"scene_{scene.kind}", (TerrainSegment(Terrain.LEVEL_GROUND, 12.0),), "indoor", fps,
                            (None, None))  # fmt: skip
        probe = WalkPlan(walk, seed, conditions=conditions, mount=mount)
        t_stop = probe.trajectory.time_at_distance(scene.face_s - scene.stop_m)
        if t_stop is None:
            raise ValueError(f"scene {scene.kind}: the walk never reaches {scene.face_s - scene.stop_m:.2f} m")
        super().__init__(walk, seed, duration_s=t_stop, conditions=conditions, mount=mount)
        self.scene = scene
        # The gait follows the level walk: it ends before the obstacle could change it.
        self.profile = TerrainProfile(walk.segments, walls_m=walk.walls_m, unevenness_m=self.noise.unevenness_m,
                                      rng=np.random.default_rng(seed), obstacles=scene.obstacles,
                                      curbs=scene.curbs)  # fmt: skip


def blocked_share(truth: FrameTruth, face_s: float) -> float | None:
    """The share of the frame's window that lies beyond the obstacle's near face; None where the
    window starts past the face or less than 5 cm before it (on a curb's top: level ground, the
    step itself not in view)."""
    if face_s < truth.window_start_s - _FACE_TOLERANCE_M:
        return None
    return float(np.clip((truth.window_start_s + WINDOW_M - face_s) / WINDOW_M, 0.0, 1.0))


def scene_steps(kind: str, seed: int, *, conditions: WalkConditions | None = None,
                fps: float = 25.0) -> tuple[Scene, Iterator[WalkStep]]:  # fmt: skip
    scene = draw_scene(kind, np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(77,))))
    plan = ScenePlan(scene, seed, fps=fps, conditions=conditions)
    return scene, plan.steps()
