"""Learned decoders of classifier score sequences: what a filter could make of the realistic
classifier model, beyond the filters we write by hand.

The report's best offline filter on that model (the HMM smoothed, wide centred medians) falls
short of no-class-below-98 %. That is no bound: it only says what those designs read in the
scores. A small GRU trained on the model's own score sequences, for other walks and other seeds,
reads whatever the model leaves there. Its inputs are only the top class and its probability
per frame (what issue 12's table describes), not the runner-up, whose identity the model draws
by a rule of its own. Causal, it sees what an online filter sees; bidirectional, the whole walk.

Offline only (torch): `python -m efrs_service.training.filter_bound TRAIN.npz REPORT.npz`, with
sequences as `efrs evaluate` saves them (`sequences.npz`). It trains on TRAIN's true classes with
score draws from seed 1000 on, picks per-class offsets for the lowest class on TRAIN with the
model's tuning seeds, and reports on REPORT's walks with its report seeds. Nothing here is
published by the service; the figures are in the model card.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from efrs_service.config import load_config
from efrs_service.evaluation import metrics as M
from efrs_service.evaluation.classifier_model import REAL, realistic_probabilities
from efrs_service.evaluation.realistic import REPORT_SEEDS, TUNING_SEEDS, scored_as_real
from efrs_service.evaluation.sequences import LabelledSequence, load_sequences
from efrs_service.perception.classes import NUM_CLASSES
from efrs_service.perception.filters import HmmForwardFilter, centred_median, run_filter
from efrs_service.perception.pipeline import build_hmm

FEATURES = NUM_CLASSES + 1
# Score draws for training start here, well clear of the realistic model's tuning and report seeds.
TRAINING_SEED_BASE = 1000


@dataclasses.dataclass(frozen=True)
class BoundOptions:
    environment: str = "indoor"
    causal: bool = True
    lag_frames: int = 0  # causal only: each frame decided once this many later frames are in
    steps: int = 1500
    hidden: int = 64
    chunk_frames: int = 300
    batch: int = 32
    redraw_every: int = 20  # steps between fresh score draws for every training walk
    impure_weight: float = 0.3  # frames whose window shows two classes count less: the targets skip them
    seed: int = 0
    threads: int = 2


def features(probabilities: np.ndarray) -> np.ndarray:
    """(N, 6): the top class one-hot and its probability."""
    p = np.asarray(probabilities, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != NUM_CLASSES or not np.isfinite(p).all():
        raise ValueError(f"expected (N, {NUM_CLASSES}) finite class probabilities, got shape {p.shape}")
    top = p.argmax(axis=1)
    return np.column_stack([np.eye(NUM_CLASSES)[top], p[np.arange(len(p)), top]]).astype(np.float32)


class Decoder(nn.Module):
    def __init__(self, hidden: int, causal: bool, lag_frames: int = 0) -> None:
        super().__init__()
        if lag_frames < 0 or (lag_frames and not causal):
            raise ValueError(f"lag_frames must be >= 0, and only for a causal decoder, got {lag_frames}")
        self.causal, self.lag_frames = causal, lag_frames
        self.gru = nn.GRU(FEATURES, hidden, num_layers=2, batch_first=True, bidirectional=not causal)
        self.head = nn.Linear(hidden * (1 if causal else 2), NUM_CLASSES)

    @property
    def name(self) -> str:
        if not self.causal:
            return "decoder_bidirectional"
        return f"decoder_lag_{self.lag_frames}" if self.lag_frames else "decoder_causal"

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, 5) logits for (B, N, 6) features; with a lag, frame t's from the state after t + lag
        (the last frame repeated past the end)."""
        if self.lag_frames:
            x = torch.cat([x, x[:, -1:].expand(-1, self.lag_frames, -1)], dim=1)
        return self.head(self.gru(x)[0])[:, self.lag_frames:]


