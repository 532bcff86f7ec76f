"""The generator's pinhole camera, everything from :mod:`sdca_geom`: intrinsics from the field of view and
the ``3 × 4`` projection of world points ``(x, y, z)``."""

from __future__ import annotations

import numpy as np
import torch

import sdca_geom as g

__all__ = ["bev_width", "make_camera", "project", "projection_matrix"]


def make_camera(
    height: float, pitch: float, image_size: tuple[int, int], fov_deg: tuple[float, float] = g.CITYUHK_FOV_DEG
) -> g.GroundCamera:
    """One float64 camera with intrinsics from the field of view at ``image_size``."""
    return g.GroundCamera.from_fov(
        torch.tensor([height], dtype=torch.float64),
        torch.tensor([pitch], dtype=torch.float64),
        image_size,
        fov_deg,
    )


def projection_matrix(cam: g.GroundCamera) -> np.ndarray:
    """The ``(B, 3, 4)`` pinhole matrix acting on ``(x, y, z, 1)`` world points.

    Assembled from :func:`sdca_geom.image_from_world` at the planes ``z = 0`` and ``z = 1``: its entries are
    affine in the plane height, so the ``z`` column is the difference of the two third columns.
    """
    H0 = cam.image_from_world(0.0).double()
    H1 = cam.image_from_world(1.0).double()
    P = torch.stack([H0[..., 0], H0[..., 1], H1[..., 2] - H0[..., 2], H0[..., 2]], dim=-1)
    return P.numpy()


def project(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(3, 4)`` matrix, ``(n, 3)`` points -> ``(uv (n, 2), depth (n,))``."""
    p = X @ P[:, :3].T + P[:, 3]
    return p[:, :2] / p[:, 2:3], p[:, 2]


def bev_width(
    height: float,
    pitch: float,
    image_size: tuple[int, int],
    bev_size: tuple[int, int],
    fov_deg: tuple[float, float] = g.CITYUHK_FOV_DEG,
) -> float:
    """Width across of the BEV map (``W_B`` times :func:`sdca_geom.bev_scale`) of one camera, metres.

    Proportional to ``height``; over the pitch it has one minimum in ``(0, π/2]`` (the scale is
    ``∝ 1 / (sin θ (v_c cos θ + f_v sin θ))`` and that denominator rises, then falls), so over a range of
    poses it is widest at the greatest height and one of the two end pitches.
    """
    cam = make_camera(height, pitch, image_size, fov_deg)
    return float(cam.bev_scale(bev_size[0])[0]) * bev_size[1]
