"""Static int8 quantization of the trained CNN: onnxruntime's QDQ tooling, calibrated on training images.

    efrs quantize                     # or: python -m efrs_service.training.quantize (same options)

writes `models/efrs_cnn_int8.onnx` and its metadata `efrs_cnn_int8.json` from `models/efrs_cnn.onnx`.
The calibration images are a seeded, class-balanced draw from the fp32 model's own training split,
rebuilt by `build_dataset` from the recipe in its metadata (the same cache `efrs train` fills).

What stays fp32, and why (measured on the 2-core AVX-512 VNNI box, one intra-op thread):
- the first convolution with its ReLU and pooling: with one input channel onnxruntime's int8
  convolution falls back to an im2col of one byte per tap, 6-8x slower than its fp32 NCHWc kernel,
  and a uint8 pooling of its 100 x 100 x 16 output costs 3x the fp32 one;
- the logits (the fully connected layer's output) and the softmax: 8-bit logits flip 2.2x as many
  validation images (0.34 % against 0.15 % of 8 430) and raise the largest probability error from
  0.040 to 0.063, and were no faster.
Convolutions 2 and 3, the second pooling and the fully connected layer run in int8: uint8
activations per tensor, int8 symmetric weights per output channel. Two exact rewrites come first:
- on request (`--equalize`), cross-layer equalization (Nagel et al. 2019, "Data-free quantization
  through weight equalization and bias correction"): each channel between two convolutions is
  scaled by s in the first one (weights and bias) and by 1/s in the second's input weights, with s
  chosen to give the channel the same weight range on both sides. ReLU and max pooling commute with a positive scale, so the
  function is the same. Without it one channel's range sets a tensor's uint8 step for all of them:
  the first pooling's channels span 0.2-14 on a model trained with the randomised family, which left
  some with four levels and moved probabilities by up to 0.10 on the recordings; with it, 0.025;
- the last feature map is flattened in (h, w, c) order with the fully connected weights permuted to
  match, which spares onnxruntime a transpose back from its channels-last int8 layout (~6 % per image).
On request (`--reduce-range`) the weights take 7 bits (+-64): AVX2's int8 kernels add pairs of
products in int16 with saturation, which equalized activations reach (the recordings' largest error
0.070 there, 0.025 with VNNI); with 7 bits no pair can, and every CPU gives the same integers.

onnxruntime's QDQ propagation would move the first QuantizeLinear above the first max pooling, and a
uint8 max pooling in NCHW costs more than everything int8 saves; the metadata therefore asks the
classifier to create its session without that optimizer (`session.disabled_optimizers`).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import platform
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
from onnx import helper, numpy_helper
from onnxruntime.quantization import CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from efrs_service.config import PipelineConfig
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES
from efrs_service.perception.classifier import OnnxClassifier
from efrs_service.training.augment import AugmentParams
from efrs_service.training.dataset import SOURCE_PAPER, SOURCE_WALK, DataRecipe, ImageSet, build_dataset

log = logging.getLogger(__name__)

METHODS = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
           "percentile": CalibrationMethod.Percentile}  # fmt: skip
DISABLED_OPTIMIZERS = ["QDQPropagationTransformer"]
PERCENTILE = 99.999  # onnxruntime's default, written down so the recipe does not depend on it
REWRITE_TOLERANCE = 1e-5  # as the export's parity check: float summation order only


class QuantizeError(ValueError):
    """The fp32 model or the calibration data cannot be quantized; nothing was written."""


@dataclass(frozen=True)
class CalibrationRecipe:
    images: int = 1000  # drawn from the training split, the same number per class where a class has enough
    seed: int = 0
    method: str = "percentile"
    per_channel: bool = True
    # Cross-layer equalization first (the module docstring). A per-model choice, off by default: the
    # shipped model needs it (0.100 -> 0.025 max error on the recordings), but on the earlier model
    # it lowered that only from 0.041 to 0.037 and moved 4 of the 306 windows' answers against 2.
    equalize: bool = False
    # Weights in 7 bits (onnxruntime's reduce_range): two products of a uint8 activation and a
    # weight then never exceed int16, so AVX2's pairwise int16 sums (vpmaddubsw) cannot saturate and
    # every CPU computes the same network. Equalized activations fill their range, and saturated
    # there. The shipped model takes both (`efrs quantize --equalize --reduce-range`).
    reduce_range: bool = False

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.images < 1:
            raise ValueError(f"images must be >= 1, got {self.images}")

    def to_dict(self) -> dict:
        return asdict(self)


def training_recipe(metadata: dict[str, Any]) -> DataRecipe:
    """The data recipe a model was trained on, from its metadata."""
    try:
        recipe = dict(metadata["data"]["recipe"])
    except (KeyError, TypeError):
        raise QuantizeError(
            "the fp32 model's metadata has no data.recipe: cannot rebuild its training images"
        ) from None
    augment = recipe.pop("augment", {})
    try:
        return DataRecipe(**recipe, augment=AugmentParams(**augment))
    except (TypeError, ValueError) as exc:
        raise QuantizeError(f"the fp32 model's data.recipe is not one this version can rebuild ({exc})") from None


def calibration_draw(train: ImageSet, recipe: CalibrationRecipe) -> np.ndarray:
    """Indices into `train`: class-balanced (what a class lacks goes to the others), seeded, sorted."""
    if len(train) == 0:
        raise QuantizeError("the training split is empty: no calibration images")
    rng = np.random.default_rng(recipe.seed)
    total = min(recipe.images, len(train))
    by_class = [rng.permutation(np.flatnonzero(train.labels == c)) for c in range(NUM_CLASSES)]
    take = [0] * NUM_CLASSES
    while sum(take) < total:
        open_classes = [c for c in range(NUM_CLASSES) if take[c] < len(by_class[c])]
        share = max(1, (total - sum(take)) // len(open_classes))
        for c in open_classes:
            take[c] = min(len(by_class[c]), take[c] + share, take[c] + total - sum(take))
    return np.sort(np.concatenate([idx[:n] for idx, n in zip(by_class, take, strict=True)]))


class _Images(CalibrationDataReader):
    def __init__(self, images: np.ndarray, input_name: str) -> None:
        self._images, self._name, self._i = images, input_name, 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self._i >= len(self._images):
            return None
        image = self._images[self._i]
        self._i += 1
        return {self._name: image[None, None].astype(np.float32)}

    def rewind(self) -> None:
        self._i = 0


def _kept_fp32(model: onnx.ModelProto) -> list[str]:
    """The first convolution with what follows it up to the first pooling (see the module docstring)."""
    nodes = list(model.graph.node)
    first = next((i for i, n in enumerate(nodes) if n.op_type == "Conv"), None)
    if first is None:
        raise QuantizeError("the model has no Conv node")
    kept = []
    for node in nodes[first:]:
        kept.append(node.name)
        if node.op_type == "MaxPool":
            return kept
    raise QuantizeError("the model has no MaxPool after its first Conv")


def _nhwc_fully_connected(model: onnx.ModelProto) -> None:
    """Flattens the last feature map in (h, w, c) order, its weights permuted to match.

    The same function: the fully connected layer sums over every feature either way. onnxruntime
    runs the int8 convolutions channels-last, and this Transpose cancels the one it would insert
    to flatten in (c, h, w) order (a copy of the 40 000 features per image).
    """
    graph = model.graph
    flatten = next((n for n in graph.node if n.op_type == "Flatten"), None)
    gemm = next((n for n in graph.node if n.op_type == "Gemm"), None)
    if flatten is None or gemm is None or gemm.input[0] != flatten.output[0]:
        raise QuantizeError("expected the features to be flattened straight into one Gemm")
    shapes = {v.name: v.type.tensor_type.shape for v in graph.value_info}
    dims = [d.dim_value for d in shapes[flatten.input[0]].dim][1:] if flatten.input[0] in shapes else []
    if len(dims) != 3 or not all(dims):
        raise QuantizeError(f"the flattened feature map has no known (C, H, W) shape: {dims}")
    c, h, w = dims
    weights = next(t for t in graph.initializer if t.name == gemm.input[1])
    trans_b = next((a.i for a in gemm.attribute if a.name == "transB"), 0)
    array = numpy_helper.to_array(weights)
    rows = array if trans_b else array.T  # (classes, c * h * w)
    rows = rows.reshape(-1, c, h, w).transpose(0, 2, 3, 1).reshape(rows.shape[0], -1)
    weights.CopyFrom(numpy_helper.from_array(np.ascontiguousarray(rows if trans_b else rows.T), weights.name))
    nhwc = flatten.input[0] + "_nhwc"
    position = list(graph.node).index(flatten)
    graph.node.insert(position, helper.make_node("Transpose", [flatten.input[0]], [nhwc], perm=[0, 2, 3, 1],
                                                 name="features_to_nhwc"))  # fmt: skip
    flatten.input[0] = nhwc


def _equalize_convolutions(model: onnx.ModelProto) -> list[list[float]]:
    """Cross-layer equalization of each pair of consecutive convolutions; returns each pair's scales.

    Channel c of the first one's output is scaled by s_c = sqrt(r2_c / r1_c), where r1_c is the
    largest |weight| of its filter and r2_c that of the second one's weights reading it: both
    become sqrt(r1_c r2_c). Only ReLU and max pooling may lie between (positively homogeneous).
    """
    graph = model.graph
    initializers = {t.name: t for t in graph.initializer}
    convs = [n for n in graph.node if n.op_type == "Conv"]
    nodes = list(graph.node)
    scales = []
    for first, second in itertools.pairwise(convs):
        between = nodes[nodes.index(first) + 1 : nodes.index(second)]
        if any(n.op_type not in ("Relu", "MaxPool") for n in between) or len(first.input) < 3:
            raise QuantizeError(f"cannot equalize {first.name!r} with {second.name!r}: "
                                f"{[n.op_type for n in between]} between them, or no bias")  # fmt: skip
        w1, b1, w2 = (numpy_helper.to_array(initializers[name]).astype(np.float64)
                      for name in (first.input[1], first.input[2], second.input[1]))  # fmt: skip
        r1 = np.abs(w1).reshape(len(w1), -1).max(axis=1)
        r2 = np.abs(w2).transpose(1, 0, 2, 3).reshape(w2.shape[1], -1).max(axis=1)
        # A channel that is zero on either side carries nothing: leave it as it is.
        s = np.where((r1 > 0) & (r2 > 0), np.sqrt(r2 / np.where(r1 > 0, r1, 1.0)), 1.0)
        for name, array in ((first.input[1], w1 * s[:, None, None, None]), (first.input[2], b1 * s),
                            (second.input[1], w2 / s[None, :, None, None])):  # fmt: skip
            initializers[name].CopyFrom(numpy_helper.from_array(array.astype(np.float32), name))
        scales.append([float(v) for v in s])
    return scales


def _check_same_function(reference: Path, candidate: Path, images: np.ndarray) -> float:
    """Max |candidate - reference| over `images`; the rewrites must not change the fp32 network."""
    outs = []
    for path in (reference, candidate):
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        name = session.get_inputs()[0].name
        outs.append(session.run(None, {name: images[:, None].astype(np.float32)})[0])
    diff = float(np.max(np.abs(outs[0] - outs[1])))
    if not diff <= REWRITE_TOLERANCE:
        raise QuantizeError(f"the prepared fp32 graph differs from {reference.name} by {diff:.3g}")
    return diff


@dataclass(frozen=True)
class Quantized:
    kept_fp32: list[str]  # the nodes left in fp32
    equalization: list[list[float]]  # per pair of convolutions, the scale of each channel between them


def quantize_onnx(fp32_path: Path, out_path: Path, images: np.ndarray, recipe: CalibrationRecipe) -> Quantized:
    """Writes the QDQ int8 model; returns what stayed fp32 and how the graph was equalized."""
    with tempfile.TemporaryDirectory(prefix="efrs-quantize-") as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        # onnxruntime's recommended preparation: shape inference and its basic (portable) graph folding.
        quant_pre_process(str(fp32_path), str(prepared))
        model = onnx.load(str(prepared))
        equalization = _equalize_convolutions(model) if recipe.equalize else []
        _nhwc_fully_connected(model)
        onnx.save(model, str(prepared))
        _check_same_function(fp32_path, prepared, images[:64])
        kept = _kept_fp32(model)
        input_name = model.graph.input[0].name
        quantize_static(
            str(prepared), str(out_path), _Images(images, input_name), quant_format=QuantFormat.QDQ,
            op_types_to_quantize=["Conv", "Relu", "MaxPool", "Transpose", "Flatten", "Gemm"],
            per_channel=recipe.per_channel, reduce_range=recipe.reduce_range,
            activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
            nodes_to_exclude=kept, calibrate_method=METHODS[recipe.method],
            extra_options={"OpTypesToExcludeOutputQuantization": ["Gemm"], "CalibPercentile": PERCENTILE},
        )  # fmt: skip
    onnx.checker.check_model(onnx.load(str(out_path)))
    return Quantized(kept, equalization)


def compare_on(fp32: np.ndarray, int8: np.ndarray, labels: np.ndarray) -> dict[str, float | int | None]:
    """Agreement of two models' probabilities on the same images, and each one's accuracy."""
    if len(labels) == 0:
        return {"images": 0, "argmax_agreement": None, "fp32_accuracy": None, "int8_accuracy": None,
                "max_abs_probability_diff": None}  # fmt: skip
    a, b = fp32.argmax(axis=1), int8.argmax(axis=1)
    return {
        "images": len(labels), "argmax_agreement": float(np.mean(a == b)),
        "fp32_accuracy": float(np.mean(a == labels)), "int8_accuracy": float(np.mean(b == labels)),
        "max_abs_probability_diff": float(np.max(np.abs(fp32 - int8))),
    }  # fmt: skip


def _validation(val: ImageSet, fp32: np.ndarray, int8: np.ndarray) -> tuple[dict, dict]:
    """The fp32 metadata's validation measures for the int8 model, and the comparison with fp32."""
    paper = val.source == SOURCE_PAPER
    pure_walk = (val.source == SOURCE_WALK) & val.pure
    walk = val.source == SOURCE_WALK
    predicted = int8.argmax(axis=1)

    def acc(mask: np.ndarray) -> float | None:
        return float(np.mean(predicted[mask] == val.labels[mask])) if mask.any() else None

    validation = {"accuracy": acc(np.ones(len(val), bool)), "paper_accuracy": acc(paper),
                  "walk_pure_accuracy": acc(pure_walk), "walk_all_accuracy": acc(walk)}  # fmt: skip
    sets = {"all": np.ones(len(val), bool), "paper": paper, "walk_pure": pure_walk}
    comparison = {name: compare_on(fp32[mask], int8[mask], val.labels[mask]) for name, mask in sets.items()}
    return validation, comparison