def train_decoder(truth: Sequence[LabelledSequence], options: BoundOptions) -> tuple[Decoder, list[float]]:
    """A decoder trained on the realistic model's scores for `truth`'s classes; and its loss per step."""
    if options.environment not in REAL:
        raise ValueError(f"environment must be one of {sorted(REAL)}, got {options.environment!r}")
    walks = [s for s in truth if len(s.label) > options.chunk_frames + options.lag_frames]
    if not walks:
        raise ValueError(f"no training walk is longer than {options.chunk_frames + options.lag_frames} frames")
    torch.manual_seed(options.seed)
    torch.set_num_threads(options.threads)
    rng = np.random.default_rng(options.seed)
    decoder = Decoder(options.hidden, options.causal, options.lag_frames)
    span = options.chunk_frames + options.lag_frames  # a lagged frame's later inputs are real ones
    optimiser = torch.optim.Adam(decoder.parameters(), lr=2e-3)
    losses: list[float] = []
    drawn: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for step in range(options.steps):
        if step % options.redraw_every == 0:
            scores = np.random.default_rng(TRAINING_SEED_BASE + options.seed * 100_000 + step)
            drawn = [(features(realistic_probabilities(s.label, options.environment, scores)), s.label,
                      np.where(s.pure, 1.0, options.impure_weight)) for s in walks]  # fmt: skip
        if step == int(0.8 * options.steps):
            for group in optimiser.param_groups:
                group["lr"] = 5e-4
        xs, ys, ws = [], [], []
        for k in rng.integers(len(drawn), size=options.batch):
            x, y, w = drawn[k]
            i = int(rng.integers(0, len(y) - span + 1))
            xs.append(x[i:i + span])
            ys.append(y[i:i + options.chunk_frames])
            ws.append(w[i:i + options.chunk_frames])
        logits = decoder(torch.from_numpy(np.stack(xs)))[:, :options.chunk_frames]
        loss = nn.functional.cross_entropy(logits.reshape(-1, NUM_CLASSES), torch.from_numpy(np.stack(ys)).reshape(-1),
                                           reduction="none")  # fmt: skip
        loss = (loss * torch.from_numpy(np.stack(ws)).float().reshape(-1)).mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
    return decoder, losses


def log_posteriors(decoder: Decoder, probabilities: np.ndarray) -> np.ndarray:
    """(N, 5) the decoder's log posterior per frame for one sequence of scores."""
    with torch.no_grad():
        logits = decoder(torch.from_numpy(features(probabilities))[None])[0]
    return torch.log_softmax(logits, dim=1).numpy().astype(np.float64)


def decode(decoder: Decoder, probabilities: np.ndarray, bias: np.ndarray | None = None) -> np.ndarray:
    """(N,) classes for one sequence of scores: the most probable, after adding `bias` (5,) to the
    log posteriors (None: none)."""
    scores = log_posteriors(decoder, probabilities)
    return (scores if bias is None else scores + bias).argmax(axis=1).astype(np.int64)


def tune_bias(decoder: Decoder, truth: Sequence[LabelledSequence], environment: str,
              seeds: range = TUNING_SEEDS) -> np.ndarray:  # fmt: skip
    """Per-class offsets to the log posteriors that raise the lowest class's pure-frame accuracy
    on `truth` scored with `seeds` (coordinate search): the decision for no-class-below, where the
    plain argmax maximises the average."""
    scored = [s for seed in seeds for s in scored_as_real(list(truth), environment, seed)]
    posteriors = [(s, log_posteriors(decoder, s.probabilities)) for s in scored]

    def lowest(bias: np.ndarray) -> float:
        accuracy = M.pure_accuracy([(s, (lp + bias).argmax(axis=1)) for s, lp in posteriors])["lowest_class"]
        return accuracy[1] if accuracy else 0.0

    bias = np.zeros(NUM_CLASSES)
    best = lowest(bias)
    for _ in range(3):
        for c, step in itertools.product(range(NUM_CLASSES), (-1.0, -0.5, -0.25, -0.1, 0.1, 0.25, 0.5, 1.0)):
            trial = bias.copy()
            trial[c] += step
            value = lowest(trial)
            if value > best:
                best, bias = value, trial
    return bias


