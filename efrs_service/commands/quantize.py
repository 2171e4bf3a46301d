"""`efrs quantize`: the trained CNN statically quantized to int8, calibrated on its training images."""

from __future__ import annotations

import argparse
from pathlib import Path

from efrs_service.config import DEFAULT_CONFIG_PATH, SHIPPED_MODELS, load_config
from efrs_service.errors import UsageError

PROJECT_ROOT = DEFAULT_CONFIG_PATH.parent


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("quantize", help="quantize the CNN to int8 (onnxruntime QDQ static, offline)")
    p.add_argument(
        "--model",
        type=Path,
        default=PROJECT_ROOT / SHIPPED_MODELS["fp32"],
        help="fp32 ONNX model to quantize (its .json metadata beside it)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=PROJECT_ROOT / SHIPPED_MODELS["int8"],
        help="int8 ONNX model to write; its .json metadata goes beside it",
    )
    p.add_argument("--images", type=int, default=1000, help="calibration images from the training split")
    p.add_argument("--seed", type=int, default=0, help="seed of the calibration draw")
    p.add_argument(
        "--method",
        choices=("minmax", "entropy", "percentile"),
        default="percentile",
        help="how activation ranges are calibrated",
    )
    p.add_argument("--per-tensor", action="store_true", help="one weight scale per tensor instead of per channel")
    p.add_argument("--equalize", action="store_true",
                   help="cross-layer equalization of the convolutions before calibrating (uneven channel ranges)")  # fmt: skip
    p.add_argument("--reduce-range", action="store_true",
                   help="weights in 7 bits, so that AVX2's int16 pair sums cannot saturate")  # fmt: skip
    p.add_argument("--workers", type=int, default=2, help="processes simulating walks (when the dataset is not cached)")
    p.add_argument(
        "--cache-dir",
        type=Path,
        default=PROJECT_ROOT / ".cache" / "training",
        help="dataset cache (npz), shared with `efrs train`",
    )
    p.set_defaults(func=run)  # fmt: skip


def run(args: argparse.Namespace) -> int:
    if args.images < 1 or args.workers < 1:
        raise UsageError("--images and --workers must be >= 1")
    try:
        from efrs_service.training.quantize import CalibrationRecipe, QuantizeError, build_int8
    except ImportError as exc:
        raise UsageError(f"quantizing needs the onnx package: pip install -e '.[train]' ({exc})") from None

    config = load_config(args.config).pipeline
    recipe = CalibrationRecipe(images=args.images, seed=args.seed, method=args.method, per_channel=not args.per_tensor,
                               equalize=args.equalize, reduce_range=args.reduce_range)  # fmt: skip
    try:
        metadata = build_int8(args.model, args.out, config, recipe, args.cache_dir, workers=args.workers)
    except QuantizeError as exc:
        raise UsageError(f"cannot quantize: {exc}; no model written") from None
    calibration = metadata["quantization"]["calibration"]
    print(
        f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB) and {args.out.with_suffix('.json').name}; "
        f"calibrated on {sum(calibration['class_counts'].values())} training images ({args.method}, seed {args.seed})"
    )
    print("validation: " + ", ".join(f"{k} {v:.4f}" for k, v in metadata["validation"].items() if v is not None))
    for name, p in metadata["parity"].items():
        print(
            f"vs fp32, {name}: argmax agreement {100 * p['argmax_agreement']:.2f} % of {p['images']} images, "
            f"max |p_int8 - p_fp32| {p['max_abs_probability_diff']:.3g}"
        )
    return 0