def build_int8(
    fp32_path: Path,
    out_path: Path,
    config: PipelineConfig,
    recipe: CalibrationRecipe,
    cache_dir: Path | None,
    workers: int = 2,
) -> dict[str, Any]:
    """Quantizes `fp32_path` into `out_path` and writes its metadata beside it; returns the metadata."""
    t0 = time.perf_counter()
    fp32_meta_path = fp32_path.with_suffix(".json")
    fp32_config = config.model_copy(update={"classifier": config.classifier.model_copy(
        update={"precision": "fp32", "model": fp32_path, "metadata": fp32_meta_path})})  # fmt: skip
    fp32 = OnnxClassifier(fp32_path, fp32_meta_path, fp32_config)
    data_recipe = training_recipe(fp32.metadata)
    dataset = build_dataset(data_recipe, config, cache_dir, workers=workers)
    idx = calibration_draw(dataset.train, recipe)
    calib = dataset.train.select(idx)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    quantized = quantize_onnx(fp32_path, out_path, calib.images, recipe)

    metadata = build_metadata(fp32.metadata, fp32_path, out_path, recipe, calib, quantized, len(dataset.train))
    meta_path = out_path.with_suffix(".json")
    _write_json(meta_path, metadata)
    int8_config = fp32_config.model_copy(update={"classifier": config.classifier.model_copy(
        update={"precision": "int8", "model": out_path, "metadata": meta_path})})  # fmt: skip
    int8 = OnnxClassifier(out_path, meta_path, int8_config)
    log.info("comparing int8 with fp32 on %d validation images", len(dataset.val))
    p32, p8 = fp32.predict_batch(dataset.val.images), int8.predict_batch(dataset.val.images)
    metadata["validation"], metadata["parity"] = _validation(dataset.val, p32, p8)
    metadata["parity_max_abs_diff"] = metadata["parity"]["all"]["max_abs_probability_diff"]
    metadata["quantization"]["seconds"] = round(time.perf_counter() - t0, 1)
    _write_json(meta_path, metadata)
    return metadata


