"""A scene's images assembled into the CityUHK-X-BEV arrays: padded annotations, the maps, ROI, cameras.

The maps are rendered with :mod:`sdca_geom` (``render_heatmap`` in the image, ``render_bev_map`` in the
BEV, σ = ``cfg.sigma``); the ROI with :func:`sdca_models.data.roi.roi_mask`.
"""

from __future__ import annotations

import numpy as np
import torch

import sdca_geom as g
from sdca_geom.heatmaps import render_bev_map
from sdca_models.data.roi import roi_mask
from sdca_models.data.synthetic.config import SynthConfig
from sdca_models.data.synthetic.render import SynthImage, render_image
from sdca_models.data.synthetic.scene import sample_scene

__all__ = ["generate_scene", "scene_arrays", "scene_stats"]


def _pad(rows: list[np.ndarray], K: int, width: int, homogeneous: bool) -> np.ndarray:
    """``(N, width+hom, K)`` from per-image ``(n_i, width)`` arrays, zero-padded; homogeneous rows get 1."""
    out = np.zeros((len(rows), width + int(homogeneous), K), dtype=np.float32)
    for i, r in enumerate(rows):
        n = len(r)
        out[i, :width, :n] = np.asarray(r, dtype=np.float32).reshape(n, width).T
        if homogeneous:
            out[i, width, :n] = 1.0
    return out


def scene_arrays(images: list[SynthImage], cfg: SynthConfig) -> dict[str, np.ndarray]:
    """Assemble one scene's images into the CityUHK-X-BEV arrays (maps rendered with sdca_geom)."""
    N = len(images)
    K = max(1, max(im.people.n for im in images))
    H, W = cfg.image_size
    counts = np.array([im.people.n for im in images], dtype=np.int64)
    head = _pad([im.head_uv for im in images], K, 2, True)
    feet = _pad([im.feet_uv for im in images], K, 2, True)
    world = _pad([im.people.xy for im in images], K, 2, True)
    bev = _pad([im.bev_uv for im in images], K, 2, True)
    cam = g.GroundCamera.from_fov(
        torch.tensor([im.height for im in images], dtype=torch.float64),
        torch.tensor([im.pitch for im in images], dtype=torch.float64),
        cfg.image_size,
        cfg.fov_deg,
    )
    valid = torch.from_numpy(counts)

    def render(pts: np.ndarray, size) -> np.ndarray:
        t = torch.from_numpy(np.ascontiguousarray(pts[:, :2].transpose(0, 2, 1))).double()
        return g.render_heatmap(t, size, sigma=cfg.sigma, valid=valid).float().numpy()

    vis = np.zeros((N, K), dtype=np.uint8)
    hh = np.zeros((N, K), dtype=np.float32)
    for i, im in enumerate(images):
        vis[i, : im.people.n] = im.feet_visible
        hh[i, : im.people.n] = im.people.head_height
    centre = np.zeros((N, 3), dtype=np.float32)
    centre[:, :2] = cam.bev_center().numpy()
    centre[:, 2] = 1.0
    return {
        "image": np.stack([im.image for im in images]),
        "head_map": render(head, (H, W)),
        "feet_map": render(feet, (H, W)),
        "bev_map": render_bev_map(
            torch.from_numpy(np.ascontiguousarray(feet[:, :2].transpose(0, 2, 1))).double(),
            cam,
            cfg.bev,
            sigma=cfg.sigma,
            valid=valid,
        )
        .float()
        .numpy(),
        "head_annotation": head,
        "feet_annotation": feet,
        "num_annotations": counts,
        "world_coord": world,
        "bev_coord": bev,
        "bev_center": centre,
        "bev_scale": cam.bev_scale(cfg.bev[0]).float().numpy(),
        "camera_height": cam.height.float().numpy(),
        "camera_angle": cam.pitch.float().numpy(),
        "camera_fu": cam.fu.float().numpy(),
        "camera_fv": cam.fv.float().numpy(),
        "roi_mask": roi_mask(cam, cfg.image_size, cfg.bev),
        "feet_visible": vis,
        "head_height": hh,
    }


def generate_scene(cfg: SynthConfig, index: int) -> dict[str, np.ndarray]:
    """All arrays of scene ``index`` (``images_per_scene`` images)."""
    scene = sample_scene(cfg, index)
    images = [render_image(cfg, scene, j) for j in range(cfg.images_per_scene)]
    return scene_arrays(images, cfg)


def scene_stats(arrays: dict[str, np.ndarray], d0: float = 1.5) -> dict[str, float]:
    """People, visible-feet share and the share of people closer than ``d0`` to someone."""
    counts = arrays["num_annotations"]
    people = int(counts.sum())
    vis = int(sum(arrays["feet_visible"][i, :n].sum() for i, n in enumerate(counts)))
    viol = 0
    for i, n in enumerate(counts):
        w = arrays["world_coord"][i, :2, :n].T.astype(np.float64)
        if n > 1:
            d = np.linalg.norm(w[:, None] - w[None], axis=-1)
            np.fill_diagonal(d, np.inf)
            viol += int((d.min(1) < d0).sum())
    return {"images": len(counts), "people": people, "visible": vis, "violating": viol}
