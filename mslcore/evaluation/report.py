"""What ``mslnet eval`` writes: the markdown tables (Table II of the paper plus F1, MCC, AUC),
strict JSON, ROC curves and a reliability diagram.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mslcore.evaluation.evaluate import COLUMNS, reliability_curve, roc_curve

if TYPE_CHECKING:
    from mslcore.evaluation.evaluate import SetResult

HEADERS = {"accuracy": "Accuracy", "precision": "Precision", "recall": "Recall"}


def json_ready(value):
    """NaN and infinities become None (strict JSON), numpy scalars plain numbers."""
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def _cell(value) -> str:
    if isinstance(value, float):
        return (
            "–"
            if not np.isfinite(value)
            else f"{value:.4f}"
            if abs(value) < 0.1
            else f"{value:.3f}"
        )
    return str(value)


def format_markdown(summaries: Sequence[dict], *, header: str = "") -> str:
    """One markdown table per set, in the paper's Table II layout plus F1, MCC and AUC."""
    from mslcore.evaluation.datasets import CONVENTIONS, PEER_NAMES

    lines = [header] if header else []
    lines.append(
        'Precision = TP/(TP+FP) (the paper\'s Eq. 14 calls it "Recall"); Recall = TP/(TP+FN). '
        "D_* in units of the bbox diagonal. Every column is the mean over the clouds of a set."
    )
    for s in summaries:
        label = CONVENTIONS.get(s["set"], "BENCHMARK rule (within 1.0 h of a sharp curve)")
        lines += ["", f"### {s['set']} ({s['n_clouds']} clouds; labels: {label})", ""]
        cols = ["method", "threshold", *(HEADERS.get(c, c) for c in COLUMNS)]
        lines.append("| " + " | ".join(cols) + " |")
        lines.append("|" + "---|" * len(cols))
        for method, row in s["rows"].items():
            lines.append(
                "| "
                + " | ".join([method, _cell(row["threshold"]), *(_cell(row[c]) for c in COLUMNS)])
                + " |"
            )
        notes = [f"{m}: {r['note']}" for m, r in s["rows"].items() if r.get("note")]
        notes += [f"{m}: ECE {r['ECE']:.3f}" for m, r in s["rows"].items() if "ECE" in r]
        peers = [m.split(":", 1)[1] for m in s["rows"] if m.startswith("peer:")]
        if peers:
            notes.append(
                "peer:* = stored predictions on the same points, threshold 0.5: "
                + "; ".join(f"{p} {PEER_NAMES[p]}" for p in peers if p in PEER_NAMES)
            )
        if notes:
            lines += ["", *(f"- {n}" for n in notes)]
    return "\n".join(lines) + "\n"


def plot_curves(results: Sequence[SetResult], roc_path: Path, reliability_path: Path) -> None:
    """ROC curves (one panel per set) and a reliability diagram of the probabilistic methods."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
    for ax, result in zip(axes.flat, results):
        for method in result.metrics:
            labels = np.concatenate(result.curve_labels[method])
            scores = np.concatenate(result.curve_scores[method])
            fpr, tpr = roc_curve(labels, scores)
            auc = float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))
            ax.plot(
                fpr,
                tpr,
                lw=1.2,
                label=f"{method} ({auc:.3f})",
                ls="-" if not method.startswith("peer:") else ":",
            )
        ax.plot([0, 1], [0, 1], color="0.8", lw=0.8)
        ax.set(title=result.name, xlabel="FPR", ylabel="TPR", xlim=(0, 1), ylim=(0, 1))
        ax.legend(fontsize=6, loc="lower right")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(roc_path, dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 5))
    for result in results:
        for method in sorted(result.probabilistic):
            mean_p, observed, counts, ece = reliability_curve(
                np.concatenate(result.curve_labels[method]),
                np.concatenate(result.curve_scores[method]),
            )
            ok = counts > 0
            ax.plot(
                mean_p[ok],
                observed[ok],
                marker="o",
                ms=3,
                lw=1,
                label=f"{result.name} {method} (ECE {ece:.3f})",
            )
    ax.plot([0, 1], [0, 1], color="0.6", ls="--", lw=0.8)
    ax.set(
        xlabel="predicted probability",
        ylabel="observed sharp fraction",
        xlim=(0, 1),
        ylim=(0, 1),
        title="reliability",
    )
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(reliability_path, dpi=110)
    plt.close(fig)
