"""The int8 CNN (`models/efrs_cnn_int8.onnx`, written by `efrs quantize`): it loads through the same
classifier, its metadata and hash hold, it is the paper's network with int8 weights, it agrees with
fp32 on the paper database's validation split and the bundled (held-out) recordings, the config's
precision picks it, and bad files are refused with a ModelError."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import numpy_helper

from efrs_service.cli import main
from efrs_service.config import DEFAULT_CONFIG_PATH, ConfigError, PipelineConfig, load_config, parse_config
from efrs_service.offline.inputs import merge_by_host_time
from efrs_service.perception import classifier as classifier_module
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES
from efrs_service.perception.classifier import ModelError, OnnxClassifier, load_classifier
from efrs_service.perception.pipeline import Pipeline, SideView, side_view
from efrs_service.perception.step import paired_frames
from efrs_service.recording.reader import RecordingReader
from efrs_service.sensing.sync import Synchroniser
from efrs_service.simulation.paper_db import iter_database, sample_image
from efrs_service.training.dataset import DataRecipe, ImageSet, paper_val_t
from efrs_service.training.quantize import (
    CalibrationRecipe,
    QuantizeError,
    _equalize_convolutions,
    build_int8,
    calibration_draw,
    quantize_onnx,
    training_recipe,
)

ROOT = DEFAULT_CONFIG_PATH.parent
FP32, FP32_META = ROOT / "models" / "efrs_cnn.onnx", ROOT / "models" / "efrs_cnn.json"
INT8, INT8_META = ROOT / "models" / "efrs_cnn_int8.onnx", ROOT / "models" / "efrs_cnn_int8.json"
RECORDINGS = sorted((ROOT / "fakes" / "recordings").glob("*.mcap"))

# Measured with onnxruntime 1.32 (models/README.md), the shipped model (equalized, 7-bit weights):
# the paper database's 2 000 validation images agree to the last one (max |dp| 4.4e-4); on the 306
# recording frames 1 flips, a near-tie of fp32 (top two 0.058 apart), max |dp| 0.044, mean 0.0015
# (the earlier model: 2 flips, 0.041, 0.0022). The bounds leave room for another near-tie flip and
# some drift between onnxruntime versions, not for a broken calibration.
RECORDING_AGREEMENT_MIN = 0.99
FLIP_MARGIN_MAX = 0.1  # a flipped frame's fp32 top two are closer than this
MAX_ABS_DP = 0.05
MEAN_ABS_DP = 0.004
PAPER_MAX_ABS_DP = 0.005


def _config(**classifier) -> PipelineConfig:
    return parse_config({"pipeline": {"classifier": classifier}}).pipeline


@pytest.fixture(scope="module")
def int8() -> OnnxClassifier:
    return load_classifier(_config(precision="int8"))


@pytest.fixture(scope="module")
def fp32() -> OnnxClassifier:
    return load_classifier(_config(precision="fp32"))


@pytest.fixture(scope="module")
def paper_images() -> tuple[np.ndarray, np.ndarray]:
    """The paper database's validation split, as `efrs evaluate` draws it."""
    meta = json.loads(FP32_META.read_text())["data"]["recipe"]
    val_t = paper_val_t(meta["paper_per_class"], meta["paper_seed"], meta["paper_val_fraction"])
    samples = [s for s in iter_database(meta["paper_per_class"], meta["paper_seed"]) if s.t in val_t]
    return np.stack([sample_image(s) for s in samples]), np.array([int(s.label) for s in samples])


@pytest.fixture(scope="module")
def recording_images() -> np.ndarray:
    """Every window the pipeline sees in the bundled recordings (part of the held-out evaluation)."""
    config = load_config().pipeline
    images = []
    for path in RECORDINGS:
        with RecordingReader(path) as reader:
            frames, imu = list(reader.frames()), list(reader.imu_samples())
        for frame, paired in paired_frames(merge_by_host_time(frames, imu), Synchroniser(config.sync)):
            view = side_view(frame, paired, config)
            if isinstance(view, SideView):
                images.append(view.image)
    assert len(images) > 200
    return np.stack(images)


