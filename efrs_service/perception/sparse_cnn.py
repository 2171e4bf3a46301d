"""The paper's CNN, computed where the binary image has something (`_sparse_cnn.c`).

A side-view image sets a few hundred of its 10 000 pixels, and each layer's output differs from
the empty image's only near them. The empty image's maps are computed here once from the ONNX
model's own weights; per image the compiled kernel adds what the set pixels change.

Two models: the fp32 one (`efrs train`), whose probabilities come out as onnxruntime's to float32
rounding, and its int8 quantization (`efrs quantize`), computed in integers as onnxruntime computes
it on x86-64 with AVX2 (`dense_int8`, and the kernel's comment): the arithmetic the held-out
figures were measured with, now the same on every CPU (tests/test_sparse_cnn.py). With 7-bit
weights (`efrs quantize --reduce-range`, the shipped model) no pair sum can saturate, and
onnxruntime's VNNI kernels give the same integers too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from efrs_service.perception import _sparse_cnn

IMAGE_SIZE = 100
# The paper's network (models/README.md) as `efrs train` exports it: the ops in order, and the
# shapes of the weights they take.
LAYOUT = ["Conv", "Relu", "MaxPool", "Conv", "Relu", "MaxPool", "Conv", "Relu", "Flatten", "Gemm", "Softmax"]
# The same network after `efrs quantize` (QDQ, ReLUs of convs 2-3 folded into their uint8 outputs,
# the features flattened channels-last), as onnxruntime's quantizer writes it.
DQ, Q = "DequantizeLinear", "QuantizeLinear"
INT8_LAYOUT = [DQ, DQ, "Conv", DQ, DQ, DQ, DQ, "Relu", "MaxPool", Q, DQ, "Conv", Q, DQ, "MaxPool", Q, DQ, "Conv", Q, DQ,
               "Transpose", Q, DQ, "Flatten", Q, DQ, "Gemm", "Softmax"]
INT16_MAX = 32767
SHAPES = [(16, 1, 3, 3), (16,), (32, 16, 3, 3), (32,), (64, 32, 3, 3), (64,), (5, 40000), (5,)]


class NetworkError(ValueError):
    """The model is not the network this engine computes; the message says where it differs."""


def _graph(model_bytes: bytes):
    import onnx  # only this engine needs it, once at load

    try:
        return onnx.load_model_from_string(model_bytes).graph
    except Exception as exc:  # protobuf's decode errors have no common public base
        raise NetworkError(f"not an ONNX model ({exc})") from None


def _check_attributes(graph) -> None:
    import onnx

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
        if node.op_type == "Transpose" and attributes.get("perm") != [0, 2, 3, 1]:
            raise NetworkError(f"transpose {node.name!r} is not to channels-last: {attributes}")


def _weights(graph) -> list[np.ndarray]:
    """The eight weight arrays of the paper's network, in layer order, from an fp32 ONNX model."""
    from onnx import numpy_helper

    _check_attributes(graph)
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
    """The compiled kernel's network (an opaque capsule) from an fp32 or int8 ONNX model's bytes."""
    return _network(_graph(model_bytes))[0]


