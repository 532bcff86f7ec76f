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
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from ._checks import check_number, check_shape, check_size, check_tensor, check_value
from .camera import GroundCamera

__all__ = ["BEVPoints", "bev_points", "heatmap_peaks", "render_bev_map", "render_heatmap"]

#: Smallest accepted ``sigma``: the truncation disc of radius ``3 sigma`` must always contain the pixel
#: nearest to the centre (at most ``sqrt(2)/2`` px away), otherwise a person could render as nothing.
SIGMA_MIN = 0.25


def _validity(valid: Tensor | None, B: int, N: int, device: torch.device) -> Tensor:
    """``valid`` as a ``(B, N)`` bool mask: given as a mask, as ``(B,)`` counts, or None (all valid)."""
    if valid is None:
        return torch.ones(B, N, dtype=torch.bool, device=device)
    if not isinstance(valid, Tensor):
        raise TypeError(f"valid must be None, a (B, N) bool tensor or a (B,) count tensor, got {type(valid)}")
    if valid.dtype == torch.bool:
        check_shape(valid, "valid as a mask", ["B", "N"], {"B": B, "N": N})
        return valid.to(device)
    if valid.is_floating_point() or valid.is_complex():
        raise TypeError(f"valid must be a bool mask (B, N) or integer counts (B,), got dtype {valid.dtype}")
    check_shape(valid, "valid as counts", ["B"], {"B": B})
    check_value((valid >= 0) & (valid <= N), f"valid counts must lie in [0, N = {N}]", valid)
    return torch.arange(N, device=device).unsqueeze(0) < valid.to(device).unsqueeze(1)


def _check_points(points: Tensor, name: str = "points") -> dict[str, int]:
    return check_tensor(points, name, ["B", "N", "2"], dtype="floating")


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
    H, W = check_size(size, "size")
    sigma = check_number(sigma, "sigma", ge=SIGMA_MIN, what=f"a finite number >= {SIGMA_MIN} px")
    B, N = points.shape[0], points.shape[1]
    mask = _validity(valid, B, N, points.device)
    check_value(torch.isfinite(points).all(dim=-1) | ~mask, "points must be finite where valid")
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


class BEVPoints(NamedTuple):
    """Feet mapped to the ground: BEV pixels, world metres and which of them are people."""

    bev: Tensor  #: ``(B, N, 2)`` BEV pixel coordinates ``(u^B, v^B)``.
    world: Tensor  #: ``(B, N, 2)`` ground-plane world coordinates ``(x, y)`` in metres.
    valid: Tensor  #: ``(B, N)`` bool: a valid input point whose ray meets the ground in front of the camera.


def bev_points(
    feet_points: Tensor, camera: GroundCamera, bev_size: tuple[int, int], valid: Tensor | None = None
) -> BEVPoints:
    r"""Annotated feet in the image → BEV pixels :math:`{}_I H_B^{-1} q` (inverse of paper eq. 4) and metres.

    Args:
        feet_points: ``(B, N, 2)`` image pixels ``(u, v)`` of the feet, in pixels of the image that the
            camera's intrinsics refer to; padded entries may hold anything.
        camera: ``B`` cameras (or one, shared by the batch).
        bev_size: ``(H_B, W_B)``.
        valid: ``None``, a ``(B, N)`` bool mask or ``(B,)`` counts, as in :func:`render_heatmap`.

    Returns:
        :class:`BEVPoints` ``(bev, world, valid)``; ``valid`` also drops feet at or above the horizon (their
        ray never meets the ground in front of the camera). Where ``valid`` is False the coordinates are
        meaningless.
    """
    _check_points(feet_points, "feet_points")
    if not isinstance(camera, GroundCamera):
        raise TypeError(f"camera must be a GroundCamera, got {type(camera).__name__}")
    size = check_size(bev_size)
    B, N = feet_points.shape[0], feet_points.shape[1]
    if camera.batch_size not in (1, B):
        raise ValueError(f"feet_points have batch size {B} but camera has {camera.batch_size}")
    mask = _validity(valid, B, N, feet_points.device)
    pts = feet_points.to(camera.dtype)
    pts = torch.where(mask.unsqueeze(-1), pts, torch.zeros((), dtype=pts.dtype, device=pts.device))
    bev, front_b = camera.image_to_bev(pts, size)
    world, front_w = camera.image_to_world(pts)
    return BEVPoints(bev, world, mask & front_b & front_w)


def render_bev_map(
    feet_points: Tensor,
    camera: GroundCamera,
    bev_size: tuple[int, int],
    sigma: float = 5.0,
    valid: Tensor | None = None,
) -> Tensor:
    r"""The BEV location map :math:`M_{BEV}` of annotated feet (paper §3.3): :func:`bev_points` followed by
    :func:`render_heatmap` on the BEV grid (σ in BEV pixels, 5 in the paper).

    Returns:
        ``(B, 1, H_B, W_B)`` in the camera's dtype; it sums to the number of valid people whose BEV position
        falls inside the map.
    """
    pts = bev_points(feet_points, camera, bev_size, valid)
    return render_heatmap(pts.bev, check_size(bev_size), sigma=sigma, valid=pts.valid)


#: The shape of every map of the protocol: heatmaps, BEV maps, risk maps and masks.
MAP_SHAPE = ("B", "1", "H", "W")


