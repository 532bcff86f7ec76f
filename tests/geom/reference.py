"""Independent references for the geometry tests: a full pinhole camera in numpy float64.

Built from a rotation matrix and a translation (not from the supplement's matrices), so agreement with
``sdca_geom`` checks the closed forms rather than restating them.
"""

from __future__ import annotations

import math

import numpy as np


def rotation_world_to_camera(pitch: float) -> np.ndarray:
    """Rows are the optical axes in world coordinates: X right, Y down, Z forward."""
    forward = np.array([math.cos(pitch), 0.0, -math.sin(pitch)])
    right = np.array([0.0, -1.0, 0.0])  # world y points left
    down = np.cross(forward, right)  # right-handed optical frame: X x Y = Z  <=>  Y = Z x X
    return np.stack([right, down, forward])


def project(points_xyz: np.ndarray, height: float, pitch: float, fu, fv, uc, vc):
    """Project world points (N, 3) with a camera at (0, 0, height); returns (uv (N, 2), depth (N,))."""
    R = rotation_world_to_camera(pitch)
    centre = np.array([0.0, 0.0, height])
    cam = (points_xyz - centre) @ R.T
    depth = cam[:, 2]
    u = fu * cam[:, 0] / depth + uc
    v = fv * cam[:, 1] / depth + vc
    return np.stack([u, v], axis=1), depth


def backproject_to_plane(uv: np.ndarray, height: float, pitch: float, fu, fv, uc, vc, plane_height: float):
    """Intersect pixel rays with z = plane_height; returns (xy (N, 2), ray parameter t (N,))."""
    R = rotation_world_to_camera(pitch)
    rays_cam = np.stack([(uv[:, 0] - uc) / fu, (uv[:, 1] - vc) / fv, np.ones(len(uv))], axis=1)
    rays = rays_cam @ R  # camera -> world directions (R is orthonormal)
    t = (plane_height - height) / rays[:, 2]
    xy = t[:, None] * rays[:, :2]
    return xy, t


def bev_to_world(uvb: np.ndarray, height: float, pitch: float, fv, vc, bev_size):
    """Supplement eq. wTB written out from its definition (x_c, s)."""
    H_B, W_B = bev_size
    s = (2 * vc / H_B) * height / (math.sin(pitch) * (vc * math.cos(pitch) + fv * math.sin(pitch)))
    xc = height / math.tan(pitch)
    x = xc + s * (H_B / 2 - uvb[:, 1])
    y = 0.0 + s * (W_B / 2 - uvb[:, 0])
    return np.stack([x, y], axis=1), s


def bev_scale_by_bisection(height, pitch, fv, vc, bev_height) -> float:
    """Scale from its defining property, found numerically: the ground point seen at the bottom-centre
    image row 2 vc lies H_B / 2 BEV pixels below the centre row."""
    x_c = height / math.tan(pitch)
    lo, hi = -1e6, x_c  # the bottom row sees ground nearer than the centre row
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        _, v = _ground_row(mid, height, pitch, fv, vc)
        # v decreases as x grows; we want v(mid) == 2 vc
        if v > 2 * vc or v < 0:
            lo = mid
        else:
            hi = mid
    x_bc = 0.5 * (lo + hi)
    return (x_c - x_bc) / (bev_height / 2)


def _ground_row(x, height, pitch, fv, vc):
    uv, depth = project(np.array([[x, 0.0, 0.0]]), height, pitch, 1.0, fv, 0.0, vc)
    return depth[0], uv[0, 1] if depth[0] > 0 else -1.0
