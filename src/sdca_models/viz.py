"""Pictures of training and evaluation: loss curves, BEV / risk maps, overlays back-projected onto the image.

Everything draws with matplotlib's non-interactive ``Agg`` backend and writes PNG files atomically.

* :func:`plot_training_log` — the loss terms per step and per epoch (train and validation), the
  validation Chamfer distance and risk IoU, the learning rate; stage boundaries marked.
* :func:`save_sdca_picture` — one image: the photo with the predicted BEV map back-projected onto the
  ground (:func:`sdca_geom.image_warp`), ground-truth and predicted BEV maps with their people, and the
  ground-truth and predicted risk maps with their risk masks.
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

import numpy as np
import torch
from torch import Tensor

import sdca_geom as g

__all__ = [
    "back_project",
    "denormalize",
    "plot_metric_curve",
    "plot_training_log",
    "save_sdca_picture",
]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)
    _plt().close(fig)
    return path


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
    return _save(fig, out_png)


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
    return _save(fig, out_png)


# --------------------------------------------------------------------------------------------------
# BEV / risk pictures
# --------------------------------------------------------------------------------------------------


def denormalize(image: Tensor) -> np.ndarray:
    """``(3, H, W)`` ImageNet-normalised tensor → ``(H, W, 3)`` float array in [0, 1]."""
    from .data import IMAGENET_MEAN, IMAGENET_STD

    mean = torch.tensor(IMAGENET_MEAN, dtype=image.dtype).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=image.dtype).view(3, 1, 1)
    return (image.detach().cpu() * std + mean).clamp(0, 1).permute(1, 2, 0).numpy()


def back_project(
    bev: Tensor, camera: g.GroundCamera, image_size: tuple[int, int], plane_height: float = 0.0
) -> Tensor:
    """BEV maps ``(B, C, H_B, W_B)`` drawn onto the image (:func:`sdca_geom.image_warp`): ``(B, C, H, W)``."""
    cam = camera.to(dtype=bev.dtype, device=bev.device)
    return g.image_warp(bev, *cam.as_tuple(), plane_height=plane_height, image_size=image_size).contiguous()


def save_sdca_picture(
    path: str | os.PathLike,
    batch: Mapping[str, Tensor],
    j: int,
    pred: Tensor,
    cfg: Any = None,
    title: str = "",
) -> Path:
    """Image ``j`` of a batch: photo + back-projected prediction, GT / predicted BEV and risk maps.

    Args:
        path: the PNG to write.
        batch: the data layer's batch.
        j: which image of the batch.
        pred: ``(B, 1, H_B, W_B)`` predicted BEV densities.
        cfg: :class:`sdca_models.config.EvalConfig` (safe distance, risk threshold, peaks).
        title: the method's name.
    """
    from .config import EvalConfig
    from .data import camera_from_batch

    cfg = cfg or EvalConfig()
    cam = camera_from_batch(batch)[j]
    gt = batch["bev_map"][j : j + 1].float()
    pr = pred[j : j + 1].detach().float().cpu()
    H_B = gt.shape[-2]
    s = cam.bev_scale(H_B)
    risk_gt = g.risk_map(gt, s, cfg.safe_distance)
    risk_pr = g.risk_map(pr, s, cfg.safe_distance)
    m_gt = g.risk_mask(risk_gt, cfg.risk_threshold)
    m_pr = g.risk_mask(risk_pr, cfg.risk_threshold)
    iou = float(g.mask_iou(m_pr, m_gt)[0])
    image = denormalize(batch["image"][j])
    H, W = image.shape[:2]
    over = back_project(pr, cam, (H, W))[0, 0].numpy()
    over_mask = back_project(m_pr.float(), cam, (H, W))[0, 0].numpy()
    pk_pr = g.heatmap_peaks(pr, cfg.nms_size, cfg.peak_threshold)[0].numpy()
    n = int(batch["num_people"][j])
    gt_pts = batch["bev_points"][j, :n].numpy()
    feet = batch["feet_points"][j, :n].numpy()

    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(14, 8))
    ax = axes[0, 0]
    ax.imshow(image)
    if over.max() > 0:
        ax.imshow(np.ma.masked_less_equal(over, over.max() * 0.05), cmap="magma", alpha=0.6)
    ax.contour(over_mask, levels=[0.5], colors="red", linewidths=0.8)
    ax.scatter(feet[:, 0], feet[:, 1], s=6, c="cyan", marker="x", linewidths=0.6)
    ax.set_title("image + predicted BEV map / risk mask (red)\nback-projected; GT feet (cyan)", fontsize=9)
    ax = axes[0, 1]
    ax.imshow(gt[0, 0].numpy(), cmap="viridis")
    ax.scatter(gt_pts[:, 0], gt_pts[:, 1], s=6, c="w", marker="+", linewidths=0.5)
    ax.set_title(f"GT BEV map ({n} people, {float(gt.sum()):.1f} in map)", fontsize=9)
    ax = axes[0, 2]
    ax.imshow(pr[0, 0].numpy(), cmap="viridis")
    if len(pk_pr):
        ax.scatter(pk_pr[:, 0], pk_pr[:, 1], s=8, facecolors="none", edgecolors="r", linewidths=0.6)
    ax.scatter(gt_pts[:, 0], gt_pts[:, 1], s=6, c="w", marker="+", linewidths=0.5)
    ax.set_title(
        f"{title or 'predicted'} BEV map (sum {float(pr.sum()):.1f}, {len(pk_pr)} peaks)", fontsize=9
    )
    ax = axes[1, 0]
    ax.imshow(risk_gt[0, 0].numpy(), cmap="inferno")
    ax.contour(m_gt[0, 0].numpy().astype(float), levels=[0.5], colors="cyan", linewidths=0.8)
    ax.set_title(f"GT risk map, mask risk >= {cfg.risk_threshold}", fontsize=9)
    ax = axes[1, 1]
    ax.imshow(risk_pr[0, 0].numpy(), cmap="inferno")
    ax.contour(m_pr[0, 0].numpy().astype(float), levels=[0.5], colors="cyan", linewidths=0.8)
    ax.set_title(f"predicted risk map (IoU {100 * iou:.1f} %)", fontsize=9)
    ax = axes[1, 2]
    both = np.zeros((*m_gt.shape[-2:], 3))
    both[..., 1] = m_gt[0, 0].numpy()
    both[..., 0] = m_pr[0, 0].numpy()
    ax.imshow(both)
    ax.set_title("risk masks: GT green, predicted red, both yellow", fontsize=9)
    for a in axes.flat:  # people outside a map must not widen its axes
        a.set_xlim(-0.5, (W if a is axes[0, 0] else gt.shape[-1]) - 0.5)
        a.set_ylim((H if a is axes[0, 0] else gt.shape[-2]) - 0.5, -0.5)
        a.set_xticks([])
        a.set_yticks([])
    fig.suptitle(
        f"{title}: h = {float(cam.height[0]):.2f} m, pitch = {math.degrees(float(cam.pitch[0])):.1f}°, "
        f"s = {float(s[0]):.3f} m/px",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, path)
