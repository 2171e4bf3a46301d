"""`efrs evaluate`: the paper's reporting on labelled sets, written as Markdown + PNGs + JSON."""

from __future__ import annotations

import json
import logging
import multiprocessing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from efrs_service.config import PipelineConfig
from efrs_service.evaluation import metrics as M
from efrs_service.evaluation.countdown import countdown_metrics, with_changes
from efrs_service.evaluation.countdown import targets as countdown_targets
from efrs_service.evaluation.families import compare_by_family, randomised_jobs, run_jobs
from efrs_service.evaluation.lead_bounds import forced_pure_errors, lead_bounds
from efrs_service.evaluation.plots import plot_confusion, plot_countdown, plot_filter_comparison, plot_timeline
from efrs_service.evaluation.realistic import MIN_CLASS_ACCURACY, compare_on_model
from efrs_service.evaluation.sequences import LabelledSequence, from_stream, save_sequences, simulated_sequence
from efrs_service.evaluation.stair_features import stair_features
from efrs_service.evaluation.stair_features import targets as stair_targets
from efrs_service.evaluation.unknown_scenes import (
    TARGET_PURE_UNKNOWN,
    TARGET_SCENE_UNKNOWN,
    run_scenes,
    scene_jobs,
    unknown_section,
)
from efrs_service.perception.classes import CLASS_NAMES, Terrain
from efrs_service.perception.classifier import CheckedModel, load_classifier
from efrs_service.perception.filters import HmmForwardFilter
from efrs_service.perception.pipeline import Pipeline, build_hmm
from efrs_service.simulation.walk import check_truth_window

log = logging.getLogger(__name__)

# The issue's targets, checked on every report.
TARGET_PAPER = 1.0
TARGET_WALK_FILTERED = 0.99
TARGET_WALK_RAW = 0.97
TARGET_LEAD_S = 0.6  # on transitions in view >= M.ELIGIBLE_SIGHT_S before their deadline
TARGET_MEDIAN_LEAD_S = 1.0
TARGET_SIGHT_TO_SWITCH_P95_S = 0.2


@dataclass
class EvaluationOptions:
    walks: int = 12
    walk_seed: int = 9000  # not used by training (1000+ train, 5000+ validation)
    walk_duration_s: float | None = None  # None: each scenario to its end
    paper: bool = True
    inputs: list[Path] = field(default_factory=list)
    workers: int = 2
    timelines: int = 4
    randomised_walks: int = 0  # walks of the randomised family of conditions (`families.py`)
    randomised_seed: int = 11000
    scenes_per_kind: int = 0  # obstacle scenes of each kind (`simulation/scenes.py`) for the unknown answer
    scene_seed: int = 13000


def _paper_db(classifier: CheckedModel, config: PipelineConfig, out: Path) -> dict[str, Any]:
    from efrs_service.simulation.paper_db import iter_database, sample_image
    from efrs_service.simulation.paper_eval import evaluate_paper_features
    from efrs_service.training.dataset import paper_val_t

    recipe = classifier.metadata.get("data", {}).get("recipe", {})
    per_class = int(recipe.get("paper_per_class", 1000)) or 1000
    seed = int(recipe.get("paper_seed", 0))
    val_t = paper_val_t(per_class, seed, float(recipe.get("paper_val_fraction", 0.4)))
    samples = [s for s in iter_database(per_class, seed) if s.t in val_t]
    g = config.geometry
    images = np.stack([sample_image(s, g.window_m, g.pixel_m) for s in samples])
    truth = np.array([int(s.label) for s in samples])
    predicted = classifier.predict_batch(images).argmax(axis=1)
    m = M.confusion(truth, predicted)
    plot_confusion(m, f"paper database, validation split ({len(samples)} images)", out / "confusion_paper_db.png")
    features = evaluate_paper_features(samples, config.stairs.inlier_distance_m, config.stairs.min_line_points,
                                       g.window_m).summary()  # fmt: skip
    return {
        "images": len(samples), "per_class": per_class, "seed": seed, "accuracy": M.accuracy(truth, predicted),
        "per_class_accuracy": M.per_class_accuracy(m), "confusion": m.tolist(), "features": features,
    }  # fmt: skip


