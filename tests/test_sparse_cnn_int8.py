"""The sparse engine on the int8 model (`perception/sparse_cnn.py`, `_sparse_cnn.c`): the integer
network as onnxruntime computes it on x86-64 with AVX2, on every CPU. Checked against its dense
numpy form (`dense_int8`) everywhere, and against onnxruntime itself where onnxruntime's kernels
are AVX2's; the pair saturation is shown to matter; a graph it cannot compute is refused by name."""

from __future__ import annotations

import platform
from pathlib import Path

import numpy as np
import onnx
import pytest

from efrs_service.perception import sparse_cnn
from efrs_service.perception.classifier import ModelError, OnnxClassifier, SparseClassifier, load_classifier
from efrs_service.perception.sparse_cnn import Int8Parts, NetworkError, SparseNetwork, dense_int8
from tests.test_cnn_int8 import INT8, paper_images, recording_images  # noqa: F401  (fixtures)
from tests.test_sparse_cnn import _config, _model_bytes, _replace_initialiser

# The same integers; float32 rounding in the first layer's sums and the softmax only.
MAX_ABS_DP = 1e-5


def _cpu_flags() -> set[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    line = next((line for line in text.splitlines() if line.startswith("flags")), "")
    return set(line.partition(":")[2].split())


def _onnxruntime_computes_the_engines_arithmetic() -> tuple[bool, str]:
    """onnxruntime's u8s8 convolutions saturate pair sums on x86-64 AVX2 without VNNI (vpmaddubsw),
    as the engine does; elsewhere they do not, which makes no difference where no pair can pass
    int16: with 7-bit weights (`efrs quantize --reduce-range`, the shipped model's)."""
    parts = Int8Parts.of(onnx.load(INT8).graph)
    if max(np.abs(parts.w2).max(), np.abs(parts.w3).max()) <= 64:
        return True, ""
    flags = _cpu_flags()
    if platform.machine() not in ("x86_64", "AMD64") or "avx2" not in flags:
        return False, f"this CPU ({platform.machine()}) has no AVX2 and the model's weights are 8-bit"
    vnni = sorted(flags & {"avx512_vnni", "avx_vnni", "amx_int8"})
    if vnni:
        return False, (f"this CPU has {', '.join(vnni)}: onnxruntime's int8 kernels there do not saturate as "
                       "AVX2's, and the model's weights are 8-bit")  # fmt: skip
    return True, ""


COMPARABLE, WHY_NOT = _onnxruntime_computes_the_engines_arithmetic()
needs_avx2_onnxruntime = pytest.mark.skipif(not COMPARABLE, reason=f"compared with onnxruntime only where it computes "
                                            f"the figures' arithmetic: {WHY_NOT}; the numpy form checks the engine")


@pytest.fixture(scope="module")
def sparse() -> SparseClassifier:
    classifier = load_classifier(_config(precision="int8", engine="sparse"))
    assert isinstance(classifier, SparseClassifier)
    return classifier


@pytest.fixture(scope="module")
def parts() -> Int8Parts:
    return Int8Parts.of(onnx.load(INT8).graph)


def _agree(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape and a.dtype == np.float32
    assert float(np.abs(a - b).max()) <= MAX_ABS_DP
    np.testing.assert_array_equal(a.argmax(axis=-1), b.argmax(axis=-1))


def _made_up_images() -> list[np.ndarray]:
    rng = np.random.default_rng(5)
    images = [np.zeros((100, 100), np.uint8), np.ones((100, 100), np.uint8),
              (rng.random((100, 100)) < 0.03).astype(np.uint8), (rng.random((100, 100)) < 0.5).astype(np.uint8)]  # fmt: skip
    corners = np.zeros((100, 100), np.uint8)
    corners[[0, 0, 99, 99], [0, 99, 0, 99]] = 1
    return [*images, corners]


def test_equals_its_numpy_form_on_the_recordings_and_made_up_images(sparse, parts, recording_images) -> None:  # noqa: F811
    images = [*recording_images[::3], *_made_up_images()]
    _agree(np.stack([sparse(image) for image in images]), np.stack([dense_int8(parts, image) for image in images]))


def _eight_bit_weights(graph) -> None:
    """Convolutions 2 and 3 with their 7-bit weights doubled (clipped at 127) and their weight and
    bias scales halved: nearly the same network, with twice the integers in each product."""
    from onnx import numpy_helper

    init = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    producer = {out: node for node in graph.node for out in node.output}
    for conv in [n for n in graph.node if n.op_type == "Conv"][1:]:
        weights, bias = producer[conv.input[1]], producer[conv.input[2]]
        q, scale = init[weights.input[0]], init[weights.input[1]]
        _replace_initialiser(graph, weights.input[0], np.clip(q.astype(np.int32) * 2, -127, 127).astype(np.int8))
        _replace_initialiser(graph, weights.input[1], (scale / 2).astype(np.float32))
        _replace_initialiser(graph, bias.input[0], init[bias.input[0]] * 2)
        _replace_initialiser(graph, bias.input[1], (init[bias.input[1]] / 2).astype(np.float32))


def test_the_pair_saturation_is_computed_and_matters(parts, recording_images, monkeypatch) -> None:  # noqa: F811
    """The shipped weights are 7-bit (`efrs quantize --reduce-range`): no pair of products passes
    int16, and the saturating and plain sums agree on every window. With 8-bit weights some pairs
    pass it on real windows; there the two differ, and the engine gives the saturating form."""
    images = recording_images[:120]
    eight_bit = _int8_model(_eight_bit_weights)
    network, eight_bit_parts = SparseNetwork(eight_bit), Int8Parts.of(onnx.load_from_string(eight_bit).graph)
    assert np.abs(eight_bit_parts.w2).max() == 127 and np.abs(parts.w2).max() <= 64

    def dense(p: Int8Parts) -> np.ndarray:
        return np.stack([dense_int8(p, image) for image in images])

    saturated, saturated_shipped = dense(eight_bit_parts), dense(parts)
    monkeypatch.setattr(sparse_cnn, "INT16_MAX", 2**40)
    plain, plain_shipped = dense(eight_bit_parts), dense(parts)
    np.testing.assert_array_equal(saturated_shipped, plain_shipped)
    differs = np.abs(saturated - plain).max(axis=1) > 10 * MAX_ABS_DP
    assert differs.sum() >= 3, differs.sum()
    _agree(np.stack([network(image) for image in images[differs]]), saturated[differs])


@needs_avx2_onnxruntime
def test_equals_onnxruntime_on_the_paper_database(sparse, paper_images) -> None:  # noqa: F811
    images, labels = paper_images
    probabilities = sparse.predict_batch(images)
    _agree(probabilities, load_classifier(_config(precision="int8")).predict_batch(images))
    assert (probabilities.argmax(axis=1) == labels).all()  # 100 %, as the int8 model's


@needs_avx2_onnxruntime
def test_equals_onnxruntime_on_the_recordings_and_made_up_images(sparse, recording_images) -> None:  # noqa: F811
    onnx_int8 = load_classifier(_config(precision="int8"))
    assert isinstance(onnx_int8, OnnxClassifier)
    _agree(sparse.predict_batch(recording_images), onnx_int8.predict_batch(recording_images))
    for image in _made_up_images():
        _agree(sparse(image), onnx_int8(image))


def _int8_model(change) -> bytes:
    return _model_bytes(change, INT8)


def _transpose(graph):
    return next(node for node in graph.node if node.op_type == "Transpose")


def _zero_point_of(graph, op: str, index: int) -> str:
    return [node for node in graph.node if node.op_type == op][index].input[2]


@pytest.mark.parametrize(("change", "message"), [
    (lambda g: _replace_initialiser(g, _zero_point_of(g, "QuantizeLinear", 0), np.uint8(3)), "zero point 0"),
    (lambda g: _replace_initialiser(g, _zero_point_of(g, "DequantizeLinear", 0), np.ones(5, np.int32)), "zero point other than 0"),
    (lambda g: g.node.remove(_transpose(g)), r"layers are \[.*\]"),
    (lambda g: _transpose(g).attribute[0].CopyFrom(
        onnx.helper.make_attribute("perm", [0, 1, 2, 3])), "not to channels-last"),
])  # fmt: skip
def test_an_int8_graph_it_cannot_compute_is_refused(change, message) -> None:
    with pytest.raises(NetworkError, match=message):
        SparseNetwork(_int8_model(change))


def test_weights_too_large_for_exact_float_sums_are_refused() -> None:
    def huge_bias(graph) -> None:
        conv = [n for n in graph.node if n.op_type == "Conv"][1]
        bias = next(n for n in graph.node if n.output[0] == conv.input[2]).input[0]
        _replace_initialiser(graph, bias, np.full(32, 1 << 24, np.int32))

    with pytest.raises(NetworkError, match="past float32's exact integers"):
        SparseNetwork(_int8_model(huge_bias))


def test_a_graph_of_the_other_precision_is_refused(tmp_path) -> None:
    import hashlib
    import json

    # The fp32 graph with metadata that calls it int8 (and hashes it right): the engine reads the
    # graph, not the label.
    model, meta = tmp_path / "m.onnx", tmp_path / "m.json"
    blob = INT8.with_name("efrs_cnn.onnx").read_bytes()
    model.write_bytes(blob)
    metadata = json.loads(INT8.with_suffix(".json").read_text())
    meta.write_text(json.dumps({**metadata, "sha256": hashlib.sha256(blob).hexdigest()}))
    config = _config(precision="int8", engine="sparse", model=str(model))
    with pytest.raises(ModelError, match=r"its graph is the fp32 network, but pipeline\.classifier\.precision is 'int8'"):
        load_classifier(config)
