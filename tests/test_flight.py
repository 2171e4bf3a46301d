"""The flight's geometry (perception/flight.py): the median of one flight's recent measurements,
forgotten when the flight ends, and never older than its window."""

from __future__ import annotations

import dataclasses
import statistics

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from efrs_service.config import FlightConfig, parse_config
from efrs_service.perception.classes import Terrain
from efrs_service.perception.flight import FlightEstimate, StairFlight
from efrs_service.perception.pipeline import Pipeline
from efrs_service.service.message import EstimateMessage, SensorHealth, SensorsHealth, as_sent, from_estimate
from efrs_service.simulation.walk import TerrainSegment, render_static

UP, DOWN, LEVEL = Terrain.UP_STAIRS, Terrain.DOWN_STAIRS, Terrain.LEVEL_GROUND


def feed(flight: StairFlight, rows) -> list[FlightEstimate]:
    return [flight.update(t, cls, h, w) for t, cls, h, w in rows]


def test_the_median_of_the_flight_outvotes_one_bad_frame_and_covers_frames_that_measure_nothing() -> None:
    flight = StairFlight(FlightConfig())
    out = feed(flight, [(0.00, UP, 0.17, 0.30), (0.04, UP, 0.30, None), (0.08, UP, 0.171, 0.29),
                        (0.12, UP, None, None)])  # fmt: skip
    assert out[0] == FlightEstimate(0.17, 0.30, 0.0)
    assert out[1].height_m == pytest.approx(0.235) and out[1].width_m == 0.30  # two: their mean
    assert out[2].height_m == pytest.approx(0.171) and out[2].width_m == pytest.approx(0.295)
    # A frame that measures nothing still has the flight's values, and says how old they are.
    assert out[3].height_m == pytest.approx(0.171) and out[3].age_s == pytest.approx(0.04)


@pytest.mark.parametrize(
    "interruption",
    [(0.08, LEVEL, None, None), (0.08, DOWN, None, None), (0.08, None, None, None), (0.9, UP, None, None)],
    ids=["landing", "other_direction", "unknown", "gap_in_the_stream"],
)
def test_a_flight_ends_with_its_class_an_unknown_or_a_gap(interruption) -> None:
    flight = StairFlight(FlightConfig(max_gap_s=0.5))
    feed(flight, [(0.0, UP, 0.17, 0.30), (0.04, UP, 0.17, 0.30)])
    after = flight.update(*interruption)
    assert after == FlightEstimate()
    # The next flight starts from nothing: the old one's values are not carried into it.
    t = interruption[0] + 0.04
    assert flight.update(t, UP, None, None) == FlightEstimate()
    assert flight.update(t + 0.04, UP, 0.12, None) == FlightEstimate(0.12, None, 0.0)


def test_measurements_older_than_the_window_are_not_published() -> None:
    flight = StairFlight(FlightConfig(window_s=1.0))
    rows = [(0.0, UP, 0.17, 0.30)] + [(0.1 * k, UP, None, None) for k in range(1, 13)]
    out = feed(flight, rows)
    assert out[10].height_m == 0.17 and out[10].age_s == pytest.approx(1.0)
    assert out[11] == FlightEstimate() and out[12] == FlightEstimate()


def test_time_going_backwards_starts_a_new_flight() -> None:
    flight = StairFlight(FlightConfig())
    feed(flight, [(5.0, UP, 0.17, 0.30)])
    assert flight.update(4.9, UP, None, None) == FlightEstimate()


def test_at_most_max_measurements_are_kept() -> None:
    flight = StairFlight(FlightConfig(max_measurements=3))
    out = feed(flight, [(0.01 * k, DOWN, h, None) for k, h in enumerate((0.5, 0.5, 0.15, 0.15, 0.15))])
    assert out[-1].height_m == 0.15  # the two 0.5s have left the window of three


def test_disabled_publishes_nothing_and_reset_forgets() -> None:
    assert StairFlight(FlightConfig(enabled=False)).update(0.0, UP, 0.17, 0.3) == FlightEstimate()
    flight = StairFlight(FlightConfig())
    flight.update(0.0, UP, 0.17, 0.3)
    flight.reset()
    assert flight.update(0.04, UP, None, None) == FlightEstimate()


