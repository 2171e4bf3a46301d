"""Issue 14: the next terrain change's distance and time. The edge search on hand-made profiles
(one riser, one slope break, none), the tracker on edges that close at a known speed, and a
short simulated walk through the real pipeline against the simulator's change truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from efrs_service.config import CountdownConfig, load_config
from efrs_service.evaluation.countdown import countdown_metrics
from efrs_service.evaluation.sequences import simulated_sequence
from efrs_service.perception.change_point import Edge, EdgeKind, Profile, find_edges
from efrs_service.perception.classes import Terrain
from efrs_service.perception.countdown import CountdownTracker, next_change

LEVEL, UP_STAIRS, DOWN_STAIRS = Terrain.LEVEL_GROUND, Terrain.UP_STAIRS, Terrain.DOWN_STAIRS
UP_RAMP, DOWN_RAMP = Terrain.UP_RAMP, Terrain.DOWN_RAMP
FLOOR_Z = -0.5  # the floor below a knee camera
DENSITY = 400  # slab points per metre of surface, about a pico flexx's at 1 m


def surface(rng: np.random.Generator, x0: float, x1: float, z0: float, z1: float, noise_m: float = 0.004) -> np.ndarray:
    """Points along a straight piece of profile from (x0, z0) to (x1, z1), with range-like noise."""
    n = max(int(math.hypot(x1 - x0, z1 - z0) * DENSITY), 2)
    u = rng.uniform(0.0, 1.0, n)
    x = x0 + u * (x1 - x0) + rng.normal(0.0, noise_m, n)
    z = z0 + u * (z1 - z0) + rng.normal(0.0, noise_m, n)
    return np.stack([x, z], axis=1).astype(np.float32)


def up_flight(rng: np.random.Generator, first_riser_m: float, steps: int = 4, tread_m: float = 0.3,
              riser_m: float = 0.17, start_m: float = 0.4) -> np.ndarray:  # fmt: skip
    parts = [surface(rng, start_m, first_riser_m, FLOOR_Z, FLOOR_Z)]
    for k in range(steps):
        x, z = first_riser_m + k * tread_m, FLOOR_Z + k * riser_m
        parts.append(surface(rng, x, x, z, z + riser_m))  # the riser's face, seen from below
        parts.append(surface(rng, x, x + tread_m, z + riser_m, z + riser_m))
    return np.concatenate(parts)


def down_flight(rng: np.random.Generator, nosing_m: float, steps: int = 4, tread_m: float = 0.3,
                riser_m: float = 0.17, start_m: float = 0.4) -> np.ndarray:  # fmt: skip
    """A knee camera sees each tread below a nosing only past the nosing's shadow."""
    parts = [surface(rng, start_m, nosing_m, FLOOR_Z, FLOOR_Z)]
    for k in range(1, steps + 1):
        x, z = nosing_m + (k - 1) * tread_m, FLOOR_Z - k * riser_m
        shadow = tread_m * 0.4
        parts.append(surface(rng, x + shadow, x + tread_m, z, z))
    return np.concatenate(parts)


def ramp(rng: np.random.Generator, break_m: float, slope_deg: float, end_m: float = 2.4,
         start_m: float = 0.4) -> np.ndarray:  # fmt: skip
    rise = math.tan(math.radians(slope_deg)) * (end_m - break_m)
    return np.concatenate([surface(rng, start_m, break_m, FLOOR_Z, FLOOR_Z),
                           surface(rng, break_m, end_m, FLOOR_Z, FLOOR_Z + rise)])  # fmt: skip


def edges_of(points: np.ndarray) -> Profile:
    profile = find_edges(points, 0.3, 2.5)
    assert profile is not None
    return profile


# -- the edge search on hand-made profiles ---------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_level_ground_has_no_edge_and_no_change(seed: int) -> None:
    rng = np.random.default_rng(seed)
    profile = edges_of(surface(rng, 0.4, 2.4, FLOOR_Z, FLOOR_Z, noise_m=0.006))
    assert profile.edges == ()
    assert profile.near_m == pytest.approx(0.4, abs=0.03) and profile.far_m == pytest.approx(2.4, abs=0.03)
    assert next_change(profile, LEVEL, 3.0) is None