def test_shipped_int8_loads_through_the_same_classifier(int8: OnnxClassifier) -> None:
    assert isinstance(int8, OnnxClassifier) and int8.precision == "int8"
    assert int8.model_path == INT8 and int8.metadata_path == INT8_META
    rng = np.random.default_rng(0)
    images = (rng.random((4, 100, 100)) < 0.03).astype(np.uint8)
    single = np.stack([int8(im).copy() for im in images])
    assert single.shape == (4, NUM_CLASSES) and single.dtype == np.float32
    assert np.allclose(single.sum(axis=1), 1.0, atol=1e-5) and np.all(single >= 0)
    assert np.array_equal(single, int8.predict_batch(images))


def test_int8_metadata_matches_config_file_and_its_fp32_source() -> None:
    meta, source = json.loads(INT8_META.read_text()), json.loads(FP32_META.read_text())
    g = load_config().pipeline.geometry
    assert meta["format"] == source["format"] == "efrs-cnn/1" and meta["precision"] == "int8"
    assert meta["class_names"] == list(CLASS_NAMES)
    assert (meta["image_size"], meta["pixel_m"], meta["window_m"]) == (g.image_size, g.pixel_m, g.window_m)
    assert meta["sha256"] == hashlib.sha256(INT8.read_bytes()).hexdigest()
    # Quantized from the shipped fp32 model, with the same schema around it.
    assert meta["source_model"] == {"file": FP32.name, "sha256": source["sha256"]}
    assert {k for k in source if k not in ("validation_per_epoch", "training_curve")} <= set(meta)
    calibration = meta["quantization"]["calibration"]
    assert {"images", "seed", "method", "per_channel", "source", "class_counts"} <= set(calibration)
    assert sum(calibration["class_counts"].values()) == calibration["images"] > 0
    assert "training split" in calibration["source"]
    assert meta["quantization"]["format"] == "QDQ"
    assert meta["session"] == {"disabled_optimizers": ["QDQPropagationTransformer"]}
    assert meta["validation"]["paper_accuracy"] == 1.0
    assert meta["parity"]["paper"]["argmax_agreement"] == 1.0


def _layer_weights(model: onnx.ModelProto) -> tuple[list[str], list[np.ndarray], dict[str, int]]:
    """Op types without the Q/DQ nodes; each Conv's and Gemm's weights, dequantized where int8;
    and the element type each layer's weights are stored in."""
    inits = {t.name: t for t in model.graph.initializer}
    values = {name: numpy_helper.to_array(t).astype(np.float64) for name, t in inits.items()}
    stored = {name: t.data_type for name, t in inits.items()}
    for node in model.graph.node:
        if node.op_type == "DequantizeLinear" and node.input[0] in inits:
            q, scale, zero = (values[name] for name in node.input[:3])
            # Per output channel along axis 0, as the quantizer writes weights.
            shape = (-1,) + (1,) * (q.ndim - 1) if scale.ndim else ()
            values[node.output[0]] = (q - zero.reshape(shape)) * scale.reshape(shape)
            stored[node.output[0]] = stored[node.input[0]]
    ops = [n.op_type for n in model.graph.node if n.op_type not in ("QuantizeLinear", "DequantizeLinear")]
    layers = [n for n in model.graph.node if n.op_type in ("Conv", "Gemm")]
    return (
        ops,
        [values[n.input[1]] for n in layers],
        {f"{n.op_type}{i}": stored[n.input[1]] for i, n in enumerate(layers)},
    )


