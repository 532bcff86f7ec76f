"""Pictures of an evaluation: the photo with the predicted BEV map back-projected onto the ground
(:func:`sdca_geom.image_warp`), ground-truth and predicted BEV maps with their people, and the ground-truth
and predicted risk maps with their risk masks.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

import sdca_geom as g
from sdca_models.plotting import plt as _plt
from sdca_models.plotting import save_figure

__all__ = ["back_project", "denormalize", "save_sdca_picture"]

# --------------------------------------------------------------------------------------------------
# BEV / risk pictures
# --------------------------------------------------------------------------------------------------


def denormalize(image: Tensor) -> np.ndarray:
    """``(3, H, W)`` ImageNet-normalised tensor → ``(H, W, 3)`` float array in [0, 1]."""
    from sdca_models.data import IMAGENET_MEAN, IMAGENET_STD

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
        cfg: :class:`sdca_models.evaluation.protocol.EvalConfig` (safe distance, risk threshold, peaks).
        title: the method's name.
    """
    from sdca_models.data import camera_from_batch
    from sdca_models.evaluation.protocol import EvalConfig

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
    return save_figure(fig, path)
