"""The `unknown` answer: window shapes no class has, the gate's hysteresis, the simulator's
obstacle scenes through the real pipeline, and what the service publishes."""

from __future__ import annotations

import numpy as np
import pytest

from efrs_service.config import UnknownConfig, load_config
from efrs_service.offline.inputs import merge_by_host_time
from efrs_service.perception.classes import Terrain
from efrs_service.perception.estimate import Estimate
from efrs_service.perception.pipeline import Pipeline
from efrs_service.perception.step import paired_frames
from efrs_service.perception.unknown import (
    UnknownGate,
    UnknownReason,
    WindowShape,
    class_reason,
    view_reason,
    window_shape,
)
from efrs_service.sensing.sync import Synchroniser
from efrs_service.simulation.obstacles import Box
from efrs_service.simulation.raycast import CameraPose, raycast
from efrs_service.simulation.scenes import BLOCKED_SHARE, SCENE_KINDS, ScenePlan, blocked_share, draw_scene
from efrs_service.simulation.terrain import TerrainProfile, TerrainSegment
from efrs_service.simulation.walk import camera_rotation

CHECKS = UnknownConfig()
RNG = np.random.default_rng(5)


def profile_points(xs: np.ndarray, zs: np.ndarray, noise_m: float = 0.004) -> np.ndarray:
    """Window points along a hand-made side profile, a few per sample, with range-like noise."""
    x = np.repeat(xs, 4) + RNG.normal(0, noise_m, 4 * len(xs))
    z = np.repeat(zs, 4) + RNG.normal(0, noise_m, 4 * len(zs))
    return np.stack([x, z], axis=1).astype(np.float32)


def floor(x0: float, x1: float, z: float = -0.5) -> tuple[np.ndarray, np.ndarray]:
    xs = np.arange(x0, x1, 0.005)
    return xs, np.full(len(xs), z)


def face(x: float, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    zs = np.arange(z0, z1, 0.005)
    return np.full(len(zs), x), zs


def join(*parts: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    return profile_points(np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts]))


def up_stairs(x0: float, tread: float, riser: float, n: int, z0: float = -0.5) -> list:
    parts, z = [floor(0.3, x0, z0)], z0
    for k in range(n):
        x = x0 + k * tread
        parts += [face(x, z, z + riser), floor(x, x + tread, z + riser)]
        z += riser
    return parts


def shape_reason(shape, decided: Terrain, checks: UnknownConfig, flight_lately: bool = True):
    return view_reason(shape, checks) or class_reason(shape, decided, checks, flight_lately)


def test_level_floor_stairs_and_ramps_are_known() -> None:
    assert shape_reason(window_shape(join(floor(0.3, 1.3))), Terrain.LEVEL_GROUND, CHECKS) is None
    stairs = join(*up_stairs(0.5, 0.28, 0.2, 3))  # the tallest riser the classes allow
    assert window_shape(stairs).tallest_face_m < CHECKS.max_face_m
    assert shape_reason(window_shape(stairs), Terrain.UP_STAIRS, CHECKS) is None
    xs = np.arange(0.3, 1.3, 0.005)
    ramp = profile_points(xs, -0.5 + np.tan(np.radians(16)) * (xs - 0.3))
    assert shape_reason(window_shape(ramp), Terrain.UP_RAMP, CHECKS) is None
    down = profile_points(xs, -0.5 - np.tan(np.radians(16)) * (xs - 0.3))
    assert shape_reason(window_shape(down), Terrain.DOWN_RAMP, CHECKS) is None


def test_a_face_taller_than_any_riser_is_out_of_distribution() -> None:
    wall = join(floor(0.3, 0.7), face(0.7, -0.5, -0.15))
    shape = window_shape(wall)
    assert shape.tallest_face_m == pytest.approx(0.35, abs=0.02)
    assert shape_reason(shape, Terrain.UP_STAIRS, CHECKS) is UnknownReason.OUT_OF_DISTRIBUTION
    assert shape_reason(shape, Terrain.LEVEL_GROUND, CHECKS) is UnknownReason.OUT_OF_DISTRIBUTION


