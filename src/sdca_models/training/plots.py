"""Pictures of a training run: the loss terms per step and per epoch, validation metrics, learning rate.

* :func:`plot_training_log` — the loss terms per step and per epoch (train and validation), the
  validation Chamfer distance and risk IoU, the learning rate; stage boundaries marked.
* :func:`plot_metric_curve` — validation/test metrics versus training time, with reference lines
  (e.g. the CC oracle).
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from sdca_models.plotting import plt as _plt
from sdca_models.plotting import save_figure

__all__ = ["plot_metric_curve", "plot_training_log"]

# --------------------------------------------------------------------------------------------------
# Training curves
# --------------------------------------------------------------------------------------------------


def plot_training_log(records: Iterable[Mapping[str, Any]], out_png: str | os.PathLike) -> Path:
    """Loss curves of a run from its ``log.jsonl`` records (or the path of that file).

    Panels: total loss per step and per epoch (train, val); each term ``bev``, ``head``, ``feet``,
    ``pose`` per epoch (train solid, val dashed, log scale); validation Chamfer D and risk IoU; the
    learning rate. Vertical lines mark the epochs where the stage changes.
    """
    if isinstance(records, str | os.PathLike):
        import json

        records = [json.loads(line) for line in Path(records).read_text().splitlines() if line.strip()]
    records = list(records)
    steps = [r for r in records if r.get("kind") == "step"]
    epochs = [r for r in records if r.get("kind") == "epoch"]
    plt = _plt()
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    ax = axes[0, 0]
    if steps:
        ax.plot(
            [r["step"] for r in steps], [r["loss"] for r in steps], lw=0.6, alpha=0.5, label="train (step)"
        )
    if epochs:
        ax.plot(
            [r["step"] for r in epochs],
            [r.get("train/loss", math.nan) for r in epochs],
            "o-",
            ms=3,
            label="train (epoch mean)",
        )
        ax.plot(
            [r["step"] for r in epochs],
            [r.get("val/loss", math.nan) for r in epochs],
            "s--",
            ms=3,
            label="val",
        )
    ax.set_xlabel("step")
    ax.set_ylabel("total loss (stage weights)")
    ax.set_yscale("log")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    ax.set_title("total loss")

    ax = axes[0, 1]
    e = [r["epoch"] for r in epochs]
    for i, term in enumerate(("bev", "head", "feet", "pose")):
        c = f"C{i}"
        tr = [r.get(f"train/{term}", math.nan) for r in epochs]
        va = [r.get(f"val/{term}", math.nan) for r in epochs]
        if any(v > 0 for v in tr if v == v):
            ax.plot(e, tr, "-", color=c, label=f"{term} train")
        if any(v > 0 for v in va if v == v):
            ax.plot(e, va, "--", color=c, label=f"{term} val")
    ax.set_yscale("log")
    ax.set_xlabel("epoch")
    ax.set_title("loss terms (unweighted L_i)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, ncol=2)

    ax = axes[1, 0]
    ch = [r.get("val/chamfer", math.nan) for r in epochs]
    ax.plot(e, ch, "o-", color="C3", ms=3, label="val Chamfer D (m)")
    ax.set_xlabel("epoch")
    ax.set_ylabel("Chamfer D (m)")
    ax2 = ax.twinx()
    ax2.plot(
        e,
        [100 * r.get("val/risk_iou", math.nan) for r in epochs],
        "s-",
        color="C2",
        ms=3,
        label="val risk IoU %",
    )
    ax2.set_ylabel("risk IoU %")
    ax.set_title("validation SDCA metrics")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8)

    ax = axes[1, 1]
    if steps:
        ax.plot([r["step"] for r in steps], [r["lr"] for r in steps], color="C4")
    ax.set_xlabel("step")
    ax.set_ylabel("learning rate")
    ax.set_title("learning rate")

    for prev, cur in itertools.pairwise(epochs):
        if prev.get("stage") != cur.get("stage"):
            for a in (axes[0, 1], axes[1, 0]):
                a.axvline(prev["epoch"] + 0.5, color="grey", lw=0.8, ls=":")
            for a in (axes[0, 0], axes[1, 1]):
                a.axvline(prev["step"], color="grey", lw=0.8, ls=":")
            axes[0, 1].text(
                prev["epoch"] + 0.5,
                1,
                cur.get("stage", ""),
                fontsize=7,
                rotation=90,
                va="bottom",
                transform=axes[0, 1].get_xaxis_transform(),
            )
    fig.tight_layout()
    return save_figure(fig, out_png)


def plot_metric_curve(
    points: Sequence[Mapping[str, float]],
    out_png: str | os.PathLike,
    references: Mapping[str, Mapping[str, float]] | None = None,
    x_key: str = "minutes",
    title: str = "",
) -> Path:
    """Chamfer D and risk IoU versus ``x_key`` (e.g. training minutes), with horizontal reference lines.

    Args:
        points: dicts with ``x_key``, ``chamfer`` (m) and ``risk_iou`` (fraction).
        out_png: destination.
        references: name → metrics dict (``chamfer``, ``risk_iou``) drawn as dashed lines.
        x_key: the abscissa's key.
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    xs = [p[x_key] for p in points]
    for ax, key, label, f in (
        (axes[0], "chamfer", "Chamfer D (m) ↓", 1.0),
        (axes[1], "risk_iou", "risk IoU % ↑", 100),
    ):
        ax.plot(xs, [p[key] * f for p in points], "o-", label="BEV-Net")
        for i, (name, m) in enumerate((references or {}).items()):
            if key in m:
                ax.axhline(m[key] * f, ls="--", color=f"C{i + 1}", label=name)
        ax.set_xlabel(x_key)
        ax.set_ylabel(label)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, out_png)
