"""The paper's CNN in fp32, computed where the binary image has something (`_sparse_cnn.c`).

A side-view image sets a few hundred of its 10 000 pixels, and each layer's output differs from
the empty image's only near them. The empty image's maps are computed here once, in float64, from
the ONNX model's own weights; per image the compiled kernel adds what the set pixels change. The
network and its weights are the fp32 model's, unchanged: probabilities agree with onnxruntime's to
float32 rounding (tests/test_sparse_cnn.py), where int8 changes them by up to 0.04.
"""

from __future__ import annotations

import numpy as np

from efrs_service.perception import _sparse_cnn

IMAGE_SIZE = 100
# The paper's network (models/README.md) as `efrs train` exports it: the ops in order, and the
# shapes of the weights they take.
LAYOUT = ["Conv", "Relu", "MaxPool", "Conv", "Relu", "MaxPool", "Conv", "Relu", "Flatten", "Gemm", "Softmax"]
SHAPES = [(16, 1, 3, 3), (16,), (32, 16, 3, 3), (32,), (64, 32, 3, 3), (64,), (5, 40000), (5,)]


class NetworkError(ValueError):
    """The model is not the network this engine computes; the message says where it differs."""


def _weights(model_bytes: bytes) -> list[np.ndarray]:
    """The eight weight arrays of the paper's network, in layer order, from an fp32 ONNX model."""
    import onnx  # only this engine needs it, once at load
    from onnx import numpy_helper

    try:
        graph = onnx.load_model_from_string(model_bytes).graph
    except Exception as exc:  # protobuf's decode errors have no common public base
        raise NetworkError(f"not an ONNX model ({exc})") from None
    ops = [node.op_type for node in graph.node]
    if ops != LAYOUT:
        raise NetworkError(f"layers are {ops}, the sparse engine computes {LAYOUT}")
    for node in graph.node:
        attributes = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type == "Conv" and (attributes.get("pads") != [1, 1, 1, 1] or attributes.get("strides", [1, 1]) != [1, 1]
                                       or attributes.get("group", 1) != 1 or attributes.get("dilations", [1, 1]) != [1, 1]):
            raise NetworkError(f"convolution {node.name!r} is not 3x3 'same' with stride 1: {attributes}")
        if node.op_type == "MaxPool" and (attributes.get("kernel_shape") != [2, 2] or attributes.get("strides") != [2, 2]):
            raise NetworkError(f"pooling {node.name!r} is not 2x2 with stride 2: {attributes}")
        if node.op_type == "Gemm" and (attributes.get("transB") != 1 or attributes.get("alpha", 1.0) != 1.0
                                       or attributes.get("beta", 1.0) != 1.0):
            raise NetworkError(f"fully connected layer {node.name!r} is not y = x W^T + b: {attributes}")
    initialisers = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    names = [name for node in graph.node if node.op_type in ("Conv", "Gemm") for name in node.input[1:]]
    arrays = [initialisers.get(name) for name in names]
    shapes = [None if a is None else a.shape for a in arrays]
    if shapes != SHAPES or any(a.dtype != np.float32 for a in arrays):
        raise NetworkError(f"weights have shapes {shapes}, the sparse engine computes {SHAPES} in float32")
    return [np.asarray(a, dtype=np.float64) for a in arrays]


def _conv_same(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3x3 'same' cross-correlation of a (C, H, W) map, ONNX's Conv, in float64."""
    h, width = x.shape[1:]
    padded = np.pad(x, ((0, 0), (1, 1), (1, 1)))
    out = np.broadcast_to(b[:, None, None], (w.shape[0], h, width)).copy()
    for dy in range(3):
        for dx in range(3):
            out += np.einsum("oc,chw->ohw", w[:, :, dy, dx], padded[:, dy : dy + h, dx : dx + width])
    return out


def _pool(x: np.ndarray) -> np.ndarray:
    c, h, w = x.shape
    return x.reshape(c, h // 2, 2, w // 2, 2).max(axis=(2, 4))


def _channels_last(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.moveaxis(x, 0, -1), dtype=np.float32)


def network(model_bytes: bytes) -> object:
    """The compiled kernel's network (an opaque capsule) from an fp32 ONNX model's bytes."""
    w1, b1, w2, b2, w3, b3, fc, fc_bias = _weights(model_bytes)
    # The empty image's maps: conv 1 gives its bias everywhere; the padding makes the later ones
    # differ at the borders.
    e1 = np.maximum(b1, 0.0)
    p2 = _conv_same(np.broadcast_to(e1[:, None, None], (16, 50, 50)), w2, b2)
    e2 = _pool(np.maximum(p2, 0.0))
    p3 = _conv_same(e2, w3, b3)
    logits0 = fc @ np.maximum(p3, 0.0).reshape(-1) + fc_bias  # ONNX flattens (c, h, w)

    def taps(w: np.ndarray) -> np.ndarray:  # (out, in, 3, 3) -> [3 dy + dx][in][out]
        return np.ascontiguousarray(w.transpose(2, 3, 1, 0).reshape(9, w.shape[1], w.shape[0]), dtype=np.float32)

    fc_positions = np.ascontiguousarray(fc.reshape(5, 64, 625).transpose(2, 0, 1), dtype=np.float32)
    f32 = np.float32
    return _sparse_cnn.network(
        taps(w1).reshape(-1), b1.astype(f32), e1.astype(f32), taps(w2).reshape(-1), _channels_last(p2).reshape(-1),
        _channels_last(e2).reshape(-1), taps(w3).reshape(-1), _channels_last(p3).reshape(-1), fc_positions.reshape(-1),
        logits0.astype(f32),
    )  # fmt: skip


class SparseNetwork:
    """`network` with a call per image: (100, 100) uint8 -> 5 probabilities (float32)."""

    def __init__(self, model_bytes: bytes) -> None:
        self._network = network(model_bytes)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        out = np.empty(5, dtype=np.float32)
        if image.dtype != np.uint8 or not image.flags.c_contiguous:  # the pipeline's images are both already
            image = np.ascontiguousarray(image, dtype=np.uint8)
        _sparse_cnn.classify(self._network, image, out)
        return out
