"""The CNN alone (onnxruntime, one intra-op thread) and the whole pipeline with it."""

from __future__ import annotations

import numpy as np

from efrs_service.benchmarks.pipeline import simulated_frames
from efrs_service.benchmarks.timing import BenchResult, summarize_ms, time_calls
from efrs_service.config import load_config
from efrs_service.perception.classifier import load_classifier
from efrs_service.perception.pipeline import Pipeline, SideView, side_view


def run(quick: bool) -> list[BenchResult]:
    config = load_config().pipeline  # the shipped model and filter, as the service runs them
    pairs = simulated_frames(quick)
    classifier = load_classifier(config)
    pipeline = Pipeline(config, classifier=classifier)
    views = (side_view(frame, imu, config) for frame, imu, _ in pairs)
    images = [view.image for view in views if isinstance(view, SideView)]
    repeat = 2 if quick else 10

    cnn = []
    for _ in range(repeat):
        for image in images:
            cnn.extend(time_calls(lambda image=image: classifier(image), 1, warmup=0))
    pipeline.filter.reset()
    whole = []
    for _ in range(max(1, repeat // 3)):
        for frame, imu, _ in pairs:
            whole.extend(time_calls(lambda f=frame, i=imu: pipeline.process(f, i), 1, warmup=0))
    results = [
        summarize_ms("cnn: onnxruntime inference, 1 image", np.asarray(cnn), median_max=0.5),
        summarize_ms("pipeline: whole, with CNN", np.asarray(whole), median_max=1.5, p99_max=4.0),
    ]
    for r in results:
        r.extra["frames"] = len(pairs)
        r.extra["intra_op_threads"] = config.classifier.intra_op_threads
    results[1].extra["filter"] = getattr(pipeline.filter, "name", config.filter.kind)
    return results