def test_bad_flight_config_is_refused_by_name() -> None:
    with pytest.raises(Exception, match="window_s"):
        parse_config({"pipeline": {"stairs": {"flight": {"window_s": 0}}}})
    with pytest.raises(Exception, match="max_measurements"):
        parse_config({"pipeline": {"stairs": {"flight": {"max_measurements": 0}}}})


STAIRS = (TerrainSegment(Terrain.LEVEL_GROUND, 0.5), TerrainSegment(Terrain.UP_STAIRS, 2.4, tread_m=0.30, riser_m=0.15))


def test_the_pipeline_publishes_the_flight_and_the_message_carries_it_and_drops_it_when_stale(monkeypatch) -> None:
    config = parse_config({"pipeline": {"filter": {"kind": "raw"}}}).pipeline
    pipeline = Pipeline(config)
    frame, imu = render_static(STAIRS, 0.5, 25.0, heading_deg=77.0, noise=False, seed=1)
    first = pipeline.process(frame, imu)
    assert first.filtered_class == "up_stairs"
    assert first.flight_height_m == first.stair_height_m and first.flight_width_m == first.stair_width_m
    assert first.flight_age_s == 0.0
    # The same view 40 ms later, from which the stair estimate is withheld (as where the view ends
    # on a riser face): the flight's values stay, 40 ms old.
    later = dataclasses.replace(frame, device_time_ns=frame.device_time_ns + 40_000_000,
                                host_time_ns=frame.host_time_ns + 40_000_000)  # fmt: skip
    monkeypatch.setattr("efrs_service.perception.pipeline.estimate_stairs", lambda *args: None)
    second = pipeline.process(later, imu)
    assert second.stair_height_m is None and second.stair_width_m is None
    assert second.flight_height_m == first.stair_height_m and second.flight_age_s == pytest.approx(0.04)

    health = SensorHealth(state="streaming", rate_hz=25.0, age_ms=1.0)
    message = from_estimate(second, 1, later.host_time_ns, SensorsHealth(camera=health, imu=health), 0.9)
    assert message.flight_height_m == second.flight_height_m and message.flight_width_m == second.flight_width_m
    stale = as_sent(message, later.host_time_ns + 10**9, 100.0)
    envelope = {"schema_", "seq", "capture_device_ns", "capture_host_ns", "publish_host_ns", "age_ms", "valid",
                "reason", "sensors"}  # fmt: skip
    # Nothing measured survives into a stale message, whatever fields the schema gains.
    assert {name for name in EstimateMessage.model_fields if name not in envelope
            and getattr(stale, name) is not None} == set()  # fmt: skip
    pipeline.reset()
    assert pipeline.flight.update(later.device_time_ns / 1e9, UP, None, None) == FlightEstimate()


def test_estimate_fields_names_match_the_estimate() -> None:
    from efrs_service.perception.estimate import Estimate

    names = {f.name for f in dataclasses.fields(Estimate)}
    assert set(FlightEstimate(0.1, 0.2, 0.0).estimate_fields()) <= names
    assert np.isfinite(FlightEstimate(0.1, 0.2, 0.0).estimate_fields()["flight_height_m"])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.floats(0.0, 0.3), st.one_of(st.none(), st.floats(0.05, 0.4))), max_size=80),
       st.integers(1, 20), st.floats(0.1, 2.0))  # fmt: skip
def test_the_published_median_is_that_of_the_measurements_in_the_window(steps, capacity, window_s) -> None:
    flight = StairFlight(FlightConfig(window_s=window_s, max_measurements=capacity, max_gap_s=10.0))
    t, kept = 0.0, []
    for dt, height in steps:
        t += dt
        if height is not None:
            kept = [*kept, (t, height)][-capacity:]
        kept = [(s, v) for s, v in kept if s >= t - window_s]
        out = flight.update(t, UP, height, None)
        expected = statistics.median(v for _, v in kept) if kept else None
        assert out.height_m == (pytest.approx(expected) if expected is not None else None)
        assert out.age_s == (pytest.approx(t - kept[-1][0], abs=1e-6) if kept else None)
