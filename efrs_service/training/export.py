"""ONNX export, the parity check against onnxruntime, and the model's metadata file."""

from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch

from efrs_service.training.model import EfrsCnn, WithSoftmax

OPSET = 17
INPUT_NAME, OUTPUT_NAME = "image", "probabilities"
PARITY_TOLERANCE = 1e-5


class ParityError(RuntimeError):
    """onnxruntime and PyTorch disagree on the exported model."""


def file_sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def export_onnx(model: EfrsCnn, path: Path) -> Path:
    """Writes the model with its softmax; eval mode folds batch norm into the convolutions."""
    wrapped = WithSoftmax(model).eval()
    size = model.image_size
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        # The TorchScript exporter is deprecated in favour of torch.export, which needs onnxscript;
        # for this static graph both give the same operators.
        warnings.simplefilter("ignore")
        torch.onnx.export(
            wrapped, (torch.zeros(1, 1, size, size),), str(path), opset_version=OPSET,
            input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            do_constant_folding=True, dynamo=False,
        )  # fmt: skip
    return path


def check_parity(model: EfrsCnn, path: Path, images: np.ndarray) -> float:
    """Max |onnxruntime - PyTorch| over a batch of uint8 (N, S, S) images; raises above tolerance."""
    batch = np.ascontiguousarray(images[:, None].astype(np.float32))
    with torch.no_grad():
        expected = WithSoftmax(model).eval()(torch.from_numpy(batch)).numpy()
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run([OUTPUT_NAME], {INPUT_NAME: batch})[0]
    diff = float(np.max(np.abs(got - expected)))
    if not diff <= PARITY_TOLERANCE:
        raise ParityError(f"{path}: onnxruntime differs from PyTorch by {diff:.3g} (> {PARITY_TOLERANCE:g})")
    return diff


def write_metadata(path: Path, metadata: dict) -> Path:
    path.write_text(json.dumps(metadata, indent=2) + "\n")
    return path
