"""Figures: confusion matrices, the Fig. 13 timeline, accuracy against delay per filter."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from efrs_service.evaluation.metrics import LABELS, TRUTH, LeadTime
from efrs_service.evaluation.sequences import LabelledSequence
from efrs_service.perception.classes import CLASS_NAMES

# Short names: these sit among the filters' labels.
REFERENCES = {TRUTH: "truth", LABELS: "training labels + hmm"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_confusion(m: np.ndarray, title: str, path: Path) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.6, 4.8))
    totals = m.sum(axis=1, keepdims=True)
    share = np.divide(m, totals, out=np.zeros(m.shape, float), where=totals > 0)
    ax.imshow(share, cmap="Blues", vmin=0, vmax=1)
    for i in range(m.shape[0]):
        for j in range(m.shape[1]):
            if m[i, j]:
                ax.text(j, i, f"{m[i, j]}\n{100 * share[i, j]:.1f}%", ha="center", va="center", fontsize=7,
                        color="white" if share[i, j] > 0.5 else "black")  # fmt: skip
    labels = [n.replace("_", "\n") for n in CLASS_NAMES]
    ax.set_xticks(range(len(labels)), labels, fontsize=7)
    ax.set_yticks(range(len(labels)), labels, fontsize=7)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_timeline(seq: LabelledSequence, filtered: np.ndarray, filter_name: str, leads: list[LeadTime],
                  path: Path) -> Path:
    """Like the paper's Fig. 13: predicted, filtered and true class over time, lead times marked."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(11, 3.6))
    t = seq.t_s
    ax.step(t, seq.label, where="post", color="k", lw=2.5, alpha=0.35, label="true class (window majority)")
    ax.plot(t, seq.raw + 0.08, ".", ms=2.5, color="C3", label="predicted (CNN argmax)")
    ax.step(t, filtered - 0.08, where="post", color="C0", lw=1.2, label=f"filtered ({filter_name})")
    for lead in leads:
        ax.axvline(lead.deadline_s, color="C2", lw=0.8, ls="--")
        if lead.lead_s is not None:
            y = CLASS_NAMES.index(lead.to_class)
            ax.annotate("", xy=(lead.deadline_s - lead.lead_s, y + 0.3), xytext=(lead.deadline_s, y + 0.3),
                        arrowprops={"arrowstyle": "<->", "color": "C2", "lw": 0.8})  # fmt: skip
            ax.text(lead.deadline_s - lead.lead_s / 2, y + 0.38, f"{lead.lead_s:.2f} s", fontsize=6, ha="center",
                    color="C2")  # fmt: skip
    ax.set_yticks(range(len(CLASS_NAMES)), CLASS_NAMES, fontsize=7)
    ax.set_ylim(-0.5, len(CLASS_NAMES) - 0.3)
    ax.set_xlabel("time (s); dashed: a transition's deadline (toe-off onto stairs / ramp, heel contact off)")
    ax.set_title(f"{seq.name}: classification over time (cf. paper Fig. 13)", fontsize=9)
    ax.legend(fontsize=7, loc="upper right", ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_filter_comparison(rows: list[dict], path: Path) -> Path:
    """Accuracy on pure frames against the delay each filter adds to a switch."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for row in rows:
        x, y = row.get("added_delay_frames"), row.get("accuracy_pure")
        if x is None or y is None:
            continue
        if row["filter"] in REFERENCES:
            # Not filters but yardsticks: the truth itself, and the filter fed a perfect classifier.
            ax.plot(x, 100 * y, "x", color="C2")
            ax.annotate(REFERENCES[row["filter"]], (x, 100 * y), fontsize=7, xytext=(4, 4), textcoords="offset points")
            continue
        ax.plot(x, 100 * y, "o" if row["online"] else "s", color="C0" if row["online"] else "C1")
        ax.annotate(row["filter"], (x, 100 * y), fontsize=7, xytext=(4, 3), textcoords="offset points")
    ax.set_xlabel("switch delay added to the raw argmax (frames, mean)")
    ax.set_ylabel("accuracy on pure frames (%)")
    ax.set_title("decision filters: o online, s offline (centred), x references", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_countdown(sequences: list[LabelledSequence], path: Path, reach_s: float = 1.0) -> Path:
    """Like the paper's Fig. 13 for issue 14: the predicted and true time to the next terrain
    change over each walk (one panel per walk), with the prediction's +-1 sd."""
    from efrs_service.evaluation.countdown import reach

    plt = _pyplot()
    fig, axes = plt.subplots(len(sequences), 1, figsize=(11, 2.2 * len(sequences)), squeeze=False)
    for ax, seq in zip(axes[:, 0], sequences, strict=True):
        assert seq.countdown is not None and seq.change_truth is not None
        t, est, truth = seq.t_s, seq.countdown, seq.change_truth
        within = np.isfinite(truth[:, 0]) & (truth[:, 0] <= reach(t, truth[:, 3], reach_s))
        true_s = np.where(within, truth[:, 2], np.nan)
        true_s[1:][np.diff(true_s) > 0.5] = np.nan  # no line up to the next change's countdown
        ax.plot(t, true_s, color="k", lw=2.2, alpha=0.4, label="true time to the change (in reach)")
        ax.plot(t, est[:, 3], ".", ms=2.5, color="C0", label="predicted time_to_transition_s")
        ax.fill_between(t, est[:, 3] - est[:, 4], est[:, 3] + est[:, 4], color="C0", alpha=0.15, lw=0)
        ax.set_ylim(0, 3.0)
        ax.set_ylabel("s", fontsize=7)
        ax.set_title(seq.name, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="upper right", ncol=2)
    axes[-1, 0].set_xlabel("walk time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