@pytest.mark.parametrize("riser_m", [0.6, 1.0, 1.45])
def test_one_riser_is_found_where_it_stands(riser_m: float) -> None:
    profile = edges_of(up_flight(np.random.default_rng(1), riser_m))
    first = profile.edges[0]
    assert first.kind is EdgeKind.STEP_UP
    assert first.x_m == pytest.approx(riser_m, abs=0.02)
    assert first.rise_m == pytest.approx(0.17, abs=0.02)
    found = next_change(profile, LEVEL, 3.0)
    assert found is not None and found[0].x_m == pytest.approx(riser_m, abs=0.02) and found[1] is UP_STAIRS


def test_a_down_flight_starts_at_its_first_nosing() -> None:
    profile = edges_of(down_flight(np.random.default_rng(2), 0.9))
    assert profile.edges[0].kind is EdgeKind.STEP_DOWN and profile.edges[0].rise_m < -0.1
    found = next_change(profile, LEVEL, 3.0)
    assert found is not None and found[1] is DOWN_STAIRS
    assert found[0].x_m == pytest.approx(0.9, abs=0.03)


def test_a_single_step_is_a_curb_not_stairs() -> None:
    rng = np.random.default_rng(3)
    points = np.concatenate([surface(rng, 0.4, 1.0, FLOOR_Z, FLOOR_Z), surface(rng, 1.0, 1.0, FLOOR_Z, FLOOR_Z + 0.12),
                             surface(rng, 1.0, 2.4, FLOOR_Z + 0.12, FLOOR_Z + 0.12)])  # fmt: skip
    profile = edges_of(points)
    assert [e.kind for e in profile.edges] == [EdgeKind.STEP_UP]
    assert next_change(profile, LEVEL, 3.0) is None


@pytest.mark.parametrize(("slope_deg", "expected"), [(8.0, UP_RAMP), (-8.0, DOWN_RAMP), (5.0, UP_RAMP)])
def test_one_slope_break_is_found_and_read_as_a_ramp(slope_deg: float, expected: Terrain) -> None:
    profile = edges_of(ramp(np.random.default_rng(4), 1.0, slope_deg))
    breaks = [e for e in profile.edges if e.kind is EdgeKind.BREAK]
    assert len(breaks) == 1
    assert breaks[0].x_m == pytest.approx(1.0, abs=0.08)
    assert breaks[0].slope_after_deg - breaks[0].slope_before_deg == pytest.approx(slope_deg, abs=1.0)
    found = next_change(profile, LEVEL, 3.0)
    assert found is not None and found[1] is expected and found[0].x_m == pytest.approx(1.0, abs=0.08)


def test_from_a_ramp_the_change_is_where_it_levels_out() -> None:
    rng = np.random.default_rng(6)
    rise = math.tan(math.radians(8.0)) * 0.8
    points = np.concatenate([surface(rng, 0.4, 1.2, FLOOR_Z, FLOOR_Z + rise),
                             surface(rng, 1.2, 2.4, FLOOR_Z + rise, FLOOR_Z + rise)])  # fmt: skip
    profile = edges_of(points)
    found = next_change(profile, UP_RAMP, 3.0)
    assert found is not None and found[1] is LEVEL and found[0].x_m == pytest.approx(1.2, abs=0.08)
    # The same break read from level ground would be a descent: the underfoot decides the reading.
    assert next_change(profile, LEVEL, 3.0) is not None


def test_on_a_flight_the_change_is_the_last_riser_before_a_landing() -> None:
    rng = np.random.default_rng(7)
    points = up_flight(rng, 0.5, steps=3)  # risers at 0.5, 0.8, 1.1; the top runs on
    top = FLOOR_Z + 3 * 0.17
    points = np.concatenate([points, surface(rng, 1.4, 2.4, top, top)])
    found = next_change(edges_of(points), UP_STAIRS, 3.0)
    assert found is not None and found[1] is LEVEL and found[0].x_m == pytest.approx(1.1, abs=0.02)
    # A flight that runs out of view has no end in view yet.
    assert next_change(edges_of(up_flight(rng, 0.5, steps=6)), UP_STAIRS, 3.0) is None


