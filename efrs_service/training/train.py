"""The training loop: SGD with momentum as in the paper, seeded, with a progress bar and a curve."""

from __future__ import annotations

import logging
import platform
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from efrs_service.config import PipelineConfig
from efrs_service.perception.classes import CLASS_NAMES, NUM_CLASSES
from efrs_service.training.dataset import SOURCE_PAPER, SOURCE_WALK, Dataset, ImageSet
from efrs_service.training.export import OPSET, check_parity, export_onnx, file_sha256, write_metadata
from efrs_service.training.model import FILTERS, EfrsCnn

log = logging.getLogger(__name__)


class TrainingError(ValueError):
    """The data or options cannot train a model; nothing was written."""


@dataclass(frozen=True)
class TrainOptions:
    epochs: int = 3  # the paper's
    learning_rate: float = 0.001
    momentum: float = 0.8
    batch_size: int = 32
    seed: int = 0
    threads: int = 2
    max_batches: int | None = None  # stop each epoch early (smoke tests)
    balance_classes: bool = True
    # Walk frames whose window holds two classes are few (a second or so per transition) yet they
    # decide the lead time; this multiplies how often they are drawn.
    transition_weight: float = 1.0


@dataclass
class History:
    step: list[int] = field(default_factory=list)
    loss: list[float] = field(default_factory=list)
    accuracy: list[float] = field(default_factory=list)
    val_step: list[int] = field(default_factory=list)
    val: list[dict[str, float]] = field(default_factory=list)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def check_dataset(dataset: Dataset) -> None:
    if len(dataset.train) == 0:
        raise TrainingError("training set is empty: no images to train on")
    present = np.flatnonzero(dataset.train.class_counts())
    if present.size < 2:
        names = [CLASS_NAMES[i] for i in present]
        raise TrainingError(f"training set holds one class only ({', '.join(names)}): a classifier needs at least two")
    missing = [CLASS_NAMES[i] for i in range(NUM_CLASSES) if i not in present]
    if missing:
        log.warning("training set has no images of %s", ", ".join(missing))


def _batch(images: np.ndarray, idx: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(images[idx][:, None].astype(np.float32))


def predict(model: nn.Module, images: np.ndarray, batch_size: int = 256) -> np.ndarray:
    """Softmax probabilities (N, 5)."""
    model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, images.shape[0], batch_size):
            out.append(torch.softmax(model(_batch(images, np.arange(i, min(i + batch_size, images.shape[0])))), 1))
    return torch.cat(out).numpy() if out else np.zeros((0, NUM_CLASSES), np.float32)


def validation_figures(model: nn.Module, val: ImageSet) -> dict[str, float]:
    if len(val) == 0:
        return {}
    probs = predict(model, val.images)
    correct = probs.argmax(1) == val.labels
    eps = 1e-7
    loss = float(-np.mean(np.log(probs[np.arange(len(val)), val.labels] + eps)))
    figures = {"loss": loss, "accuracy": float(correct.mean())}
    paper = val.source == SOURCE_PAPER
    walk_pure = (val.source == SOURCE_WALK) & val.pure
    if paper.any():
        figures["paper_accuracy"] = float(correct[paper].mean())
    if walk_pure.any():
        figures["walk_pure_accuracy"] = float(correct[walk_pure].mean())
    if (val.source == SOURCE_WALK).any():
        figures["walk_all_accuracy"] = float(correct[val.source == SOURCE_WALK].mean())
    return figures


def recompute_batch_norm(model: EfrsCnn, images: np.ndarray, rng: np.random.Generator, batches: int = 40,
                         batch_size: int = 128) -> None:
    """Batch-norm statistics over the training data, as MATLAB's trainNetwork finishes ("population").

    The running averages lag far behind early in training (the paper's N(0, 0.01) weights make
    the first activations tiny); inference must normalise with the statistics of the final weights.
    """
    norms = [m for m in model.modules() if isinstance(m, nn.BatchNorm2d)]
    saved = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None  # cumulative average over the passes below
    model.train()
    with torch.no_grad():
        for _ in range(batches):
            model(_batch(images, rng.integers(0, images.shape[0], batch_size)))
    for m, momentum in zip(norms, saved, strict=True):
        m.momentum = momentum
    model.eval()


