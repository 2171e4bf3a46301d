"""The walk simulator: geometry, conventions, clocks and truth of simulated pico flexx + IMU walks."""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from efrs_service.perception.classes import Terrain
from efrs_service.simulation.walk import (
    DEFAULT_MOUNT,
    FrameTruth,
    TerrainSegment,
    WalkPlan,
    WalkScenario,
    iter_walk,
    render_static,
    scenario,
    simulate_walk,
)
from efrs_service.simulation.walk_io import load_walk, save_walk

H, W = 171, 224
LEVEL = Terrain.LEVEL_GROUND


def quat_matrix(q) -> np.ndarray:
    """Independent of the simulator's own helper on purpose."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def ground_points(frame, imu, mount=DEFAULT_MOUNT) -> np.ndarray:
    """Valid points in the ground frame: x = optical axis on the horizontal, z up, origin at camera."""
    r_enu_cam = quat_matrix(imu.quaternion) @ mount
    p = frame.points[frame.confidence > 0].astype(float) @ r_enu_cam.T
    yaw = np.arctan2(r_enu_cam[1, 2], r_enu_cam[0, 2])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1], p[:, 2]], axis=1)


@pytest.fixture(scope="module")
def short_walk():
    sc = scenario("level_stairs_up_level_ramp_down", np.random.default_rng(3))
    return simulate_walk(sc, 11, duration_s=0.6)


def test_same_seed_same_walk_other_seed_other_walk(short_walk):
    sc = short_walk.scenario
    again = simulate_walk(sc, 11, duration_s=0.6)
    assert len(again.frames) == len(short_walk.frames) == 15
    for a, b in zip(short_walk.frames, again.frames, strict=True):
        assert np.array_equal(a.points, b.points) and np.array_equal(a.confidence, b.confidence)
        assert (a.device_time_ns, a.host_time_ns) == (b.device_time_ns, b.host_time_ns)
    assert short_walk.imu == again.imu
    assert short_walk.truths == again.truths
    other = simulate_walk(sc, 12, duration_s=0.6)
    assert not np.array_equal(other.frames[3].points, short_walk.frames[3].points)
    assert other.meta["heading_deg"] != short_walk.meta["heading_deg"]


def test_frames_shape_dtype_invalid_pixels_and_range(short_walk):
    for k, f in enumerate(short_walk.frames):
        assert f.points.shape == (H, W, 3) and f.points.dtype == np.float32
        assert f.confidence.shape == (H, W) and f.confidence.dtype == np.uint8
        assert f.sequence == k
        invalid = f.confidence == 0
        assert np.all(f.points[invalid] == 0.0)
        valid = ~invalid
        assert 0.5 < valid.mean() < 0.999  # dropouts exist, but most pixels return
        ranges = np.linalg.norm(f.points[valid].astype(float), axis=1)
        assert ranges.max() <= 4.0 + 1e-5 and ranges.min() > 0.05
        assert np.all(f.points[valid][:, 2] > 0)  # in front of the camera
    period = np.diff([f.device_time_ns for f in short_walk.frames])
    assert np.all(period == 40_000_000)  # 25 fps indoor
    latency = np.array([f.host_time_ns for f in short_walk.frames]) - short_walk.meta["host_clock_epoch_ns"]
    latency -= np.array([f.device_time_ns for f in short_walk.frames]) - short_walk.meta["camera_clock_epoch_ns"]
    assert np.all((latency >= 5_000_000) & (latency <= 15_000_000))


@pytest.mark.parametrize("heading", [0.0, 123.0, 301.0])
def test_level_ground_lies_at_minus_camera_height_in_enu(heading):
    mounts = [DEFAULT_MOUNT, DEFAULT_MOUNT @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])]
    for mount in mounts:
        frame, imu = render_static(
            [TerrainSegment(LEVEL, 20.0)], 0.5, 35.0, roll_deg=3.0, heading_deg=heading, distance_m=5.0,
            yaw_deg=2.0, mount=mount,
        )
        valid = frame.confidence > 0
        assert valid.mean() > 0.99
        enu = frame.points[valid].astype(float) @ (quat_matrix(imu.quaternion) @ mount).T
        assert np.abs(enu[:, 2] + 0.5).max() < 1e-4
        assert np.linalg.norm(imu.acceleration) == pytest.approx(9.81, abs=1e-9)
        # The walk heads along heading_deg (counter-clockwise from east) up to the 2 deg yaw.
        optical = (quat_matrix(imu.quaternion) @ mount)[:, 2]
        seen = np.degrees(np.arctan2(optical[1], optical[0]))
        assert abs((seen - heading - 2.0 + 180) % 360 - 180) < 1e-6


def test_walls_appear_at_their_distance():
    frame, imu = render_static([TerrainSegment(LEVEL, 20.0)], 0.5, 15.0, walls_m=(0.7, 0.9), distance_m=2.0)
    g = ground_points(frame, imu)
    on_floor = np.abs(g[:, 2] + 0.5) < 1e-4
    on_left, on_right = np.abs(g[:, 1] - 0.7) < 1e-4, np.abs(g[:, 1] + 0.9) < 1e-4
    assert on_left.sum() > 500 and on_right.sum() > 500
    assert np.all(on_floor | on_left | on_right)
    assert np.all(g[on_left | on_right, 2] >= -0.5 - 1e-4)


STAIRS = [
    TerrainSegment(LEVEL, 1.0),
    TerrainSegment(Terrain.UP_STAIRS, 1.8, tread_m=0.30, riser_m=0.15),
    TerrainSegment(LEVEL, 3.0),
]


def stair_levels(slab: np.ndarray, first_riser_x: float, h: float, sign: float) -> set[int]:
    """Check every slab point lies on 0.30 x 0.15 stairs (6 treads, 7 risers) seen from height h;
    return the treads (0 = floor before the flight) seen with at least 30 points."""
    risers = first_riser_x + 0.30 * np.arange(7)
    tread_index = np.searchsorted(risers, slab[:, 0], side="right")
    tread_z = -h + sign * 0.15 * tread_index
    on_tread = np.abs(slab[:, 2] - tread_z) < 1e-3
    on_riser = np.min(np.abs(slab[:, 0:1] - risers[None, :]), axis=1) < 1e-3
    assert np.all(on_tread | on_riser), "points off the stairs' surface"
    seen = tread_index[on_tread]
    return {int(i) for i in np.unique(seen) if np.sum(seen == i) >= 30}


@pytest.mark.parametrize("pitch", [20.0, 40.0, 60.0])
@pytest.mark.parametrize("heading", [0.0, 90.0, 217.0])
def test_stair_treads_appear_at_their_heights(pitch, heading):
    h, d = 0.5, 0.6  # camera 0.5 m above the floor, 0.4 m before the first riser
    frame, imu = render_static(STAIRS, h, pitch, heading_deg=heading, distance_m=d)
    g = ground_points(frame, imu)
    levels = stair_levels(g[np.abs(g[:, 1]) < 0.1], 1.0 - d, h, 1.0)
    # The lowest ray reaches the floor before the first riser only when pitched down enough,
    # and at 40 deg the top ray still ends on the second riser.
    expected = {20.0: {1, 2, 3}, 40.0: {0, 1}, 60.0: {0, 1}}[pitch]
    assert expected <= levels


def test_camera_right_above_a_riser_and_down_stairs():
    frame, imu = render_static(STAIRS, 0.5, 50.0, heading_deg=45.0, distance_m=1.0)
    g = ground_points(frame, imu)
    # Above the first riser the camera is 0.5 m above its top, i.e. over tread 1.
    assert {1, 2} <= stair_levels(g[np.abs(g[:, 1]) < 0.1], 0.0, 0.65, 1.0)
    down = [TerrainSegment(LEVEL, 1.0), TerrainSegment(Terrain.DOWN_STAIRS, 1.8, tread_m=0.30, riser_m=0.15),
            TerrainSegment(LEVEL, 3.0)]
    frame, imu = render_static(down, 0.5, 45.0, heading_deg=300.0, distance_m=1.1, roll_deg=-4.0)
    g = ground_points(frame, imu)
    assert {2, 3, 4, 7} <= stair_levels(g[np.abs(g[:, 1]) < 0.1], -0.1, 0.35, -1.0)


def test_imu_is_100hz_with_monotonic_clocks(short_walk):
    dev = np.array([s.device_time_ns for s in short_walk.imu])
    host = np.array([s.host_time_ns for s in short_walk.imu])
    assert len(dev) >= 65
    assert np.all(np.abs(np.diff(dev) - 10_000_000) <= 1)
    assert np.all(np.diff(host) > 0)
    assert [s.packet_counter for s in short_walk.imu] == list(range(len(dev)))
    q = np.array([s.quaternion for s in short_walk.imu])
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    # IMU samples cover the first frame's exposure and the IMU clock has a constant offset.
    offset = short_walk.meta["imu_clock_epoch_ns"] - short_walk.meta["camera_clock_epoch_ns"]
    assert offset != 0 and abs(offset) <= 5_000_000_000
    assert dev[0] - offset < short_walk.frames[0].device_time_ns
    latency = host - short_walk.meta["host_clock_epoch_ns"] - (dev - short_walk.meta["imu_clock_epoch_ns"])
    assert np.all((latency >= 1_000_000) & (latency <= 3_000_000))
    # Pitch of the optical axis swings through the gait (noise-free attitude error < 1 deg).
    optical = np.array([(quat_matrix(s.quaternion) @ DEFAULT_MOUNT)[:, 2] for s in short_walk.imu])
    pitch = np.degrees(np.arcsin(-optical[:, 2]))
    assert pitch.max() - pitch.min() > 15


def test_truth_follows_the_scenario_and_transitions_are_in_order():
    sc = dataclasses.replace(scenario("level_stairs_up_level_ramp_down", np.random.default_rng(3)), fps=5.0)
    plan = WalkPlan(sc, 5)
    kinds = [s.kind for s in sc.segments]
    transitions = plan.transitions
    assert [(t.from_class, t.to_class) for t in transitions] == list(itertools.pairwise(kinds))
    assert all(a.time_s < b.time_s for a, b in itertools.pairwise(transitions))
    starts = np.cumsum([0.0] + [s.effective_length_m for s in sc.segments])[1:-1]
    assert np.allclose([t.distance_m for t in transitions], starts)
    truths = [step.truth for step in plan.steps()]
    assert truths[-1].camera_s_m == pytest.approx(plan.profile.end_s, abs=0.3)
    pure = [t.label for t in truths if t.pure]
    collapsed = [k for i, k in enumerate(pure) if i == 0 or pure[i - 1] != k]
    assert collapsed == kinds
    stairs, ramp = sc.segments[1], sc.segments[3]
    for t in truths:
        assert t.window_end_s - t.window_start_s == pytest.approx(1.0)
        assert t.window_start_s >= t.camera_s_m - 0.05
        if t.label is Terrain.UP_STAIRS:
            assert (t.stair_width_m, t.stair_height_m, t.slope_deg) == (stairs.tread_m, stairs.riser_m, None)
        elif t.label is Terrain.DOWN_RAMP:
            assert t.slope_deg == ramp.slope_deg and t.stair_width_m is None
        else:
            assert t.slope_deg == 0.0
        upcoming = [i for i, tr in enumerate(transitions) if tr.time_s > t.t_s]
        assert t.next_transition == (upcoming[0] if upcoming else None)
    # The camera sees the stairs before the foot gets there.
    first_stairs = next(t.t_s for t in truths if t.label is Terrain.UP_STAIRS and t.pure)
    assert first_stairs < transitions[0].time_s - 0.2
    # What is in view of the window: shares of its points, and only of classes the window covers.
    for t in truths:
        if t.window_visible:
            assert sum(t.visible_fractions) == pytest.approx(1.0)
            assert all(v == 0 or c > 0 for v, c in zip(t.visible_fractions, t.class_fractions, strict=True))
    # Climbing, the landing above covers the window before it is in view.
    top = transitions[1]
    hidden = [t for t in truths if t.t_s < top.time_s and t.class_fractions[Terrain.LEVEL_GROUND] > 0.3]
    assert hidden and min(t.visible_fractions[Terrain.LEVEL_GROUND] - t.class_fractions[Terrain.LEVEL_GROUND]
                          for t in hidden) < -0.2
    assert FrameTruth.from_dict(truths[0].to_dict()) == truths[0]


def test_heading_changes_only_the_imu_yaw():
    sc = scenario("ramp_up_level_stairs_down", np.random.default_rng(8))
    a = simulate_walk(sc, 4, duration_s=0.5, heading_deg=0.0)
    b = simulate_walk(sc, 4, duration_s=0.5, heading_deg=217.0)
    assert a.meta["heading_deg"] == 0.0 and b.meta["heading_deg"] == 217.0
    for k in (0, 6, 12):
        fa, fb = a.frames[k], b.frames[k]
        assert np.array_equal(fa.points, fb.points)
        # The sample received just before the frame, as a latest-sample sync would pick it.
        ia = max((s for s in a.imu if s.host_time_ns <= fa.host_time_ns), key=lambda s: s.host_time_ns)
        ib = max((s for s in b.imu if s.host_time_ns <= fb.host_time_ns), key=lambda s: s.host_time_ns)
        assert not np.allclose(ia.quaternion, ib.quaternion)
        assert np.allclose(ground_points(fa, ia), ground_points(fb, ib), atol=1e-5)


def test_random_heading_per_walk_and_noise_levels():
    sc = scenario("level", np.random.default_rng(0))
    headings = {WalkPlan(sc, seed).heading_deg for seed in range(4)}
    assert len(headings) == 4
    frame_clean, _ = render_static([TerrainSegment(LEVEL, 20.0)], 0.5, 30.0, distance_m=3.0)
    frame_noisy, _ = render_static([TerrainSegment(LEVEL, 20.0)], 0.5, 30.0, distance_m=3.0, noise=True, seed=2)
    both = (frame_clean.confidence > 0) & (frame_noisy.confidence > 0)
    r_clean = np.linalg.norm(frame_clean.points[both].astype(float), axis=1)
    r_noisy = np.linalg.norm(frame_noisy.points[both].astype(float), axis=1)
    rel = (r_noisy - r_clean) / r_clean
    assert 0.007 < rel.std() < 0.014  # about 1 % of range
    dropped = (frame_clean.confidence > 0) & (frame_noisy.confidence == 0)
    assert 0.001 < dropped.mean() < 0.02


def test_flying_pixels_fill_depth_edges():
    segments = [TerrainSegment(LEVEL, 1.0), TerrainSegment(Terrain.DOWN_STAIRS, 1.5, tread_m=0.3, riser_m=0.18),
                TerrainSegment(LEVEL, 3.0)]
    clean, imu = render_static(segments, 0.5, 25.0, distance_m=0.5)
    noisy, imu_n = render_static(segments, 0.5, 25.0, distance_m=0.5, noise=True, seed=1)
    # Down stairs hide their risers: the clean view has empty height bands between treads,
    # mixed pixels at the tread edges put points into them.
    def between_treads(frame, sample):
        g = ground_points(frame, sample)
        g = g[(np.abs(g[:, 1]) < 0.3) & (g[:, 0] < 2.0)]
        z = g[:, 2] + 0.5
        return np.sum((z < -0.04) & (z > -0.14))
    assert between_treads(clean, imu) == 0
    assert between_treads(noisy, imu_n) > 30


def test_iter_walk_matches_simulate_walk(short_walk):
    steps = list(iter_walk(short_walk.scenario, 11, duration_s=0.6))
    assert [s.truth for s in steps] == short_walk.truths
    assert [i for s in steps for i in s.imu] == short_walk.imu
    for step in steps:
        assert all(i.host_time_ns <= step.frame.host_time_ns for i in step.imu)


def test_save_and_load_round_trip(short_walk, tmp_path):
    path = save_walk(short_walk, tmp_path / "walk.npz")
    back = load_walk(path)
    assert back.scenario == short_walk.scenario
    assert back.truths == short_walk.truths and back.transitions == short_walk.transitions
    assert back.imu == short_walk.imu and back.meta == short_walk.meta
    assert np.array_equal(back.mount, short_walk.mount)
    for a, b in zip(short_walk.frames, back.frames, strict=True):
        assert np.array_equal(a.points, b.points) and np.array_equal(a.confidence, b.confidence)
        assert (a.device_time_ns, a.host_time_ns, a.sequence) == (b.device_time_ns, b.host_time_ns, b.sequence)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match=r"junk\.npz"):
        load_walk(tmp_path / "junk.npz")


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="signed"):
        TerrainSegment(Terrain.DOWN_RAMP, 3.0, slope_deg=8.0)
    with pytest.raises(ValueError, match="riser_m"):
        TerrainSegment(Terrain.UP_STAIRS, 3.0, tread_m=0.3)
    with pytest.raises(ValueError, match="unknown scenario"):
        scenario("moon_walk", np.random.default_rng(0))
    with pytest.raises(ValueError, match="mount"):
        render_static([TerrainSegment(LEVEL, 5.0)], 0.5, 30.0, mount=np.eye(3) * 2)
    with pytest.raises(ValueError, match="fps"):
        WalkScenario("x", (TerrainSegment(LEVEL, 5.0),), "indoor", 0.0)
    with pytest.raises(ValueError, match="duration_s"):
        simulate_walk(scenario("level"), 0, duration_s=-1.0)


@pytest.mark.parametrize("name", ["random", "random_outdoor", "ramp_up_level_stairs_down_outdoor"])
def test_builtin_scenarios_stay_within_the_ranges(name):
    for seed in range(5):
        sc = scenario(name, np.random.default_rng(seed))
        assert sc.fps == (15.0 if sc.environment == "outdoor" else 25.0)
        assert sc.segments[0].kind is LEVEL and sc.segments[-1].kind is LEVEL
        for seg in sc.segments:
            if seg.kind.is_stairs:
                assert 0.25 <= seg.tread_m <= 0.40 and 0.10 <= seg.riser_m <= 0.20
            elif seg.kind is not LEVEL:
                assert 4.0 <= abs(seg.slope_deg) <= 16.0
        kinds = [s.kind for s in sc.segments]
        assert all(a != b for a, b in itertools.pairwise(kinds))
