"""The place behind the people: ground texture in world coordinates, a row of buildings, sky and haze.

Every ground pixel's world coordinates are exact (:func:`sdca_geom.image_to_world` of the ends of each image
row of a zero-roll camera); textures are anti-aliased by the pixel footprint, so far tiles fade instead of
aliasing.
"""

from __future__ import annotations

import math

import numpy as np
import torch

import sdca_geom as g
from sdca_models.data.synthetic.config import SynthConfig
from sdca_models.data.synthetic.scene import Scene

__all__ = ["render_background"]


def _value_noise(grid: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bilinear value noise of a periodic grid at continuous coordinates ``a, b`` (cells)."""
    n0, n1 = grid.shape
    ia, ib = np.floor(a), np.floor(b)
    fa, fb = (a - ia).astype(np.float32), (b - ib).astype(np.float32)
    ia = ia.astype(np.int64) % n0
    ib = ib.astype(np.int64) % n1
    ja, jb = (ia + 1) % n0, (ib + 1) % n1
    fa, fb = fa * fa * (3 - 2 * fa), fb * fb * (3 - 2 * fb)
    top = grid[ia, ib] * (1 - fb) + grid[ia, jb] * fb
    bot = grid[ja, ib] * (1 - fb) + grid[ja, jb] * fb
    return top * (1 - fa) + bot * fa


def _hash2(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    return np.modf(np.abs(np.sin(i * 12.9898 + j * 78.233) * 43758.5453))[0].astype(np.float32)


def _line_coverage(coord: np.ndarray, period: float, width: float, fp: np.ndarray) -> np.ndarray:
    """Anti-aliased periodic lines: coverage in [0, 1] of lines of ``width`` every ``period`` (metres),
    faded out where the pixel footprint ``fp`` approaches the period (no moiré)."""
    d = np.abs(coord / period - np.round(coord / period)) * period
    cov = np.clip((0.5 * width + 0.5 * fp - d) / np.maximum(fp, 1e-6), 0.0, 1.0)
    mean = min(1.0, width / period)
    fade = np.clip(1.0 - fp / (0.5 * period), 0.0, 1.0)
    return cov * fade + mean * (1 - fade)


def render_background(cam: g.GroundCamera, P: np.ndarray, scene: Scene, cfg: SynthConfig) -> dict:
    """Ground, buildings and sky for one camera: ``image (3, H, W)`` float32 in [0, 1] and the ground rows.

    A zero-roll camera sees the lines ``x = const`` of the ground as image rows, and along a row ``y`` is
    affine in ``u``; so :func:`sdca_geom.image_to_world` of the two ends of every row gives the exact world
    coordinates of every ground pixel (an affine interpolation along the row), at the cost of ``2 H``
    points instead of ``H W``.
    """
    H, W = cfg.image_size
    f32 = np.float32
    v_idx = torch.arange(H, dtype=torch.float64)
    ends = torch.stack(
        [
            torch.stack([torch.zeros(H, dtype=torch.float64), v_idx], -1),
            torch.stack([torch.full((H,), W - 1.0, dtype=torch.float64), v_idx], -1),
        ],
        1,
    ).reshape(1, 2 * H, 2)
    xy_ends, front_ends = cam.image_to_world(ends)
    xy_ends = xy_ends[0].numpy().reshape(H, 2, 2)
    front = front_ends[0].numpy().reshape(H, 2).all(axis=1)
    x_row = xy_ends[:, 0, 0]
    wall = scene.wall
    g_row = front & (x_row > 0)
    if wall is not None:
        g_row &= x_row <= wall.x
    # Pixel rays with unit depth (d = M^-1 (u, v, 1)): affine in u and v.
    Minv = np.linalg.inv(P[:, :3])
    u_col = np.arange(W, dtype=np.float64)
    h = float(cam.height[0])
    fv = float(cam.fv[0])
    # Planar (3, H, W): every colour operation is a contiguous 2-D one (an (H, W, 3) layout with
    # broadcast colours is ~4x slower).
    img = np.empty((3, H, W), dtype=f32)
    sky_top, sky_bot = (c.astype(f32) for c in scene.sky)
    haze = scene.haze

    rows = np.flatnonzero(g_row)
    if rows.size:
        gp = scene.ground
        x = np.broadcast_to(x_row[rows, None], (rows.size, W)).astype(f32)
        y0, y1 = xy_ends[rows, 0, 1], xy_ends[rows, 1, 1]
        y = (y0[:, None] + (y1 - y0)[:, None] * (u_col / (W - 1))[None, :]).astype(f32)
        # Footprint (metres per pixel along the ground) at the row's centre column, depth per row.
        vr = rows.astype(np.float64)
        d_c = Minv @ np.stack([np.full(rows.size, W / 2.0), vr, np.ones(rows.size)])
        depth = h / np.maximum(-d_c[2], 1e-9)
        dn2 = (d_c**2).sum(0)
        fp = (depth * dn2 / (fv * np.maximum(-d_c[2], 1e-9))).astype(f32)[:, None]
        ca, sa = math.cos(gp.angle), math.sin(gp.angle)
        a = x * f32(ca) + y * f32(sa)
        b = y * f32(ca) - x * f32(sa)
        ta, tb = gp.tile
        tile_shade = (_hash2(np.floor(a / f32(ta)), np.floor(b / f32(tb))) - f32(0.5)) * f32(2 * gp.tile_var)
        tile_shade *= np.clip(1.0 - fp / f32(0.5 * min(ta, tb)), 0.0, 1.0)
        grout = np.maximum(_line_coverage(a, ta, gp.grout, fp), _line_coverage(b, tb, gp.grout, fp))
        cb, sb = math.cos(gp.band_angle), math.sin(gp.band_angle)
        band = _line_coverage(x * f32(cb) + y * f32(sb), gp.band_period, gp.band_width, fp)
        c2 = gp.noise_cell
        # Smooth (metres-wide cells): evaluated on every other pixel and repeated.
        coarse = _value_noise(gp.noise, x[::2, ::2] / f32(c2), y[::2, ::2] / f32(c2))
        noise = f32(gp.noise_amp) * np.repeat(np.repeat(coarse, 2, 0), 2, 1)[: rows.size, :W]
        shade = (1.0 + tile_shade + noise) * (1.0 - f32(1.0 - gp.grout_dark) * grout)
        base, alt = gp.base.astype(f32), gp.band_color.astype(f32)
        fog = (1.0 - np.exp(-depth / haze)).astype(f32)[:, None]
        shade *= 1 - fog
        band_shade = band * shade
        for c in range(3):
            img[c, rows] = base[c] * shade + (alt[c] - base[c]) * band_shade + sky_bot[c] * fog

    rows = np.flatnonzero(~g_row)
    if rows.size:
        vv = rows.astype(np.float64)[:, None]
        d = [Minv[k, 0] * u_col[None, :] + Minv[k, 1] * vv + Minv[k, 2] for k in range(3)]
        dn = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        tsky = np.clip(d[2] / dn * 3.0, 0.0, 1.0).astype(f32)
        out = np.stack([sky_bot[c] + tsky * (sky_top[c] - sky_bot[c]) for c in range(3)])
        if wall is not None:
            dx = d[0]
            t_w = np.where(dx > 1e-9, wall.x / np.maximum(dx, 1e-9), np.inf)
            zw = h + t_w * d[2]
            yw = t_w * d[1]
            blk = (
                np.floor((np.where(np.isfinite(yw), yw, 0) + wall.offset) / wall.block).astype(np.int64) % 64
            )
            on_wall = (dx > 1e-9) & (zw >= 0) & (zw <= wall.heights[blk])
            fpw = np.where(on_wall, t_w * dn / fv, 1.0).astype(f32)
            win_y = _line_coverage(yw.astype(f32), wall.win, 0.55 * wall.win, fpw)
            win_z = _line_coverage((zw - wall.floor / 2).astype(f32), wall.floor, 0.45 * wall.floor, fpw)
            windows = (win_y * win_z * (zw > 3.5)).astype(f32)
            fog = (1.0 - np.exp(-np.where(on_wall, t_w, 0.0) / haze)).astype(f32)
            gain = (1 - 0.55 * windows) * (1 - 0.25 * (zw < 3.2)).astype(f32) * (1 - fog)
            wc = wall.colors.astype(f32)
            for c in range(3):
                wall_c = wc[blk, c] * gain + f32(0.15) * windows * (1 - fog) + sky_bot[c] * fog
                out[c] = np.where(on_wall, wall_c, out[c])
        img[:, rows] = out
    img *= f32(scene.light)
    return {"image": img, "ground_rows": g_row}
