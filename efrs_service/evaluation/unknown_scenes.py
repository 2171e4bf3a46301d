"""`efrs evaluate --scenes N`: how often the pipeline answers `unknown` where it should (walls,
doors, boxes, legs, curbs: `simulation/scenes.py`) and where it should not (pure frames of the
walks), and whether it ever costs a transition its lead time."""

from __future__ import annotations

import multiprocessing
from collections import Counter
from typing import Any

import numpy as np
from tqdm import tqdm

from efrs_service.config import PipelineConfig
from efrs_service.evaluation import metrics as M
from efrs_service.evaluation.sequences import LabelledSequence

TARGET_SCENE_UNKNOWN = 0.90
TARGET_PURE_UNKNOWN = 0.005


def scene_jobs(per_kind: int, seed: int, config: PipelineConfig) -> list[tuple]:
    from efrs_service.simulation.scenes import SCENE_KINDS

    return [(kind, seed + i * len(SCENE_KINDS) + k, config) for i in range(per_kind)
            for k, kind in enumerate(SCENE_KINDS)]  # fmt: skip


def run_scene(job: tuple) -> dict[str, Any]:
    """One scene walked through the pipeline under randomised conditions (picklable for a pool)."""
    from efrs_service.offline.inputs import merge_by_host_time
    from efrs_service.perception.pipeline import Pipeline
    from efrs_service.perception.step import paired_frames
    from efrs_service.sensing.sync import Synchroniser
    from efrs_service.simulation.conditions import sample_conditions
    from efrs_service.simulation.scenes import ScenePlan, blocked_share, draw_scene

    kind, seed, config = job
    conditions = sample_conditions(np.random.default_rng([seed, 12]))
    scene = draw_scene(kind, np.random.default_rng([seed, 77]))
    plan = ScenePlan(scene, seed, fps=float(conditions.fps or 25.0), conditions=conditions,
                     mount=np.asarray(config.mount.camera_to_imu, dtype=float))  # fmt: skip
    steps = list(plan.steps())
    truths = {s.frame.sequence: s.truth for s in steps}
    pipeline = Pipeline(config)
    rows = []
    pairs = paired_frames(merge_by_host_time([s.frame for s in steps], [i for s in steps for i in s.imu]),
                          Synchroniser(config.sync))  # fmt: skip
    for frame, imu in pairs:
        estimate = pipeline.process(frame, imu)
        if estimate.valid:
            rows.append((blocked_share(truths[frame.sequence], scene.face_s), estimate.unknown_reason,
                         estimate.filtered_class))  # fmt: skip
    return {"kind": kind, "seed": seed, "description": scene.description, "rows": rows}


def run_scenes(jobs: list[tuple], workers: int) -> list[dict[str, Any]]:
    if workers <= 1 or len(jobs) <= 1:
        return [run_scene(j) for j in tqdm(jobs, desc="scenes", unit="scene", leave=False)]
    with multiprocessing.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
        return list(tqdm(pool.imap(run_scene, jobs), total=len(jobs), desc="scenes", unit="scene", leave=False))


def scene_table(results: list[dict[str, Any]], blocked: float) -> list[dict[str, Any]]:
    """Per scene kind: frames with >= `blocked` of the window beyond the obstacle, the share of
    them answered unknown and why; frames the obstacle is only entering; frames whose window
    starts past it (a curb's top, level ground: not scored)."""
    out = []
    for kind in sorted({r["kind"] for r in results}, key=[r["kind"] for r in results].index):
        rows = [row for r in results if r["kind"] == kind for row in r["rows"]]
        scored = [row for row in rows if row[0] is not None and row[0] >= blocked]
        entering = [row for row in rows if row[0] is not None and 0.0 < row[0] < blocked]
        past = sum(1 for row in rows if row[0] is None)
        answered = Counter(row[2] if row[1] is None else "unknown" for row in scored)
        out.append({"kind": kind, "scenes": sum(1 for r in results if r["kind"] == kind), "frames": len(scored),
                    "unknown": _share(answered["unknown"], len(scored)),
                    "entering_frames": len(entering),
                    "entering_unknown": _share(sum(1 for row in entering if row[1] is not None), len(entering)),
                    "past_frames": past,
                    "reasons": dict(Counter(str(row[1]) for row in scored if row[1] is not None)),
                    "answers": dict(answered)})  # fmt: skip
    return out


def _share(count: int, total: int) -> float | None:
    return count / total if total else None


def pure_unknown(sequences: list[LabelledSequence]) -> dict[str, Any]:
    """How many pure frames (the window one class) were answered unknown."""
    with_flags = [s for s in sequences if s.unknown is not None and len(s.unknown) == len(s.t_s)]
    pure = sum(int(s.pure.sum()) for s in with_flags)
    unknown = sum(int((s.unknown & s.pure).sum()) for s in with_flags)
    return {"pure_frames": pure, "unknown": unknown, "share": _share(unknown, pure)}


def lead_lost(sequences: list[LabelledSequence]) -> list[dict[str, Any]]:
    """Transitions whose lead, measured on the published mode, is shorter than the filter's own."""
    out = []
    for seq in sequences:
        for own, published in zip(M.lead_times(seq, seq.online), M.lead_times(seq, seq.published), strict=True):
            if (published.lead_s or 0.0) + 1e-9 < (own.lead_s or 0.0):
                out.append({"sequence": seq.name, "deadline_s": own.deadline_s,
                            "from_class": own.from_class, "to_class": own.to_class, "lead_s": own.lead_s,
                            "published_lead_s": published.lead_s})  # fmt: skip
    return out


def unknown_section(results: list[dict[str, Any]], sequences: list[LabelledSequence],
                    seed: int) -> dict[str, Any]:  # fmt: skip
    from efrs_service.simulation.scenes import BLOCKED_SHARE

    table = scene_table(results, BLOCKED_SHARE)
    scored = sum(r["frames"] for r in table)
    unknown = sum(r["answers"].get("unknown", 0) for r in table)
    return {"seed": seed, "blocked_share": BLOCKED_SHARE, "scenes": table, "frames": scored,
            "unknown": _share(unknown, scored), "pure": pure_unknown(sequences), "lead_lost": lead_lost(sequences)}
