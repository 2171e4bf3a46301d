"""The one order every runner follows: each IMU sample to the synchroniser, each frame paired at
its time and processed. Offline streams, the evaluation, training, the benchmarks and the live
loop all go through here, so what is measured offline is what runs on the prosthesis."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

from drivers.types import DepthFrame, ImuSample
from efrs_service.config import PipelineConfig
from efrs_service.perception.estimate import Estimate
from efrs_service.perception.pipeline import Pipeline
from efrs_service.sensing.sync import Synchroniser


def paired_frames(
    items: Iterable[DepthFrame | ImuSample], synchroniser: Synchroniser
) -> Iterator[tuple[DepthFrame, ImuSample | None]]:
    """Each frame of a stream in receipt order with the IMU orientation the synchroniser gives it."""
    for item in items:
        if isinstance(item, DepthFrame):
            yield item, synchroniser.pair(item)
        else:
            synchroniser.add_imu(item)


class PerceptionStep:
    """A pipeline and its synchroniser, owned by one thread."""

    def __init__(self, config: PipelineConfig, pipeline: Pipeline | None = None) -> None:
        self.config = config
        self.pipeline = pipeline if pipeline is not None else Pipeline(config)
        self.synchroniser = Synchroniser(config.sync)

    def add_imu(self, sample: ImuSample) -> None:
        self.synchroniser.add_imu(sample)

    def process(self, frame: DepthFrame) -> Estimate:
        return self.pipeline.process(frame, self.synchroniser.pair(frame))

    def run(self, items: Iterable[DepthFrame | ImuSample]) -> Iterator[Estimate]:
        for frame, imu in paired_frames(items, self.synchroniser):
            yield self.pipeline.process(frame, imu)

    def reset(self) -> None:
        """Forget everything seen: the stream restarted, and no decision may span the seam."""
        self.pipeline.reset()
        self.synchroniser = Synchroniser(self.config.sync)