def test_too_few_points_give_no_profile() -> None:
    assert find_edges(np.zeros((0, 2), np.float32), 0.3, 2.5) is None
    assert find_edges(surface(np.random.default_rng(8), 0.4, 0.45, FLOOR_Z, FLOOR_Z)[:5], 0.3, 2.5) is None


# -- the tracker ------------------------------------------------------------------------------------


def riser_profile(x_m: float, near_m: float = 0.4, far_m: float = 2.4) -> Profile:
    edges = (Edge(x_m, EdgeKind.STEP_UP, 0.0, 0.0, 0.17), Edge(x_m + 0.3, EdgeKind.STEP_UP, 0.0, 0.0, 0.17))
    return Profile(edges, near_m, far_m)


FPS = 25.0


def walk_towards(tracker: CountdownTracker, start_m: float, speed: float, seconds: float, t0: float = 0.0,
                 seen=lambda d: True) -> list:  # fmt: skip
    out = []
    for k in range(int(seconds * FPS)):
        t = t0 + k / FPS
        d = start_m - speed * (t - t0)
        out.append((t, d, tracker.update(t, riser_profile(d) if seen(d) else None, LEVEL)))
    return out


def test_a_change_is_reported_once_confirmed_and_timed_once_the_speed_settles() -> None:
    config = CountdownConfig()
    tracker = CountdownTracker(config)
    rows = walk_towards(tracker, 2.0, 1.1, 1.6)
    first = [c for _, _, c in rows[: config.confirm_hits - 1]]
    assert all(c.distance_m is None and c.time_s is None for c in first)
    reported = [(d, c) for _, d, c in rows if c.distance_m is not None]
    assert len(reported) == len(rows) - (config.confirm_hits - 1)
    assert all(c.to_class is UP_STAIRS and abs(c.distance_m - d) < 0.02 for d, c in reported)
    # The filter's own sd (under 2 cm here) with what it cannot model, in proportion to the distance.
    model = config.distance_model_sd
    assert all(model * d <= c.distance_sd_m < model * d + 0.02 for d, c in reported)
    # A prior speed of 1 +- 0.5 m/s is no time: it is given only once the edge's motion settled it.
    assert reported[0][1].time_s is None and reported[0][1].speed_mps is None
    timed = [(d, c) for d, c in reported if c.time_s is not None]
    assert timed, "the speed never settled on 1.6 s of a steadily closing edge"
    for d, c in timed:
        assert c.speed_mps == pytest.approx(1.1, abs=0.05)
        assert c.time_s == pytest.approx(d / 1.1, abs=0.05)
        assert c.time_sd_s is not None and config.time_model_sd * c.time_s <= c.time_sd_s < config.time_model_sd * c.time_s + 0.05


def test_passing_the_change_puts_its_terrain_underfoot_and_carries_the_speed_as_a_guess() -> None:
    tracker = CountdownTracker(CountdownConfig())
    tracker.update(0.0, None, LEVEL)
    assert tracker.underfoot is LEVEL
    rows = walk_towards(tracker, 1.5, 1.0, 1.6, seen=lambda d: d > 0.45)  # below the view's near edge: coasting
    passed = [t for t, d, c in rows if c.distance_m is None and t > 0.5]
    assert passed and tracker.underfoot is UP_STAIRS
    # Coasting under the view, the distance keeps closing until the camera is over the riser.
    coasting = [(d, c) for _, d, c in rows if d <= 0.45 and c.distance_m is not None]
    assert coasting and all(abs(c.distance_m - d) < 0.05 for d, c in coasting)
    # The speed carries over as the next track's prior, but stairs are walked slower than level
    # ground: on the new terrain it is a guess, not a settled speed, until an edge there settles it.
    assert tracker.update(rows[-1][0] + 0.04, None, UP_STAIRS).speed_mps is None
    follow = walk_towards(tracker, 0.9, 0.6, 0.2, t0=rows[-1][0] + 0.08)
    assert follow[0][2].distance_m is None  # a new edge waits for its confirmation
    assert tracker._speed_at(follow[-1][0])[0] == pytest.approx(1.0, abs=0.05)