def test_int8_is_the_papers_network_with_int8_weights() -> None:
    model = onnx.load(str(INT8))
    onnx.checker.check_model(model)
    ops, int8_layers, stored = _layer_weights(model)
    _, fp32_layers, _ = _layer_weights(onnx.load(str(FP32)))
    # The paper's layers. The ReLUs after convolutions 2 and 3 live in their outputs' ranges (zero
    # point 0); the Transpose flattens in (h, w, c) order for fully connected weights permuted to match.
    assert ops == ["Conv", "Relu", "MaxPool", "Conv", "MaxPool", "Conv", "Transpose", "Flatten", "Gemm", "Softmax"]
    f32, i8 = onnx.TensorProto.FLOAT, onnx.TensorProto.INT8
    assert stored == {"Conv0": f32, "Conv1": i8, "Conv2": i8, "Gemm3": i8}
    # Equalized: each channel between two convolutions scaled by s in the first and 1/s in the second.
    # A model quantized without it (`CalibrationRecipe`'s default) has no scales: all ones.
    quantization = json.loads(INT8_META.read_text())["quantization"]
    s1, s2 = (np.array(s) for s in quantization.get("equalization") or [[1.0] * 16, [1.0] * 32])
    assert s1.shape == (16,) and s2.shape == (32,) and np.all(s1 > 0) and np.all(s2 > 0)
    levels = 64 if quantization["calibration"].get("reduce_range") else 127  # weights in 7 or 8 bits

    def as_written(a: np.ndarray) -> np.ndarray:  # the quantizer scales in float64 and stores float32
        return a.astype(np.float32).astype(np.float64)

    conv1 = as_written(fp32_layers[0] * s1[:, None, None, None])
    assert np.array_equal(int8_layers[0], conv1)  # the first convolution, as trained, scaled
    # The second convolution is scaled twice, in two steps, as the quantizer does.
    conv2 = as_written(as_written(fp32_layers[1] / s1[None, :, None, None]) * s2[:, None, None, None])
    conv3 = as_written(fp32_layers[2] / s2[None, :, None, None])
    fc = fp32_layers[3].reshape(NUM_CLASSES, 64, 25, 25).transpose(0, 2, 3, 1).reshape(NUM_CLASSES, -1)
    for got, want in zip(int8_layers[1:], [conv2, conv3, fc], strict=True):
        assert got.shape == want.shape
        # Symmetric per output channel: every weight within half a step of its trained value.
        step = np.abs(want).reshape(len(want), -1).max(axis=1) / levels
        assert np.all(np.abs(got - want).reshape(len(want), -1) <= 0.5 * step[:, None] + 1e-12)


def test_int8_agrees_with_fp32(int8: OnnxClassifier, fp32: OnnxClassifier, paper_images, recording_images) -> None:
    images, labels = paper_images
    p32, p8 = fp32.predict_batch(images), int8.predict_batch(images)
    assert np.array_equal(p8.argmax(axis=1), labels), (
        "int8 must classify the paper database's validation split at 100 %"
    )
    assert np.array_equal(p8.argmax(axis=1), p32.argmax(axis=1))
    assert np.max(np.abs(p8 - p32)) <= PAPER_MAX_ABS_DP

    r32, r8 = fp32.predict_batch(recording_images), int8.predict_batch(recording_images)
    same = r32.argmax(axis=1) == r8.argmax(axis=1)
    assert same.mean() >= RECORDING_AGREEMENT_MIN, f"argmax agreement {same.mean():.4f} on {len(same)} frames"
    top2 = np.sort(r32, axis=1)[:, -2:]
    assert np.all(top2[~same, 1] - top2[~same, 0] < FLIP_MARGIN_MAX), "int8 flipped a frame fp32 was sure of"
    diff = np.abs(np.concatenate([r8 - r32, p8 - p32]))
    assert diff.max() <= MAX_ABS_DP and diff.mean() <= MEAN_ABS_DP, (diff.max(), diff.mean())


