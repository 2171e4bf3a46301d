"""Prometheus metrics, read from the loop's and the hub's own counters at scrape time.

Nothing is counted twice and nothing costs the loop per frame except the loop-duration
histogram's one observation. Each app has its own registry, so several apps in one process
(the tests) do not collide.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from efrs_service.service.message import Reason

if TYPE_CHECKING:
    from efrs_service.service.hub import Hub
    from efrs_service.service.loop import ProcessingLoop

LOOP_BUCKETS_S = (0.0005, 0.001, 0.002, 0.003, 0.005, 0.0075, 0.01, 0.015, 0.025, 0.05, 0.1)


class ServiceCollector(Collector):
    def __init__(self, loop: ProcessingLoop, hub: Hub, clock) -> None:
        self.loop, self.hub, self.clock = loop, hub, clock

    def collect(self) -> Iterator:
        stats = self.loop.stats
        for name, value, doc in (
            ("efrs_frames_processed", stats.processed, "frames run through the pipeline"),
            ("efrs_frames_skipped", stats.skipped, "camera frames the loop passed over to take a newer one"),
            ("efrs_frames_rate_limited", stats.rate_limited, "frames left out to stay under service.max_rate_hz"),
            ("efrs_imu_samples", stats.imu_samples, "IMU samples handed to the synchroniser"),
            ("efrs_imu_samples_missed", stats.imu_missed, "IMU samples gone before the loop drained them"),
            ("efrs_pipeline_errors", stats.errors, "frames on which the pipeline raised"),
            ("efrs_messages_published", stats.published, "estimate messages published"),
            ("efrs_ws_conflated", self.hub.conflated_total, "messages replaced unsent in a slow client's slot"),
            ("efrs_ws_connections", self.hub.connected_total, "WebSocket clients accepted"),
        ):
            yield CounterMetricFamily(name, doc, value=value)
        invalid = CounterMetricFamily("efrs_invalid_messages", "invalid messages published, by reason", labels=["reason"])
        for reason in Reason:
            invalid.add_metric([reason.value], stats.invalid.get(reason.value, 0))
        yield invalid
        reconnects = CounterMetricFamily("efrs_sensor_reconnects", "reconnects per sensor", labels=["sensor"])
        up = GaugeMetricFamily("efrs_sensor_streaming", "1 while the sensor streams", labels=["sensor"])
        for sensor, device in (("camera", self.loop.sensors.camera), ("imu", self.loop.sensors.imu)):
            status = device.status
            reconnects.add_metric([sensor], status.reconnects)
            up.add_metric([sensor], 1.0 if status.state.value == "streaming" else 0.0)
        yield reconnects
        yield up
        yield GaugeMetricFamily("efrs_ws_clients", "WebSocket clients connected", value=len(self.hub.clients))
        latest = self.hub.latest
        age = GaugeMetricFamily("efrs_estimate_age_ms", "age of the newest message's frame now (NaN: none)")
        if latest is not None and latest.capture_host_ns is not None:
            age.add_metric([], (self.clock() - latest.capture_host_ns) / 1e6)
        else:
            age.add_metric([], float("nan"))
        yield age


def build_registry(loop: ProcessingLoop, hub: Hub, clock) -> tuple[CollectorRegistry, Histogram]:
    registry = CollectorRegistry(auto_describe=True)
    registry.register(ServiceCollector(loop, hub, clock))
    histogram = Histogram("efrs_loop_duration_seconds", "one processed frame, from taking it to publishing it",
                          buckets=LOOP_BUCKETS_S, registry=registry)  # fmt: skip
    return registry, histogram
