r"""Local and global infection-risk measures on the BEV map (BEV-Net paper §3.4).

* :func:`risk_map`: :math:`R = M_{BEV} * K` (paper eq. 7), ``K`` the disc of radius :math:`r = d_0 / s` BEV
  pixels (the count of people within the safe distance of each ground point), each image with its own radius.
* :func:`risk_mask`: :math:`R \ge r_0` (``r_0 = 1.8``: a point with at least two people within ``d_0``).
* :func:`global_risk` (paper eq. 8): :math:`R_g = \frac{1}{s^2 H W}\sum_{R \ge r_0} M_{BEV}`, people in
  violation per square metre.
* :func:`individual_risk`: the local risk at each person's BEV pixel.
* :func:`violating_pairs`: the pairs of people closer than ``d_0``, with their distances.

Disc convention: the kernel holds the integer offsets ``(du, dv)`` with ``du² + dv² <= r²``, ``r`` computed
in float64 as ``safe_distance / scale``; pixels outside the map count as empty (zero padding). See
``docs/protocol.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from ._checks import check_nonnegative, check_number, check_shape, check_tensor, check_value
from .heatmaps import MAP_SHAPE, _compare

__all__ = ["global_risk", "individual_risk", "risk_map", "risk_mask", "violating_pairs"]


def _check_map(x: Tensor, name: str, sizes: dict[str, int] | None = None) -> dict[str, int]:
    """A finite floating ``(B, 1, H, W)`` map; returns its named sizes."""
    dims = check_tensor(x, name, MAP_SHAPE, dtype="floating", sizes=sizes)
    check_value(torch.isfinite(x), f"{name} must be finite (no NaN or inf)")
    return dims


def _check_distance(d: float, name: str = "safe_distance") -> float:
    return check_number(d, name, gt=0, what="a positive finite number of metres")


def _scale_tensor(scale: float | Tensor, batch: int, device: torch.device) -> Tensor:
    """``scale`` as a float64 ``(B,)`` tensor of positive, finite metres per BEV pixel."""
    if isinstance(scale, Tensor):
        if not scale.is_floating_point():
            raise TypeError(f"scale must be a floating-point tensor or a number, got dtype {scale.dtype}")
        s = scale.detach().to(device=device, dtype=torch.float64)
    else:
        s = torch.tensor(check_number(scale, "scale", finite=False), dtype=torch.float64, device=device)
    if s.dim() > 1 or (s.dim() == 1 and s.shape[0] not in (1, batch)):
        raise ValueError(f"scale must be a scalar or have shape (B,) = ({batch},), got {tuple(s.shape)}")
    s = s.reshape(-1).expand(batch)
    check_value(torch.isfinite(s) & (s > 0), "scale must be positive and finite (metres per BEV pixel)", s)
    return s


def _fast_len(n: int) -> int:
    """Smallest integer >= n whose prime factors are 2, 3 and 5 (fast FFT sizes)."""
    best = 1 << max(0, (n - 1).bit_length())
    p5 = 1
    while p5 < best:
        p35 = p5
        while p35 < best:
            q = p35
            while q < n:
                q *= 2
            best = min(best, q)
            p35 *= 3
        p5 *= 5
    return best


def risk_map(bev_map: Tensor, scale: float | Tensor, safe_distance: float = 1.5) -> Tensor:
    r"""Local risk :math:`R = M_{BEV} * K` (paper eq. 7) with a disc of radius ``safe_distance / scale``.

    ``R(u, v)`` is the mass of the map within the safe distance of the ground point ``(u, v)``: the number
    of people within ``d_0`` for a map whose people sum to 1 each. The disc holds the integer offsets with
    ``du² + dv² <= r²``; outside the map is empty. Each image has its own radius.

    Computed in float64 by a batched FFT convolution, zero-padded so that nothing wraps around: exact up to
    the FFT's rounding, and the cost does not grow with the radius (radii reach hundreds of pixels for
    low, steep cameras), unlike a direct convolution. Differentiable with respect to ``bev_map``. An empty
    batch gives an empty result.

    Args:
        bev_map: ``(B, 1, H, W)`` BEV location map, finite.
        scale: metres per BEV pixel, a positive number or ``(B,)`` tensor (not differentiated).
        safe_distance: ``d_0`` in metres (1.5 in the paper).

    Returns:
        ``(B, 1, H, W)`` in the dtype of ``bev_map``; non-negative where ``bev_map`` is.

    Example:
        >>> from sdca_geom import render_heatmap
        >>> people = torch.tensor([[[20.0, 20.0], [30.0, 20.0]]], dtype=torch.float64)
        >>> m = render_heatmap(people, (40, 64), sigma=1.0)
        >>> r = risk_map(m, scale=0.1)  # d0 = 1.5 m is 15 px: the two are 10 px (1 m) apart
        >>> round(float(r[0, 0, 20, 20]), 6), round(float(r[0, 0, 20, 55]), 6)
        (2.0, 0.0)
    """
    _check_map(bev_map, "bev_map")
    d0 = _check_distance(safe_distance)
    s = _scale_tensor(scale, bev_map.shape[0], bev_map.device)
    out = _disc_sum(bev_map.to(torch.float64), (d0 / s) ** 2)
    # The FFT's rounding noise around true zeros: clamped where the map is non-negative (a tensor
    # condition, so nothing is read back to the host).
    out = torch.where((bev_map >= 0).all(), out.clamp_min(0.0), out)
    return out.to(bev_map.dtype)


def _disc_sum(x: Tensor, r2: Tensor) -> Tensor:
    """Sum of ``x (B, C, H, W)`` over the disc ``du² + dv² <= r2[b]`` around each pixel (zero padding).

    One kernel FFT per image serves all its channels (the evaluation stacks prediction and ground truth).
    """
    B, _, H, W = x.shape
    if x.numel() == 0:  # an empty batch (or map): nothing to sum, and the FFT refuses empty sizes
        return x.new_zeros(x.shape)
    if torch.compiler.is_compiling():
        # The radius is data: size the transform for the largest disc that matters, the whole map.
        Ry, Rx = H - 1, W - 1
    else:
        # Largest offset in any disc (+1 guards the square root's rounding; the kernel test is d² <= r²).
        R = math.floor(math.sqrt(float(r2.max()))) + 1
        # Offsets beyond the map never reach another pixel of it: crop the kernel there.
        Ry, Rx = min(R, H - 1), min(R, W - 1)
    N1, N2 = _fast_len(H + Ry), _fast_len(W + Rx)  # >= H + Ry: no circular wrap into the output
    dev = x.device
    dy = (torch.arange(N1, device=dev) + N1 // 2) % N1 - N1 // 2
    dx = (torch.arange(N2, device=dev) + N2 // 2) % N2 - N2 // 2
    d2 = (dy.unsqueeze(-1) ** 2 + dx.unsqueeze(0) ** 2).to(torch.float64)
    crop = (dy.abs() <= Ry).unsqueeze(-1) & (dx.abs() <= Rx).unsqueeze(0)
    kernel = ((d2 <= r2.view(B, 1, 1)) & crop).to(x.dtype)
    spec = torch.fft.rfft2(x, s=(N1, N2)) * torch.fft.rfft2(kernel).unsqueeze(1)
    return torch.fft.irfft2(spec, s=(N1, N2))[..., :H, :W]


def risk_mask(risk: Tensor, threshold: float = 1.8) -> Tensor:
    r"""Risk mask :math:`R \ge r_0` (paper §3.4; ``r_0 = 1.8``).

    Args:
        risk: ``(B, 1, H, W)`` local risk from :func:`risk_map`.
        threshold: ``r_0``, people within ``d_0``.

    Returns:
        ``(B, 1, H, W)`` bool; the threshold is compared exactly whatever the dtype of ``risk``.
    """
    _check_map(risk, "risk")
    return _compare(risk, check_number(threshold, "threshold"), strict=False)


def global_risk(
    bev_map: Tensor, mask: Tensor, scale: float | Tensor, roi_mask: Tensor | None = None
) -> Tensor:
    r"""Global risk :math:`R_g = \frac{1}{s^2 H W} \sum_{u,v:\,R(u,v) \ge r_0} M_{BEV}(u, v)` (paper eq. 8).

    People in violation of the safe distance per square metre of the BEV canvas. With ``roi_mask`` the
    denominator is instead the visible ground area ``s² · |roi|`` (an option; the paper divides by the
    whole canvas); an empty ``roi_mask`` gives 0.

    Args:
        bev_map: ``(B, 1, H, W)`` BEV location map, finite and non-negative (a density of people; a
            negative value would count as people taken away).
        mask: ``(B, 1, H, W)`` bool risk mask from :func:`risk_mask`.
        scale: metres per BEV pixel, a positive number or ``(B,)``.
        roi_mask: optional ``(B, 1, H, W)`` bool, the BEV pixels that see visible ground.

    Returns:
        ``(B,)`` in people per square metre, float64.
    """
    dims = _check_map(bev_map, "bev_map")
    check_nonnegative(" (a density of people per BEV pixel)", bev_map=bev_map)
    B, _, H, W = bev_map.shape
    check_tensor(mask, "mask", MAP_SHAPE, dtype="bool", sizes=dims)
    s = _scale_tensor(scale, B, bev_map.device)
    total = (bev_map.to(torch.float64) * mask).sum(dim=(1, 2, 3))
    if roi_mask is None:
        return total / (s * s * (H * W))
    check_tensor(roi_mask, "roi_mask", MAP_SHAPE, dtype="bool", sizes=dims)
    pixels = roi_mask.sum(dim=(1, 2, 3)).to(torch.float64)
    return torch.where(pixels > 0, total / (s * s * pixels.clamp_min(1.0)), torch.zeros_like(total))


def individual_risk(risk: Tensor, points: Sequence[Tensor] | Tensor) -> list[Tensor]:
    """The local risk at each person's BEV pixel.

    Args:
        risk: ``(B, 1, H, W)`` from :func:`risk_map`.
        points: per image a ``(K_b, 2)`` tensor of BEV pixel coordinates ``(u, v)`` (e.g. from
            :func:`sdca_geom.heatmap_peaks`), or one ``(B, K, 2)`` tensor. Floating coordinates are rounded
            to the nearest pixel (``floor(x + 1/2)``).

    Returns:
        ``B`` tensors of shape ``(K_b,)`` in the dtype of ``risk``.

    Raises:
        ValueError: a point outside the map, or a number of point sets other than ``B``.
    """
    _check_map(risk, "risk")
    B, _, H, W = risk.shape
    if isinstance(points, Tensor):
        check_shape(points, "points as one tensor", ["B", "K", "2"])
        points = list(points)
    if len(points) != B:
        raise ValueError(f"points must hold one point set per image ({B}), got {len(points)}")
    out = []
    for b, p in enumerate(points):
        check_tensor(p, f"points[{b}]", ["K", "2"])
        pi = torch.floor(p + 0.5).long() if p.is_floating_point() else p.long()
        u, v = pi[:, 0].to(risk.device), pi[:, 1].to(risk.device)
        inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        check_value(inside, f"points[{b}] has pixels outside the {H}x{W} map")
        out.append(risk[b, 0, v, u])
    return out


def violating_pairs(
    world_points: Tensor | Sequence[Tensor], safe_distance: float = 1.5
) -> tuple[Tensor, Tensor] | list[tuple[Tensor, Tensor]]:
    """The pairs of people closer than ``safe_distance`` (strictly), with their distances.

    Args:
        world_points: ``(N, 2)`` ground-plane positions in metres, or a sequence of them (one per image).
        safe_distance: ``d_0`` in metres.

    Returns:
        ``(pairs, distances)``: ``(P, 2)`` int64 indices ``i < j`` in lexicographic order and ``(P,)``
        distances in metres; a list of such tuples for a sequence input.

    Example:
        >>> pairs, dist = violating_pairs(torch.tensor([[0.0, 0.0], [1.0, 0.0], [5.0, 0.0]]))
        >>> pairs.tolist(), dist.tolist()
        ([[0, 1]], [1.0])
    """
    d0 = _check_distance(safe_distance)
    if not isinstance(world_points, Tensor):
        return [violating_pairs(p, d0) for p in world_points]
    check_tensor(world_points, "world_points", ["N", "2"], dtype="floating")
    check_value(torch.isfinite(world_points), "world_points must be finite")
    N = world_points.shape[0]
    pairs, dists = [], []
    rows = max(1, (1 << 22) // max(N, 1))  # bound the memory of a block of distances
    for start in range(0, N, rows):
        block = world_points[start : start + rows]
        d = torch.linalg.vector_norm(block.unsqueeze(1) - world_points.unsqueeze(0), dim=-1)
        i = torch.arange(start, start + block.shape[0], device=world_points.device).unsqueeze(1)
        j = torch.arange(N, device=world_points.device).unsqueeze(0)
        ii, jj = torch.nonzero((d < d0) & (j > i), as_tuple=True)
        pairs.append(torch.stack([ii + start, jj], dim=-1))
        dists.append(d[ii, jj])
    if not pairs:
        return torch.zeros(0, 2, dtype=torch.long, device=world_points.device), world_points.new_zeros(0)
    return torch.cat(pairs), torch.cat(dists)