def _sequences(config: PipelineConfig, options: EvaluationOptions) -> list[LabelledSequence]:
    from efrs_service.offline.inputs import open_input
    from efrs_service.training.dataset import walk_specs

    out = []
    for path in options.inputs:
        out.append(from_stream(open_input(path), config, Pipeline(config)))
    jobs = [(s.scenario, s.seed, options.walk_duration_s, config)
            for s in walk_specs(options.walks, options.walk_seed, options.walk_duration_s)]  # fmt: skip
    if jobs and options.workers > 1:
        with multiprocessing.get_context("spawn").Pool(options.workers) as pool:
            out += list(tqdm(pool.imap(simulated_sequence, jobs), total=len(jobs), desc="walks", unit="walk"))
    else:
        out += [simulated_sequence(job) for job in tqdm(jobs, desc="walks", unit="walk")]
    return out


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def compare_filters(sequences: list[LabelledSequence], hmm: HmmForwardFilter,
                    outputs: list[dict[str, np.ndarray]] | None = None) -> tuple[list[dict], dict]:  # fmt: skip
    """Per filter over all sequences: accuracy (pure / all), switch delay, lead times, spurious
    switches. `outputs`: each sequence's `M.filter_outputs`, when the caller has them already."""
    outputs = outputs if outputs is not None else [M.filter_outputs(seq, hmm) for seq in sequences]
    raw_switch = [dict(M.switch_frames(seq, o["raw"])) for seq, o in zip(sequences, outputs, strict=True)]
    rows, details = [], {}
    for spec in M.filter_specs(hmm):
        correct_pure = total_pure = correct_all = total_all = 0
        delays, added, leads, spurious = [], [], [], []
        missed_switch = 0
        for seq, outs, raw_sw in zip(sequences, outputs, raw_switch, strict=True):
            o = outs[spec.name]
            correct_pure += int(np.sum((o == seq.label) & seq.pure))
            total_pure += int(seq.pure.sum())
            correct_all += int(np.sum(o == seq.label))
            total_all += len(o)
            for k, j in M.switch_frames(seq, o):
                if j is None:
                    missed_switch += 1
                    continue
                delays.append(j - k)
                if raw_sw.get(k) is not None:
                    added.append(j - raw_sw[k])
            leads += M.lead_times(seq, o)
            spurious += [(seq.name, t) for t in M.spurious_switches(seq, o)]
        row = {
            "filter": spec.name, "online": spec.online, "nominal_delay_frames": spec.nominal_delay_frames,
            "accuracy_pure": correct_pure / total_pure if total_pure else None,
            "accuracy_all": correct_all / total_all if total_all else None,
            "switch_delay_frames": _mean(delays), "added_delay_frames": _mean(added),
            "switches_not_settled": missed_switch,
            **M.lead_summary(leads, TARGET_LEAD_S),
            "unscored_transitions": sum(M.unscored(seq) for seq in sequences),
            "spurious_switches": len(spurious),
        }  # fmt: skip
        rows.append(row)
        details[spec.name] = {"lead_times": [lead.to_dict() for lead in leads],
                              "spurious": [{"sequence": n, "t_s": round(t, 3)} for n, t in spurious]}  # fmt: skip
    return rows, details


def _walk_section(sequences: list[LabelledSequence], config: PipelineConfig, out: Path,
                  options: EvaluationOptions) -> dict[str, Any]:
    hmm = build_hmm(config.filter)
    rows, details = compare_filters(sequences, hmm)
    sight = [lead for seq in sequences for lead in M.first_sight_leads(seq)]
    known = [x for x in sight if x is not None]
    first_sight = {"transitions": len(sight), "known": len(known),
                   "eligible": sum(1 for x in known if x >= M.ELIGIBLE_SIGHT_S),
                   "below_target": sum(1 for x in known if x < TARGET_LEAD_S),
                   "min_s": M.round_s(min(known)) if known else None}  # fmt: skip
    forced = sum(forced_pure_errors(seq, TARGET_LEAD_S) for seq in sequences)
    plot_filter_comparison(rows, out / "filter_comparison.png")
    label = np.concatenate([s.label for s in sequences]) if sequences else np.zeros(0, np.int64)
    pure = np.concatenate([s.pure for s in sequences]) if sequences else np.zeros(0, bool)
    raw = np.concatenate([s.raw for s in sequences]) if sequences else np.zeros(0, np.int64)
    online = np.concatenate([s.online for s in sequences]) if sequences else np.zeros(0, np.int64)
    m_raw, m_online = M.confusion(label[pure], raw[pure]), M.confusion(label[pure], online[pure])
    online_name = sequences[0].online_filter if sequences else ""
    plot_confusion(m_raw, "walks, pure frames, raw CNN", out / "confusion_walks_raw.png")
    plot_confusion(m_online, f"walks, pure frames, filtered ({online_name})", out / "confusion_walks_filtered.png")
    timelines = []
    # Round-robin over environments, so indoor and outdoor both get a Fig. 13.
    by_env: dict[str, list[int]] = {}
    for i, seq in enumerate(sequences):
        by_env.setdefault(seq.environment, []).append(i)
    picked = [i for group in zip(*by_env.values(), strict=False) for i in group] if by_env else []
    for i in picked[: options.timelines]:
        seq = sequences[i]
        leads = M.lead_times(seq, seq.online)
        name = f"timeline_{i:02d}_{seq.environment or 'input'}.png"
        plot_timeline(seq, seq.online, online_name, leads, out / name)
        timelines.append(name)
    return {
        "sequences": [{"name": s.name, "environment": s.environment, "fps": s.fps, "frames": s.frames,
                       "valid_frames": len(s.t_s), "pure_frames": int(s.pure.sum()),
                       "transitions": len(s.transitions),
                       "features": M.feature_errors(s)} for s in sequences],
        "online_filter": online_name,
        "frames": int(sum(s.frames for s in sequences)), "valid_frames": len(label), "pure_frames": int(pure.sum()),
        "accuracy_pure_raw": M.accuracy(label[pure], raw[pure]),
        "accuracy_pure_filtered": M.accuracy(label[pure], online[pure]),
        "accuracy_all_raw": M.accuracy(label, raw), "accuracy_all_filtered": M.accuracy(label, online),
        "per_class_accuracy_raw": M.per_class_accuracy(m_raw),
        "per_class_accuracy_filtered": M.per_class_accuracy(m_online),
        "confusion_raw": m_raw.tolist(), "confusion_filtered": m_online.tolist(),
        "filters": rows, "filter_details": details, "timelines": timelines, "first_sight": first_sight,
        "failing_transitions": failing_transitions(details.get(online_name, {}).get("lead_times", [])),
        "lead_by_kind": M.lead_by_kind([lead for seq in sequences for lead in M.lead_times(seq, seq.online)]),
        "pure_frames_forced_by_lead": forced,
        "lead_bounds": [b.to_dict() for b in lead_bounds(sequences, TARGET_LEAD_S, TARGET_MEDIAN_LEAD_S,
                                                         TARGET_SIGHT_TO_SWITCH_P95_S)],
    }  # fmt: skip


