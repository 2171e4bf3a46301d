"""Running the pipeline over a whole offline stream, exactly as the live loop would."""

from __future__ import annotations

from collections.abc import Iterator

from efrs_service.config import PipelineConfig
from efrs_service.offline.inputs import SensorStream
from efrs_service.perception.estimate import Estimate
from efrs_service.perception.pipeline import Pipeline
from efrs_service.perception.step import PerceptionStep


def run_stream(stream: SensorStream, config: PipelineConfig, pipeline: Pipeline | None = None) -> Iterator[Estimate]:
    return PerceptionStep(config, pipeline).run(stream.items)
