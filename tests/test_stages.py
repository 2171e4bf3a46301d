"""Each pipeline stage against hand-made geometry with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from efrs_service.perception.alignment import (
    OrientationError,
    ground_rotation,
    ground_slab,
    quaternion_to_matrix,
    to_ground,
    valid_points,
)
from efrs_service.perception.filters import CausalMedianFilter, RawArgmax, centred_median
from efrs_service.perception.projection import Window, binary_image, crop_window, side_view_slab
from efrs_service.perception.slope import slope_deg
from efrs_service.perception.stairs import estimate_stairs, tread_lines
from tests.scenes import MOUNT, pose_scene, surface_profile


def ground_points(kind: str, pitch: float, heading: float, roll: float = 0.0, **geometry: float) -> np.ndarray:
    """All ground-frame points through the readable forms: the oracle for `ground_slab`."""
    frame, imu = pose_scene(surface_profile(kind, **geometry), pitch, roll, heading)
    rotation = ground_rotation(imu.quaternion, MOUNT)
    return to_ground(valid_points(frame.points, frame.confidence, 4.0), rotation)


def slab(kind: str, pitch: float, heading: float, roll: float = 0.0, half_width: float = 0.1, **geometry: float
         ) -> np.ndarray:  # fmt: skip
    """The side-view slab as the pipeline makes it (`ground_slab`, flying-pixel filter off)."""
    frame, imu = pose_scene(surface_profile(kind, **geometry), pitch, roll, heading)
    return ground_slab(frame.points, frame.confidence, ground_rotation(imu.quaternion, MOUNT), half_width, 4.0)[0]


def _rows(xz: np.ndarray) -> np.ndarray:
    """Rows in a canonical order: by x to the millimetre (a riser's points share an x that float32
    and float64 round differently), then by z."""
    return xz[np.lexsort((xz[:, 1], np.round(xz[:, 0], 3)))]


SCENES = {"level": {}, "ramp": {"slope_deg": 8.0, "start": 0.3},
          "stairs": {"tread": 0.3, "riser": 0.15, "start": 0.5}}  # fmt: skip


@pytest.mark.parametrize("kind", sorted(SCENES))
@pytest.mark.parametrize("pitch, heading, roll", [(20.0, 0.0, 0.0), (45.0, 123.0, 4.0), (60.0, -45.0, -3.0)])
def test_ground_slab_is_the_readable_stages_composed(kind: str, pitch: float, heading: float, roll: float) -> None:
    # The scenes' pixel rows fall exactly on |y| = 0.1, where float32 and float64 round apart.
    production = slab(kind, pitch, heading, roll, half_width=0.1037, **SCENES[kind])
    oracle = side_view_slab(ground_points(kind, pitch, heading, roll, **SCENES[kind]), 0.1037)
    assert production.shape == oracle.shape and production.shape[0] > 100
    np.testing.assert_allclose(_rows(production), _rows(oracle), atol=2e-5)


def test_ground_slab_on_a_broken_frame_keeps_what_valid_points_keeps() -> None:
    rng = np.random.default_rng(5)
    points = rng.uniform(-1.5, 3.0, (171, 224, 3)).astype(np.float32)
    points[..., 1] *= 0.05  # most pixels near the slab, some outside it
    confidence = rng.integers(0, 3, (171, 224)).astype(np.uint16)
    points[rng.random((171, 224)) < 0.05] = np.nan
    points[rng.random((171, 224)) < 0.02] = np.inf
    points[rng.random((171, 224)) < 0.03] = 0.0  # the zero point: no measurement
    points[:5] *= 3  # beyond max_range
    rotation = ground_rotation((0.93, -0.35, 0.05, 0.02), MOUNT)
    xz, measured = ground_slab(points, confidence, rotation, 0.1, 4.0)
    oracle = side_view_slab(to_ground(valid_points(points, confidence, 4.0), rotation), 0.1)
    assert xz.shape == oracle.shape and xz.shape[0] > 1000
    np.testing.assert_allclose(_rows(xz), _rows(oracle), atol=2e-5)
    finite = np.isfinite(points).all(axis=2)
    assert measured == int(np.count_nonzero((confidence > 0) & finite))


@pytest.mark.parametrize("heading", [0.0, 90.0, 217.0, -45.0])
@pytest.mark.parametrize("pitch", [10.0, 35.0, 60.0])
def test_alignment_levels_ground_whatever_the_heading(pitch: float, heading: float) -> None:
    pts = ground_points("level", pitch, heading, roll=4.0)
    assert pts.shape[0] > 1000
    np.testing.assert_allclose(pts[:, 2], -0.5, atol=1e-4)
    # x is forward along the walk, whatever the compass says.
    assert np.all(pts[:, 0] > 0.0)
    assert abs(float(np.mean(pts[:, 1]))) < 0.05


def test_alignment_keeps_camera_at_origin_and_is_a_rotation() -> None:
    q = (0.9, 0.1, -0.3, 0.2)
    r = ground_rotation(q, MOUNT)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(r), 1.0)
    # Ground x has no lateral component of the optical axis.
    assert abs((r @ np.array([0.0, 0.0, 1.0]))[1]) < 1e-12


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (np.nan, 0.0, 0.0, 1.0), (1.0, 0.0, 0.0)])
def test_bad_quaternion_is_a_clear_error(q) -> None:
    with pytest.raises(OrientationError, match="quaternion"):
        quaternion_to_matrix(q)


def test_valid_points_drops_invalid_nan_and_far() -> None:
    pts = np.array([[[0, 0, 1], [np.nan, 0, 1], [0, 0, 9], [0, 0, 2]]], dtype=np.float32)
    conf = np.array([[10, 10, 10, 0]], dtype=np.uint8)
    out = valid_points(pts, conf, 4.0)
    np.testing.assert_array_equal(out, [[0, 0, 1]])


def test_slab_keeps_only_the_side_view() -> None:
    pts = np.array([[1.0, 0.05, 0.2], [1.0, -0.099, 0.3], [1.0, 0.1, 0.4], [1.0, -0.5, 0.5]], dtype=np.float32)
    np.testing.assert_allclose(side_view_slab(pts, 0.1), [[1.0, 0.2], [1.0, 0.3]])


def test_window_crops_x_before_taking_z_min() -> None:
    near = np.column_stack((np.linspace(0.3, 1.2, 50), np.zeros(50)))
    far_low = np.array([[2.5, -1.5], [3.0, -2.0]])  # a flight going down, beyond the window
    window = crop_window(np.vstack((near, far_low)), 1.0)
    assert window.x_min == pytest.approx(0.3)
    assert window.z_min == pytest.approx(0.0)
    image = binary_image(window, 0.01, 100)
    assert image.sum() == 50 - np.count_nonzero(near[:, 0] >= 1.3)
    assert image[0].sum() > 0 and image[1:].sum() == 0


def test_binary_image_pixels_follow_eq3() -> None:
    pts = np.array([[0.0, 0.0], [0.005, 0.0], [0.015, 0.0], [0.5, 0.25], [0.999, 0.999]])
    image = binary_image(Window(pts, 0.0, 0.0), 0.01, 100)
    assert image.dtype == np.uint8 and image.shape == (100, 100)
    assert image[0, 0] == 1 and image[0, 1] == 1 and image[25, 50] == 1 and image[99, 99] == 1
    assert image.sum() == 4


def test_binary_image_of_nothing_is_empty() -> None:
    assert binary_image(crop_window(np.zeros((0, 2)), 1.0), 0.01, 100).sum() == 0


@pytest.mark.parametrize("heading", [0.0, 123.0])
@pytest.mark.parametrize("pitch", [20.0, 45.0])
def test_twelve_degree_ramp(pitch: float, heading: float) -> None:
    window = crop_window(slab("ramp", pitch, heading, slope_deg=12.0, start=0.0), 1.0)
    assert slope_deg(window.points) == pytest.approx(12.0, abs=0.05)
    down = slab("ramp", pitch, heading, slope_deg=-12.0, start=0.0)
    assert slope_deg(crop_window(down, 1.0).points) == pytest.approx(-12.0, abs=0.05)


def test_slope_of_vertical_or_tiny_set_is_none() -> None:
    assert slope_deg(np.array([[1.0, 0.0], [1.0, 1.0]])) is None
    assert slope_deg(np.zeros((1, 2))) is None


@pytest.mark.parametrize("heading", [0.0, 90.0, 217.0])
@pytest.mark.parametrize("pitch", [20.0, 40.0, 60.0])
def test_up_stairs_030_by_015(pitch: float, heading: float) -> None:
    # At 40 degrees the first riser is placed where the camera sees the landing before it and
    # the whole first tread; at 60 it sees only the landing and part of the first tread.
    start = 0.5 if pitch == 40.0 else 0.3
    window = crop_window(slab("stairs", pitch, heading, tread=0.30, riser=0.15, start=start), 1.0)
    est = estimate_stairs(window.points, 0.02, 10)
    assert est is not None
    assert est.height_m == pytest.approx(0.15, rel=0.03)
    if pitch >= 60.0:
        # Looking this steeply the camera sees the ground and part of the first tread only:
        # no tread ends in view, so the width is unknown, not guessed.
        assert window.points[:, 0].max() < 0.5
        assert est.width_m is None
    else:
        assert est.width_m == pytest.approx(0.30, rel=0.03)


@pytest.mark.parametrize("pitch", [20.0, 40.0])
def test_down_stairs_030_by_015(pitch: float) -> None:
    window = crop_window(slab("stairs", pitch, 60.0, tread=0.30, riser=-0.15, start=0.5), 1.0)
    est = estimate_stairs(window.points, 0.02, 10)
    assert est is not None
    assert est.height_m == pytest.approx(0.15, rel=0.03)
    assert est.width_m == pytest.approx(0.30, rel=0.03)


def test_the_tread_search_the_pipeline_runs_finds_the_widest_treads() -> None:
    rng = np.random.default_rng(4)
    for trial in range(20):
        tread, riser = rng.uniform(0.25, 0.4), rng.uniform(0.1, 0.2)
        x = rng.uniform(0, 1, 2000)
        z = np.floor(x / tread) * riser + rng.normal(0, 0.004, x.size)
        pts = np.vstack((np.column_stack((x, z)), rng.uniform(0, 1, (100, 2))))
        first, second = tread_lines(pts, 0.02, 2)
        # Oracle: each true tread level's support, counted in occupied 1 cm columns as eq. 5's
        # search counts it; the best line is the widest tread, the second the next one.
        support = {k: len(set(np.floor(pts[np.abs(pts[:, 1] - k * riser) <= 0.02, 0] / 0.01).astype(int)))
                   for k in range(int(1 / tread) + 1)}  # fmt: skip
        levels = [round(line.z_median / riser) for line in (first, second)]
        for line, level in zip((first, second), levels, strict=True):
            assert abs(line.z_median - level * riser) < 0.01, (trial, line)  # on a tread, not a riser
        assert levels[0] != levels[1] and first.columns >= second.columns, trial
        # The first is the widest tread (grid alignment may cost a column or two).
        assert first.columns >= max(support.values()) - 2 and support[levels[0]] >= max(support.values()) - 2, trial


def test_stairs_need_two_populated_lines() -> None:
    flat = np.column_stack((np.linspace(0, 1, 500), np.zeros(500)))
    assert estimate_stairs(flat, 0.02, 10) is None
    assert estimate_stairs(np.zeros((3, 2)), 0.02, 10) is None


def one_hot(label: int) -> np.ndarray:
    p = np.full(5, 0.01)
    p[label] = 0.96
    return p


def test_causal_median_is_the_centred_median_delayed() -> None:
    labels = [0] * 10 + [1, 0] + [1] * 10 + [3] * 3 + [1] * 6
    f = CausalMedianFilter(7)
    online = [f.update(one_hot(label)) for label in labels]
    offline = centred_median(labels, 7)
    assert f.delay_frames == 3
    # Once the window is full, the online output at t is the centred output at t - 3.
    assert online[9:] == list(offline[6:-3])
    # An isolated error is removed.
    assert (3 not in offline and offline[11] == 1) or offline[11] == 0


def test_raw_and_bad_probabilities() -> None:
    assert RawArgmax().update(one_hot(4)) == 4
    with pytest.raises(ValueError, match="5 finite class probabilities"):
        CausalMedianFilter(7).update(np.array([np.nan, 0, 0, 0, 1]))
    with pytest.raises(ValueError, match="odd"):
        CausalMedianFilter(6)


def test_flying_pixels_between_two_surfaces_are_found() -> None:
    from efrs_service.benchmarks.reference import flying_pixels

    depth = np.array([[1.0, 1.0, 1.0, 1.5, 2.0, 2.0, 2.0]])
    flags = flying_pixels(depth.ravel(), np.arange(7), 7, 0.05)
    # Only the pixel between the near and the far surface; the two edge pixels are real.
    assert flags.tolist() == [False, False, False, True, False, False, False]
    # An invalid neighbour (xyz = 0) is no evidence of mixing.
    depth[0, 4] = 0.0
    assert not flying_pixels(depth.ravel(), np.array([3]), 7, 0.05)[0]
    # Neither are pixels beyond the image's edge, across rows or columns.
    # Pixel (0, 2) differs from its left neighbour and from (1, 0), which follows it in memory
    # but is no neighbour; above it there is nothing.
    image = np.array([[1.0, 1.0, 5.0], [9.0, 1.0, 1.0]])
    assert not flying_pixels(image.ravel(), np.array([2]), 3, 0.05)[0]


def test_tread_lines_count_columns_not_points() -> None:
    from efrs_service.perception.stairs import tread_lines

    rng = np.random.default_rng(0)
    tread = np.column_stack((np.linspace(0.0, 0.3, 60), 0.15 + rng.normal(0, 0.002, 60)))
    # A riser sampled ten times more densely than the tread, as a camera facing it sees it.
    riser = np.column_stack((0.3 + rng.normal(0, 0.003, 600), np.linspace(0.15, 0.30, 600)))
    lines = tread_lines(np.vstack((tread, riser)), 0.02, 1)
    assert lines[0].z_median == pytest.approx(0.15, abs=0.005)
    assert lines[0].columns >= 29


@pytest.mark.parametrize("tilt_deg", [-3.0, -1.5, 0.0, 2.0, 3.0])
def test_riser_height_survives_a_levelling_error(tilt_deg: float) -> None:
    """Issue 12 part 5: a frame levelled a few degrees off tilts the treads; the riser height is the
    perpendicular distance between the tread planes, not the difference of their heights (which
    would be off by the tilt times the tread: ~1.6 cm of a 16 cm riser at 3 deg)."""
    rng = np.random.default_rng(int(10 * tilt_deg) + 50)
    tread, riser = 0.29, 0.16
    x = rng.uniform(0.2, 1.2, 3000)
    steps = np.floor((x - 0.2) / tread)
    # The pipeline's frame: the camera at the origin, 0.5 m above the first tread.
    flight = np.column_stack((x, steps * riser - 0.5 + rng.normal(0, 0.003, x.size)))
    edges = 0.2 + tread * np.arange(1, 4)
    risers = np.vstack([np.column_stack((np.full(200, e) + rng.normal(0, 0.003, 200),
                                         rng.uniform(k * riser, (k + 1) * riser, 200) - 0.5))
                        for k, e in enumerate(edges)])  # fmt: skip
    points = np.vstack((flight, risers))
    a = np.radians(tilt_deg)
    tilted = points @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    est = estimate_stairs(tilted, 0.02, 10)
    assert est is not None
    assert est.height_m == pytest.approx(riser, rel=0.03), (tilt_deg, est)
    if est.width_m is not None:
        assert est.width_m == pytest.approx(tread, rel=0.05), (tilt_deg, est)


def _far_down_stairs(rng: np.random.Generator, tilt_deg: float, riser: float, tread: float) -> np.ndarray:
    """Walking down stairs: the treads 1.1-2.2 m ahead, seen from 0.5 m above the tread underfoot
    with 1 % range noise along each ray, levelled `tilt_deg` off. Each tread shows the sliver that
    the nosing above it leaves in view."""
    x = rng.uniform(1.1, 2.2, 20000)
    step = np.floor((x + 0.1) / tread)
    z = -0.5 - step * riser
    # The nosing of the tread above, at this tread's start, hides the rays that pass below it.
    nosing_x, nosing_z = step * tread - 0.1, z + riser
    true = np.column_stack((x, z))[x >= nosing_x * z / nosing_z][:3000]
    noisy = true * (1.0 + rng.normal(0, 0.01, (len(true), 1)))
    a = np.radians(tilt_deg)
    return noisy @ np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])


@pytest.mark.parametrize("tilt_deg", [-3.0, 0.0, 3.0])
def test_riser_height_of_far_treads_with_range_noise_along_rays(tilt_deg: float) -> None:
    """Issue 12 part 5: noise along a grazing ray is mostly in x. A fit that takes it for vertical
    tips far treads by degrees and the height by tens of percent; the fit along rays does not."""
    riser, tread = 0.15, 0.28
    errors, vertical_errors = [], []
    for seed in range(8):
        points = _far_down_stairs(np.random.default_rng(seed), tilt_deg, riser, tread)
        est, vertical = estimate_stairs(points, 0.02, 10), estimate_stairs(points, 0.02, 10, camera_at_origin=False)
        assert est is not None and vertical is not None
        errors.append(abs(est.height_m - riser) / riser)
        vertical_errors.append(abs(vertical.height_m - riser) / riser)
    assert np.median(errors) <= 0.03 and max(errors) <= 0.08, errors
    assert np.median(vertical_errors) > np.median(errors), (vertical_errors, errors)


def _up_flight(rng: np.random.Generator, first_edge: float, near: float, far: float) -> np.ndarray:
    """Up stairs (0.3 m treads, 0.15 m risers) below a camera at the origin, 0.5 m above the
    first tread, sampled from `near` to `far`: treads and the riser faces between them."""
    tread, riser = 0.3, 0.15
    x = rng.uniform(near, far, 2000)
    steps = np.floor((x - first_edge) / tread) + 1
    flight = np.column_stack((x, -0.5 + steps * riser + rng.normal(0, 0.002, x.size)))
    edges = first_edge + tread * np.arange(0, 3)
    faces = [np.column_stack((np.full(300, e) + rng.normal(0, 0.002, 300),
                              rng.uniform(-0.5 + k * riser, -0.5 + (k + 1) * riser, 300)))
             for k, e in enumerate(edges) if near < e < far]  # fmt: skip
    return np.vstack([flight, *faces])


def test_a_tread_underfoot_cut_by_the_view_still_gives_the_riser_height() -> None:
    """Issue 12 part 5: the view's near edge leaves 5 cm of the tread underfoot before the first
    riser. Nothing lies below it, so it is a tread, and its level gives the height."""
    points = _up_flight(np.random.default_rng(3), first_edge=0.25, near=0.20, far=0.52)
    est = estimate_stairs(points, 0.02, 10)
    assert est is not None and est.height_m == pytest.approx(0.15, rel=0.03), est
    # The tread's far end (0.55 m) is out of view: no width is guessed.
    assert est.width_m is None


def test_a_slice_of_a_riser_is_no_tread_and_stray_points_end_no_tread() -> None:
    """A riser's face spread in x by noise is no tread (there is more face beneath it), and a
    few stray points above a tread's cut end do not make it end at a riser."""
    rng = np.random.default_rng(4)
    tread = np.column_stack((rng.uniform(0.3, 0.6, 600), -0.5 + rng.normal(0, 0.002, 600)))
    # A face 0.3 m tall at 0.6 m, 6 cm thick in x (grazing-ray noise), and a second tread beyond.
    face = np.column_stack((0.6 + rng.uniform(0.0, 0.06, 1500), rng.uniform(-0.5, -0.2, 1500)))
    upper = np.column_stack((rng.uniform(0.66, 0.75, 300), -0.2 + rng.normal(0, 0.002, 300)))
    stray = np.array([[0.74, -0.14], [0.745, -0.13]])
    est = estimate_stairs(np.vstack((tread, face, upper, stray)), 0.02, 10)
    # The face is taller than a riser can be, and its slices are no treads: whatever pair is
    # found, it is the two treads 0.3 m apart, and the upper one's end is cut by the view.
    assert est is not None and est.height_m == pytest.approx(0.3, rel=0.03), est
    assert est.width_m is None