def train_model(dataset: Dataset, options: TrainOptions, image_size: int) -> tuple[EfrsCnn, History]:
    check_dataset(dataset)
    seed_everything(options.seed)
    torch.set_num_threads(options.threads)
    model = EfrsCnn(image_size)
    optimiser = torch.optim.SGD(model.parameters(), lr=options.learning_rate, momentum=options.momentum)
    loss_fn = nn.CrossEntropyLoss()
    train = dataset.train
    rng = np.random.default_rng(options.seed)
    counts = train.class_counts().astype(np.float64)
    # Walks are mostly level ground; drawing each class equally often keeps the rare ones learnt.
    weights = 1.0 / counts[train.labels] if options.balance_classes else np.ones(len(train))
    weights = np.where(train.pure, weights, weights * options.transition_weight)
    weights /= weights.sum()
    batches_per_epoch = int(np.ceil(len(train) / options.batch_size))
    if options.max_batches is not None:
        batches_per_epoch = min(batches_per_epoch, options.max_batches)
    history = History()
    step = 0
    for epoch in range(options.epochs):
        model.train()
        order = rng.choice(len(train), size=batches_per_epoch * options.batch_size, p=weights)
        bar = tqdm(range(batches_per_epoch), desc=f"epoch {epoch + 1}/{options.epochs}", unit="batch")
        smooth_loss = smooth_acc = None
        for b in bar:
            idx = order[b * options.batch_size : (b + 1) * options.batch_size]
            x, y = _batch(train.images, idx), torch.from_numpy(train.labels[idx])
            optimiser.zero_grad()
            logits = model(x)
            loss = loss_fn(logits, y)
            loss.backward()
            optimiser.step()
            step += 1
            loss_v = float(loss.detach())
            acc_v = float((logits.argmax(1) == y).float().mean())
            if not np.isfinite(loss_v):
                raise TrainingError(f"loss became {loss_v} at step {step}; lower the learning rate")
            history.step.append(step)
            history.loss.append(loss_v)
            history.accuracy.append(acc_v)
            smooth_loss = loss_v if smooth_loss is None else 0.95 * smooth_loss + 0.05 * loss_v
            smooth_acc = acc_v if smooth_acc is None else 0.95 * smooth_acc + 0.05 * acc_v
            bar.set_postfix(loss=f"{smooth_loss:.3f}", acc=f"{smooth_acc:.3f}")
        bar.close()
        recompute_batch_norm(model, train.images, rng, batches=min(40, max(2, batches_per_epoch)))
        figures = validation_figures(model, dataset.val)
        history.val_step.append(step)
        history.val.append(figures)
        log.info("epoch %d: %s", epoch + 1, ", ".join(f"{k} {v:.4f}" for k, v in figures.items()))
    return model.eval(), history