def build_metadata(
    fp32_meta: dict[str, Any],
    fp32_path: Path,
    out_path: Path,
    recipe: CalibrationRecipe,
    calib: ImageSet,
    quantized: Quantized,
    training_images: int,
) -> dict[str, Any]:
    # The fp32 model's own figures and files do not describe this one; its training and data do.
    dropped = ("sha256", "validation", "validation_per_epoch", "parity_max_abs_diff", "training_curve")
    meta = {k: v for k, v in fp32_meta.items() if k not in dropped}
    counts = np.bincount(calib.labels, minlength=NUM_CLASSES)
    meta.update({
        "precision": "int8",
        "source_model": {"file": fp32_path.name, "sha256": fp32_meta["sha256"]},
        "quantization": {
            "tool": "onnxruntime.quantization.quantize_static", "format": "QDQ",
            "onnxruntime": ort.__version__, "onnx": onnx.__version__, "python": platform.python_version(),
            "activations": "uint8, per tensor, asymmetric",
            "weights": ("int8 in 7 bits (+-64), " if recipe.reduce_range else "int8, ") + "symmetric, "
            + ("per output channel" if recipe.per_channel else "per tensor"),
            "kept_fp32": ["the first convolution, its ReLU and max pooling (nodes "
                          + ", ".join(quantized.kept_fp32) + ")",
                          "the fully connected layer's output (logits) and the softmax"],
            "calibration": {
                **recipe.to_dict(),
                "source": "training split of data.recipe (efrs_service.training.dataset.build_dataset), "
                          "a class-balanced draw without replacement seeded by `seed`",
                "class_counts": dict(zip(CLASS_NAMES, counts.tolist(), strict=True)),
                "paper_images": int(np.sum(calib.source == SOURCE_PAPER)),
                "walk_images": int(np.sum(calib.source == SOURCE_WALK)),
                "augmented_images": int(np.sum(calib.augmented)),
                "training_split_images": training_images,
                **({"percentile": PERCENTILE} if recipe.method == "percentile" else {}),
            },
            "graph_changes": [*(["cross-layer equalization: each channel between two convolutions scaled by s in "
                                 "the first (weights and bias) and 1/s in the second, s = sqrt(r2 / r1) of the "
                                 "channel's largest |weight| on each side (`equalization`): the same function"]
                                if quantized.equalization else []),
                              "the last feature map is flattened in (h, w, c) order, the fully connected layer's "
                              "weights permuted to match: the same function, one transpose fewer for onnxruntime"],
            "equalization": quantized.equalization,
        },
        "session": {"disabled_optimizers": list(DISABLED_OPTIMIZERS)},
        "sha256": hashlib.sha256(out_path.read_bytes()).hexdigest(),
    })  # fmt: skip
    return meta


def _write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n")


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m efrs_service.training.quantize [options]` is `efrs quantize [options]`."""
    import sys

    from efrs_service.cli import main as cli_main

    return cli_main(["quantize", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