def _one_tread_between_risers(rng: np.random.Generator, view_top_z: float, edge_on_next: bool) -> np.ndarray:
    """Climbing: one tread (0.4-0.7 m, 0.2 m below the camera) between the riser below it and the
    riser above it, whose top (the nosing, 0.15 m up) is where the next tread starts, seen edge-on
    if `edge_on_next`. The view's top edge cuts everything above `view_top_z`."""
    tread = np.column_stack((rng.uniform(0.4, 0.7, 800), -0.2 + rng.normal(0, 0.002, 800)))
    face = np.column_stack((0.7 + rng.normal(0, 0.002, 600), rng.uniform(-0.2, -0.05, 600)))
    parts = [tread, face[face[:, 1] <= view_top_z]]
    if edge_on_next:
        parts.append(np.column_stack((rng.uniform(0.71, 0.78, 40), -0.05 + rng.normal(0, 0.002, 40))))
    return np.vstack(parts)


def test_a_riser_whose_nosing_is_seen_gives_the_height_with_one_tread() -> None:
    """Issue 12 part 5: a riser and the levels of its two treads are what a height needs; the upper
    tread's level may be its nosing, seen where rays pass over the face's top to what lies beyond."""
    est = estimate_stairs(_one_tread_between_risers(np.random.default_rng(5), 0.0, True), 0.02, 10)
    assert est is not None and est.height_m == pytest.approx(0.15, rel=0.03) and est.width_m is None, est
    # The same face cut by the view's top, with no ray over it, is no height: it would be a guess.
    assert estimate_stairs(_one_tread_between_risers(np.random.default_rng(5), -0.09, False), 0.02, 10) is None
