"""Camera poses: a scene's base pose over the configured ranges and the per-image jitter around it.

A pose is ``(height m, pitch rad)``. Poses whose BEV map spans fewer than ``min_bev_width_m`` metres across
are redrawn (a 2.2 m camera pitched 65° sees one paving slab: no crowd scene).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from sdca_models.data.synthetic.camera import bev_width
from sdca_models.data.synthetic.config import SynthConfig

__all__ = ["bev_width_m", "draw_base_pose", "sample_pose"]


def bev_width_m(h: float, pitch: float, cfg: SynthConfig) -> float:
    """Width across of the BEV map of a camera at height ``h`` and ``pitch`` (:func:`camera.bev_width`)."""
    return bev_width(h, pitch, cfg.image_size, cfg.bev, cfg.fov_deg)


def draw_base_pose(cfg: SynthConfig, rng: np.random.Generator) -> tuple[float, float]:
    """A scene's base pose: height and pitch uniform over the ranges, redrawn while the BEV is too narrow.

    Raises:
        ValueError: 200 draws in a row were narrower than ``min_bev_width_m`` (the setting leaves only a
            sliver of the pose ranges; :class:`SynthConfig` already refuses one that leaves none).
    """
    p0, p1 = (math.radians(a) for a in cfg.pitch_range_deg)
    widest = 0.0
    for _ in range(200):
        h = float(rng.uniform(*cfg.height_range))
        th = float(rng.uniform(p0, p1))
        width = bev_width_m(h, th, cfg)
        if width >= cfg.min_bev_width_m:
            return h, th
        widest = max(widest, width)
    raise ValueError(
        f"min_bev_width_m = {cfg.min_bev_width_m:g} m: none of 200 camera poses drawn from pitch_range_deg "
        f"{cfg.pitch_range_deg} and height_range {cfg.height_range} gives a BEV map that wide (widest "
        f"{widest:.1f} m); lower min_bev_width_m or widen the ranges"
    )


def sample_pose(cfg: SynthConfig, base: tuple[float, float], rng: np.random.Generator) -> tuple[float, float]:
    """A scene's ``base`` pose ``(height, pitch)`` with the per-image jitter, kept in the configured range.

    A jittered pose may be a little narrower than the base (down to ``0.9 * min_bev_width_m``); after 50
    narrower draws the image keeps the base pose itself, with a :class:`RuntimeWarning` (rare: the base is
    at least ``min_bev_width_m`` wide and the jitter small).

    Raises:
        ValueError: the base pose itself is narrower than ``0.9 * min_bev_width_m``.
    """
    base_h, base_th = base
    p0, p1 = (math.radians(a) for a in cfg.pitch_range_deg)
    j = math.radians(cfg.pose_jitter_deg)
    for _ in range(50):
        th = float(np.clip(base_th + rng.uniform(-j, j), p0, p1))
        dh = rng.uniform(-cfg.height_jitter, cfg.height_jitter)
        h = float(np.clip(base_h * (1 + dh), *cfg.height_range))
        if bev_width_m(h, th, cfg) >= cfg.min_bev_width_m * 0.9:
            return h, th
    where = f"base pose h = {base_h:.2f} m, pitch = {math.degrees(base_th):.2f} deg"
    width = bev_width_m(base_h, base_th, cfg)
    if width < cfg.min_bev_width_m * 0.9:
        raise ValueError(
            f"min_bev_width_m = {cfg.min_bev_width_m:g} m: the {where} sees a BEV map only {width:.1f} m wide"
        )
    warnings.warn(
        f"min_bev_width_m = {cfg.min_bev_width_m:g} m: 50 poses jittered around the {where} "
        f"(pose_jitter_deg = {cfg.pose_jitter_deg:g}, height_jitter = {cfg.height_jitter:g}) were all "
        "narrower than 0.9 x min_bev_width_m; this image uses the base pose unjittered",
        RuntimeWarning,
        stacklevel=2,
    )
    return base_h, base_th