def test_precision_picks_the_shipped_model(fp32: OnnxClassifier, int8: OnnxClassifier) -> None:
    assert PipelineConfig().classifier.precision == "fp32"
    assert _config().classifier.model_path == FP32 and fp32.precision == "fp32"
    assert _config(precision="int8").classifier.model_path == INT8
    assert _config(precision="int8", model=None).classifier.model_path == INT8
    shipped = load_config().pipeline.classifier
    assert shipped.model_path == (FP32 if shipped.precision == "fp32" else INT8)
    assert Pipeline(_config(precision="int8")).classifier.precision == "int8"
    # A model given explicitly is used as it is, whatever the default file of its precision.
    explicit = _config(precision="int8", model=str(INT8))
    assert load_classifier(explicit).model_path == INT8
    with pytest.raises(ConfigError, match=r"pipeline\.classifier\.precision"):
        _config(precision="int4")


def test_precision_and_model_must_agree() -> None:
    with pytest.raises(
        ModelError, match=r"efrs_cnn\.json: the model is fp32, but pipeline\.classifier\.precision is 'int8'"
    ):
        load_classifier(_config(precision="int8", model=str(FP32)))
    with pytest.raises(ModelError, match=r"efrs_cnn_int8\.json: the model is int8, but .*precision is 'fp32'"):
        load_classifier(_config(model=str(INT8)))


def test_cli_names_a_precision_mismatch(tmp_path: Path, capsys) -> None:
    cfg = tmp_path / "config.yaml"
    cfg.write_text(f"pipeline:\n  classifier:\n    precision: int8\n    model: {FP32}\n")
    assert main(["--config", str(cfg), "evaluate", "--out", str(tmp_path / "out"), "--walks", "0"]) == 2
    assert "the model is fp32, but pipeline.classifier.precision is 'int8'" in capsys.readouterr().err


def _copy(tmp_path: Path) -> tuple[Path, Path]:
    model, meta = tmp_path / "q.onnx", tmp_path / "q.json"
    shutil.copy(INT8, model)
    shutil.copy(INT8_META, meta)
    return model, meta


def _edit_meta(meta: Path, **changes) -> None:
    data = json.loads(meta.read_text())
    data.update(changes)
    meta.write_text(json.dumps(data))


def test_truncated_or_swapped_int8_model_is_refused(tmp_path: Path) -> None:
    model, meta = _copy(tmp_path)
    config = _config(precision="int8")
    model.write_bytes(INT8.read_bytes()[:4000])
    with pytest.raises(ModelError, match=r"q\.onnx: file hash .* does not match q\.json"):
        OnnxClassifier(model, meta, config)
    _edit_meta(meta, sha256=hashlib.sha256(model.read_bytes()).hexdigest())
    with pytest.raises(ModelError, match=r"q\.onnx: onnxruntime cannot load the model"):
        OnnxClassifier(model, meta, config)
    shutil.copy(FP32, model)  # the fp32 bytes under the int8 metadata
    _edit_meta(meta, sha256=json.loads(INT8_META.read_text())["sha256"])
    with pytest.raises(ModelError, match=r"q\.onnx: file hash"):
        OnnxClassifier(model, meta, config)
    model.unlink()
    with pytest.raises(ModelError, match=r"q\.onnx: cannot read model \("):
        OnnxClassifier(model, meta, config)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"precision": "int4"}, r"precision = 'int4', expected one of fp32, int8"),
        ({"precision": None}, r"precision = None"),
        ({"session": ["QDQPropagationTransformer"]}, r"'session' must be an object"),
        ({"session": {"disabled_optimizers": "QDQPropagationTransformer"}}, r"'disabled_optimizers' is a list"),
        ({"session": {"disabled_optimizers": [3]}}, r"'disabled_optimizers' is a list"),
        (
            {"session": {"disabled_optimizers": ["QDQPropagationTransfomer"]}},
            r"unknown optimizer\(s\) \['QDQPropagationTransfomer'\]",
        ),
        ({"image_size": 64}, r"image_size = 64"),
    ],
)
def test_bad_int8_metadata_is_refused(tmp_path: Path, changes: dict, message: str) -> None:
    model, meta = _copy(tmp_path)
    _edit_meta(meta, **changes)
    with pytest.raises(ModelError, match=r"q\.json: .*" + message):
        OnnxClassifier(model, meta, _config(precision="int8"))


