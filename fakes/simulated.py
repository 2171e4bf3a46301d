"""The walk simulator as a sensor source: a `Playback` for the replay fakes, rendered as it plays.

The timeline (every frame's and IMU sample's receipt time) is known before anything is rendered,
so the simulated camera and IMU are the replay fakes on one clock, with the same timing modes,
looping and pause as a recording; each frame is ray-cast only when its turn comes.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from drivers.types import DepthFrame, ImuSample
from efrs_service.simulation.walk import WalkPlan, scenario
from fakes.replay import ReplayCamera, ReplayClock, ReplayImu, Timing

DEFAULT_SCENARIO = "level_stairs_up_level_ramp_down"


class WalkPlayback:
    def __init__(self, plan: WalkPlan) -> None:
        self.plan = plan
        self.name = f"simulated:{plan.scenario.name}:seed={plan.seed}"

    def timeline(self, kinds: tuple[str, ...]) -> list[tuple[int, str]]:
        events: list[tuple[int, int, str]] = []
        if "imu" in kinds:
            events += [(int(t), 0, "imu") for t in self.plan.imu_host_ns]
        if "depth" in kinds:
            events += [(int(t), 1, "depth") for t in self.plan.frame_host_ns]
        events.sort()  # on equal receipt times the IMU sample first, as offline
        return [(t, kind) for t, _, kind in events]

    def frames(self, start: int = 0) -> Iterator[DepthFrame]:
        for k in range(start, len(self.plan.frame_times)):
            yield self.plan.render(k)[0]

    def imu_samples(self, start: int = 0) -> Iterator[ImuSample]:
        for j in range(start, len(self.plan.imu_times)):
            yield self.plan.imu_sample(j)


def open_simulated(
    seed: int = 0, duration_s: float = 20.0, environment: str = "indoor", timing: Timing = "realtime",
    loop: bool = False, scenario_name: str = DEFAULT_SCENARIO,
) -> tuple[ReplayCamera, ReplayImu]:
    """A simulated camera and IMU walking `scenario_name` (not yet connected)."""
    plan = WalkPlan(scenario(scenario_name, np.random.default_rng(seed), environment=environment), seed,
                    duration_s=duration_s)
    playback = WalkPlayback(plan)
    clock = ReplayClock(playback, timing, loop=loop)
    return ReplayCamera(playback, clock=clock), ReplayImu(playback, clock=clock)
