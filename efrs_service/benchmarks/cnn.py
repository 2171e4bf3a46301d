"""The CNN alone, each engine interleaved image by image (onnxruntime fp32 and int8 with one intra-op
thread, the sparse engine on either model), and the whole pipeline with the configured one."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from efrs_service.benchmarks.pipeline import simulated_frames
from efrs_service.benchmarks.timing import BenchResult, summarize_ms, time_calls
from efrs_service.config import PROJECT_ROOT, SHIPPED_MODELS, PipelineConfig, load_config
from efrs_service.perception.classifier import CheckedModel, load_classifier
from efrs_service.perception.pipeline import Pipeline, SideView, side_view

if TYPE_CHECKING:
    from efrs_service.benchmarks.paper_pipeline import PaperPipeline

log = logging.getLogger(__name__)

# Per image, one intra-op thread: fp32 the first model card's target, int8 the quantization's (issue
# 13's for the CNN, which the sparse engine takes on in fp32).
MEDIAN_MAX_MS = {"fp32": 0.5, "int8": 0.15, "fp32 sparse": 0.15, "int8 sparse": 0.15}
ENGINES = (("fp32", "onnxruntime"), ("int8", "onnxruntime"), ("fp32", "sparse"), ("int8", "sparse"))
# Issue 13: the whole pipeline with its CNN, per frame.
WHOLE_MEDIAN_MAX_MS, WHOLE_P99_MAX_MS = 0.6, 1.2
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


def engine_label(config: PipelineConfig) -> str:
    c = config.classifier
    return c.precision if c.engine == "onnxruntime" else f"{c.precision} {c.engine}"


def _classifiers(config: PipelineConfig) -> dict[str, CheckedModel]:
    """The configured model and engine, and every other shipped model and engine when the model is there."""
    configured = engine_label(config)
    out = {configured: load_classifier(config)}
    for precision, engine in ENGINES:
        other = config.with_precision(precision, engine)
        if engine_label(other) == configured:
            continue
        if (PROJECT_ROOT / SHIPPED_MODELS[precision]).is_file():
            out[engine_label(other)] = load_classifier(other)
        else:
            log.warning("no %s model at %s: timing %s only", precision, SHIPPED_MODELS[precision], configured)
    return dict(sorted(out.items()))


def _paper_pipeline(config: PipelineConfig, pairs: Sequence) -> PaperPipeline:
    """The paper's pipeline as written (`paper_pipeline`, fp32), warmed on the first frames."""
    from efrs_service.benchmarks.paper_pipeline import PaperPipeline

    paper = PaperPipeline(config)
    for frame, imu, _ in pairs[:10]:
        paper.process(frame, imu)
    return paper


def _versus_paper(paper: PaperPipeline, pipeline: Pipeline, pairs: Sequence, repeat: int, name: str) -> BenchResult:
    """A production pipeline (its CNN, every check and the countdown) against the paper's as
    written, call by call on the same frames."""
    from efrs_service.benchmarks.pipeline import interleaved_ms, versus_reference

    pipeline.reset()
    result = versus_reference(
        name, interleaved_ms(pairs, lambda p: pipeline.process(p[0], p[1]), lambda p: paper.process(p[0], p[1]), repeat),
    )  # fmt: skip
    result.target, result.passed = "speed-up >= 4x", bool(result.extra["speedup"] >= 4.0)
    return result


def _what(label: str) -> str:
    return "sparse engine (C)" if label.endswith("sparse") else "onnxruntime inference"


def _whole(pipeline: Pipeline, pairs: Sequence, repeat: int, name: str) -> BenchResult:
    pipeline.reset()
    whole = []
    for _ in range(repeat):
        for frame, imu, _ in pairs:
            whole.extend(time_calls(lambda f=frame, i=imu: pipeline.process(f, i), 1, warmup=0))
    return summarize_ms(name, np.asarray(whole), median_max=WHOLE_MEDIAN_MAX_MS, p99_max=WHOLE_P99_MAX_MS)


def run(quick: bool) -> list[BenchResult]:
    config = load_config().pipeline  # the shipped model and filter, as the service runs them
    pairs = simulated_frames(quick)
    classifiers = _classifiers(config)
    configured = engine_label(config)
    pipeline = Pipeline(config, classifier=classifiers[configured])
    views = (side_view(frame, imu, config) for frame, imu, _ in pairs)
    images = [view.image for view in views if isinstance(view, SideView)]
    repeat = 2 if quick else 10

    # Interleaved image by image, so a busy spell on this shared machine hits every engine alike.
    samples: dict[str, list[float]] = {label: [] for label in classifiers}
    order = list(classifiers.items())
    for _ in range(repeat):
        for image in images:
            for label, classifier in order:
                samples[label].extend(time_calls(lambda c=classifier, im=image: c(im), 1, warmup=0))
            order.reverse()  # no engine always runs just after another's cache traffic
    results = [
        summarize_ms(f"cnn {label}: {_what(label)}, 1 image", np.asarray(values), median_max=MEDIAN_MAX_MS[label])
        for label, values in samples.items()
    ]  # fmt: skip
    for r, label in zip(results, samples, strict=True):
        r.extra["model"] = classifiers[label].model_path.name
    whole_repeat = max(1, repeat // 3)
    results.append(_whole(pipeline, pairs, whole_repeat, "pipeline: whole, with CNN"))
    pipeline.reset()
    paced_pairs = pairs[: 60 if quick else 300]
    paced = paced_ms(lambda p: pipeline.process(p[0], p[1]), paced_pairs, CAMERA_PERIOD_S)
    cold = summarize_ms("pipeline: whole, with CNN, frames 22 ms apart", paced)
    cold.extra["back_to_back_median_ms"] = round(results[-1].median, 4)
    cold.extra["paced_over_back_to_back"] = round(cold.median / results[-1].median, 2)
    results.append(cold)
    paper = _paper_pipeline(config, pairs)
    paper_repeat = 1 if quick else 3
    results.append(_versus_paper(paper, pipeline, pairs, paper_repeat,
                                 "pipeline: whole, with CNN, against the paper's as written (interleaved)"))  # fmt: skip
    for r in results[-3:]:
        r.extra["precision"] = configured
        r.extra["filter"] = getattr(pipeline.filter, "name", config.filter.kind)
    # The sparse engine's pipeline beside the configured one, when that is another.
    sparse_label = engine_label(config.with_precision("fp32", "sparse"))
    if sparse_label != configured and sparse_label in classifiers:
        sparse = Pipeline(config.with_precision("fp32", "sparse"), classifier=classifiers[sparse_label])
        extra = [_whole(sparse, pairs, whole_repeat, f"pipeline: whole, with CNN ({sparse_label})")]
        versus = _versus_paper(paper, sparse, pairs, paper_repeat,
                               f"pipeline: whole, with CNN ({sparse_label}), against the paper's as written (interleaved)")
        for r in (*extra, versus):
            r.extra["precision"] = sparse_label
        results += [*extra, versus]
    for r in results:
        r.extra["frames"] = len(pairs)
        r.extra["intra_op_threads"] = config.classifier.intra_op_threads
    return results
