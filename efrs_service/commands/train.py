"""`efrs train`: build the mixed dataset, train the paper's CNN, export to ONNX (needs the `train` extra)."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from efrs_service.config import DEFAULT_CONFIG_PATH, load_config
from efrs_service.errors import UsageError

log = logging.getLogger(__name__)
PROJECT_ROOT = DEFAULT_CONFIG_PATH.parent


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("train", help="train the terrain CNN and export it to ONNX (PyTorch, offline)")
    p.add_argument("--out", type=Path, default=PROJECT_ROOT / "models" / "efrs_cnn.onnx",
                   help="ONNX file to write; its .json metadata and training_curve.png go beside it")
    p.add_argument("--epochs", type=int, default=3, help="passes over the training set (paper: 3)")
    p.add_argument("--lr", type=float, default=0.001, help="SGD learning rate (paper: 0.001)")
    p.add_argument("--momentum", type=float, default=0.8, help="SGD momentum (paper: 0.8)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2, help="torch threads")
    p.add_argument("--max-batches", type=int, default=None, help="cut each epoch short (smoke test)")
    p.add_argument("--paper-per-class", type=int, default=1000, help="paper database samples per class")
    p.add_argument("--paper-augmented", type=int, default=2, help="augmented copies of each paper training image")
    p.add_argument("--train-walks", type=int, default=48, help="simulated training walks")
    p.add_argument("--clean-walks", type=int, default=12, help="extra training walks without sensor noise")
    p.add_argument("--randomised-walks", type=int, default=0, metavar="N",
                   help="extra training walks drawn from the randomised family of conditions (camera pitch and "
                        "height, speed, fps, noise, a mount seated up to 3 deg off and not corrected, static starts)")
    p.add_argument("--randomised-seed", type=int, default=20000,
                   help="first seed of the randomised training walks (must miss the evaluation's held-out seeds)")
    p.add_argument("--val-walks", type=int, default=12, help="simulated validation walks (other seeds)")
    p.add_argument("--walk-duration", type=float, default=30.0, help="seconds per walk")
    p.add_argument("--walk-augmented", type=int, default=1, help="augmented passes over each training walk")
    p.add_argument("--walk-label", choices=("anticipate", "anticipate_visible", "majority"), default="anticipate",
                   help="label of a walk frame whose window holds two classes: the class ahead once it covers "
                        "--anticipate of the window, else its majority (anticipate, the default); the same, but "
                        "only with the class ahead in the image, and the class the image shows most where the "
                        "majority is out of view (anticipate_visible); or the window's majority")
    p.add_argument("--anticipate", type=float, default=0.2, help="share of the window the class ahead must cover")
    p.add_argument("--transition-weight", type=float, default=1.0,
                   help="how much more often walk frames in transition (window of two classes) are drawn")
    p.add_argument("--workers", type=int, default=2, help="processes simulating walks")
    p.add_argument("--cache-dir", type=Path, default=PROJECT_ROOT / ".cache" / "training",
                   help="dataset cache (npz), reused when the recipe matches")
    p.add_argument("--no-cache", action="store_true", help="neither read nor write the dataset cache")
    p.set_defaults(func=run)  # fmt: skip


# Seeds `efrs evaluate --randomised` reports on (12000+) or its filters were tuned on (11000+);
# randomised training walks must not share them.
HELD_OUT_RANDOMISED_SEEDS = (range(11000, 11032), range(12000, 12032))


def _positive(name: str, value: float | int | None, allow_zero: bool = False) -> None:

    if value is not None and (value < 0 or (value == 0 and not allow_zero)):
        raise UsageError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value}")


def run(args: argparse.Namespace) -> int:

    for name in ("epochs", "lr", "batch_size", "threads", "max_batches", "workers", "walk_duration",
                 "transition_weight"):
        _positive(f"--{name.replace('_', '-')}", getattr(args, name))
    for name in ("paper_per_class", "paper_augmented", "train_walks", "clean_walks", "val_walks", "walk_augmented",
                 "randomised_walks"):
        _positive(f"--{name.replace('_', '-')}", getattr(args, name), allow_zero=True)
    seeds = range(args.randomised_seed, args.randomised_seed + args.randomised_walks)
    for held in HELD_OUT_RANDOMISED_SEEDS:
        if seeds and max(seeds.start, held.start) < min(seeds.stop, held.stop):
            raise UsageError(f"--randomised-seed: walks {seeds.start}-{seeds.stop - 1} overlap the evaluation's "
                             f"held-out randomised seeds {held.start}-{held.stop - 1}")
    if not 0.0 < args.anticipate <= 0.5:
        raise UsageError(f"--anticipate must lie in (0, 0.5], got {args.anticipate}")
    if not 0.0 <= args.momentum < 1.0:
        raise UsageError(f"--momentum must lie in [0, 1), got {args.momentum}")
    try:
        from efrs_service.training.dataset import DataRecipe, build_dataset
        from efrs_service.training.train import TrainingError, TrainOptions, train_and_export
    except ImportError as exc:
        raise UsageError(f"training needs PyTorch: pip install -e '.[train]' ({exc})") from None

    config = load_config(args.config).pipeline
    recipe = DataRecipe(
        paper_per_class=args.paper_per_class, paper_augmented_copies=args.paper_augmented,
        train_walks=args.train_walks, clean_walks=args.clean_walks, val_walks=args.val_walks, walk_duration_s=args.walk_duration,
        walk_augmented_passes=args.walk_augmented, paper_seed=args.seed, walk_label=args.walk_label,
        anticipate_fraction=args.anticipate, randomised_walks=args.randomised_walks,
        randomised_walk_seed=args.randomised_seed,
    )  # fmt: skip
    options = TrainOptions(epochs=args.epochs, learning_rate=args.lr, momentum=args.momentum,
                           batch_size=args.batch_size, seed=args.seed, threads=args.threads,
                           max_batches=args.max_batches, transition_weight=args.transition_weight)  # fmt: skip
    try:
        dataset = build_dataset(recipe, config, None if args.no_cache else args.cache_dir, workers=args.workers)
    except ValueError as exc:  # a configuration the simulator's truth cannot label
        raise UsageError(str(exc)) from None
    try:
        metadata = train_and_export(dataset, options, config, args.out)
    except TrainingError as exc:
        raise UsageError(f"cannot train: {exc}; no model written") from None
    val = metadata["validation"]
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB), {args.out.with_suffix('.json').name}, "
          f"training_curve.png; parity max |ORT - torch| = {metadata['parity_max_abs_diff']:.2g}")  # fmt: skip
    print("validation: " + ", ".join(f"{k} {v:.4f}" for k, v in val.items()))
    return 0
