"""The terrain classifier: the paper's CNN (section II.E), run by onnxruntime or the sparse engine.

A binary window image in, five class probabilities out. The model file comes with a JSON
metadata file written by `efrs train` (fp32) or `efrs quantize` (int8); the service refuses a model
whose metadata does not match its own configuration (classes, image geometry, precision) or whose
bytes do not match the hash.
"""

from __future__ import annotations

import abc
import hashlib
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from efrs_service.config import ConfigError, PipelineConfig
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES

log = logging.getLogger(__name__)

Classifier = Callable[[np.ndarray], np.ndarray]

METADATA_FORMAT = "efrs-cnn/1"
PRECISIONS = ("fp32", "int8")
# onnxruntime ignores names it does not know, so a misspelt one would silently do nothing.
KNOWN_DISABLED_OPTIMIZERS = frozenset({"QDQPropagationTransformer"})


class ModelError(ConfigError):
    """The model or its metadata cannot be used; the message names the file and what is wrong."""


def _read_metadata(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise ModelError(f"{path}: cannot read model metadata ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise ModelError(f"{path}: model metadata is not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise ModelError(f"{path}: model metadata must be a JSON object, got {type(data).__name__}")
    return data


def check_metadata(metadata: dict[str, Any], path: Path, config: PipelineConfig) -> None:
    """Raises ModelError naming the first field that disagrees with the configuration."""
    g = config.geometry
    if metadata.get("format") != METADATA_FORMAT:
        raise ModelError(f"{path}: metadata format = {metadata.get('format')!r}, expected {METADATA_FORMAT!r}")
    expected = {
        "class_names": list(CLASS_NAMES),
        "image_size": g.image_size,
        "pixel_m": g.pixel_m,
        "window_m": g.window_m,
    }
    for key, want in expected.items():
        if key not in metadata:
            raise ModelError(f"{path}: model metadata lacks '{key}'")
        got = metadata[key]
        same = np.isclose(got, want, rtol=1e-9) if isinstance(want, float) and isinstance(got, int | float) else got == want
        if not same:
            raise ModelError(f"{path}: model was trained for {key} = {got!r}, but the configuration has {want!r}")
    if not isinstance(metadata.get("sha256"), str):
        raise ModelError(f"{path}: model metadata lacks the model file's 'sha256'")
    precision = metadata_precision(metadata, path)
    if precision != config.classifier.precision:
        raise ModelError(
            f"{path}: the model is {precision}, but pipeline.classifier.precision is {config.classifier.precision!r} "
            f"(set precision: {precision}, or point model at a {config.classifier.precision} model)"
        )
    disabled_optimizers(metadata, path)


def metadata_precision(metadata: dict[str, Any], path: Path) -> str:
    # `efrs train` writes no precision: its models are the fp32 network as trained.
    precision = metadata.get("precision", "fp32")
    if precision not in PRECISIONS:
        raise ModelError(f"{path}: precision = {precision!r}, expected one of {', '.join(PRECISIONS)}")
    return precision


def disabled_optimizers(metadata: dict[str, Any], path: Path) -> list[str]:
    """onnxruntime graph optimizers to leave out for this model (`efrs quantize` says why for its int8 graph)."""
    session = metadata.get("session", {})
    names = session.get("disabled_optimizers", []) if isinstance(session, dict) else None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ModelError(f"{path}: 'session' must be an object whose 'disabled_optimizers' is a list of names")
    unknown = sorted(set(names) - KNOWN_DISABLED_OPTIMIZERS)
    if unknown:
        raise ModelError(f"{path}: unknown optimizer(s) {unknown} in session.disabled_optimizers "
                         f"(known: {sorted(KNOWN_DISABLED_OPTIMIZERS)})")  # fmt: skip
    return names


class CheckedModel(abc.ABC):
    """A model file's bytes and metadata, checked against each other and the configuration; an
    engine that runs it is a subclass, which loads the checked bytes in `_load`."""

    def __init__(self, model_path: Path | str, metadata_path: Path | str | None, config: PipelineConfig) -> None:
        self.model_path = Path(model_path)
        self.metadata_path = Path(metadata_path) if metadata_path is not None else self.model_path.with_suffix(".json")
        try:
            blob = self.model_path.read_bytes()
        except OSError as exc:
            raise ModelError(f"{self.model_path}: cannot read model ({exc.strerror})") from None
        self.metadata = _read_metadata(self.metadata_path)
        check_metadata(self.metadata, self.metadata_path, config)
        self.digest = hashlib.sha256(blob).hexdigest()
        if self.digest != self.metadata["sha256"]:
            raise ModelError(
                f"{self.model_path}: file hash {self.digest[:12]}... does not match {self.metadata_path.name}'s "
                f"{str(self.metadata['sha256'])[:12]}... (truncated, replaced or not the model this metadata describes)"
            )
        self.precision = metadata_precision(self.metadata, self.metadata_path)
        self.size = config.geometry.image_size
        self._load(blob, config)

    @abc.abstractmethod
    def _load(self, blob: bytes, config: PipelineConfig) -> None:
        """Make the engine from the model's checked bytes."""

    @abc.abstractmethod
    def __call__(self, image: np.ndarray) -> np.ndarray:
        """(S, S) image -> the five class probabilities."""

    def check_image(self, image: np.ndarray) -> None:
        if image.shape != (self.size, self.size):
            raise ValueError(f"image must be ({self.size}, {self.size}), got {image.shape}")

    def predict_batch(self, images: np.ndarray) -> np.ndarray:
        """(N, S, S) uint8 -> (N, 5) probabilities (offline evaluation), one image at a time."""
        out = np.empty((images.shape[0], NUM_CLASSES), dtype=np.float32)
        for i, image in enumerate(images):
            out[i] = self(image)
        return out


class OnnxClassifier(CheckedModel):
    """The trained CNN in one onnxruntime session, created once. Not thread-safe (one buffer)."""

    def _load(self, blob: bytes, config: PipelineConfig) -> None:
        options = ort.SessionOptions()
        options.intra_op_num_threads = config.classifier.intra_op_threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        # The service feeds one image at a time; fixing the exported free batch dimension lets
        # onnxruntime plan static shapes (about 5 % faster per image on this model).
        options.add_free_dimension_override_by_name("batch", 1)
        names = disabled_optimizers(self.metadata, self.metadata_path)
        extra = {"disabled_optimizers": names} if names else {}
        try:
            self.session = ort.InferenceSession(blob, options, providers=["CPUExecutionProvider"], **extra)
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable graphs
            raise ModelError(f"{self.model_path}: onnxruntime cannot load the model ({exc})") from None
        size = config.geometry.image_size
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 1:
            raise ModelError(f"{self.model_path}: expected one input and one output, got {len(inputs)} and {len(outputs)}")
        in_shape, out_shape = list(inputs[0].shape), list(outputs[0].shape)
        if len(in_shape) != 4 or in_shape[1:] != [1, size, size] or inputs[0].type != "tensor(float)":
            raise ModelError(
                f"{self.model_path}: input is {inputs[0].type} {in_shape}, the pipeline feeds float [N, 1, {size}, {size}]"
            )
        if len(out_shape) != 2 or out_shape[1] != NUM_CLASSES:
            raise ModelError(f"{self.model_path}: output shape {out_shape}, expected [N, {NUM_CLASSES}]")
        self._input_name, self._output_names = inputs[0].name, [outputs[0].name]
        self._buffer = np.zeros((1, 1, size, size), dtype=np.float32)
        self._plane = self._buffer[0, 0]
        log.info("CNN %s loaded (%s, sha256 %s..., %d intra-op thread(s))", self.model_path.name, self.precision,
                 self.digest[:12], config.classifier.intra_op_threads)  # fmt: skip

    def __call__(self, image: np.ndarray) -> np.ndarray:
        self.check_image(image)
        # One conversion into the preallocated input; onnxruntime reads the buffer in place.
        np.copyto(self._plane, image, casting="unsafe")
        return self.session.run(self._output_names, {self._input_name: self._buffer})[0][0]


class SparseClassifier(CheckedModel):
    """The model's network computed where the image has something (perception/sparse_cnn.py): the
    fp32 model, or the int8 one in the integer arithmetic its figures were measured with."""

    def _load(self, blob: bytes, config: PipelineConfig) -> None:
        from efrs_service.perception.sparse_cnn import IMAGE_SIZE, NetworkError, SparseNetwork

        if self.size != IMAGE_SIZE:
            raise ModelError(f"{self.model_path}: the sparse engine computes {IMAGE_SIZE} x {IMAGE_SIZE} images, "
                             f"the configuration has {self.size}")  # fmt: skip
        try:
            self._network = SparseNetwork(blob)
        except NetworkError as exc:
            raise ModelError(f"{self.model_path}: {exc}") from None
        precision = config.classifier.precision
        if self._network.precision != precision:
            raise ModelError(f"{self.model_path}: its graph is the {self._network.precision} network, but "
                             f"pipeline.classifier.precision is {precision!r}")  # fmt: skip
        log.info("CNN %s loaded (%s, sparse engine, sha256 %s...)", self.model_path.name, precision, self.digest[:12])

    def __call__(self, image: np.ndarray) -> np.ndarray:
        self.check_image(image)
        return self._network(image)


def load_classifier(config: PipelineConfig) -> CheckedModel:
    engine = SparseClassifier if config.classifier.engine == "sparse" else OnnxClassifier
    return engine(config.classifier.model_path, config.classifier.metadata_path, config)