def _network(graph) -> tuple[object, str]:
    """(the kernel's network, its precision) of a graph."""
    ops = [node.op_type for node in graph.node]
    if ops == INT8_LAYOUT:
        return _int8_network(Int8Parts.of(graph)), "int8"
    if ops != LAYOUT:
        raise NetworkError(f"layers are {ops}, the sparse engine computes {LAYOUT} (fp32) or {INT8_LAYOUT} (int8)")
    w1, b1, w2, b2, w3, b3, fc, fc_bias = _weights(graph)
    # The empty image's maps: conv 1 gives its bias everywhere; the padding makes the later ones
    # differ at the borders.
    e1 = np.maximum(b1, 0.0)
    p2 = _conv_same(np.broadcast_to(e1[:, None, None], (16, 50, 50)), w2, b2)
    e2 = _pool(np.maximum(p2, 0.0))
    p3 = _conv_same(e2, w3, b3)
    logits0 = fc @ np.maximum(p3, 0.0).reshape(-1) + fc_bias  # ONNX flattens (c, h, w)

    fc_positions = np.ascontiguousarray(fc.reshape(5, 64, 625).transpose(2, 0, 1), dtype=np.float32)
    f32 = np.float32
    return _sparse_cnn.network(
        _taps(w1).reshape(-1), b1.astype(f32), e1.astype(f32), _taps(w2).reshape(-1), _channels_last(p2).reshape(-1),
        _channels_last(e2).reshape(-1), _taps(w3).reshape(-1), _channels_last(p3).reshape(-1), fc_positions.reshape(-1),
        logits0.astype(f32),
    ), "fp32"  # fmt: skip


def _taps(w: np.ndarray) -> np.ndarray:
    """(out, in, 3, 3) -> [3 dy + dx][in][out], float32."""
    return np.ascontiguousarray(w.transpose(2, 3, 1, 0).reshape(9, w.shape[1], w.shape[0]), dtype=np.float32)


