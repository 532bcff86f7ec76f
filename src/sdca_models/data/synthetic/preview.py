"""A preview picture of a data set's first images, their annotations, BEV maps and ROI outlines."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

import sdca_geom as g
from sdca_models.data.h5io import atomic_path, open_scene, validate_scene

__all__ = ["preview"]


def preview(out_png: str | os.PathLike, root: str | os.PathLike, max_scenes: int = 4) -> Path:
    """A PNG grid of the first image of up to ``max_scenes`` scene files in ``root``.

    Per row: the image with head (green) and feet (red; hollow when occluded) marks and the image-view
    outline of the BEV region (yellow, :func:`sdca_geom.bev_roi_mask`); the BEV map with the ROI outline
    (cyan); the feet map. Works for synthetic and real files.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = sorted(Path(root).glob("scene_*.h5"))[:max_scenes]
    if not files:
        raise FileNotFoundError(f"{root}: no scene_*.h5 files to preview")
    fig, axes = plt.subplots(len(files), 3, figsize=(13.5, 3.4 * len(files)), squeeze=False)
    for r, path in enumerate(files):
        with open_scene(path) as f:
            info = validate_scene(f, path)
            n = int(f["num_annotations"][0])
            img = f["image"][0].transpose(1, 2, 0)
            head, feet = f["head_annotation"][0, :2, :n], f["feet_annotation"][0, :2, :n]
            vis = f["feet_visible"][0, :n].astype(bool) if "feet_visible" in f else np.ones(n, bool)
            bev_map, feet_map = f["bev_map"][0, 0], f["feet_map"][0, 0]
            roi = np.asarray(f["roi_mask"][0]).reshape(info.bev_size)
            h, th = float(f["camera_height"][0]), float(f["camera_angle"][0])
            fu, fv = float(f["camera_fu"][0]), float(f["camera_fv"][0])
            world = f["world_coord"][0, :2, :n].T
        H, W = info.image_size
        _, outline = g.bev_roi_mask(h, th, fu, fv, W / 2.0, H / 2.0, info.image_size, info.bev_size)
        ax = axes[r, 0]
        ax.imshow(img)
        ol = outline[0].numpy()
        if len(ol):
            ol = np.vstack([ol, ol[:1]])
            ax.plot(ol[:, 0], ol[:, 1], "-", color="yellow", lw=1.2)
        ax.scatter(head[0], head[1], s=9, c="lime", marker="o", lw=0)
        ax.scatter(feet[0, vis], feet[1, vis], s=9, c="red", marker="o", lw=0)
        ax.scatter(feet[0, ~vis], feet[1, ~vis], s=14, facecolors="none", edgecolors="red", lw=0.8)
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
        viol = 0
        if n > 1:
            d = np.linalg.norm(world[:, None] - world[None], axis=-1)
            np.fill_diagonal(d, np.inf)
            viol = int((d.min(1) < 1.5).sum())
        ax.set_title(
            f"{path.stem}: h={h:.1f} m, pitch={math.degrees(th):.1f}°, {n} people, "
            f"{int((~vis).sum())} occluded feet",
            fontsize=8,
        )
        ax = axes[r, 1]
        ax.imshow(bev_map, cmap="magma")
        ax.contour(roi, levels=[0.5], colors="cyan", linewidths=0.8)
        ax.set_title(f"BEV map (sum {bev_map.sum():.1f}), ROI; {viol} people < 1.5 m", fontsize=8)
        ax = axes[r, 2]
        ax.imshow(feet_map, cmap="magma")
        ax.set_title(f"feet map (sum {feet_map.sum():.1f})", fontsize=8)
        for a in axes[r]:
            a.set_xticks([])
            a.set_yticks([])
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        plt.close(fig)
    return out
