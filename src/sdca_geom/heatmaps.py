r"""Ground-truth heatmaps and their peaks (BEV-Net paper §3.3 and §3.4).

* :func:`render_heatmap`: a mixture of truncated Gaussians, one per person, each summing to 1.
* :func:`bev_points` / :func:`render_bev_map`: annotated feet in the image → BEV pixels (and world metres)
  through :math:`{}_I H_B^{-1}`, then the BEV location map.
* :func:`heatmap_peaks`: the protocol's 5×5 non-maximum suppression and threshold.

Pixel convention (as everywhere in :mod:`sdca_geom`): ``u`` is the column, ``v`` the row, and integer
coordinates are pixel *centres*; pixel ``(u, v)`` covers ``[u - 1/2, u + 1/2) × [v - 1/2, v + 1/2)``. The
map of size ``(H, W)`` covers ``[-1/2, W - 1/2) × [-1/2, H - 1/2)``. The decisions taken where the paper is
silent are collected in ``docs/protocol.md``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._checks import bev_size_tuple

__all__ = ["render_heatmap"]

#: Smallest accepted ``sigma``: the truncation disc of radius ``3 sigma`` must always contain the pixel
#: nearest to the centre (at most ``sqrt(2)/2`` px away), otherwise a person could render as nothing.
SIGMA_MIN = 0.25


def _size_tuple(size: object) -> tuple[int, int]:
    return bev_size_tuple(size, name="size")


def _validity(valid: Tensor | None, B: int, N: int, device: torch.device) -> Tensor:
    """``valid`` as a ``(B, N)`` bool mask: given as a mask, as ``(B,)`` counts, or None (all valid)."""
    if valid is None:
        return torch.ones(B, N, dtype=torch.bool, device=device)
    if not isinstance(valid, Tensor):
        raise TypeError(f"valid must be None, a (B, N) bool tensor or a (B,) count tensor, got {type(valid)}")
    if valid.dtype == torch.bool:
        if tuple(valid.shape) != (B, N):
            raise ValueError(f"valid as a mask must have shape (B, N) = {(B, N)}, got {tuple(valid.shape)}")
        return valid.to(device)
    if valid.is_floating_point() or valid.is_complex():
        raise TypeError(f"valid must be a bool mask (B, N) or integer counts (B,), got dtype {valid.dtype}")
    if tuple(valid.shape) != (B,):
        raise ValueError(f"valid as counts must have shape (B,) = ({B},), got {tuple(valid.shape)}")
    if bool(((valid < 0) | (valid > N)).any()):
        raise ValueError(f"valid counts must lie in [0, N = {N}], got {valid.tolist()}")
    return torch.arange(N, device=device).unsqueeze(0) < valid.to(device).unsqueeze(1)


def _check_points(points: Tensor, name: str = "points") -> None:
    if not isinstance(points, Tensor):
        raise TypeError(f"{name} must be a tensor of shape (B, N, 2), got {type(points).__name__}")
    if points.dim() != 3 or points.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (B, N, 2), got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {points.dtype}")


def _check_sigma(sigma: float) -> float:
    if isinstance(sigma, bool) or not isinstance(sigma, int | float) or not math.isfinite(sigma):
        raise TypeError(f"sigma must be a finite Python number, got {sigma!r}")
    if sigma < SIGMA_MIN:
        raise ValueError(f"sigma must be >= {SIGMA_MIN} px, got {sigma!r}")
    return float(sigma)


def render_heatmap(
    points: Tensor, size: tuple[int, int], sigma: float = 5.0, valid: Tensor | None = None
) -> Tensor:
    r"""Render a batch of point sets as mixtures of truncated, normalised Gaussians (paper §3.3).

    Each person ``j`` at the exact, sub-pixel position :math:`c_j = (u_j, v_j)` contributes

    .. math::
        G_j(p) = \frac{g_j(p)}{\sum_{p' \in D_j \cap \Omega} g_j(p')}\,[p \in D_j \cap \Omega], \qquad
        g_j(p) = \exp\!\left(-\frac{\lVert p - c_j \rVert^2}{2\sigma^2}\right),

    where ``p`` runs over integer pixel centres, :math:`D_j = \{p : \lVert p - c_j\rVert \le 3\sigma\}` is
    the truncation disc around the exact centre (it fits in a ``(2K+1)²`` patch with
    ``K = floor(3σ + 1/2)``: the 31×31 kernel at σ = 5) and :math:`\Omega` is the map. So every person whose
    centre lies inside the map contributes exactly 1 to the map's sum, also at the border, where the
    Gaussian is renormalised over the part of its disc inside the map. A centre is inside when its nearest
    pixel ``(floor(u + 1/2), floor(v + 1/2))`` is a pixel of the map, i.e.
    ``-1/2 <= u < W - 1/2`` and ``-1/2 <= v < H - 1/2``; people outside contribute nothing, not even the
    part of their disc that overlaps the map.

    Batched without a Python loop over people: the ``(B, N, 2K+1, 2K+1)`` patches are computed at once and
    scatter-added. Differentiable with respect to ``points`` (the truncation and the out-of-map cut are
    piecewise constant in the positions, so the gradient is that of the smooth part).

    Args:
        points: ``(B, N, 2)`` pixel coordinates ``(u, v)`` (column, row), floating point; padded entries
            (invalid per ``valid``) may hold anything, NaN included.
        size: ``(H, W)`` of the output map.
        sigma: standard deviation in pixels, ``>= 0.25``; the paper uses 5.
        valid: ``None`` (every point is a person), a ``(B, N)`` bool mask, or ``(B,)`` integer counts
            (the first ``counts[b]`` points of image ``b`` are people).

    Returns:
        ``(B, 1, H, W)`` heatmap in the dtype and on the device of ``points``; the sum of image ``b`` is the
        number of its valid people whose centre is inside the map (up to rounding).

    Raises:
        TypeError / ValueError: wrong shapes or dtypes, non-finite valid points, ``sigma < 0.25``.

    Example:
        >>> pts = torch.tensor([[[10.3, 20.7], [100.0, 50.0]]])
        >>> m = render_heatmap(pts, (64, 128))
        >>> m.shape, round(float(m.sum()), 5)
        (torch.Size([1, 1, 64, 128]), 2.0)
    """
    _check_points(points)
    H, W = _size_tuple(size)
    sigma = _check_sigma(sigma)
    B, N = points.shape[0], points.shape[1]
    mask = _validity(valid, B, N, points.device)
    if not bool(torch.isfinite(points[mask]).all()):
        raise ValueError("points must be finite where valid")
    # Padding may hold NaN: replace it before any arithmetic so neither values nor gradients see it.
    pts = torch.where(mask.unsqueeze(-1), points, torch.zeros((), dtype=points.dtype, device=points.device))
    dtype, device = points.dtype, points.device

    K = math.floor(3.0 * sigma + 0.5)
    offs = torch.arange(-K, K + 1, device=device)
    centre = torch.floor(pts.detach() + 0.5)  # nearest pixel (ties go up), (B, N, 2)
    inside = (
        mask
        & (centre[..., 0] >= 0)
        & (centre[..., 0] <= W - 1)
        & (centre[..., 1] >= 0)
        & (centre[..., 1] <= H - 1)
    )
    ci = centre.to(torch.long)
    cols = ci[..., 0, None] + offs  # (B, N, P)
    rows = ci[..., 1, None] + offs
    du = offs.to(dtype) - (pts[..., 0] - centre[..., 0]).unsqueeze(-1)  # pixel centre - exact centre
    dv = offs.to(dtype) - (pts[..., 1] - centre[..., 1]).unsqueeze(-1)
    # The Gaussian is separable; the disc is not. Fold the map bounds and the "inside" flag into the 1-d
    # factors so that only the disc test is done on the (B, N, P, P) patches.
    gu = torch.exp(du * du / (-2.0 * sigma * sigma)) * ((cols >= 0) & (cols < W))
    gv = torch.exp(dv * dv / (-2.0 * sigma * sigma)) * (((rows >= 0) & (rows < H)) & inside.unsqueeze(-1))
    du2, dv2 = du.detach() ** 2, dv.detach() ** 2
    disc = (dv2.unsqueeze(-1) + du2.unsqueeze(-2)) <= (3.0 * sigma) ** 2  # (B, N, P_v, P_u)
    g = gv.unsqueeze(-1) * gu.unsqueeze(-2) * disc
    norm = g.sum(dim=(-1, -2), keepdim=True)
    # The centre pixel is always in the disc, so norm > 0 wherever the person counts.
    g = g / torch.where(norm > 0, norm, torch.ones_like(norm))

    row_base = rows.clamp(0, H - 1) * W + (torch.arange(B, device=device) * (H * W)).view(B, 1, 1)
    flat = row_base.unsqueeze(-1) + cols.clamp(0, W - 1).unsqueeze(-2)
    out = torch.zeros(B * H * W, dtype=dtype, device=device)
    out.index_add_(0, flat.reshape(-1), g.reshape(-1))
    return out.view(B, 1, H, W)
