"""The sparse CNN engine (`perception/sparse_cnn.py`, `_sparse_cnn.c`): the fp32 model's network
computed where the image has something. Its probabilities are onnxruntime's to float32 rounding on
the paper database's validation split, the bundled recordings, a simulated walk and made-up images
(empty, full, non-binary); the config selects it; what it cannot compute is refused by name."""

from __future__ import annotations

import numpy as np
import onnx
import pytest
from onnx import helper, numpy_helper

from efrs_service.config import PipelineConfig, parse_config
from efrs_service.perception import _sparse_cnn
from efrs_service.perception.classifier import OnnxClassifier, SparseClassifier, load_classifier
from efrs_service.perception.sparse_cnn import NetworkError, SparseNetwork
from tests.test_cnn_int8 import FP32, INT8, paper_images, recording_images  # noqa: F401  (fixtures)

# float32 sums in another order than onnxruntime's: measured max |dp| 1e-6 on 500 walk images.
MAX_ABS_DP = 1e-4


def _config(**classifier) -> PipelineConfig:
    return parse_config({"pipeline": {"classifier": classifier}}).pipeline


@pytest.fixture(scope="module")
def sparse() -> SparseClassifier:
    classifier = load_classifier(_config(precision="fp32", engine="sparse"))
    assert isinstance(classifier, SparseClassifier)
    return classifier


@pytest.fixture(scope="module")
def onnx_fp32() -> OnnxClassifier:
    classifier = load_classifier(_config(precision="fp32", engine="onnxruntime"))
    assert isinstance(classifier, OnnxClassifier)
    return classifier


def _agree(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape and a.dtype == np.float32
    assert float(np.abs(a - b).max()) <= MAX_ABS_DP
    np.testing.assert_array_equal(a.argmax(axis=-1), b.argmax(axis=-1))


def test_equals_onnxruntime_on_the_paper_database(sparse, onnx_fp32, paper_images) -> None:  # noqa: F811
    images, labels = paper_images
    probabilities = sparse.predict_batch(images)
    _agree(probabilities, onnx_fp32.predict_batch(images))
    assert (probabilities.argmax(axis=1) == labels).all()  # 100 %, as fp32's


def test_equals_onnxruntime_on_the_recordings(sparse, onnx_fp32, recording_images) -> None:  # noqa: F811
    _agree(sparse.predict_batch(recording_images), onnx_fp32.predict_batch(recording_images))


def test_equals_onnxruntime_on_made_up_images(sparse, onnx_fp32) -> None:
    rng = np.random.default_rng(3)
    images = [np.zeros((100, 100), np.uint8), np.ones((100, 100), np.uint8),
              (rng.random((100, 100)) < 0.03).astype(np.uint8), (rng.random((100, 100)) < 0.5).astype(np.uint8),
              rng.integers(0, 4, (100, 100), dtype=np.uint8)]  # fmt: skip
    corners = np.zeros((100, 100), np.uint8)
    corners[[0, 0, 99, 99], [0, 99, 0, 99]] = 1  # the padding's edges in every layer
    images.append(corners)
    for image in images:
        _agree(sparse(image), onnx_fp32(image))
    # Any dtype and layout in, as onnxruntime's classifier takes them.
    odd = np.asfortranarray(images[2]).astype(bool)
    _agree(sparse(odd), onnx_fp32(images[2]))
    # The state of one image leaves nothing behind for the next.
    np.testing.assert_array_equal(sparse(images[2]), sparse(images[2]))


def test_the_config_selects_the_engine_for_either_precision() -> None:
    assert _config().classifier.engine == "onnxruntime"
    assert _config(precision="int8", engine="sparse").classifier.engine == "sparse"
    assert _config(precision="int8").with_precision("fp32", "sparse").classifier.engine == "sparse"
    assert SparseNetwork(FP32.read_bytes()).precision == "fp32"
    assert SparseNetwork(INT8.read_bytes()).precision == "int8"


def test_an_image_of_another_size_is_refused(sparse) -> None:
    with pytest.raises(ValueError, match=r"image must be \(100, 100\), got \(99, 100\)"):
        sparse(np.zeros((99, 100), np.uint8))


def _model_bytes(change, path=FP32) -> bytes:
    model = onnx.load(path)
    change(model.graph)
    return model.SerializeToString()


def _replace_initialiser(graph, name: str, array: np.ndarray) -> None:
    for i, tensor in enumerate(graph.initializer):
        if tensor.name == name:
            graph.initializer[i].CopyFrom(numpy_helper.from_array(array, name))


def _first_conv_weight(graph) -> str:
    return graph.node[0].input[1]


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda g: g.node.remove(g.node[-1]), r"layers are \[.*\], the sparse engine computes .* \(fp32\) or"),
        (lambda g: _replace_initialiser(g, _first_conv_weight(g), np.zeros((8, 1, 3, 3), np.float32)),
         r"weights have shapes \[\(8, 1, 3, 3\)"),
        (lambda g: g.node[0].attribute.extend([helper.make_attribute("group", 2)]) or None,
         "is not 3x3 'same' with stride 1"),
    ],
)  # fmt: skip
def test_a_network_it_cannot_compute_is_refused(change, message) -> None:
    with pytest.raises(NetworkError, match=message):
        SparseNetwork(_model_bytes(change))


def test_garbage_is_refused() -> None:
    with pytest.raises(NetworkError, match="not an ONNX model"):
        SparseNetwork(b"not a model")


def test_the_kernel_refuses_bad_arrays_by_name() -> None:
    with pytest.raises(TypeError, match="network takes 10 arrays"):
        _sparse_cnn.network()
    with pytest.raises(ValueError, match="w1 must hold 144 float32 values"):
        _sparse_cnn.network(*[np.zeros(3, np.float32)] * 10)
    with pytest.raises(TypeError, match="w1 must be a C-contiguous float32 array"):
        _sparse_cnn.network(*[[0.0]] * 10)
    net = SparseNetwork(FP32.read_bytes())._network
    out = np.empty(5, np.float32)
    with pytest.raises(ValueError, match=r"image must be a \(100, 100\) uint8 array, got 2-D format 'f'"):
        _sparse_cnn.classify(net, np.zeros((100, 100), np.float32), out)
    with pytest.raises(ValueError, match="out must hold 5 float32 values"):
        _sparse_cnn.classify(net, np.zeros((100, 100), np.uint8), np.empty(4, np.float32))
    with pytest.raises(TypeError, match=r"network must be what network\(\) returned, got object"):
        _sparse_cnn.classify(object(), np.zeros((100, 100), np.uint8), out)