def test_a_step_that_falls_away_again_is_no_up_stairs() -> None:
    box = join(floor(0.3, 0.6), face(0.6, -0.5, -0.3), floor(0.6, 0.9, -0.3), floor(1.1, 1.4))
    shape = window_shape(box)
    assert shape.fall_after_rise_m == pytest.approx(0.2, abs=0.03)
    assert shape_reason(shape, Terrain.UP_STAIRS, CHECKS) is UnknownReason.OUT_OF_DISTRIBUTION
    # Only up stairs cannot fall: the same profile decided as down stairs is the class's business.
    assert shape_reason(shape, Terrain.DOWN_STAIRS, CHECKS) is None


def test_a_single_step_is_no_flight_and_on_level_ground_a_curb() -> None:
    curb = join(floor(0.3, 0.6), face(0.6, -0.5, -0.35), floor(0.6, 1.3, -0.35))
    shape = window_shape(curb)
    assert shape.single_step_m == pytest.approx(0.7, abs=0.03)
    ood = UnknownReason.OUT_OF_DISTRIBUTION
    assert shape.levels == 2
    assert shape_reason(shape, Terrain.LEVEL_GROUND, CHECKS, flight_lately=False) is ood
    assert shape_reason(shape, Terrain.UP_STAIRS, CHECKS, flight_lately=False) is ood
    # The same view at the top of a flight is its last step: the switch to level must show.
    assert shape_reason(shape, Terrain.LEVEL_GROUND, CHECKS, flight_lately=True) is None
    assert shape_reason(shape, Terrain.UP_STAIRS, CHECKS, flight_lately=True) is None
    kerb_down = join(floor(0.3, 0.6), floor(0.66, 1.3, -0.65))
    assert window_shape(kerb_down).single_step_m == pytest.approx(0.64, abs=0.03)
    # A flight shows its next riser within a tread's depth: never a single step.
    flight = window_shape(join(*up_stairs(0.5, 0.4, 0.15, 2)))
    assert flight.single_step_m == 0.0 and flight.levels == 3


def test_no_floor_and_too_little_window() -> None:
    canopy = join(floor(0.3, 1.0, -0.05))
    assert shape_reason(window_shape(canopy), Terrain.LEVEL_GROUND, CHECKS) is UnknownReason.NO_FLOOR
    strip = join(floor(0.3, 0.45))
    assert shape_reason(window_shape(strip), Terrain.UP_STAIRS, CHECKS) is UnknownReason.SHORT_WINDOW


def test_past_the_window_the_slab_carries_the_profile_on() -> None:
    # A box whose top fills the window's far end: its far side drops only past the window.
    box_window = join(floor(0.3, 0.6), face(0.6, -0.5, -0.3), floor(0.6, 1.3, -0.3))
    beyond = join(floor(1.6, 2.2))
    assert window_shape(box_window).fall_after_rise_m < CHECKS.max_fall_m
    shape = window_shape(box_window, beyond)
    assert shape.fall_after_rise_m == pytest.approx(0.2, abs=0.03)
    assert shape.extent_m == pytest.approx(1.0, abs=0.02)  # the window's own, not the slab's
    assert shape_reason(shape, Terrain.UP_STAIRS, CHECKS) is UnknownReason.OUT_OF_DISTRIBUTION
    # A curb down seen with 0.3 m of its lower side in the window runs on past it.
    kerb = join(floor(0.3, 1.0), floor(1.06, 1.3, -0.65))
    assert window_shape(kerb).single_step_m < CHECKS.min_step_run_m
    assert window_shape(kerb, join(floor(1.3, 2.3, -0.65))).single_step_m == pytest.approx(1.24, abs=0.03)
    # A face past the window is not the window's face.
    wall_beyond = join(face(1.6, -0.5, 0.5))
    assert window_shape(join(floor(0.3, 1.3)), wall_beyond).tallest_face_m < 0.05


