"""Stairs whose treads slope (outdoor drainage): the simulator keeps the nosings where they were."""

from __future__ import annotations

import math

import numpy as np
import pytest

from efrs_service.perception.classes import Terrain
from efrs_service.simulation.conditions import WalkConditions, sample_conditions
from efrs_service.simulation.terrain import TerrainProfile, TerrainSegment


def flight(slope_deg: float, kind: Terrain = Terrain.UP_STAIRS) -> TerrainProfile:
    stairs = TerrainSegment(kind, 1.2, tread_m=0.3, riser_m=0.15, tread_slope_deg=slope_deg)
    return TerrainProfile((TerrainSegment(Terrain.LEVEL_GROUND, 2.0), stairs, TerrainSegment(Terrain.LEVEL_GROUND, 2.0)))


@pytest.mark.parametrize("kind", [Terrain.UP_STAIRS, Terrain.DOWN_STAIRS])
def test_a_sloping_tread_tilts_between_nosings_that_keep_their_heights(kind: Terrain) -> None:
    flat, sloped = flight(0.0, kind), flight(2.0, kind)
    nosings = 2.0 + 0.3 * np.arange(5) + 1e-6  # just past each riser
    assert sloped.height_at(nosings) == pytest.approx(flat.height_at(nosings), abs=1e-6)
    mid = nosings[:-1] + 0.15
    assert sloped.height_at(mid) - flat.height_at(mid) == pytest.approx(0.15 * math.tan(math.radians(2.0)), abs=1e-6)
    stairs = sloped.placed[2]  # after the lead-in and the level approach
    assert stairs.kind is kind and stairs.tread_slope_deg == 2.0 and stairs.to_dict()["tread_slope_deg"] == 2.0


def test_tread_slopes_are_checked() -> None:
    with pytest.raises(ValueError, match="takes no tread_slope_deg"):
        TerrainSegment(Terrain.LEVEL_GROUND, 2.0, tread_slope_deg=1.0)
    with pytest.raises(ValueError, match=r"tread_slope_deg must lie in \[-5, 5\]"):
        TerrainSegment(Terrain.UP_STAIRS, 1.2, tread_m=0.3, riser_m=0.15, tread_slope_deg=6.0)
    with pytest.raises(ValueError, match="swallow its riser"):
        TerrainSegment(Terrain.UP_STAIRS, 4.0, tread_m=2.0, riser_m=0.1, tread_slope_deg=5.0)


def test_the_randomised_family_slopes_its_treads_and_keeps_earlier_draws() -> None:
    drawn = [sample_conditions(np.random.default_rng([seed, 12])) for seed in range(20)]
    assert all(1.0 <= abs(c.tread_slope_deg) <= 2.0 for c in drawn)
    assert {c.tread_slope_deg > 0 for c in drawn} == {True, False}
    segments = (TerrainSegment(Terrain.LEVEL_GROUND, 2.0), TerrainSegment(Terrain.DOWN_STAIRS, 1.2, tread_m=0.3,
                                                                            riser_m=0.15))  # fmt: skip
    sloped = WalkConditions(tread_slope_deg=1.5).slope_treads(segments)
    assert sloped[0] == segments[0] and sloped[1].tread_slope_deg == 1.5
    assert WalkConditions.from_dict(WalkConditions(tread_slope_deg=1.5).to_dict()).tread_slope_deg == 1.5
    assert WalkConditions.from_dict({"mount_error_deg": [1.0, 0.0]}).tread_slope_deg == 0.0


@pytest.mark.parametrize("kind", [Terrain.UP_STAIRS, Terrain.DOWN_STAIRS])
@pytest.mark.parametrize("slope_deg", [-2.0, 0.0, 1.5])
def test_the_truth_riser_height_is_the_distance_between_tread_planes(kind: Terrain, slope_deg: float) -> None:
    """The pipeline measures the perpendicular distance between tread planes (issue 12 part 5), so
    the walk's truth is that distance on the rendered profile, not the nominal riser."""
    from efrs_service.simulation.terrain import tread_plane_distance

    profile = flight(slope_deg, kind)
    stairs = profile.placed[2]
    a = math.radians(slope_deg)
    # Two points on each of two successive treads, read off the profile the camera sees.
    s = 2.0 + np.array([0.05, 0.25, 0.35, 0.55])
    z = profile.height_at(s)
    normal = np.array([-math.sin(a), math.cos(a)])
    first, second = np.column_stack((s[:2], z[:2])) @ normal, np.column_stack((s[2:], z[2:])) @ normal
    assert first[0] == pytest.approx(first[1], abs=1e-6) and second[0] == pytest.approx(second[1], abs=1e-6)
    assert tread_plane_distance(stairs) == pytest.approx(abs(second[0] - first[0]), abs=1e-6)
    if slope_deg == 0.0:
        assert tread_plane_distance(stairs) == pytest.approx(0.15)
