"""Running the pipeline over a whole offline stream, exactly as the live loop would."""

from __future__ import annotations

from collections.abc import Iterator

from drivers.types import DepthFrame
from efrs_service.config import PipelineConfig
from efrs_service.offline.inputs import SensorStream
from efrs_service.perception.estimate import Estimate
from efrs_service.perception.pipeline import Pipeline
from efrs_service.sensing.sync import Synchroniser


def run_stream(stream: SensorStream, config: PipelineConfig, pipeline: Pipeline | None = None) -> Iterator[Estimate]:
    pipeline = pipeline if pipeline is not None else Pipeline(config)
    synchroniser = Synchroniser(config.sync)
    for item in stream.items:
        if isinstance(item, DepthFrame):
            yield pipeline.process(item, synchroniser.pair(item))
        else:
            synchroniser.add_imu(item)
