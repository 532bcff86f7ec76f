"""Camera poses: a scene's base pose over the configured ranges and the per-image jitter around it.

A pose is ``(height m, pitch rad)``. Poses whose BEV map spans fewer than ``min_bev_width_m`` metres across
are redrawn (a 2.2 m camera pitched 65° sees one paving slab: no crowd scene).
"""

from __future__ import annotations

import math

import numpy as np

from sdca_models.data.synthetic.camera import make_camera
from sdca_models.data.synthetic.config import SynthConfig

__all__ = ["bev_width_m", "draw_base_pose", "sample_pose"]


def bev_width_m(h: float, pitch: float, cfg: SynthConfig) -> float:
    """Width across of the BEV map of a camera at height ``h`` and ``pitch``, metres."""
    cam = make_camera(h, pitch, cfg.image_size, cfg.fov_deg)
    return float(cam.bev_scale(cfg.bev[0])[0]) * cfg.bev[1]


def draw_base_pose(cfg: SynthConfig, rng: np.random.Generator) -> tuple[float, float]:
    """A scene's base pose: height and pitch uniform over the ranges, redrawn while the BEV is too narrow."""
    p0, p1 = (math.radians(a) for a in cfg.pitch_range_deg)
    for _ in range(200):
        h = float(rng.uniform(*cfg.height_range))
        th = float(rng.uniform(p0, p1))
        if bev_width_m(h, th, cfg) >= cfg.min_bev_width_m:
            break
    return h, th


def sample_pose(cfg: SynthConfig, base: tuple[float, float], rng: np.random.Generator) -> tuple[float, float]:
    """A scene's ``base`` pose ``(height, pitch)`` with the per-image jitter, kept in the configured range."""
    base_h, base_th = base
    p0, p1 = (math.radians(a) for a in cfg.pitch_range_deg)
    j = math.radians(cfg.pose_jitter_deg)
    for _ in range(50):
        th = float(np.clip(base_th + rng.uniform(-j, j), p0, p1))
        dh = rng.uniform(-cfg.height_jitter, cfg.height_jitter)
        h = float(np.clip(base_h * (1 + dh), *cfg.height_range))
        if bev_width_m(h, th, cfg) >= cfg.min_bev_width_m * 0.9:
            return h, th
    return base_h, base_th