def test_a_landing_tilted_by_a_levelling_error_does_not_fall_like_a_box() -> None:
    # The flight's last step and two metres of landing, tilted 3 degrees down: 10 cm lower at
    # its far end than at its near end, and no drop anywhere.
    xs = np.arange(0.6, 2.6, 0.005)
    landing = profile_points(xs, -0.33 - np.tan(np.radians(3.0)) * (xs - 0.6))
    shape = window_shape(np.concatenate([join(floor(0.3, 0.6), face(0.6, -0.5, -0.33)), landing]))
    assert shape.fall_after_rise_m < CHECKS.max_fall_m


def test_levels_are_found_from_neighbour_to_neighbour_so_a_levelling_tilt_keeps_them_apart() -> None:
    # 2 degrees of tilt over two metres lifts the far end 7 cm, more than the 10 cm curb's gap to
    # the near level's lowest points once both are sorted together.
    xs = np.arange(0.3, 2.3, 0.005)
    tilt = np.tan(np.radians(2.0)) * (xs - 0.3)
    zs = np.where(xs < 0.8, -0.5, -0.6) + tilt
    keep = (xs < 0.8) | (xs > 0.86)  # the curb's face looks away from the camera
    shape = window_shape(profile_points(xs[keep], zs[keep]))
    assert shape.levels == 2 and shape.single_step_m == pytest.approx(1.43, abs=0.03)
    # A stray low column splits no level; a box's top between two floors climbs only one step.
    box = join(floor(0.3, 0.6), face(0.6, -0.5, -0.3), floor(0.6, 0.9, -0.3), floor(1.1, 1.4))
    assert window_shape(box).levels == 2 and window_shape(box).single_step_m == 0.0
    stray = np.concatenate([join(floor(0.3, 1.3)), np.array([[0.81, -0.6]] * 4, dtype=np.float32)])
    assert window_shape(stray).levels == 1


def test_the_gate_holds_what_it_saw_and_a_step_no_flight_has_but_not_a_belief() -> None:
    gate = UnknownGate(UnknownConfig(release_frames=3))
    seen = UnknownReason.OUT_OF_DISTRIBUTION
    assert gate.update(seen, None, 0.99) is seen
    assert [gate.update(None, None, 0.99) for _ in range(3)] == [seen, seen, None]
    # A curb's step is held through the frames that look down at its foot...
    assert gate.update(None, UnknownReason.OUT_OF_DISTRIBUTION, 0.99) is UnknownReason.OUT_OF_DISTRIBUTION
    assert gate.update(None, None, 0.99) is UnknownReason.OUT_OF_DISTRIBUTION
    # ...until a flight comes into view: the step was its first.
    flight = WindowShape(1.0, 0.17, 0.5, 0.0, 0.0, levels=3)
    assert gate.flight_lately(flight, 1_000_000_000)
    assert gate.update(None, None, 0.99) is None
    # A flight ends the hold of a step, never of a face.
    gate.update(seen, None, 0.99)
    gate.flight_lately(flight, 1_100_000_000)
    assert gate.update(None, None, 0.99) is seen
    gate.reset()
    assert gate.update(None, None, 0.1) is UnknownReason.LOW_CONFIDENCE
    assert gate.update(None, None, 0.9) is None
    gate.update(seen, None, 0.9)
    gate.reset()
    assert gate.update(None, None, 0.9) is None
    # Too short a window is no sighting: it neither starts nor lifts an unknown.
    short = UnknownReason.SHORT_WINDOW
    assert gate.update(short, None, 0.9) is None
    assert gate.update(short, None, None, holding=False) is short  # nothing to hold yet
    gate.update(seen, None, 0.9)
    assert [gate.update(short, None, 0.9) for _ in range(5)] == [seen] * 5
    assert [gate.update(None, None, 0.9) for _ in range(3)] == [seen, seen, None]