def plot_history(history: History, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_acc, ax_loss) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    steps = np.asarray(history.step)
    k = max(1, min(50, len(steps) // 10))
    kernel = np.ones(k) / k

    def smooth(v: list[float]) -> np.ndarray:
        return np.convolve(v, kernel, mode="valid") if len(v) >= k else np.asarray(v)

    ax_acc.plot(steps, history.accuracy, color="0.8", lw=0.5, label="training (mini-batch)")
    ax_acc.plot(steps[k - 1 :], smooth(history.accuracy), color="C0", label="training (smoothed)")
    ax_loss.plot(steps, history.loss, color="0.8", lw=0.5, label="training (mini-batch)")
    ax_loss.plot(steps[k - 1 :], smooth(history.loss), color="C1", label="training (smoothed)")
    for key, style in (("accuracy", "k--o"), ("paper_accuracy", "g:s"), ("walk_pure_accuracy", "m:^")):
        pts = [(s, v[key]) for s, v in zip(history.val_step, history.val, strict=True) if key in v]
        if pts:
            ax_acc.plot(*zip(*pts, strict=True), style, label=f"validation {key.replace('_', ' ')}")
    pts = [(s, v["loss"]) for s, v in zip(history.val_step, history.val, strict=True) if "loss" in v]
    if pts:
        ax_loss.plot(*zip(*pts, strict=True), "k--o", label="validation")
    ax_acc.set_ylabel("accuracy")
    ax_acc.set_ylim(0, 1.02)
    ax_loss.set_ylabel("loss")
    ax_loss.set_xlabel("iteration")
    ax_acc.legend(fontsize=7, loc="lower right")
    ax_loss.legend(fontsize=7, loc="upper right")
    fig.suptitle("EFRS CNN training (cf. paper Fig. 11)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def train_and_export(
    dataset: Dataset, options: TrainOptions, config: PipelineConfig, out_model: Path, plot: bool = True
) -> dict:
    """Train, export to ONNX beside its metadata JSON, check parity. Returns the metadata."""
    started = time.monotonic()
    model, history = train_model(dataset, options, config.geometry.image_size)
    elapsed = time.monotonic() - started
    out_model = Path(out_model)
    tmp = out_model.with_name(out_model.name + ".tmp")
    export_onnx(model, tmp)
    parity_images = dataset.val.images[:64] if len(dataset.val) else dataset.train.images[:64]
    diff = check_parity(model, tmp, parity_images)
    tmp.replace(out_model)
    curve = None
    if plot:
        curve = plot_history(history, out_model.with_name("training_curve.png")).name
    train, val = dataset.train, dataset.val
    metadata = {
        "format": "efrs-cnn/1",
        "class_names": list(CLASS_NAMES),
        "input": {"name": "image", "shape": [1, config.geometry.image_size, config.geometry.image_size],
                  "dtype": "float32", "values": "binary occupancy 0 / 1, row = z from z_min up, column = x from x_min"},
        "output": {"name": "probabilities", "shape": [NUM_CLASSES], "softmax": True},
        "pixel_m": config.geometry.pixel_m,
        "window_m": config.geometry.window_m,
        "image_size": config.geometry.image_size,
        "slab_half_width_m": config.geometry.slab_half_width_m,
        "architecture": {"conv_filters": list(FILTERS), "kernel": 3, "padding": "same", "batch_norm": "folded",
                         "max_pool": "2x2 stride 2 after conv 1 and 2", "fully_connected": NUM_CLASSES},
        "opset": OPSET,
        "training": {
            "seed": options.seed, "epochs": options.epochs, "learning_rate": options.learning_rate,
            "momentum": options.momentum, "batch_size": options.batch_size, "optimiser": "SGD with momentum",
            "class_balanced_sampling": options.balance_classes, "transition_weight": options.transition_weight,
            "max_batches": options.max_batches,
            "steps": history.step[-1] if history.step else 0, "seconds": round(elapsed, 1),
            "torch": torch.__version__, "python": platform.python_version(),
        },
        "data": {
            "recipe": dataset.recipe.to_dict(),
            "train_images": len(train), "val_images": len(val),
            "train_class_counts": dict(zip(CLASS_NAMES, train.class_counts().tolist(), strict=True)),
            "val_class_counts": dict(zip(CLASS_NAMES, val.class_counts().tolist(), strict=True)),
            "train_paper_images": int((train.source == SOURCE_PAPER).sum()),
            "train_walk_images": int((train.source == SOURCE_WALK).sum()),
        },
        "validation": history.val[-1] if history.val else {},
        "validation_per_epoch": history.val,
        "parity_max_abs_diff": diff,
        "training_curve": curve,
        "sha256": file_sha256(out_model),
    }  # fmt: skip
    write_metadata(out_model.with_suffix(".json"), metadata)
    return metadata