@dataclass(frozen=True)
class Int8Parts:
    """The int8 model's numbers: conv 1 in float32, then uint8 activations of scales s1-s3 (zero
    point 0), int8 weights with one scale per output channel, int32 biases."""

    w1: np.ndarray
    b1: np.ndarray
    s1: np.float32
    w2: np.ndarray
    w2_scale: np.ndarray
    b2: np.ndarray
    s2: np.float32
    w3: np.ndarray
    w3_scale: np.ndarray
    b3: np.ndarray
    s3: np.float32
    fc: np.ndarray  # (5, 40 000), the features channels-last
    fc_scale: np.ndarray
    fc_bias: np.ndarray  # int32
    fc_bias_scale: np.ndarray

    @classmethod
    def of(cls, graph) -> Int8Parts:
        from onnx import numpy_helper

        _check_attributes(graph)
        init = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
        producer = {out: node for node in graph.node for out in node.output}
        consumer = {name: node for node in graph.node for name in node.input}

        def value(name: str, dtype, shape: tuple) -> np.ndarray:
            array = init.get(name)
            if array is None or array.dtype != dtype or array.shape != shape:
                found = None if array is None else (array.dtype, array.shape)
                raise NetworkError(f"{name!r} is {found}, the int8 engine computes {np.dtype(dtype)} {shape}")
            return array

        def dequantized(name: str, dtype, shape: tuple, scales: tuple) -> tuple[np.ndarray, np.ndarray]:
            node = producer.get(name)
            if node is None or node.op_type != DQ:
                raise NetworkError(f"{name!r} is not dequantized from an initialiser")
            zero = init.get(node.input[2])
            if zero is None or np.any(zero != 0):
                raise NetworkError(f"{node.input[0]!r} has a zero point other than 0")
            return value(node.input[0], dtype, shape), value(node.input[1], np.float32, scales)

        def scale_in(name: str) -> np.float32:  # of the uint8 activation a DequantizeLinear gives as `name`
            node = producer.get(name)
            if node is None or node.op_type != DQ or producer.get(node.input[0]) is None:
                raise NetworkError(f"{name!r} is not a dequantized activation")
            zero = init.get(node.input[2])
            if zero is None or zero.dtype != np.uint8 or zero != 0:
                raise NetworkError(f"activation {name!r} is not uint8 with zero point 0")
            return np.float32(value(node.input[1], np.float32, ()))

        def scale_out(name: str) -> np.float32:  # of the QuantizeLinear that takes `name`
            node = consumer.get(name)
            if node is None or node.op_type != Q:
                raise NetworkError(f"{name!r} is not quantized")
            zero = init.get(node.input[2])
            if zero is None or zero.dtype != np.uint8 or zero != 0:
                raise NetworkError(f"activation {name!r} is not quantized to uint8 with zero point 0")
            return np.float32(value(node.input[1], np.float32, ()))

        convs = [node for node in graph.node if node.op_type == "Conv"]
        gemm = next(node for node in graph.node if node.op_type == "Gemm")
        w1, b1 = value(convs[0].input[1], np.float32, SHAPES[0]), value(convs[0].input[2], np.float32, SHAPES[1])
        pool1 = next(node for node in graph.node if node.op_type == "MaxPool")
        w2, w2_scale = dequantized(convs[1].input[1], np.int8, SHAPES[2], (32,))
        b2, _ = dequantized(convs[1].input[2], np.int32, SHAPES[3], (32,))
        w3, w3_scale = dequantized(convs[2].input[1], np.int8, SHAPES[4], (64,))
        b3, _ = dequantized(convs[2].input[2], np.int32, SHAPES[5], (64,))
        fc, fc_scale = dequantized(gemm.input[1], np.int8, SHAPES[6], (5,))
        fc_bias, fc_bias_scale = dequantized(gemm.input[2], np.int32, SHAPES[7], (5,))
        s1, s2, s3 = scale_out(pool1.output[0]), scale_out(convs[1].output[0]), scale_out(convs[2].output[0])
        if (scale_in(convs[1].input[0]), scale_in(convs[2].input[0]), scale_in(gemm.input[0])) != (s1, s2, s3):
            raise NetworkError("the int8 model's activations are requantized between layers; the engine computes "
                               "one scale per layer")  # fmt: skip
        parts = cls(w1, b1, s1, w2, w2_scale, b2, s2, w3, w3_scale, b3, s3, fc, fc_scale, fc_bias, fc_bias_scale)
        for name, w, b in (("conv 2", w2, b2), ("conv 3", w3, b3)):
            # Partial sums of the kernel's deltas stay within |b| + 2 x 255 x sum |w|: below 2^24,
            # float32 adds the integers exactly in any order.
            bound = np.abs(b.astype(np.int64)) + 2 * 255 * np.abs(w.astype(np.int64)).reshape(w.shape[0], -1).sum(axis=1)
            if int(bound.max()) >= 1 << 24:
                raise NetworkError(f"{name}'s int8 sums can reach {int(bound.max())}, past float32's exact integers")
        return parts

    # Requantization of conv 2's and 3's integer sums to the next uint8 activation, in float32 as
    # onnxruntime's: s_in x s_w / s_out per output channel.
    @property
    def m2(self) -> np.ndarray:
        return (self.s1 * self.w2_scale.astype(np.float32)) / self.s2

    @property
    def m3(self) -> np.ndarray:
        return (self.s2 * self.w3_scale.astype(np.float32)) / self.s3

    # The fully connected layer's logits = integer sum x logit_scale + logit_bias, in double.
    @property
    def logit_scale(self) -> np.ndarray:
        return np.float64(self.s3) * self.fc_scale.astype(np.float64)

    @property
    def logit_bias(self) -> np.ndarray:
        return self.fc_bias.astype(np.float64) * self.fc_bias_scale.astype(np.float64)

    def fc_sum(self, q3: np.ndarray) -> np.ndarray:
        """The fully connected layer's integer sum over conv 3's (64, 25, 25) uint8 activations."""
        return self.fc.astype(np.int64) @ np.moveaxis(q3, 0, -1).reshape(-1).astype(np.int64)