def test_boxes_are_hit_where_they_stand() -> None:
    with pytest.raises(ValueError, match="z_max must exceed z_min"):
        Box(1.0, 1.2, -1.0, 1.0, 0.5, 0.5)
    wall = Box(2.0, 2.2, -4.0, 4.0, -0.1, 2.5)
    profile = TerrainProfile((TerrainSegment(Terrain.LEVEL_GROUND, 6.0),), obstacles=(wall,))
    pose = CameraPose(np.array([0.5, 0.0, 0.5]), camera_rotation(0.0, 0.0, 0.0))  # looking level ahead
    hits = raycast(profile, pose)
    centre = hits.range_m.reshape(171, 224)[85, 112]
    assert centre == pytest.approx(1.5, abs=0.01)
    # A curb raises everything beyond it.
    curbed = TerrainProfile((TerrainSegment(Terrain.LEVEL_GROUND, 6.0),), curbs=((2.0, 0.15),))
    assert curbed.height_at(1.9)[0] == pytest.approx(0.0) and curbed.height_at(2.1)[0] == pytest.approx(0.15)
    with pytest.raises(ValueError, match="curb"):
        TerrainProfile((TerrainSegment(Terrain.LEVEL_GROUND, 6.0),), curbs=((2.0, 0.0),))


def run_scene(kind: str, seed: int, enabled: bool = True) -> list[tuple[Estimate, float, float]]:
    """Per frame: the estimate, the share of the window blocked, and how far beyond the window's
    end the obstacle stands (negative: inside)."""
    config = load_config(None).pipeline
    config = config.model_copy(update={"unknown": config.unknown.model_copy(update={"enabled": enabled})})
    scene = draw_scene(kind, np.random.default_rng(seed))
    plan = ScenePlan(scene, seed)
    steps = list(plan.steps())
    truths = {s.frame.sequence: s.truth for s in steps}
    pipeline = Pipeline(config)
    pairs = paired_frames(merge_by_host_time([s.frame for s in steps], [i for s in steps for i in s.imu]),
                          Synchroniser(config.sync))  # fmt: skip
    return [(pipeline.process(f, i), blocked_share(truths[f.sequence], scene.face_s) or 0.0,
             scene.face_s - truths[f.sequence].window_end_s) for f, i in pairs]  # fmt: skip


@pytest.mark.parametrize("kind", ["wall", "legs"])
def test_a_wall_or_legs_ahead_are_unknown_not_a_class(kind: str) -> None:
    rows = run_scene(kind, 3)
    blocked = [e for e, share, _ in rows if e.valid and share >= BLOCKED_SHARE]
    # Before the obstacle first comes within 0.2 m of the window's end (the camera's heading is not
    # quite the walk's; after a sighting the answer is held unknown a while); the filter's first frames aside.
    first_sight = next(k for k, (_, _, beyond) in enumerate(rows) if beyond < 0.2)
    clear = [e for e, _, _ in rows[:first_sight] if e.valid][5:]
    assert len(blocked) >= 10 and len(clear) >= 10
    assert np.mean([e.mode == "unknown" for e in blocked]) >= 0.9
    assert all(e.filtered_class in {t.label for t in Terrain} for e in blocked)  # a mode to hold
    assert all(e.slope_deg is None and e.stair_height_m is None for e in blocked if e.mode == "unknown")
    assert np.mean([e.mode == "level_ground" for e in clear]) >= 0.9
    # Without the checks the same frames get a class: the test can tell the two apart.
    without = [e for e, share, _ in run_scene(kind, 3, enabled=False) if e.valid and share >= BLOCKED_SHARE]
    assert not any(e.mode == "unknown" for e in without)


def test_every_scene_kind_draws_and_renders() -> None:
    for kind in SCENE_KINDS:
        scene = draw_scene(kind, np.random.default_rng(1))
        plan = ScenePlan(scene, 1)
        last = plan.render(len(plan.frame_times) - 1)[1]
        assert scene.face_s - last.camera_s_m == pytest.approx(scene.stop_m, abs=0.05), kind
    with pytest.raises(ValueError, match="unknown scene kind"):
        draw_scene("piano", np.random.default_rng(1))


def test_the_running_median_network_is_the_median_of_five() -> None:
    from efrs_service.benchmarks.reference_shape import running_median5

    rng = np.random.default_rng(3)
    for n in (3, 5, 6, 40):
        values = rng.normal(size=n)
        padded = np.concatenate((values[:1], values[:1], values, values[-1:], values[-1:]))
        expected = values if n < 5 else np.median(np.lib.stride_tricks.sliding_window_view(padded, 5), axis=1)
        np.testing.assert_allclose(running_median5(values), expected)
