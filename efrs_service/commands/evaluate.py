"""`efrs evaluate`: the paper's reporting (accuracy, confusion, feature errors, lead time, Fig. 13)
on the paper database, fresh simulated walks and any labelled input (.npz walk, .mcap recording)."""

from __future__ import annotations

import argparse
from pathlib import Path

from efrs_service.config import ConfigError, load_config
from efrs_service.errors import UsageError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("evaluate", help="evaluate the CNN and decision filters; Markdown + PNG + JSON report")
    p.add_argument("inputs", type=Path, nargs="*", help="labelled recordings (.mcap) or simulated walks (.npz)")
    p.add_argument("--out", type=Path, required=True, help="output directory (report.md, summary.json, *.png)")
    p.add_argument("--walks", type=int, default=12, help="fresh simulated walks to evaluate on (0: none)")
    p.add_argument("--walk-seed", type=int, default=9000, help="first walk seed (training uses 1000+, validation 5000+)")
    p.add_argument("--walk-duration", type=float, default=None, help="seconds per walk (default: whole scenario)")
    p.add_argument("--no-paper", action="store_true", help="skip the paper database's validation split")
    p.add_argument("--workers", type=int, default=2, help="processes simulating walks")
    p.add_argument("--timelines", type=int, default=4, help="Fig. 13-like plots to draw")
    p.add_argument("--randomised", type=int, default=0, metavar="N",
                   help="also N walks of the randomised family of conditions, reported per family")
    p.add_argument("--randomised-seed", type=int, default=11000, help="first seed of the randomised walks")
    p.add_argument("--scenes", type=int, default=0, metavar="N",
                   help="also N obstacle scenes of each kind (wall, door, box, legs, curbs) for the unknown answer")
    p.add_argument("--scene-seed", type=int, default=13000, help="first seed of the obstacle scenes")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from efrs_service.evaluation.report import EvaluationOptions, evaluate
    from efrs_service.offline.inputs import InputError

    if args.walks < 0 or args.workers < 1 or args.timelines < 0 or args.randomised < 0 or args.scenes < 0:
        raise UsageError("--walks, --randomised, --scenes and --timelines must be >= 0, --workers >= 1")
    if args.walk_duration is not None and args.walk_duration <= 0:
        raise UsageError(f"--walk-duration must be > 0, got {args.walk_duration}")
    if args.no_paper and args.walks == 0 and not args.inputs and args.randomised == 0 and args.scenes == 0:
        raise UsageError("nothing to evaluate: give inputs, --walks, --randomised or --scenes > 0, or drop --no-paper")
    config = load_config(args.config).pipeline
    options = EvaluationOptions(walks=args.walks, walk_seed=args.walk_seed, walk_duration_s=args.walk_duration,
                                paper=not args.no_paper, inputs=list(args.inputs), workers=args.workers,
                                timelines=args.timelines, randomised_walks=args.randomised,
                                randomised_seed=args.randomised_seed, scenes_per_kind=args.scenes,
                                scene_seed=args.scene_seed)  # fmt: skip
    try:
        summary = evaluate(config, args.out, options)
    except ConfigError:
        raise  # a model that does not fit the configuration: exit 2 with its own message
    except (InputError, ValueError) as exc:
        raise UsageError(str(exc)) from None
    for target in summary["targets"]:
        value = target["value"]
        value = f"{100 * value:.2f} %" if isinstance(value, float) else value
        print(f"{'PASS' if target['passed'] else 'FAIL'}  {target['target']}: {value}")
    for f in (summary.get("walks") or {}).get("failing_transitions", []):
        lead = "missed" if f["lead_s"] is None else f"lead {f['lead_s']:.2f} s"
        sight = "n/a" if f["first_sight_s"] is None else f"{f['first_sight_s']:.2f} s"
        print(f"  {'late' if f['counts'] else 'unseen'}  {f['sequence']} {f['deadline_s']:.2f} s "
              f"{f['from_class']} -> {f['to_class']}: {lead}, first sight {sight} before the deadline ({f['reason']})")
    print(f"report: {args.out / 'report.md'}")
    return 0