def heatmap_peaks(heatmap: Tensor, nms_size: int = 5, threshold: float = 1e-3) -> list[Tensor]:
    r"""Peak pixels of a batch of heatmaps: the protocol's non-maximum suppression (paper §3.4).

    A pixel is a candidate when it equals the maximum of the ``nms_size × nms_size`` window centred on it
    (the window is cut at the map border, i.e. the map is padded with ``-inf``, so people at the border are
    kept) and its value is strictly above ``threshold``. Candidates that touch (8-connectivity) form a
    plateau of equal values (two touching candidates are each other's window maximum, so they are equal);
    each plateau gives one peak, represented by its first pixel in raster order (smallest row, then
    smallest column). Equal maxima that do not touch are separate peaks.

    Unlike :func:`kornia.geometry.subpix.nms2d`, the border is seen and ties are kept once.

    Args:
        heatmap: ``(B, 1, H, W)``, finite.
        nms_size: odd window size in pixels (5 in the paper).
        threshold: peaks must be ``> threshold`` (1e-3 in the paper), compared exactly whatever the dtype.

    Returns:
        ``B`` tensors of shape ``(K_b, 2)``, int64 pixel coordinates ``(u, v)`` (column, row), in raster
        order.

    Example:
        >>> m = torch.zeros(1, 1, 5, 6)
        >>> m[0, 0, 0, 0] = m[0, 0, 3, 4] = m[0, 0, 3, 5] = 1.0
        >>> heatmap_peaks(m)[0].tolist()
        [[0, 0], [4, 3]]
    """
    check_tensor(heatmap, "heatmap", MAP_SHAPE, dtype="floating")
    check_number(nms_size, "nms_size", integer=True, gt=0, odd=True, what="a positive odd integer")
    threshold = check_number(threshold, "threshold")
    check_value(torch.isfinite(heatmap), "heatmap must be finite (no NaN or inf)")
    x = heatmap.detach()[:, 0]
    cand = (x == _window_max(x, nms_size)) & _compare(x, threshold, strict=True)
    nz = torch.nonzero(cand)  # (K, 3): b, v, u in raster order
    if nz.shape[0] > 0:
        nz = nz[_first_of_each_plateau(cand, nz)]
    counts = torch.bincount(nz[:, 0], minlength=x.shape[0]).tolist()
    return list(torch.split(nz[:, [2, 1]], counts))


def _compare(x: Tensor, threshold: float, strict: bool) -> Tensor:
    """``x > threshold`` (``strict``) or ``x >= threshold`` with the real number ``threshold``, exactly.

    A plain comparison rounds the threshold to ``x``'s dtype first (1e-3 becomes 1.0000000475e-3 in
    float32), so a float32 and a float64 copy of one map could disagree.
    """
    t = torch.tensor(threshold, dtype=x.dtype).item()
    if t > threshold or (t == threshold and not strict):
        return x >= t
    return x > t


def _window_max(x: Tensor, size: int) -> Tensor:
    """Maximum over the ``size × size`` window centred on each pixel of ``(B, H, W)``, cut at the border.

    Equal to ``F.max_pool2d(x, size, 1, size // 2)`` (which pads with ``-inf``), computed separably with
    shifted maxima (``2 (size - 1)`` elementwise maxima per pixel instead of ``size²`` window reads).
    """
    r = size // 2
    if r == 0:
        return x
    H, W = x.shape[-2:]
    xp = F.pad(x, (0, 0, r, r), value=float("-inf"))
    m = xp[..., 0:H, :]
    for i in range(1, size):
        m = torch.maximum(m, xp[..., i : i + H, :])
    mp = F.pad(m, (r, r), value=float("-inf"))
    m = mp[..., 0:W]
    for i in range(1, size):
        m = torch.maximum(m, mp[..., i : i + W])
    return m


_NEIGHBOURS = [(dv, du) for dv in (-1, 0, 1) for du in (-1, 0, 1) if (dv, du) != (0, 0)]


def _first_of_each_plateau(cand: Tensor, nz: Tensor) -> Tensor:
    """Boolean selector over the candidates ``nz`` (raster order): the first pixel of each 8-connected
    component of ``cand``. Works on the (sparse) candidate list, not on the whole map."""
    B, H, W = cand.shape
    K = nz.shape[0]
    b, v, u = nz[:, 0:1], nz[:, 1:2] + 1, nz[:, 2:3] + 1  # +1: coordinates in the 1-px padded map
    dv = torch.tensor([o[0] for o in _NEIGHBOURS], device=cand.device)
    du = torch.tensor([o[1] for o in _NEIGHBOURS], device=cand.device)
    padded = torch.zeros(B, H + 2, W + 2, dtype=torch.bool, device=cand.device)
    padded[:, 1:-1, 1:-1] = cand
    if not bool(padded[b, v + dv, u + du].any()):
        return torch.ones(K, dtype=torch.bool, device=cand.device)  # no plateau larger than one pixel
    index = torch.full((B, H + 2, W + 2), -1, dtype=torch.long, device=cand.device)
    own = torch.arange(K, device=cand.device)
    index[b[:, 0], v[:, 0], u[:, 0]] = own
    nbr = index[b, v + dv, u + du]  # (K, 8), -1 where the neighbour is not a candidate
    has = nbr >= 0
    nbr = nbr.clamp(min=0)
    # Min-label propagation with pointer jumping; labels are candidate indices, so the smallest label of
    # a component is its first pixel in raster order.
    label = own
    while True:
        nxt = torch.minimum(label, torch.where(has, label[nbr], K).amin(dim=1))
        nxt = nxt[nxt]
        if torch.equal(nxt, label):
            return label == own
        label = nxt