def test_an_edge_that_vanishes_in_plain_view_is_dropped() -> None:
    config = CountdownConfig()
    tracker = CountdownTracker(config)
    rows = walk_towards(tracker, 1.8, 1.0, 0.4)
    assert rows[-1][2].distance_m is not None
    empty = Profile((), 0.4, 2.4)  # the view covers where the edge should be, and shows none
    t = rows[-1][0]
    gone = [tracker.update(t + k / FPS, empty, LEVEL) for k in range(1, int(FPS))]
    assert gone[-1].distance_m is None and tracker.underfoot is LEVEL
    dropped_after = next(k for k, c in enumerate(gone, 1) if c.distance_m is None) / FPS
    assert dropped_after <= config.lost_in_view_s + 2 / FPS


def test_a_curb_or_unknown_underfoot_reports_nothing() -> None:
    tracker = CountdownTracker(CountdownConfig())
    curb = Profile((Edge(1.0, EdgeKind.STEP_UP, 0.0, 0.0, 0.12),), 0.4, 2.4)
    assert all(tracker.update(k / FPS, curb, LEVEL).distance_m is None for k in range(20))
    fresh = CountdownTracker(CountdownConfig())
    assert all(fresh.update(k / FPS, riser_profile(1.5), None).distance_m is None for k in range(5))
    assert fresh.underfoot is None


# -- a short simulated walk through the real pipeline -----------------------------------------------


@pytest.fixture(scope="module")
def stairs_walk():
    config = load_config(None).pipeline
    return simulated_sequence(("level_stairs_up_level_ramp_down", 14, 12.0, config))


def test_a_simulated_walk_reports_the_change_close_to_its_truth(stairs_walk) -> None:
    figures = countdown_metrics([stairs_walk])
    assert figures is not None, "the simulated walk carries no change truth"
    distance, time, silent = figures["distance"], figures["time"], figures["silent"]
    assert distance["frames"] >= 20 and distance["given"] >= 0.5, distance
    assert distance["median"] <= 0.05 and distance["p90"] <= 0.15, distance
    assert distance["class_right"] >= 0.95, distance
    assert time["count"] >= 5 and time["median"] <= 0.15, time
    assert silent["frames"] >= 20 and silent["share"] >= 0.97, silent
    # The published sds cover the errors about as a calibrated sd would (68 % / 95 %).
    assert distance["within_1sd"] >= 0.55 and distance["within_2sd"] >= 0.85, distance
    assert time["within_1sd"] >= 0.55 and time["within_2sd"] >= 0.85, time


def test_the_countdown_is_null_or_whole_per_frame(stairs_walk) -> None:
    est = stairs_walk.countdown
    distance, distance_sd, _to, time, time_sd = est.T
    # A distance always comes with its sd and class; a time only with a distance, and with its sd.
    assert np.array_equal(np.isfinite(distance), np.isfinite(distance_sd))
    assert np.array_equal(np.isfinite(distance), est[:, 2] >= 0)
    assert not (np.isfinite(time) & ~np.isfinite(distance)).any()
    assert np.array_equal(np.isfinite(time), np.isfinite(time_sd))
    assert (distance[np.isfinite(distance)] >= 0).all() and (time[np.isfinite(time)] >= 0).all()


def test_a_clock_that_steps_back_starts_the_tracker_afresh() -> None:
    tracker = CountdownTracker(CountdownConfig())
    rows = walk_towards(tracker, 1.8, 1.0, 0.6, t0=50.0)
    assert rows[-1][2].distance_m is not None
    # Back to an earlier time (a device clock restarted): nothing tracked before is reported as
    # fresh, and a change seen afterwards waits for its confirmation like any other.
    after = tracker.update(10.0, riser_profile(1.2), LEVEL)
    assert after.distance_m is None and after.time_s is None
    empty = [tracker.update(10.0 + k / FPS, None, LEVEL) for k in range(1, 40)]
    assert all(c.distance_m is None for c in empty)
