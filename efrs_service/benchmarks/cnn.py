"""The CNN alone (onnxruntime, one intra-op thread), fp32 and int8 interleaved, and the whole pipeline with it."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from efrs_service.benchmarks.pipeline import simulated_frames
from efrs_service.benchmarks.timing import BenchResult, summarize_ms, time_calls
from efrs_service.config import PROJECT_ROOT, SHIPPED_MODELS, PipelineConfig, load_config
from efrs_service.perception.classifier import OnnxClassifier, load_classifier
from efrs_service.perception.pipeline import Pipeline, SideView, side_view

log = logging.getLogger(__name__)

# Per image, one intra-op thread: fp32 the first model card's target, int8 the quantization's.
MEDIAN_MAX_MS = {"fp32": 0.5, "int8": 0.15}
# A camera at 45 fps: what the live loop sees between frames.
CAMERA_PERIOD_S = 1 / 45


def paced_ms(fn: Callable[[Any], object], items: Sequence[Any], period_s: float) -> np.ndarray:
    """Wall time in ms of `fn` on each item, the calls `period_s` apart as a camera's frames come.

    Back to back, each call finds the last one's code and data in the caches. Paced, the other
    tenants of this machine's shared L3 have evicted them in between (streaming ~256 MB between
    calls costs the CNN as much), so this is what a frame costs in the service.
    """
    out = np.empty(len(items))
    due = time.monotonic()
    for i, item in enumerate(items):
        due += period_s
        time.sleep(max(0.0, due - time.monotonic()))
        t0 = time.perf_counter_ns()
        fn(item)
        out[i] = (time.perf_counter_ns() - t0) / 1e6
    return out


def _classifiers(config: PipelineConfig) -> dict[str, OnnxClassifier]:
    """The configured model, and the shipped model of the other precision when it is there."""
    configured = config.classifier.precision
    out = {configured: load_classifier(config)}
    for precision in SHIPPED_MODELS:
        if precision != configured:
            if (PROJECT_ROOT / SHIPPED_MODELS[precision]).is_file():
                out[precision] = load_classifier(config.with_precision(precision))
            else:
                log.warning("no %s model at %s: timing %s only", precision, SHIPPED_MODELS[precision], configured)
    return dict(sorted(out.items()))


def _versus_paper(config: PipelineConfig, pipeline: Pipeline, pairs: Sequence, repeat: int) -> BenchResult:
    """The production pipeline (its configured CNN, every check and the countdown) against the
    paper's as written (`paper_pipeline`, fp32), call by call on the same frames."""
    from efrs_service.benchmarks.paper_pipeline import PaperPipeline
    from efrs_service.benchmarks.pipeline import interleaved_ms, versus_reference

    paper = PaperPipeline(config)
    for frame, imu, _ in pairs[:10]:
        paper.process(frame, imu)
    pipeline.reset()
    result = versus_reference(
        "pipeline: whole, with CNN, against the paper's as written (interleaved)",
        interleaved_ms(pairs, lambda p: pipeline.process(p[0], p[1]), lambda p: paper.process(p[0], p[1]), repeat),
    )  # fmt: skip
    result.target, result.passed = "speed-up >= 4x", bool(result.extra["speedup"] >= 4.0)
    return result


def run(quick: bool) -> list[BenchResult]:
    config = load_config().pipeline  # the shipped model and filter, as the service runs them
    pairs = simulated_frames(quick)
    classifiers = _classifiers(config)
    pipeline = Pipeline(config, classifier=classifiers[config.classifier.precision])
    views = (side_view(frame, imu, config) for frame, imu, _ in pairs)
    images = [view.image for view in views if isinstance(view, SideView)]
    repeat = 2 if quick else 10

    # Interleaved image by image, so a busy spell on this shared machine hits both models alike.
    samples: dict[str, list[float]] = {precision: [] for precision in classifiers}
    order = list(classifiers.items())
    for _ in range(repeat):
        for image in images:
            for precision, classifier in order:
                samples[precision].extend(time_calls(lambda c=classifier, im=image: c(im), 1, warmup=0))
            order.reverse()  # neither model always runs just after the other's cache traffic
    pipeline.reset()
    whole = []
    for _ in range(max(1, repeat // 3)):
        for frame, imu, _ in pairs:
            whole.extend(time_calls(lambda f=frame, i=imu: pipeline.process(f, i), 1, warmup=0))
    results = [
        summarize_ms(f"cnn {precision}: onnxruntime inference, 1 image", np.asarray(values),
                     median_max=MEDIAN_MAX_MS[precision])
        for precision, values in samples.items()
    ]  # fmt: skip
    results.append(summarize_ms("pipeline: whole, with CNN", np.asarray(whole), median_max=1.5, p99_max=4.0))
    pipeline.reset()
    paced_pairs = pairs[: 60 if quick else 300]
    paced = paced_ms(lambda p: pipeline.process(p[0], p[1]), paced_pairs, CAMERA_PERIOD_S)
    cold = summarize_ms("pipeline: whole, with CNN, frames 22 ms apart", paced)
    cold.extra["back_to_back_median_ms"] = round(results[-1].median, 4)
    cold.extra["paced_over_back_to_back"] = round(cold.median / results[-1].median, 2)
    results.append(cold)
    results.append(_versus_paper(config, pipeline, pairs, repeat=1 if quick else 3))
    for r in results:
        r.extra["frames"] = len(pairs)
        r.extra["intra_op_threads"] = config.classifier.intra_op_threads
    for r, precision in zip(results, samples, strict=False):
        r.extra["model"] = classifiers[precision].model_path.name
    for r in results[-2:]:
        r.extra["precision"] = config.classifier.precision
        r.extra["filter"] = getattr(pipeline.filter, "name", config.filter.kind)
    return results