def _conv_int(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3x3 'same' convolution of uint8 activations (C, H, W) by int8 weights plus the int32 bias, with
    each pair of adjacent input channels' products added in int16 with saturation, as onnxruntime's
    u8s8 kernels do on AVX2 (vpmaddubsw)."""
    h, width = x.shape[1:]
    padded = np.pad(x.astype(np.int64), ((0, 0), (1, 1), (1, 1)))
    out = np.broadcast_to(b.astype(np.int64)[:, None, None], (w.shape[0], h, width)).copy()
    for dy in range(3):
        for dx in range(3):
            patch = padded[:, dy : dy + h, dx : dx + width]
            products = w[:, :, dy, dx].astype(np.int64)[:, :, None, None] * patch[None]
            out += np.clip(products[:, 0::2] + products[:, 1::2], -INT16_MAX - 1, INT16_MAX).sum(axis=1)
    return out


def _requantize(acc: np.ndarray, multipliers: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(acc.astype(np.float32) * multipliers[:, None, None]), 0, 255).astype(np.float32)


def _first_layer(parts: Int8Parts, image: np.ndarray) -> np.ndarray:
    """Conv 1 in float32, ReLU, pooling, and its uint8 quantization (QuantizeLinear divides)."""
    y1 = _conv_same(image.astype(np.float64)[None], parts.w1.astype(np.float64), parts.b1.astype(np.float64))
    pooled = _pool(np.maximum(y1.astype(np.float32), np.float32(0.0)))
    return np.clip(np.rint(pooled / parts.s1), 0, 255).astype(np.float32)


def dense_int8(parts: Int8Parts, image: np.ndarray) -> np.ndarray:
    """The int8 model on one (100, 100) image, densely in numpy: 5 probabilities. The engine's
    oracle, and where its empty image's maps come from."""
    q2 = _pool(_requantize(_conv_int(_first_layer(parts, image), parts.w2, parts.b2), parts.m2))
    q3 = _requantize(_conv_int(q2, parts.w3, parts.b3), parts.m3)
    logits = parts.fc_sum(q3) * parts.logit_scale + parts.logit_bias
    e = np.exp(logits - logits.max())
    return (e / e.sum()).astype(np.float32)


def _int8_network(parts: Int8Parts) -> object:
    m2, m3 = parts.m2, parts.m3
    empty = np.zeros((IMAGE_SIZE, IMAGE_SIZE), np.uint8)
    e1 = _first_layer(parts, empty)[:, 0, 0]  # the same everywhere
    p2 = _conv_int(np.broadcast_to(e1[:, None, None], (16, 50, 50)), parts.w2, parts.b2)
    e2 = _pool(_requantize(p2, m2))
    p3 = _conv_int(e2, parts.w3, parts.b3)
    acc0 = parts.fc_sum(_requantize(p3, m3))
    fc_positions = parts.fc.reshape(5, 625, 64).transpose(1, 0, 2)  # channels-last features: [position][class][channel]
    quantized = np.concatenate(([float(parts.s1)], m2.astype(np.float64), m3.astype(np.float64), parts.logit_scale,
                                parts.logit_bias, acc0.astype(np.float64)))  # fmt: skip
    f32 = np.float32
    return _sparse_cnn.network(
        _taps(parts.w1).reshape(-1), parts.b1.astype(f32), e1.astype(f32), _taps(parts.w2).reshape(-1),
        _channels_last(p2).reshape(-1), _channels_last(e2).reshape(-1), _taps(parts.w3).reshape(-1),
        _channels_last(p3).reshape(-1), np.ascontiguousarray(fc_positions, dtype=f32).reshape(-1),
        np.zeros(5, f32), np.ascontiguousarray(quantized),
    )  # fmt: skip


class SparseNetwork:
    """`network` with a call per image: (100, 100) uint8 -> 5 probabilities (float32)."""

    def __init__(self, model_bytes: bytes) -> None:
        self._network, self.precision = _network(_graph(model_bytes))

    def __call__(self, image: np.ndarray) -> np.ndarray:
        out = np.empty(5, dtype=np.float32)
        if image.dtype != np.uint8 or not image.flags.c_contiguous:  # the pipeline's images are both already
            image = np.ascontiguousarray(image, dtype=np.uint8)
        _sparse_cnn.classify(self._network, image, out)
        return out