def test_session_runs_without_qdq_propagation(monkeypatch: pytest.MonkeyPatch) -> None:
    # Without this the first QuantizeLinear moves above the first max pooling and int8 is slower than fp32.
    seen = []
    real = classifier_module.ort.InferenceSession

    def spy(*args, **kwargs):
        seen.append(kwargs.get("disabled_optimizers"))
        return real(*args, **kwargs)

    monkeypatch.setattr(classifier_module.ort, "InferenceSession", spy)
    load_classifier(_config(precision="int8"))
    load_classifier(_config(precision="fp32"))
    assert seen == [["QDQPropagationTransformer"], None]


def _images(labels: list[int], size: int = 100) -> ImageSet:
    n = len(labels)
    rng = np.random.default_rng(1)
    return ImageSet((rng.random((n, size, size)) < 0.03).astype(np.uint8), np.array(labels, np.int64),
                    np.zeros(n, np.int64), np.arange(n), np.ones(n, bool), np.zeros(n, bool))  # fmt: skip


def test_calibration_draw_is_class_balanced_and_seeded() -> None:
    train = _images([0] * 50 + [1] * 3 + [2] * 20 + [3] * 20 + [4] * 20)
    idx = calibration_draw(train, CalibrationRecipe(images=40, seed=0))
    counts = np.bincount(train.labels[idx], minlength=NUM_CLASSES)
    # 8 per class; what up_stairs lacks goes to the others.
    assert counts.sum() == 40 and len(set(idx.tolist())) == 40 and counts[1] == 3 and counts.min() == 3
    assert counts.max() - sorted(counts)[1] <= 1
    assert np.array_equal(idx, calibration_draw(train, CalibrationRecipe(images=40, seed=0)))
    assert not np.array_equal(idx, calibration_draw(train, CalibrationRecipe(images=40, seed=1)))
    assert len(calibration_draw(train, CalibrationRecipe(images=10_000))) == len(train)
    with pytest.raises(ValueError, match="method"):
        CalibrationRecipe(method="kl")


def test_quantizing_is_reproducible_and_keeps_the_function(tmp_path: Path, paper_images) -> None:
    images = paper_images[0][::100]
    recipe = CalibrationRecipe(images=len(images))
    a, b = tmp_path / "a.onnx", tmp_path / "b.onnx"
    quantized = quantize_onnx(FP32, a, images, recipe)
    quantize_onnx(FP32, b, images, recipe)
    assert a.read_bytes() == b.read_bytes()
    assert quantized.kept_fp32 == [
        "/model/features/features.0/Conv",
        "/model/features/features.2/Relu",
        "/model/features/features.3/MaxPool",
    ]


def test_reduced_range_weights_fit_in_seven_bits(tmp_path: Path, paper_images) -> None:
    images = paper_images[0][::100]
    out = tmp_path / "rr.onnx"
    quantize_onnx(FP32, out, images, CalibrationRecipe(images=len(images), reduce_range=True))
    weights = [numpy_helper.to_array(t) for t in onnx.load(str(out)).graph.initializer
               if t.data_type == onnx.TensorProto.INT8 and len(t.dims) > 1]  # fmt: skip (not zero points)
    assert len(weights) == 3  # convolutions 2 and 3, the fully connected layer
    # Each output channel's largest weight on the 7-bit limit, none past it: a uint8 activation
    # times two of them stays within int16 (255 * 64 * 2 = 32 640), where AVX2's pair sums saturate.
    for w in weights:
        assert np.array_equal(np.abs(w).reshape(len(w), -1).max(axis=1), np.full(len(w), 64))