def failing_transitions(leads: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The transitions that miss their deadline or switch less than 0.6 s before it, with whether
    that counts against the target (in view >= 0.8 s before the deadline) or the view forbade it."""
    out = []
    for lead in leads:
        if lead["lead_s"] is not None and lead["lead_s"] >= TARGET_LEAD_S:
            continue
        sight = lead.get("first_sight_s")
        eligible = sight is not None and sight >= M.ELIGIBLE_SIGHT_S
        if lead["lead_s"] is None:
            reason = "missed"
        elif sight is None:
            reason = "first sight unknown (truth without visible shares): not counted"
        else:
            reason = "classifier or filter late" if eligible else "new class in view too late"
        out.append({**lead, "counts": lead["lead_s"] is None or eligible, "reason": reason})
    return out


def _lead_targets(online: dict[str, Any], failing: list[dict[str, Any]],
                  bounds: list[dict[str, Any]]) -> list[dict[str, Any]]:  # fmt: skip
    """Issue 12's lead-time targets on the online filter's row, each with its ceiling (`_lead_bound_lines`)."""
    unscored = online.get("unscored_transitions") or 0
    note = f" ({unscored} without a deadline, not scored)" if unscored else ""
    late = [f for f in failing if f["lead_s"] is not None and f["counts"]]
    eligible = online["eligible"]
    unknown = online.get("sight_unknown") or 0
    unseen = f", {unknown} with first sight unknown" if unknown else ""
    by_kind = {b.get("kind"): f"; any output meeting it: pure frames <= {_pct(b['accuracy_ceiling'])}" for b in bounds}
    ceiling = [by_kind.get(kind, "") for kind in ("eligible_lead", "median_lead", "sight_to_switch")]
    return [
        {"target": "every transition detected before its deadline",
         "value": f"{online['detected']}/{online['transitions']}{note}",
         "passed": online["transitions"] > 0 and online["detected"] == online["transitions"]},
        {"target": f"lead >= {TARGET_LEAD_S} s where the new class is in view >= {M.ELIGIBLE_SIGHT_S} s before the "
                   "deadline",
         "value": f"{online['eligible_at_target']}/{eligible} (of {online['transitions']}{unseen}); "
                  f"{len(late)} late, min lead {_num(online['min_lead_s'], '.3f')} s{ceiling[0]}",
         "passed": online["eligible_at_target"] == eligible},
        {"target": f"median lead >= {TARGET_MEDIAN_LEAD_S} s (detected transitions)",
         "value": f"{_num(online['median_lead_s'], '.3f')} s{ceiling[1]}",
         "passed": online["median_lead_s"] is not None and online["median_lead_s"] >= TARGET_MEDIAN_LEAD_S},
        {"target": f"first sight to stable switch, p95 <= {TARGET_SIGHT_TO_SWITCH_P95_S} s",
         "value": f"{_num(online['sight_to_switch_p95_s'], '.3f')} s "
                  f"(median {_num(online['sight_to_switch_median_s'], '.3f')} s){ceiling[2]}",
         "passed": online["sight_to_switch_p95_s"] is not None
         and online["sight_to_switch_p95_s"] <= TARGET_SIGHT_TO_SWITCH_P95_S},
    ]  # fmt: skip


def _lead_bound_lines(bounds: list[dict[str, Any]]) -> list[str]:
    if not bounds:
        return []
    L = ["", "Ceiling of each lead target, for any output at all (the truth included): to hold a new class "
             "that long it must also give it on the pure windows of the old class in that time (the knee "
             "swung down), and those count as errors against the pure-frame targets. The least such errors, "
             "over the cheapest transitions the target can be met with (`evaluation/lead_bounds.py`):", "",
         "| lead target | transitions it needs | least pure frames wrong | pure-frame accuracy at most |",
         "|---|---|---|---|"]  # fmt: skip
    for b in bounds:
        L.append(f"| {b['target']} | {b['transitions_needed']} | {b['least_pure_errors']} of {b['pure_frames']} | "
                 f"{_pct(b['accuracy_ceiling'])} |")
    return L


def _targets(summary: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    paper = summary.get("paper_db")
    if paper:
        out.append({"target": "paper database validation accuracy = 100 %", "value": paper["accuracy"],
                    "passed": paper["accuracy"] >= TARGET_PAPER})  # fmt: skip
    walks = summary.get("walks")
    if walks and walks["valid_frames"]:
        online = next(r for r in walks["filters"] if r["filter"] == walks["online_filter"]) if any(
            r["filter"] == walks["online_filter"] for r in walks["filters"]) else None  # fmt: skip
        out.append({"target": "walks, pure frames, filtered >= 99 %", "value": walks["accuracy_pure_filtered"],
                    "passed": (walks["accuracy_pure_filtered"] or 0) >= TARGET_WALK_FILTERED})
        out.append({"target": "walks, pure frames, raw >= 97 %", "value": walks["accuracy_pure_raw"],
                    "passed": (walks["accuracy_pure_raw"] or 0) >= TARGET_WALK_RAW})
        if online is not None:
            out += _lead_targets(online, walks.get("failing_transitions", []), walks.get("lead_bounds") or [])
            out.append({"target": "no spurious switch", "value": online["spurious_switches"],
                        "passed": online["spurious_switches"] == 0})
            centred = next(r for r in walks["filters"] if r["filter"] == "median_centred_7")
            out.append({"target": "online filter at least as accurate as centred median 7, added delay <= 1 frame",
                        "value": f"{online['accuracy_pure']:.4f} vs {centred['accuracy_pure']:.4f}, "
                                 f"delay {_num(online['added_delay_frames'])} frames",
                        "passed": online["accuracy_pure"] >= centred["accuracy_pure"]
                        and (online["added_delay_frames"] or 0) <= 1.0})  # fmt: skip
    randomised = summary.get("randomised")
    if randomised:
        online = randomised["overall"][randomised["online_filter"]]
        lowest = online["lowest_class"]
        out.append({"target": f"randomised conditions ({randomised['walks']} walks), pure frames, filtered >= 99.5 %",
                    "value": online["accuracy"], "passed": randomised["passed_filtered"]})
        out.append({"target": "randomised conditions: no class below 98 %",
                    "value": f"{lowest[0]} {lowest[1]:.4f}" if lowest else "n/a", "passed": randomised["passed_class"]})
        calibrated = randomised["calibrated"][randomised["online_filter"]]
        low = calibrated["lowest_class"]
        out.append({"target": "randomised conditions, mount calibrated: filtered >= 99.5 %, no class below 98 %",
                    "value": f"{100 * (calibrated['accuracy'] or 0):.2f} %, lowest {low[0]} {100 * low[1]:.2f} %"
                    if low else "n/a", "passed": bool(low) and calibrated["accuracy"] >= 0.995 and low[1] >= 0.98})
    for name, features in summary.get("stair_features", {}).items():
        out += stair_targets(name, features)
    countdown = summary.get("countdown", {}).get("sets", {})
    # Issue 14's targets hold on held-out walks across the randomised conditions; without them, on the walks.
    scored = "randomised" if "randomised" in countdown else "walks" if "walks" in countdown else None
    if scored is not None:
        out += countdown_targets(countdown[scored], scored)
    unknown = summary.get("unknown")
    if unknown:
        out += _unknown_targets(unknown)
    realistic = summary.get("realistic")
    for environment, part in (realistic or {}).get("environments", {}).items():
        online, centred = (next(r for r in part["filters"] if r["filter"] == name)
                           for name in (part["online_filter"], "median_centred_7"))  # fmt: skip
        out.append({"target": f"realistic classifier ({environment}, seeds {realistic['seeds'][0]}-"
                              f"{realistic['seeds'][1]}): filtered >= centred median 7, added delay <= 1 frame, "
                              "spurious switches no more often",
                    "value": f"{online['accuracy_pure']:.4f} vs {centred['accuracy_pure']:.4f}, delay "
                             f"{_num(online['added_delay_frames'])}, spurious {online['spurious_per_min']:.2f} vs "
                             f"{centred['spurious_per_min']:.2f}/min", "passed": part["passed"]})
        lowest = online["lowest_class"]
        value = f"{lowest[0]} {lowest[1]:.4f}" if lowest else "n/a"
        offline = part.get("best_offline") or {}
        if offline.get("lowest_class"):
            name, best = offline["lowest_class"]
            value += (f"; the best of {offline['tried']} hand-built offline filters seeing the whole walk, picked "
                      f"on these seeds: {name} {best:.4f} (no bound: see the model card)")  # fmt: skip
        out.append({"target": f"realistic classifier ({environment}): no class below 98 %", "value": value,
                    "passed": bool(lowest) and lowest[1] >= MIN_CLASS_ACCURACY})  # fmt: skip
    return out


def _unknown_targets(unknown: dict[str, Any]) -> list[dict[str, Any]]:
    pure = unknown["pure"]
    lowest = min((r for r in unknown["scenes"] if r["unknown"] is not None), key=lambda r: r["unknown"], default=None)
    return [
        {"target": f">= {TARGET_SCENE_UNKNOWN:.0%} of obstacle-scene frames answered unknown (>= "
                   f"{unknown['blocked_share']:.0%} of the window beyond the obstacle; seeds from {unknown['seed']})",
         "value": f"{_pct(unknown['unknown'])} of {unknown['frames']}; lowest {lowest['kind']} {_pct(lowest['unknown'])}"
         if lowest else "n/a", "passed": (unknown["unknown"] or 0) >= TARGET_SCENE_UNKNOWN},
    ] + ([] if not pure["pure_frames"] else [  # without walks there is nothing to judge these on
        {"target": f"<= {TARGET_PURE_UNKNOWN:.1%} of pure-class frames answered unknown (walks and randomised)",
         "value": f"{_pct(pure['share'])} ({pure['unknown']} of {pure['pure_frames']})",
         "passed": pure["share"] is not None and pure["share"] <= TARGET_PURE_UNKNOWN},
        {"target": "no transition's lead time lost to the unknown answer", "value": len(unknown["lead_lost"]),
         "passed": not unknown["lead_lost"]},
    ])  # fmt: skip


def _unknown_md(unknown: dict[str, Any] | None) -> list[str]:
    if not unknown:
        return []
    L = ["", f"## The unknown answer (obstacle scenes, seeds from {unknown['seed']})", "",
         "Each scene: a level walk towards the obstacle, under the randomised conditions, ending 0.3-0.5 m "
         f"short of it. Scored frames: >= {unknown['blocked_share']:.0%} of the window beyond the obstacle's "
         "near face; entering: less than that but more than none; past: the window starts beyond the face "
         "(on a curb's top: level ground in view, not scored).", "",
         "| scene | scenes | scored frames | unknown | entering frames | unknown while entering | past | why | "
         "answered |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in unknown["scenes"]:
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(r["reasons"].items()))
        answers = ", ".join(f"{k} {v}" for k, v in sorted(r["answers"].items(), key=lambda kv: -kv[1]))
        L.append(f"| {r['kind']} | {r['scenes']} | {r['frames']} | {_pct(r['unknown'])} | {r['entering_frames']} | "
                 f"{_pct(r['entering_unknown'])} | {r.get('past_frames', 0)} | {reasons} | {answers} |")
    pure = unknown["pure"]
    L += ["", f"Pure frames of the walks answered unknown: {pure['unknown']} of {pure['pure_frames']} "
              f"({_pct(pure['share'])}). Transitions whose published lead is shorter than the filter's: "
              f"{len(unknown['lead_lost'])}."]  # fmt: skip
    for lost in unknown["lead_lost"]:
        L.append(f"- {lost['sequence']} {lost['deadline_s']:.2f} s {lost['from_class']} -> {lost['to_class']}: "
                 f"{_num(lost['lead_s'])} s -> {_num(lost['published_lead_s'])} s")
    return L


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.2f} %"


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "n/a" if v is None else format(v, fmt)


def _confusion_md(m: list[list[int]]) -> list[str]:
    lines = ["| true \\ predicted | " + " | ".join(CLASS_NAMES) + " |", "|---" * (len(CLASS_NAMES) + 1) + "|"]
    for name, row in zip(CLASS_NAMES, m, strict=True):
        lines.append(f"| {name} | " + " | ".join(str(v) for v in row) + " |")
    return lines


def _randomised_md(randomised: dict[str, Any] | None) -> list[str]:
    if not randomised:
        return []
    names = list(randomised["overall"])
    L = ["", f"## Randomised conditions ({randomised['walks']} walks)", "",
         "Walks drawn from `simulation/conditions.py`: mean camera pitch 32-48 deg, camera height 0.42-0.56 m, "
         "0.8-1.3 m/s, 15 or 25 fps, 1-2 % range noise, 3-10 % dropouts, the mount off by up to 3 deg in pitch "
         "and roll (the config's mount uncalibrated), and static walks starting on every terrain. Pure frames, "
         "per family; lowest class in brackets.", "",
         "| family | value | frames | " + " | ".join(names) + " |", "|---|---|---|" + "---|" * len(names)]  # fmt: skip

    def cell(row: dict[str, Any]) -> str:
        lowest = row["lowest_class"]
        return f"{_pct(row['accuracy'])} ({lowest[0]} {_pct(lowest[1])})" if lowest else "n/a"

    overall = randomised["overall"]
    L.append(f"| all | | {overall[names[0]]['pure_frames']} | " + " | ".join(cell(overall[n]) for n in names) + " |")
    calibrated = randomised.get("calibrated")
    if calibrated:
        L.append(f"| all, mount calibrated (`efrs calibrate` on a standing start) | | "
                 f"{calibrated[names[0]]['pure_frames']} | " + " | ".join(cell(calibrated[n]) for n in names) + " |")  # fmt: skip
    for family, values in randomised["by_family"].items():
        for value, rows in values.items():
            L.append(f"| {family} | {value} | {rows[names[0]]['pure_frames']} | "
                     + " | ".join(cell(rows[n]) for n in names) + " |")  # fmt: skip
    return [*L, ""]


def _countdown_md(countdown: dict[str, Any] | None) -> list[str]:
    if not countdown:
        return []
    L = ["", "## Distance and time to the next terrain change (issue 14)", "",
         "Per frame, `transition_distance_m` and `time_to_transition_s` against the simulator's truth: the "
         "next class change along the walk and when the camera passes it. Distance scored while the change is "
         "0.3-1.5 m ahead, time from 1.5 s to 0.3 s out, both on frames whose change lies within the view's "
         "reach (the farthest slab point of the last second: a knee camera's view swings with the gait). "
         "Given: the share of those frames with a value (a time waits for the speed to settle). Silent: pure "
         "frames with no change within reach that report no distance. Within 1 / 2 sd: the shares of errors "
         "no larger than once and twice their own published sd (a calibrated sd gives about 68 % / 95 %).", "",
         "| set | distance given | distance error median / p90 (m) | within 1 / 2 sd | class right | time given | "
         "time error median / p90 (s) | within 1 / 2 sd | time bias (s) | silent |",
         "|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for name, m in countdown["sets"].items():
        d, t = m["distance"], m["time"]
        L.append(f"| {name} ({m['sequences']} walks) | {_pct(d['given'])} ({d['count']}/{d['frames']}) | "
                 f"{_num(d['median'], '.3f')} / {_num(d['p90'], '.3f')} | {_pct(d['within_1sd'])} / "
                 f"{_pct(d['within_2sd'])} | {_pct(d['class_right'])} | "
                 f"{_pct(t['given'])} ({t['count']}/{t['frames']}) | {_num(t['median'], '.3f')} / "
                 f"{_num(t['p90'], '.3f')} | {_pct(t['within_1sd'])} / {_pct(t['within_2sd'])} | "
                 f"{_num(t['bias'], '+.3f')} | {_pct(m['silent']['share'])} "
                 f"({m['silent']['frames']}) |")  # fmt: skip
    for name, m in countdown["sets"].items():
        L += ["", f"By the class beyond the change ({name}):", "",
              "| change | frames | distance given | distance median / p90 (m) | time median / p90 (s) | "
              "time bias (s) |", "|---|---|---|---|---|---|"]  # fmt: skip
        for kind, row in m["by_change"].items():
            L.append(f"| {kind} | {row['frames']} | {_pct(row['distance_given'])} | "
                     f"{_num(row['distance']['median'], '.3f')} / {_num(row['distance']['p90'], '.3f')} | "
                     f"{_num(row['time']['median'], '.3f')} / {_num(row['time']['p90'], '.3f')} | "
                     f"{_num(row['time']['bias'], '+.3f')} |")  # fmt: skip
    if countdown.get("figure"):
        L += ["", f"Predicted and true time to the change over {len(countdown['figure_walks'])} walks (cf. the "
              "paper's Fig. 13; shaded: +-1 sd):", "", f"![countdown]({countdown['figure']})"]
    return [*L, ""]


def _realistic_md(realistic: dict[str, Any] | None) -> list[str]:
    if not realistic:
        return []
    seeds, tuning = realistic["seeds"], realistic["tuning_seeds"]
    L = ["### Decision filters on the realistic classifier model", "",
         "The walks' true classes scored by `evaluation/classifier_model.py`: a classifier with the error "
         "statistics of real pico flexx CNN sequences (bursty, often confident errors, more of them near "
         f"changes). Report seeds {seeds[0]}-{seeds[1]}; filter parameters may only be tuned on seeds "
         f"{tuning[0]}-{tuning[1]}.", "",
         "| model | filter | online | acc. pure | lowest class | added delay (fr) | spurious / min |",
         "|---|---|---|---|---|---|---|"]  # fmt: skip
    offline_lines, tried = [], 0
    for environment, part in realistic["environments"].items():
        for r in part["filters"]:
            lowest = r["lowest_class"]
            L.append(f"| {environment} | {r['filter']} | {'yes' if r['online'] else 'no'} | "
                     f"{_pct(r['accuracy_pure'])} | {f'{lowest[0]} {_pct(lowest[1])}' if lowest else 'n/a'} | "
                     f"{_num(r['added_delay_frames'])} | {_num(r['spurious_per_min'])} |")  # fmt: skip
        offline = part.get("best_offline") or {}
        if offline.get("lowest_class"):
            name, best, tried = *offline["lowest_class"], offline["tried"]
            offline_lines.append(f"{environment}: `{offline['filter']}`, {_pct(offline['accuracy_pure'])}, lowest "
                                 f"{name} {_pct(best)}")  # fmt: skip
    if offline_lines:
        L += ["", f"The best hand-built offline filter on this model: of {tried} that see the whole walk (the "
              "HMM forward-backward smoothed over a grid of switch probabilities and burst starts, centred "
              "medians of 7-21 frames), the one whose lowest class is highest, picked on these very seeds: "
              + "; ".join(offline_lines) + ". This is no ceiling for the no-class-below-98 % target: a small "
              "GRU trained on the model's scores for other walks and seeds, seeing only each frame's top class "
              "and its probability, does better, even online (`training/filter_bound.py`, the model card)."]
    return [*L, ""]


def _by_kind_md(walks: dict[str, Any]) -> list[str]:
    kinds = walks.get("lead_by_kind") or {}
    if not kinds:
        return []
    L = ["", f"Per kind of transition ({walks['online_filter']}; medians, s):", "",
         "| transition | n | missed | first sight before deadline | lead | min lead | sight to switch |",
         "|---|---|---|---|---|---|---|"]  # fmt: skip
    for kind, r in kinds.items():
        L.append(f"| {kind} | {r['transitions']} | {r['missed']} | {_num(r['first_sight_median_s'])} | "
                 f"{_num(r['lead_median_s'])} | {_num(r['lead_min_s'])} | {_num(r['sight_to_switch_median_s'])} |")
    return L


def _failing_md(walks: dict[str, Any]) -> list[str]:
    failing = walks.get("failing_transitions") or []
    L = [*_by_kind_md(walks), "", f"### Transitions that fail the lead target ({walks['online_filter']})", ""]
    if not failing:
        return [*L, f"None: every transition switched >= {TARGET_LEAD_S} s before its deadline."]
    L += [f"Missed, or switched less than {TARGET_LEAD_S} s before the deadline. First sight says why: a new class "
          f"in view less than {M.ELIGIBLE_SIGHT_S} s before the deadline leaves no room to switch in time and does "
          "not count against the lead target (it still must be detected).", "",
          "| walk | deadline (s) | from -> to | first sight (s before deadline) | lead (s) | sight to switch (s) | "
          "counts | why |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for f in failing:
        L.append(f"| {f['sequence']} | {f['deadline_s']:.2f} | {f['from_class']} -> {f['to_class']} | "
                 f"{_num(f['first_sight_s'])} | {'missed' if f['lead_s'] is None else _num(f['lead_s'])} | "
                 f"{_num(f['sight_to_switch_s'])} | {'yes' if f['counts'] else 'no'} | {f['reason']} |")  # fmt: skip
    return L


def write_markdown(summary: dict[str, Any], path: Path) -> Path:
    L = ["# EFRS CNN evaluation", "", f"Model: `{summary['model']}` (sha256 `{summary['model_sha256'][:16]}...`)", ""]
    L += ["## Targets", "", "| target | value | passed |", "|---|---|---|"]
    for t in summary["targets"]:
        value = t["value"]
        value = _pct(value) if isinstance(value, float) else value
        L.append(f"| {t['target']} | {value} | {'yes' if t['passed'] else '**no**'} |")
    paper = summary.get("paper_db")
    if paper:
        L += ["", f"## Paper database, validation split ({paper['images']} images, t split 60/40)", "",
              f"Accuracy: **{_pct(paper['accuracy'])}** (paper: 100 %).", "", *_confusion_md(paper["confusion"]), "",
              "![confusion](confusion_paper_db.png)", "", "Feature errors, true class given (paper section V.B: max "
              "slope 0.57 / 0.71 %, width 0 %, height 1.45 %):", "", "| feature | max % | median % | p90 % | n | failures |",
              "|---|---|---|---|---|---|"]  # fmt: skip
        for key, row in paper["features"].items():
            L.append(f"| {key} | {row['max_pct']:.3f} | {row['median_pct']:.3f} | {row['p90_pct']:.3f} | "
                     f"{row['count']} | {row['failures']} |")  # fmt: skip
    L += _randomised_md(summary.get("randomised"))
    L += _countdown_md(summary.get("countdown"))
    L += _unknown_md(summary.get("unknown"))
    walks = summary.get("walks")
    if walks:
        n = len(walks["sequences"])
        L += ["", f"## Walks ({n} sequences, {walks['valid_frames']} valid frames, {walks['pure_frames']} pure)", "",
              "| | raw CNN | filtered (" + walks["online_filter"] + ") |", "|---|---|---|",
              f"| accuracy, pure frames | {_pct(walks['accuracy_pure_raw'])} | {_pct(walks['accuracy_pure_filtered'])} |",
              f"| accuracy, all frames | {_pct(walks['accuracy_all_raw'])} | {_pct(walks['accuracy_all_filtered'])} |"]
        for name in CLASS_NAMES:
            L.append(f"| {name} (pure) | {_pct(walks['per_class_accuracy_raw'][name])} | "
                     f"{_pct(walks['per_class_accuracy_filtered'][name])} |")
        L += ["", "Confusion, pure frames, filtered:", "", *_confusion_md(walks["confusion_filtered"]), "",
              "![raw](confusion_walks_raw.png) ![filtered](confusion_walks_filtered.png)", "",
              "### Decision filters", "",
              "Switch delay: frames from the true class change to the first of 5 consecutive frames of the new "
              "class; added delay: the same minus the raw argmax's. Lead time (paper Fig. 13, Sec. V): from the "
              "first filtered output of the new class that holds until the deadline to the deadline, the gait "
              "event by which the prosthesis must have switched (toe-off of the swing onto stairs or a ramp, heel "
              "contact on level ground after them; `simulation/gait_events.py`). Eligible: the new class in view "
              f">= {M.ELIGIBLE_SIGHT_S} s before the deadline. Sight to switch: from first sight of the new class "
              "to that switch.", "",
              "| filter | online | acc. pure | acc. all | switch delay (fr) | added delay (fr) | detected | "
              "lead >= 0.6 s (eligible) | min lead (s) | median lead (s) | sight to switch p95 (s) | spurious |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in walks["filters"]:
            L.append(f"| {r['filter']} | {'yes' if r['online'] else 'no'} | {_pct(r['accuracy_pure'])} | "
                     f"{_pct(r['accuracy_all'])} | {_num(r['switch_delay_frames'])} | {_num(r['added_delay_frames'])} | "
                     f"{r['detected']}/{r['transitions']} | {r['eligible_at_target']}/{r['eligible']} | "
                     f"{_num(r['min_lead_s'])} | {_num(r['median_lead_s'])} | {_num(r['sight_to_switch_p95_s'])} | "
                     f"{r['spurious_switches']} |")  # fmt: skip
        forced = walks.get("pure_frames_forced_by_lead")
        if forced is not None and walks["pure_frames"]:
            L += ["", f"Pure frames that any output holding every new class for the last 0.6 s before its "
                      f"transition must get wrong (they show another class): {forced} of {walks['pure_frames']} "
                      f"({_pct(forced / walks['pure_frames'])}). The last row feeds the HMM the training labels "
                      f"as if the CNN were sure of them: what the filter makes of a perfect classifier."]
        L += _lead_bound_lines(walks.get("lead_bounds") or [])
        L += ["", "![filters](filter_comparison.png)", "", "### Feature errors (layout of the paper's Tables III / IV)", "",
              "Mean percent error over pure frames of the class that the online filter classified right; "
              "the true value (mean over those frames) in brackets.", ""]  # fmt: skip
        header = "| feature | " + " | ".join(f"W{i}" for i in range(n)) + " |"
        L += [header, "|---" * (n + 1) + "|"]
        for key, *_ in M.FEATURES:
            cells = []
            for s in walks["sequences"]:
                row = s["features"][key]
                cells.append("" if row["mean_pct"] is None else f"{row['mean_pct']:.1f} % ({row['truth']:.3g})")
            L.append(f"| {key} | " + " | ".join(cells) + " |")
        L += ["", "Sequences: " + "; ".join(f"W{i} = {s['name']} ({s['environment']}, {s['fps']:g} fps)"
                                          for i, s in enumerate(walks["sequences"])), ""]  # fmt: skip
        L += _realistic_md(summary.get("realistic"))
        L += ["### Timelines (cf. Fig. 13)", ""] + [f"![{t}]({t})" for t in walks["timelines"]]
        lead_rows = walks["filter_details"][walks["online_filter"]]["lead_times"] if walks["online_filter"] in \
            walks["filter_details"] else []  # fmt: skip
        L += _failing_md(walks)
        L += ["", f"### Lead time per transition ({walks['online_filter']})", "",
              "First sight: how long before the deadline the new class first covered >= 10 % of the "
              "window's points in view (simulator truth), the most any classifier of these windows could reach.",
              "", "| sequence | deadline (s) | event | from | to | first sight (s before) | lead (s) | "
              "sight to switch (s) |", "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for lead in lead_rows:
            L.append(f"| {lead['sequence']} | {lead['deadline_s']:.2f} | {lead['deadline_event']} | "
                     f"{lead['from_class']} | {lead['to_class']} | {_num(lead['first_sight_s'])} | "
                     f"{_num(lead['lead_s']) if lead['lead_s'] is not None else 'missed'} | "
                     f"{_num(lead['sight_to_switch_s'])} |")  # fmt: skip
    path.write_text("\n".join(L) + "\n")
    return path


def evaluate(config: PipelineConfig, out: Path, options: EvaluationOptions) -> dict[str, Any]:
    if options.walks or options.randomised_walks or options.scenes_per_kind:
        check_truth_window(config.geometry.window_m)
    out.mkdir(parents=True, exist_ok=True)
    classifier = load_classifier(config)
    summary: dict[str, Any] = {"model": str(classifier.model_path.name), "model_sha256": classifier.metadata["sha256"],
                               "filter_config": config.filter.model_dump()}  # fmt: skip
    if options.paper:
        summary["paper_db"] = _paper_db(classifier, config, out)
    sequences = _sequences(config, options) if options.inputs or options.walks else []
    if sequences:
        summary["walks"] = _walk_section(sequences, config, out, options)
        summary["realistic"] = compare_on_model(sequences, build_hmm(config.filter))
        save_sequences(sequences, out / "sequences.npz")
    randomised: list[LabelledSequence] = []
    calibrated: list[LabelledSequence] = []
    if options.randomised_walks:
        jobs = randomised_jobs(options.randomised_walks, options.randomised_seed, options.walk_duration_s, config)
        results = run_jobs(jobs, options.workers)
        randomised, calibrated = [r[0] for r in results], [r[1] for r in results]
        summary["randomised"] = compare_by_family(results, build_hmm(config.filter))
    countdown = {name: m for name, seqs in (("walks", sequences), ("randomised", randomised),
                                            ("randomised, mount calibrated", calibrated))
                 if (m := countdown_metrics(seqs)) is not None}  # fmt: skip
    if countdown:
        shown = with_changes(randomised or sequences, options.timelines + 2)
        if shown:
            plot_countdown(shown, out / "countdown.png")
        summary["countdown"] = {"sets": countdown, "figure": "countdown.png" if shown else None,
                                "figure_walks": [s.name for s in shown]}  # fmt: skip
    stairs = {name: f for name, seqs in (("walks", sequences), ("randomised", randomised))
              if (f := stair_features(seqs)) is not None}  # fmt: skip
    if stairs:
        summary["stair_features"] = stairs
    if options.scenes_per_kind:
        scenes = run_scenes(scene_jobs(options.scenes_per_kind, options.scene_seed, config), options.workers)
        summary["unknown"] = unknown_section(scenes, sequences + randomised, options.scene_seed)
    summary["targets"] = _targets(summary)
    summary = _rounded(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json_default) + "\n")
    write_markdown(summary, out / "report.md")
    return summary


def _rounded(value: Any, digits: int = 6) -> Any:
    """Floats to `digits` significant digits, through dicts and lists: nothing in the report is
    measured better, and 0.24942576429255325 reads worse than 0.249426."""
    if isinstance(value, float | np.floating):
        return float(f"{float(value):.{digits}g}")
    if isinstance(value, dict):
        return {k: _rounded(v, digits) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_rounded(v, digits) for v in value]
    return value


def _json_default(value: Any) -> Any:
    if isinstance(value, np.integer | np.floating):
        return value.item()
    if isinstance(value, Terrain):
        return value.label
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")
