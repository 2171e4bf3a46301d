"""The shipped CNN: its architecture read from the ONNX graph, its metadata, and what the service
does with a missing, truncated, wrong-shaped or mismatched model."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from efrs_service.cli import main
from efrs_service.config import DEFAULT_CONFIG_PATH, ConfigError, PipelineConfig, load_config, parse_config
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES
from efrs_service.perception.classifier import ModelError, OnnxClassifier, load_classifier
from efrs_service.perception.pipeline import Pipeline

MODELS = DEFAULT_CONFIG_PATH.parent / "models"
SHIPPED = MODELS / "efrs_cnn.onnx"
SHIPPED_META = MODELS / "efrs_cnn.json"


@pytest.fixture(scope="module")
def graph() -> onnx.GraphProto:
    model = onnx.load(str(SHIPPED))
    onnx.checker.check_model(model)
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    return model.graph


def _initializers(graph: onnx.GraphProto) -> dict[str, np.ndarray]:
    return {t.name: numpy_helper.to_array(t) for t in graph.initializer}


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def test_architecture_is_the_papers(graph: onnx.GraphProto) -> None:
    ops = [n.op_type for n in graph.node]
    layers = [op for op in ops if op in ("Conv", "BatchNormalization", "Relu", "MaxPool", "Gemm", "MatMul", "Softmax")]
    # Batch norm is folded into the convolutions by the eval-mode export.
    assert layers == ["Conv", "Relu", "MaxPool", "Conv", "Relu", "MaxPool", "Conv", "Relu", "Gemm", "Softmax"]
    weights = _initializers(graph)
    convs = [n for n in graph.node if n.op_type == "Conv"]
    assert [weights[n.input[1]].shape for n in convs] == [(16, 1, 3, 3), (32, 16, 3, 3), (64, 32, 3, 3)]
    for n in convs:
        a = _attrs(n)
        assert list(a["pads"]) == [1, 1, 1, 1] and list(a.get("strides", [1, 1])) == [1, 1]
        assert len(n.input) == 3  # a bias: where the folded batch norm went
    for n in (n for n in graph.node if n.op_type == "MaxPool"):
        assert list(_attrs(n)["kernel_shape"]) == [2, 2] and list(_attrs(n)["strides"]) == [2, 2]
    gemm = next(n for n in graph.node if n.op_type == "Gemm")
    w = weights[gemm.input[1]]
    assert sorted(w.shape) == sorted((NUM_CLASSES, 64 * 25 * 25))
    dims = [d.dim_value or d.dim_param for d in graph.input[0].type.tensor_type.shape.dim]
    assert dims[1:] == [1, 100, 100]
    out_dims = [d.dim_value or d.dim_param for d in graph.output[0].type.tensor_type.shape.dim]
    assert out_dims[1] == NUM_CLASSES


def test_shipped_metadata_matches_config_and_file() -> None:
    import hashlib

    meta = json.loads(SHIPPED_META.read_text())
    config = load_config().pipeline
    assert meta["class_names"] == list(CLASS_NAMES)
    assert meta["image_size"] == config.geometry.image_size
    assert meta["pixel_m"] == config.geometry.pixel_m and meta["window_m"] == config.geometry.window_m
    assert meta["sha256"] == hashlib.sha256(SHIPPED.read_bytes()).hexdigest()
    assert meta["parity_max_abs_diff"] <= 1e-5
    assert meta["validation"]["paper_accuracy"] == 1.0


def test_classifier_gives_probabilities_and_matches_batch() -> None:
    config = PipelineConfig()
    classifier = load_classifier(config)
    rng = np.random.default_rng(0)
    images = (rng.random((6, 100, 100)) < 0.03).astype(np.uint8)
    single = np.stack([classifier(im).copy() for im in images])
    assert single.shape == (6, NUM_CLASSES) and single.dtype == np.float32
    assert np.allclose(single.sum(axis=1), 1.0, atol=1e-5) and np.all(single >= 0)
    assert np.allclose(single, classifier.predict_batch(images), atol=1e-6)
    with pytest.raises(ValueError, match=r"image must be \(100, 100\)"):
        classifier(np.zeros((50, 50), np.uint8))


def test_default_pipeline_runs_the_cnn() -> None:
    pipeline = Pipeline(PipelineConfig())
    assert isinstance(pipeline.classifier, OnnxClassifier)


def _copy(tmp_path: Path) -> tuple[Path, Path]:
    model, meta = tmp_path / "m.onnx", tmp_path / "m.json"
    shutil.copy(SHIPPED, model)
    shutil.copy(SHIPPED_META, meta)
    return model, meta


def _edit_meta(meta: Path, **changes) -> None:
    data = json.loads(meta.read_text())
    data.update(changes)
    meta.write_text(json.dumps(data))


def test_missing_model_or_metadata(tmp_path: Path) -> None:
    model, meta = _copy(tmp_path)
    meta.unlink()
    with pytest.raises(ModelError, match=r"m\.json: cannot read model metadata"):
        OnnxClassifier(model, meta, PipelineConfig())
    model.unlink()
    with pytest.raises(ModelError, match=r"m\.onnx: cannot read model \("):
        OnnxClassifier(model, meta, PipelineConfig())


def test_truncated_model_is_refused(tmp_path: Path) -> None:
    model, meta = _copy(tmp_path)
    model.write_bytes(SHIPPED.read_bytes()[:5000])
    with pytest.raises(ModelError, match=r"m\.onnx: file hash .* does not match m\.json"):
        OnnxClassifier(model, meta, PipelineConfig())
    # Even with a matching hash, onnxruntime's refusal comes out as a ModelError naming the file.
    import hashlib

    _edit_meta(meta, sha256=hashlib.sha256(model.read_bytes()).hexdigest())
    with pytest.raises(ModelError, match=r"m\.onnx: onnxruntime cannot load the model"):
        OnnxClassifier(model, meta, PipelineConfig())


def _wrong_shape_model(path: Path, side: int) -> None:
    x = helper.make_tensor_value_info("image", onnx.TensorProto.FLOAT, ["N", 1, side, side])
    y = helper.make_tensor_value_info("probabilities", onnx.TensorProto.FLOAT, ["N", NUM_CLASSES])
    w = numpy_helper.from_array(np.ones((1, NUM_CLASSES), np.float32), "w")
    axes = numpy_helper.from_array(np.array([2, 3], np.int64), "axes")
    nodes = [helper.make_node("ReduceMean", ["image", "axes"], ["m"], keepdims=0),
             helper.make_node("MatMul", ["m", "w"], ["z"]), helper.make_node("Softmax", ["z"], ["probabilities"])]
    graph = helper.make_graph(nodes, "wrong", [x], [y], [w, axes])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)], ir_version=9), str(path))


def test_wrong_shaped_model_is_refused(tmp_path: Path) -> None:
    import hashlib

    model, meta = _copy(tmp_path)
    _wrong_shape_model(model, 64)
    _edit_meta(meta, sha256=hashlib.sha256(model.read_bytes()).hexdigest())
    with pytest.raises(ModelError, match=r"m\.onnx: input is tensor\(float\) \['N', 1, 64, 64\].*\[N, 1, 100, 100\]"):
        OnnxClassifier(model, meta, PipelineConfig())


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"pixel_m": 0.02}, r"pixel_m = 0\.02, but the configuration has 0\.01"),
        ({"window_m": 1.5}, r"window_m = 1\.5"),
        ({"image_size": 64}, r"image_size = 64"),
        ({"class_names": list(reversed(CLASS_NAMES))}, r"class_names = \['down_ramp'"),
        ({"format": "something-else"}, r"format = 'something-else'"),
        ({"sha256": None}, r"lacks the model file's 'sha256'"),
    ],
)
def test_metadata_that_disagrees_with_config_is_refused(tmp_path: Path, changes: dict, message: str) -> None:
    model, meta = _copy(tmp_path)
    _edit_meta(meta, **changes)
    with pytest.raises(ModelError, match=r"m\.json: .*" + message):
        OnnxClassifier(model, meta, PipelineConfig())


def test_metadata_missing_key_or_not_json(tmp_path: Path) -> None:
    model, meta = _copy(tmp_path)
    data = json.loads(meta.read_text())
    del data["pixel_m"]
    meta.write_text(json.dumps(data))
    with pytest.raises(ModelError, match=r"m\.json: model metadata lacks 'pixel_m'"):
        OnnxClassifier(model, meta, PipelineConfig())
    meta.write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        OnnxClassifier(model, meta, PipelineConfig())


def test_config_geometry_change_without_retraining_stops_start_up(tmp_path: Path) -> None:
    config = parse_config({"pipeline": {"geometry": {"pixel_m": 0.02, "window_m": 2.0}}}).pipeline
    with pytest.raises(ConfigError, match=r"efrs_cnn\.json: model was trained for pixel_m"):
        Pipeline(config)


def test_cli_exits_2_naming_the_model(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "nope.onnx"
    cfg = tmp_path / "config.yaml"
    cfg.write_text(f"pipeline:\n  classifier:\n    model: {missing}\n")
    assert main(["--config", str(cfg), "evaluate", "--out", str(tmp_path / "out"), "--walks", "0"]) == 2
    err = capsys.readouterr().err
    assert "configuration error" in err and "nope.onnx: cannot read model" in err


def test_threads_are_configurable() -> None:
    config = parse_config({"pipeline": {"classifier": {"intra_op_threads": 2}}}).pipeline
    assert load_classifier(config).session.get_session_options().intra_op_num_threads == 2
    with pytest.raises(ConfigError, match="intra_op_threads"):
        parse_config({"pipeline": {"classifier": {"intra_op_threads": 0}}})