def test_equalization_keeps_the_function_and_evens_each_channels_ranges(paper_images) -> None:
    model = onnx.load(str(FP32))
    scales = _equalize_convolutions(model)
    assert [len(s) for s in scales] == [16, 32]
    images = paper_images[0][::50].astype(np.float32)[:, None]
    before, after = (ort.InferenceSession(m, providers=["CPUExecutionProvider"]).run(None, {"image": images})[0]
                     for m in (FP32.read_bytes(), model.SerializeToString()))  # fmt: skip
    assert np.max(np.abs(before - after)) <= 1e-5
    _, (conv1, conv2, conv3, _fc), _ = _layer_weights(model)

    def out_range(w: np.ndarray) -> np.ndarray:
        return np.abs(w).reshape(len(w), -1).max(axis=1)

    def in_range(w: np.ndarray) -> np.ndarray:
        return np.abs(w).transpose(1, 0, 2, 3).reshape(w.shape[1], -1).max(axis=1)

    # Pair by pair: the second pair then rescales the middle convolution's outputs, so the first
    # pair's equality holds with that step undone.
    assert np.allclose(out_range(conv2), in_range(conv3), rtol=1e-6)
    s2 = np.array(scales[1])
    assert np.allclose(out_range(conv1), in_range(conv2 / s2[:, None, None, None]), rtol=1e-6)


def test_equalization_refuses_a_layer_it_cannot_scale_through() -> None:
    model = onnx.load(str(FP32))
    next(n for n in model.graph.node if n.op_type == "Relu").op_type = "Sigmoid"
    with pytest.raises(QuantizeError, match=r"cannot equalize .*Sigmoid"):
        _equalize_convolutions(model)


@pytest.mark.timeout(240)
def test_build_int8_end_to_end_on_a_tiny_recipe(tmp_path: Path) -> None:
    """`efrs quantize`'s machinery: rebuild the training data from the fp32 metadata, calibrate,
    quantize, compare, write metadata the classifier accepts."""
    tiny = DataRecipe(paper_per_class=10, paper_augmented_copies=1, train_walks=1, clean_walks=0, val_walks=1,
                      walk_duration_s=2.0)  # fmt: skip
    fp32_model, fp32_meta = tmp_path / "f.onnx", tmp_path / "f.json"
    shutil.copy(FP32, fp32_model)
    meta = json.loads(FP32_META.read_text())
    meta["data"]["recipe"] = tiny.to_dict()
    fp32_meta.write_text(json.dumps(meta))
    out = tmp_path / "f_int8.onnx"
    got = build_int8(fp32_model, out, PipelineConfig(), CalibrationRecipe(images=30), tmp_path / "cache", workers=1)
    on_disk = json.loads(out.with_suffix(".json").read_text())
    assert on_disk == json.loads(json.dumps(got))
    assert on_disk["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    assert on_disk["quantization"]["calibration"]["images"] == 30
    assert on_disk["data"]["recipe"] == tiny.to_dict()
    assert on_disk["validation"]["paper_accuracy"] == 1.0
    assert set(on_disk["parity"]) == {"all", "paper", "walk_pure"}
    classifier = OnnxClassifier(out, None, _config(precision="int8"))
    assert classifier.precision == "int8"


def test_training_recipe_comes_from_the_fp32_metadata() -> None:
    meta = json.loads(FP32_META.read_text())
    assert training_recipe(meta).to_dict() == meta["data"]["recipe"]
    with pytest.raises(QuantizeError, match=r"no data\.recipe"):
        training_recipe({"data": {}})
    meta["data"]["recipe"]["walks_per_hour"] = 3
    with pytest.raises(QuantizeError, match="walks_per_hour"):
        training_recipe(meta)


def test_quantize_cli_checks_its_arguments(capsys) -> None:
    assert main(["quantize", "--images", "0"]) == 2
    assert "--images and --workers must be >= 1" in capsys.readouterr().err