def measure(decoder: Decoder, sequences: Sequence[LabelledSequence], environment: str,
            seeds: range = REPORT_SEEDS, hmm: HmmForwardFilter | None = None,
            bias: np.ndarray | None = None) -> dict[str, Any]:  # fmt: skip
    """Raw, centred median 7, `hmm` (if given) and the decoder (its argmax, and with `bias` if
    given) on `sequences` scored by the model with `seeds`: pure-frame accuracy, lowest class and
    spurious switches."""
    scored = [s for seed in seeds for s in scored_as_real(list(sequences), environment, seed)]
    outputs = {"raw": [s.raw for s in scored], "median_centred_7": [centred_median(s.raw.tolist(), 7) for s in scored]}
    if hmm is not None:
        outputs[hmm.name] = [run_filter(hmm, s.probabilities, s.window_far_m, s.camera_pitch_deg, s.countdown)
                             for s in scored]  # fmt: skip
    outputs[decoder.name] = [decode(decoder, s.probabilities) for s in scored]
    if bias is not None:
        outputs[f"{decoder.name}_biased"] = [decode(decoder, s.probabilities, bias) for s in scored]
    # A lagged decoder's output for frame t is only out after frame t + lag: that delay is real too.
    late = {decoder.name: decoder.lag_frames, f"{decoder.name}_biased": decoder.lag_frames}
    out: dict[str, Any] = {"environment": environment, "seeds": [seeds.start, seeds.stop - 1], "filters": {},
                           "bias": None if bias is None else [round(float(b), 3) for b in bias]}  # fmt: skip
    raw_switch = [dict(M.switch_frames(s, o)) for s, o in zip(scored, outputs["raw"], strict=True)]
    for name, outs in outputs.items():
        rows = list(zip(scored, outs, strict=True))
        accuracy = M.pure_accuracy(rows)
        # As the report's: frames from the raw output's switch to the filter's, per true change.
        added = [j - raw[k] + late.get(name, 0) for (s, o), raw in zip(rows, raw_switch, strict=True)
                 for k, j in M.switch_frames(s, o) if j is not None and raw.get(k) is not None]  # fmt: skip
        out["filters"][name] = {"accuracy_pure": accuracy["accuracy"], "lowest_class": accuracy["lowest_class"],
                                "added_delay_frames": float(np.mean(added)) if added else None,
                                "spurious": sum(len(M.spurious_switches(s, o)) for s, o in rows)}  # fmt: skip
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m efrs_service.training.filter_bound", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("train", type=Path, help="sequences.npz whose true classes train the decoder")
    parser.add_argument("report", type=Path, help="sequences.npz to measure it on (other walks)")
    parser.add_argument("--environment", choices=sorted(REAL), default="indoor")
    parser.add_argument("--bidirectional", action="store_true", help="see the whole walk (offline), not only the past")
    parser.add_argument("--lag-frames", type=int, default=0, help="causal: decide each frame this many frames late")
    parser.add_argument("--steps", type=int, default=BoundOptions.steps)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=BoundOptions.threads, help="torch threads")
    parser.add_argument("--save", type=Path, default=None, help="also write the trained decoder and its offsets here (.pt)")
    parser.add_argument("--config", type=Path, default=Path("config.yaml"), help="whose HMM to compare with")
    args = parser.parse_args(argv)
    for path in (args.train, args.report, args.config):
        if not path.is_file():
            parser.error(f"no such file: {path}")
    if args.steps < 1 or args.threads < 1:
        parser.error(f"--steps and --threads must be at least 1, got {args.steps}, {args.threads}")
    if args.lag_frames < 0 or (args.lag_frames and args.bidirectional):
        parser.error(f"--lag-frames must be >= 0 and only without --bidirectional, got {args.lag_frames}")
    options = BoundOptions(environment=args.environment, causal=not args.bidirectional, lag_frames=args.lag_frames,
                           steps=args.steps, seed=args.seed, threads=args.threads)  # fmt: skip
    hmm = build_hmm(load_config(args.config).pipeline.filter)
    truth = load_sequences(args.train)
    decoder, _ = train_decoder(truth, options)
    bias = tune_bias(decoder, truth, args.environment)
    if args.save is not None:
        torch.save({"options": dataclasses.asdict(options), "state": decoder.state_dict(), "bias": bias.tolist()},
                   args.save)  # fmt: skip
    print(json.dumps(measure(decoder, load_sequences(args.report), args.environment, hmm=hmm, bias=bias), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
