r"""How far to trust a distance: the ground distance between image points under an uncertain pose.

A calibration (:class:`~sdca_geom.calibration.Calibration`) gives the camera pose ``(h, θ)`` with a
covariance ``Σ``. The ground distance between two image points ``a, b``,
``d = ‖_W H_I(h, θ) a − _W H_I(h, θ) b‖`` (supplement eq. (S6) inverted), then has the first-order
(delta-method) standard deviation ``sd = sqrt(∇dᵀ Σ ∇d)`` with ``∇d = (∂d/∂h, ∂d/∂θ)`` taken exactly by
automatic differentiation through the core's :func:`~sdca_geom.image_to_world`. The probability that
the true distance is below a safe distance ``d0`` is ``Φ((d0 − d) / sd)``. Only the pose uncertainty is
carried; the image points are taken as exact. Computed in float64.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .camera import GroundCamera
from .points import image_to_world

__all__ = ["ground_distance_sd", "pairwise_distance_sd", "probability_closer"]

_F64 = torch.float64


def _covariance(covariance: Tensor, B: int) -> Tensor:
    c = torch.as_tensor(covariance, dtype=_F64)
    if c.dim() == 2:
        c = c[None]
    if c.dim() != 3 or c.shape[-2:] != (2, 2) or c.shape[0] not in (1, B):
        raise ValueError(f"covariance: expected (2, 2) or ({B}, 2, 2) (height, pitch), got {tuple(c.shape)}")
    if not bool(torch.isfinite(c).all()):
        raise ValueError("covariance: expected finite values")
    return c.expand(B, 2, 2)


def ground_distance_sd(
    points_a: Tensor, points_b: Tensor, camera: GroundCamera, covariance: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    r"""Ground distance between image points and its standard deviation under the pose covariance.

    Args:
        points_a, points_b: ``(B, M, 2)`` or ``(M, 2)`` image pixels ``(u, v)``; pair ``m`` is
            ``(points_a[m], points_b[m])``.
        camera: ``B`` cameras (or one, shared).
        covariance: ``(2, 2)`` or ``(B, 2, 2)`` covariance of ``(height, pitch)`` in m and rad.

    Returns:
        ``(distance, sd, valid)``, each ``(B, M)`` (``(M,)`` for unbatched points): metres, metres and
        bool. ``valid`` is False where a point is above the horizon (no ground point); there the
        distance and sd are ``+inf``.

    Raises:
        ValueError: shapes that do not pair up, a covariance of the wrong shape or not finite.
    """
    a = torch.as_tensor(points_a, dtype=_F64)
    b = torch.as_tensor(points_b, dtype=_F64)
    unbatched = a.dim() == 2
    if unbatched:
        a, b = a[None], b[None]
    if a.dim() != 3 or a.shape[-1] != 2 or a.shape != b.shape:
        raise ValueError(
            f"points_a, points_b: expected two (B, M, 2) or (M, 2) tensors of one shape, got "
            f"{tuple(points_a.shape)} and {tuple(points_b.shape)}"
        )
    cam = camera.to(_F64)
    B = max(a.shape[0], cam.batch_size)
    if a.shape[0] not in (1, B) or cam.batch_size not in (1, B):
        raise ValueError(f"points have batch size {a.shape[0]} but the camera has {cam.batch_size}")
    M = a.shape[1]
    a, b = a.expand(B, M, 2), b.expand(B, M, 2)
    cov = _covariance(covariance, B)
    # One copy of the pose per pair: one reverse pass gives every pair's gradient.
    per = lambda x: x.detach().expand(B)[:, None].expand(B, M).reshape(-1)
    with torch.enable_grad():
        h = per(cam.height).clone().requires_grad_(True)
        th = per(cam.pitch).clone().requires_grad_(True)
        pts = torch.stack([a, b], 2).reshape(B * M, 2, 2)
        ground, front = image_to_world(pts, h, th, per(cam.fu), per(cam.fv), per(cam.uc), per(cam.vc))
        diff = ground[:, 0] - ground[:, 1]
        d2 = (diff * diff).sum(-1)
        # sqrt with a zero gradient at d = 0 (coincident points are 0 m apart under any pose).
        d = torch.sqrt(d2.clamp_min(1e-300))
        dh, dt = torch.autograd.grad(d.sum(), [h, th])
    grad = torch.stack([dh, dt], -1).reshape(B, M, 2)
    var = torch.einsum("bmp,bpq,bmq->bm", grad, cov, grad).clamp_min(0.0)
    valid = front.all(-1).reshape(B, M)
    inf = torch.full((B, M), math.inf, dtype=_F64)
    dist = torch.where(valid, d.detach().reshape(B, M), inf)
    sd = torch.where(valid, var.sqrt(), inf)
    if unbatched:
        return dist[0], sd[0], valid[0]
    return dist, sd, valid


def pairwise_distance_sd(
    points: Tensor, camera: GroundCamera, covariance: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`ground_distance_sd` for every pair of ``(N, 2)`` points of one camera: ``(N, N)`` each."""
    p = torch.as_tensor(points, dtype=_F64)
    if p.dim() != 2 or p.shape[-1] != 2:
        raise ValueError(f"points: expected (N, 2), got {tuple(p.shape)}")
    if camera.batch_size != 1:
        raise ValueError(f"camera: expected one camera, got {camera.batch_size}")
    N = p.shape[0]
    ia, ib = torch.triu_indices(N, N, offset=1)
    d, s, v = ground_distance_sd(p[ia], p[ib], camera, covariance)
    D = torch.zeros(N, N, dtype=_F64)
    S = torch.zeros(N, N, dtype=_F64)
    V = torch.ones(N, N, dtype=torch.bool)
    for X, x in ((D, d), (S, s), (V, v)):
        X[ia, ib] = x
        X[ib, ia] = x
    return D, S, V


def probability_closer(distance: Tensor, sd: Tensor, safe_distance: float = 1.5) -> Tensor:
    r"""Probability that the true distance is below ``safe_distance``: :math:`\Phi((d_0 - d) / sd)`.

    With ``sd = 0`` it is 1 below ``d0``, 0 above and 0.5 at ``d0``; an infinite distance (no ground
    point) gives 0.

    Args:
        distance, sd: metres, broadcastable tensors (e.g. from :func:`ground_distance_sd`).
        safe_distance: ``d0`` in metres (1.5 m, the paper's).

    Example:
        >>> probability_closer(torch.tensor([1.0, 1.5, 2.0]), torch.tensor([0.0, 0.5, 0.0]))
        tensor([1.0000, 0.5000, 0.0000], dtype=torch.float64)
    """
    if not (isinstance(safe_distance, int | float) and math.isfinite(safe_distance) and safe_distance > 0):
        raise ValueError(f"safe_distance: expected a positive number of metres, got {safe_distance!r}")
    d = torch.as_tensor(distance, dtype=_F64)
    s = torch.as_tensor(sd, dtype=_F64)
    if bool((s < 0).any()):
        raise ValueError("sd: expected non-negative standard deviations")
    gap = safe_distance - d
    step = torch.where(gap > 0, 1.0, torch.where(gap < 0, 0.0, 0.5)).to(_F64)
    z = gap / torch.where(s > 0, s, torch.ones_like(s))
    p = torch.where((s > 0) & torch.isfinite(d) & torch.isfinite(s), torch.special.ndtr(z), step)
    return torch.where(torch.isfinite(d), p, torch.zeros_like(p))
