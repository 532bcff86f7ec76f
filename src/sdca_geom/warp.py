r"""The BEV-Transform: differentiable warps of image-view feature maps onto the BEV grid (paper §4.2, 4.3).

Backward sampling (paper eq. grid_transform): every BEV pixel ``(u^B, v^B)`` is mapped by the
image-from-BEV homography :math:`{}_I H_B` of a plane at height ``h0`` to an image point ``(u, v)``, and
the feature map is read there with bilinear interpolation. Conventions (``docs/warp.md``):

* pixel centres are integers (``align_corners=True``), intrinsics are in pixels of the warped map;
* **zero** outside the image (bilinear taps outside the image read zero, as ``grid_sample`` with
  ``padding_mode="zeros"``) and wherever the plane point is not in front of the camera (depth, the third
  homogeneous coordinate of :math:`{}_I H_B [u^B, v^B, 1]^\top`, is ``≤ 0``);
* the warp is used with *predicted* poses, so for any finite pose it returns finite values and
  gradients: the pitch is clamped into ``[PITCH_MIN, π/2]`` and the camera height to at least
  :data:`HEIGHT_MIN` (gradients pass where the value was not clamped, as with :func:`torch.clamp`).
  Shapes, dtypes, sizes and non-finite values still raise.

The fast path is a 4-tap gather over the features' pixel rows (channels-last: a view, NCHW: a tiled
transposed copy), :func:`torch.nn.functional.embedding_bag` with per-tap bilinear weights, which
reads each tap's ``C`` contiguous values and writes every output value once. Its gradient is exact: for
the features a gather over the taps sorted by table row (:class:`_TableGrad`), for the sampling
coordinates and hence the pose through the tap weights. The
separable structure of ``_I H_B`` (image row and depth depend on the BEV row only) keeps the row
quantities ``W_B`` times smaller than the pixel grid. Results are views with channels-last strides
(physically ``(B, M, H_B, W_B, C)``). Design and measurements: ``docs/warp.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from . import homography as _h
from ._checks import (
    PITCH_MAX,
    PITCH_MIN,
    ArgLike,
    bev_size_tuple,
    camera_tensors,
    check_finite,
    check_positive,
    plane_heights_tensor,
)
from .camera import GroundCamera

__all__ = [
    "HEAD_PLANE_HEIGHTS",
    "HEIGHT_MIN",
    "BEVTransform",
    "BEVWarpPlan",
    "GroupBEVTransform",
    "bev_roi_mask",
    "bev_warp",
    "bev_warp_plan",
    "image_warp",
    "warp_homography",
]

#: The head planes of the group BEV-Transform (paper §4.3): 1.1 m, 1.2 m, ..., 1.8 m.
HEAD_PLANE_HEIGHTS: tuple[float, ...] = tuple(round(1.1 + 0.1 * i, 1) for i in range(8))

#: Smallest camera height (metres) the warp uses: predicted heights below it are clamped to it (the BEV
#: scale is proportional to the height, so ``h = 0`` would collapse the BEV map onto one image point).
HEIGHT_MIN = 1e-3


# --------------------------------------------------------------------------------------------------
# Sampling core (unchecked): coordinates -> 4 bilinear taps -> embedding_bag gather.
# --------------------------------------------------------------------------------------------------


def _depth_floor(dtype: torch.dtype) -> float:
    """Depths in ``(0, floor]`` count as "not in front" (``finfo(dtype).tiny ** 0.25``).

    ``dtype`` is the caller's (camera/homography) dtype, in which the gradients come back. The
    coordinate derivatives grow like ``W / depth``; the floor keeps them, and the quotient rule's
    ``X / (w * w)`` of masked-out pixels, many orders below overflow (3e-10 m for float32).
    """
    if dtype in _REDUCED:
        dtype = torch.float32
    return torch.finfo(dtype).tiny ** 0.25


def _project(homography: Tensor, dsize: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """Apply ``(..., 3, 3)`` destination->source homographies to the pixel grid of ``dsize``.

    Returns the homogeneous ``(X, Y, w)``: ``X`` is ``(..., H_d, W_d)``; ``Y`` and ``w`` are
    ``(..., H_d, 1)`` when the first column is ``(·, 0, 0)`` for every matrix (the separable case of
    ``_I H_B`` and ``_B H_I``: the source row and the depth depend on the destination row only), else
    ``(..., H_d, W_d)``. Row-shaped tensors make every row quantity below ``W_d`` times cheaper.
    """
    Hd, Wd = dsize
    ub = torch.arange(Wd, dtype=homography.dtype, device=homography.device)
    vb = torch.arange(Hd, dtype=homography.dtype, device=homography.device).unsqueeze(-1)
    h = homography[..., None, None, :, :]
    X = h[..., 0, 0] * ub + (h[..., 0, 1] * vb + h[..., 0, 2])
    Y = h[..., 1, 1] * vb + h[..., 1, 2]
    w = h[..., 2, 1] * vb + h[..., 2, 2]
    if not bool((homography[..., 1:, 0] == 0).all()):
        Y = Y + h[..., 1, 0] * ub
        w = w + h[..., 2, 0] * ub
    return X, Y, w


def _taps(coord: Tensor, size: int, dtype: torch.dtype, index_dtype: torch.dtype):
    """The two linear-interpolation taps along one axis: ``(j0, j1), (w0, w1)``, each shaped like coord.

    ``coord`` lies in ``[-1, size]`` (clamped: beyond it every tap is outside anyway). Taps outside
    ``[0, size)`` get weight 0 (and zero derivative) and a clamped, valid index: grid_sample's zero
    padding without a padded copy. Weights come in ``dtype``, indices in ``index_dtype``.
    """
    c0 = torch.floor(coord.detach())
    frac = (coord - c0).to(dtype)  # differentiable in coord (floor has zero derivative)
    i0 = c0.to(index_dtype)  # in [-1, size]
    i1 = i0 + 1
    j0, j1 = i0.clamp(0, size - 1), i1.clamp(0, size - 1)
    return (j0, j1), ((1 - frac) * (i0 == j0), frac * (i1 == j1))


#: Bytes in the blocks of the tiled transpose: one cache line.
_TILE_BYTES = 64
#: The tiled transpose goes through a reused buffer of about this many bytes, a few images at a time.
_CHUNK_BYTES = 1 << 22


def _transpose_rows(x: Tensor, B: int, R: int, K: int) -> Tensor:
    """``(B, R, K)`` from a contiguous ``(B, K, R)`` buffer ``x``: a tiled transpose in two copies.

    A one-copy transpose reads (or writes) one element per cache line: ATen's 2-D transposed copy is
    scalar and single-threaded, the generic permuted copy no better. With blocks of ``k`` elements (64
    bytes), the first copy transposes ``k``-row strips (``(K/k, k, R) -> (K/k, R, k)``: ``k`` source
    rows streamed side by side, the destination written in full lines) and the second moves whole
    blocks (``(K/k, R, k) -> (R, K/k, k)``), so each copy reads and writes full cache lines, and ATen
    shares both between torch's threads. The strips go through one reused buffer of a few MiB, a chunk
    of images at a time, which stays in cache and keeps the workspace O(1) (with glibc's default malloc
    an input-sized temporary would be a fresh mmap, faulted in on every call). At the BEV-Net workload
    (8 x 512 x 3072 float32, 2 cores) that is 8-9 ms against 13-19 ms for B 2-D transposes
    (``docs/warp.md``). When ``k`` divides only ``R`` the blocks are taken along ``R`` (the same two
    copies in the other order); when it divides neither, one permuted copy.
    """
    src = x.detach()  # never recorded by autograd: _PixelRows is the op
    out = torch.empty(B, R, K, dtype=src.dtype, device=src.device)
    k = max(1, _TILE_BYTES // src.element_size())
    if K % k == 0:
        tiles, staged = src.view(B, K // k, k, R).transpose(2, 3), out.view(B, R, K // k, k)
        swap = lambda t: t.transpose(1, 2)  # (n, K/k, R, k) -> (n, R, K/k, k)
    elif R % k == 0:
        tiles, staged = src.view(B, K, R // k, k).transpose(1, 2), out.view(B, R // k, k, K)
        swap = lambda t: t.transpose(2, 3)  # (n, R/k, K, k) -> (n, R/k, k, K)
    else:
        return out.copy_(src.view(B, K, R).transpose(1, 2))
    n = max(1, min(B, _CHUNK_BYTES // max(1, R * K * src.element_size())))
    buf = torch.empty((n, *tiles.shape[1:]), dtype=src.dtype, device=src.device)
    for b in range(0, B, n):
        m = min(n, B - b)
        buf[:m].copy_(tiles[b : b + m])
        staged[b : b + m].copy_(swap(buf[:m]))
    return out


class _PixelRows(torch.autograd.Function):
    """Contiguous NCHW ``(B, C, H, W)`` -> ``(B·H·W, C)`` pixel rows; the backward is :class:`_Planes`."""

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        B, C, H, W = x.shape
        ctx.shape = (B, C, H, W)
        return _transpose_rows(x.contiguous(), B, H * W, C).view(B * H * W, C)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        return _Planes.apply(grad, ctx.shape)


class _Planes(torch.autograd.Function):
    """``(B·H·W, C)`` pixel rows -> NCHW ``(B, C, H, W)``: the inverse of :class:`_PixelRows`.

    Each is the other's backward, so gradients of gradients (``create_graph=True``) pass through both.
    """

    @staticmethod
    def forward(ctx, rows: Tensor, shape: tuple[int, int, int, int]) -> Tensor:
        B, C, H, W = shape
        return _transpose_rows(rows.contiguous(), B, C, H * W).view(B, C, H, W)

    @staticmethod
    def backward(ctx, grad: Tensor):
        return _PixelRows.apply(grad), None


def _pixel_rows(features: Tensor) -> Tensor:
    """The ``(B·H·W, C)`` table of pixel rows of C contiguous values that embedding_bag gathers from.

    A view for channels-last input. A strided table (B = 1 makes the reshape of NCHW a transposed view)
    would send embedding_bag down a path over 10x slower, so other layouts are copied.
    """
    B, C, H, W = features.shape
    rows = features.permute(0, 2, 3, 1)
    if rows.is_contiguous():
        return rows.reshape(B * H * W, C)
    if features.is_contiguous() and features.device.type == "cpu":
        return _PixelRows.apply(features)
    return rows.reshape(B * H * W, C).contiguous()


class _TableGrad(torch.autograd.Function):
    """Identity on the gathered rows; its backward gives the table's gradient (the gather's scatter).

    ``embedding_bag``'s own table gradient sorts the taps and then adds one scaled output-gradient row
    per tap (an ``axpy`` of ``C`` values each): 105 ms of the BEV-Net workload's backward, 6.5 ms of the
    small case's. The same sum is a gather too: sorted by table row, the taps of each row form a bag of
    output-gradient rows with the taps' weights, so the forward kernel computes it (48 and 2.4 ms,
    identical values; ``docs/warp.md``). The tap weights' gradient stays with ``embedding_bag``.
    """

    @staticmethod
    def forward(ctx, out: Tensor, table: Tensor, idx: Tensor, wts: Tensor) -> Tensor:
        ctx.save_for_backward(idx, wts)
        ctx.rows = table.shape[0]
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        idx, wts = ctx.saved_tensors
        grad_table = None
        if ctx.needs_input_grad[1]:
            flat = idx.reshape(-1)
            rows, order = torch.sort(flat, stable=True)  # stable: a fixed summation order per row
            taps = idx.shape[1]
            bags = torch.div(order, taps, rounding_mode="floor").to(flat.dtype)
            counts = torch.bincount(rows, minlength=ctx.rows)
            offsets = torch.zeros(ctx.rows, dtype=flat.dtype, device=flat.device)
            torch.cumsum(counts[:-1], 0, out=offsets[1:])
            grad_table = F.embedding_bag(
                bags, grad.contiguous(), offsets, mode="sum", per_sample_weights=wts.reshape(-1)[order]
            )
        return grad, grad_table, None, None


class _WeightGradGuard(torch.autograd.Function):
    """Identity on the tap weights that keeps unsupported second derivatives loud.

    The gather runs on the detached table (its table gradient is :class:`_TableGrad`'s), so the weights'
    gradient, ``<grad_out, tap row>``, would look constant in the table to a second differentiation and
    the cross term d(pose gradient)/d(features) would silently vanish. Under ``create_graph`` this adds
    zeros that depend on the table and raise when differentiated.
    """

    @staticmethod
    def forward(ctx, wts: Tensor, table: Tensor) -> Tensor:
        ctx.save_for_backward(table)
        return wts.view_as(wts)

    @staticmethod
    def backward(ctx, grad: Tensor):
        if torch.is_grad_enabled() and ctx.needs_input_grad[1]:
            (table,) = ctx.saved_tensors
            grad = grad + _SecondOrderError.apply(table, grad)
        return grad, None


class _SecondOrderError(torch.autograd.Function):
    """Zeros shaped like ``like`` that depend on ``table``; differentiating them raises."""

    @staticmethod
    def forward(ctx, table: Tensor, like: Tensor) -> Tensor:
        return torch.zeros_like(like)

    @staticmethod
    def backward(ctx, grad: Tensor):
        raise RuntimeError(
            "bev_warp: the second derivative of the pose gradient with respect to the features is not "
            "supported (embedding_bag's per-sample-weights gradient is differentiable once); second "
            "derivatives through the feature gradient are"
        )


def _gather(idx: Tensor, table: Tensor, wts: Tensor) -> Tensor:
    """``embedding_bag(idx, table, per_sample_weights=wts)``; the table gradient by :class:`_TableGrad`."""
    if not (table.requires_grad and torch.is_grad_enabled()):
        return F.embedding_bag(idx, table, mode="sum", per_sample_weights=wts)
    if wts.requires_grad:
        wts = _WeightGradGuard.apply(wts, table)
    out = F.embedding_bag(idx, table.detach(), mode="sum", per_sample_weights=wts)
    # wts itself, not detached: under create_graph the table gradient stays differentiable in the pose.
    return _TableGrad.apply(out, table, idx, wts)


def _coords(
    X: Tensor, Y: Tensor, w: Tensor, size: tuple[int, int], grad_dtype: torch.dtype, min_depth: float = 0.0
) -> tuple[Tensor, Tensor]:
    """Source coordinates ``(X / w, Y / w)`` clamped into ``[-1, W] × [-1, H]``; -1 where ``w ≤ min_depth``.

    Clamping keeps the integer conversion in range; pixels not in front go to -1, where both taps are
    outside. X and Y are finite (checked homographies), so no NaN can arise.
    """
    H, W = size
    thr = max(float(min_depth), _depth_floor(grad_dtype))
    front = w > thr
    w_safe = torch.where(front, w, 1.0)
    u = torch.where(front, X / w_safe, -1.0).clamp(-1, W)
    v = torch.where(front, Y / w_safe, -1.0).clamp(-1, H)
    return u, v


def _tap_table(
    u: Tensor, v: Tensor, B: int, size: tuple[int, int], dtype: torch.dtype
) -> tuple[Tensor, Tensor]:
    """``(N, 4)`` row indices into the ``(B·H·W, C)`` pixel table and bilinear weights in ``dtype``.

    ``u``: ``(B, M, H_d, W_d)``; ``v``: the same or row-shaped ``(B, M, H_d, 1)``. ``N = B·M·H_d·W_d``.
    """
    H, W = size
    itype = torch.int32 if B * H * W < 2**31 else torch.int64
    (u0, u1), (wu0, wu1) = _taps(u, W, dtype, itype)
    (v0, v1), (wv0, wv1) = _taps(v, H, dtype, itype)
    base = torch.arange(B, device=u.device, dtype=itype).view(B, 1, 1, 1) * (H * W)
    r0, r1 = v0 * W + base, v1 * W + base  # row-shaped in the separable case
    # Four taps per pixel (dv, du); stacking full tensors beats broadcasting over size-2 inner dims.
    idx = torch.stack([r0 + u0, r0 + u1, r1 + u0, r1 + u1], dim=-1).reshape(-1, 4)
    wts = torch.stack([wv0 * wu0, wv0 * wu1, wv1 * wu0, wv1 * wu1], dim=-1).reshape(-1, 4)
    return idx, wts


def _gather_rows(features: Tensor, idx: Tensor, wts: Tensor, dsize: tuple[int, int]) -> Tensor:
    """The gather of ``features (B, C, H, W)`` at the taps: ``(B, M, C, H_d, W_d)``, channels-last strides."""
    B, C = features.shape[:2]
    out = _gather(idx, _pixel_rows(features), wts)
    return out.view(B, -1, *dsize, C).permute(0, 1, 4, 2, 3)


def _sample(
    features: Tensor, X: Tensor, Y: Tensor, w: Tensor, grad_dtype: torch.dtype, min_depth: float = 0.0
) -> Tensor:
    """Bilinear sampling of ``features (B, C, H, W)`` at ``(X / w, Y / w)``; zero where ``w ≤ min_depth``.

    ``X``: ``(B, M, H_d, W_d)``; ``Y, w``: the same or row-shaped ``(B, M, H_d, 1)``; geometry dtype.
    Returns ``(B, M, C, H_d, W_d)`` in the dtype of ``features``, a view of ``(B, M, H_d, W_d, C)``.
    """
    B, _, H, W = features.shape
    u, v = _coords(X, Y, w, (H, W), grad_dtype, min_depth)
    idx, wts = _tap_table(u, v, B, (H, W), features.dtype)
    return _gather_rows(features, idx, wts, tuple(X.shape[2:]))


# --------------------------------------------------------------------------------------------------
# Boundary checks.
# --------------------------------------------------------------------------------------------------

_REDUCED = (torch.float16, torch.bfloat16)


def _check_features(features: object, name: str = "features") -> Tensor:
    if not isinstance(features, Tensor):
        raise TypeError(f"{name} must be a tensor of shape (B, C, H, W), got {type(features).__name__}")
    if features.dim() != 4:
        raise ValueError(f"{name} must have shape (B, C, H, W), got shape {tuple(features.shape)}")
    if not features.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {features.dtype}")
    if features.numel() == 0:
        raise ValueError(f"{name} must be non-empty, got shape {tuple(features.shape)}")
    return features


def _geometry_dtype(device: torch.device) -> torch.dtype:
    # Sampling coordinates are computed in float64 whatever the feature dtype: they are tiny next to the
    # gather, and float32 coordinates (a float32 homography, grid_sample's normalisation round trip)
    # alone cost up to 1e-4 on unit-variance features near the horizon. MPS has no float64.
    return torch.float32 if device.type == "mps" else torch.float64


def _camera(
    features: Tensor | None,
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike | None,
    vc: ArgLike | None,
    plane_heights: object,
    image_size: tuple[int, int],
):
    """Checked, clamped camera tensors, ``(B,)`` each, and ``(B, M)`` plane heights, in float64."""
    H, W = image_size
    named = {
        "height": height,
        "pitch": pitch,
        "fu": fu,
        "fv": fv,
        "uc": W / 2.0 if uc is None else uc,
        "vc": H / 2.0 if vc is None else vc,
    }
    extra: dict[str, object] = {}
    if features is not None and features.dtype not in _REDUCED:
        # float32/float64 features fix the geometry dtype: a camera in another dtype is rejected rather
        # than silently promoted. Half-precision features are sampled with float32 (or float64) geometry.
        extra["features"] = features
    if isinstance(plane_heights, Tensor):
        extra["plane_heights"] = plane_heights
    tensors, batch = camera_tensors(named, extra)
    B = batch if features is None else features.shape[0]
    if batch not in (1, B):
        raise ValueError(f"features have batch size {B} but the camera arguments have batch size {batch}")
    cdt = tensors[0].dtype
    gdt = _geometry_dtype(tensors[0].device if features is None else features.device)
    h, th, fu_, fv_, uc_, vc_ = (t.to(gdt).expand(B) for t in tensors)
    check_finite(height=h, pitch=th, fu=fu_, fv=fv_, uc=uc_, vc=vc_)
    # vc > 0 keeps the BEV scale s = (2 vc / H_B) h / (sin θ (vc cos θ + fv sin θ)) finite and positive.
    check_positive(fu=fu_, fv=fv_, vc=vc_)
    ph, _ = plane_heights_tensor(plane_heights, B, gdt, h.device, name="plane_heights")
    check_finite(plane_heights=ph)
    h = h.clamp(min=HEIGHT_MIN)
    th = th.clamp(PITCH_MIN, PITCH_MAX)
    return cdt, h, th, fu_, fv_, uc_, vc_, ph


#: Homography entries must stay below this magnitude, so that the projected coordinates are finite.
_MAX_ENTRY = 1e100


def _check_matrices(Hm: Tensor, name: str | None = None) -> None:
    ok = torch.isfinite(Hm).all() & (Hm.abs() < _MAX_ENTRY).all()
    if not bool(ok):
        what = name or "the camera arguments give a homography that"
        raise ValueError(
            f"{what} must be finite with entries below {_MAX_ENTRY:g} in magnitude"
            + ("" if name else " (check the intrinsics and plane heights)")
        )


def _ihb(h, th, fu, fv, uc, vc, ph, bev_size) -> Tensor:
    """``(B, M, 3, 3)`` image-from-BEV homographies for ``(B,)`` cameras and ``(B, M)`` planes."""
    c = lambda t: t.unsqueeze(-1)
    return _h._iHB(c(h), c(h) - ph, c(torch.cos(th)), c(torch.sin(th)), c(fu), c(fv), c(uc), c(vc), bev_size)


# --------------------------------------------------------------------------------------------------
# Public functions.
# --------------------------------------------------------------------------------------------------


def warp_homography(
    features: Tensor, homography: Tensor, dsize: tuple[int, int], min_depth: float = 0.0
) -> Tensor:
    r"""Warp a feature map by arbitrary destination-to-source homographies (the general path).

    For every destination pixel ``(x, y)`` (integers are pixel centres),
    ``(X, Y, w)^T = H (x, y, 1)^T`` and the output is ``features`` bilinearly sampled at
    ``(X / w, Y / w)`` with zero padding; it is **zero** where ``w ≤ min_depth`` (points behind the
    camera for a projective ``H`` whose third row gives the depth). Same exactness and gradients as
    ``grid_sample(..., align_corners=True, padding_mode="zeros")`` on the grid ``H`` defines, and as
    Kornia's ``homography_warp(..., normalized_coordinates=False)`` away from its ``w`` handling.

    Args:
        features: ``(B, C, H, W)`` floating tensor, any strides (channels-last input avoids one copy).
        homography: ``(B, 3, 3)`` or ``(B, M, 3, 3)`` destination-to-source homographies in pixels,
            floating, finite. For float32/float64 features it must have their dtype.
        dsize: ``(H_d, W_d)`` of the output.
        min_depth: destination pixels with ``w ≤ min_depth`` read zero. A floor of
            ``finfo(homography.dtype).tiny ** 0.25`` always applies, so values and gradients stay
            finite.

    Returns:
        ``(B, C, H_d, W_d)`` for ``(B, 3, 3)`` homographies, else ``(B, M, C, H_d, W_d)``; in the dtype
        of ``features``, with channels-last strides (physically ``(B, M, H_d, W_d, C)``).

    Raises:
        TypeError: non-tensor or integer inputs, a homography dtype different from the features'.
        ValueError: wrong shapes, batch mismatch, ``dsize`` not two positive integers, non-finite H.

    Example:
        >>> x = torch.arange(12.0).view(1, 1, 3, 4)
        >>> shift = torch.tensor([[[1.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])
        >>> warp_homography(x, shift, (3, 4))[0, 0, 0]
        tensor([1., 2., 3., 0.])
    """
    features = _check_features(features)
    if not isinstance(homography, Tensor):
        raise TypeError(f"homography must be a tensor, got {type(homography).__name__}")
    if not homography.is_floating_point():
        raise TypeError(f"homography must be a floating-point tensor, got dtype {homography.dtype}")
    if homography.dim() not in (3, 4) or tuple(homography.shape[-2:]) != (3, 3):
        raise ValueError(
            f"homography must have shape (B, 3, 3) or (B, M, 3, 3), got {tuple(homography.shape)}"
        )
    if homography.shape[0] != features.shape[0]:
        raise ValueError(
            f"homography has batch size {homography.shape[0]} but features have {features.shape[0]}"
        )
    if features.dtype not in _REDUCED and homography.dtype != features.dtype:
        raise TypeError(
            f"homography has dtype {homography.dtype} but features have {features.dtype}: "
            "pass both in one dtype"
        )
    if homography.device != features.device:
        raise ValueError(f"homography is on {homography.device} but features are on {features.device}")
    if homography.dim() == 4 and homography.shape[1] == 0:
        raise ValueError("homography must hold at least one matrix per image, got M = 0")
    _check_matrices(homography, "homography")
    if not isinstance(min_depth, int | float) or isinstance(min_depth, bool) or not math.isfinite(min_depth):
        raise ValueError(f"min_depth must be a finite number, got {min_depth!r}")
    size = bev_size_tuple(dsize, name="dsize")
    single = homography.dim() == 3
    Hm = homography.unsqueeze(1) if single else homography
    gdt = Hm.dtype
    X, Y, w = _project(Hm.to(_geometry_dtype(Hm.device)), size)
    out = _sample(features, X, Y, w, gdt, min_depth)
    return out[:, 0] if single else out


def _bev_geometry(features: Tensor | None, image_size: tuple[int, int], size: tuple[int, int], camera):
    """The checked camera's projected BEV grid ``(X, Y, w)`` and the gradient dtype, for :func:`bev_warp`.

    ``camera`` is ``(height, pitch, fu, fv, uc, vc, plane_heights)``; ``features`` (or ``None``) fixes the
    dtype and batch as in :func:`_camera`.
    """
    height, pitch, fu, fv, uc, vc, plane_heights = camera
    if isinstance(plane_heights, int | float) and not isinstance(plane_heights, bool):
        plane_heights = (float(plane_heights),)
    cdt, h, th, fu_, fv_, uc_, vc_, ph = _camera(
        features, height, pitch, fu, fv, uc, vc, plane_heights, image_size
    )
    if ph.dim() == 2 and ph.shape[1] == 0:
        raise ValueError("plane_heights must hold at least one plane height, got an empty group")
    Hm = _ihb(h, th, fu_, fv_, uc_, vc_, ph, size)
    _check_matrices(Hm)
    X, Y, w = _project(Hm, size)
    return X, Y, w, cdt


def bev_warp(
    features: Tensor,
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike | None = None,
    vc: ArgLike | None = None,
    plane_heights: object = (0.0,),
    bev_size: tuple[int, int] | None = None,
) -> Tensor:
    r"""BEV-Transform of an image-view feature map onto a group of horizontal planes (paper §4.2-4.3).

    For each plane ``h0`` and BEV pixel ``(u^B, v^B)``, the image point
    :math:`[u, v, 1]^\top \sim {}_I H_B(h - h_0, \theta) [u^B, v^B, 1]^\top` (paper eq. grid_transform,
    :func:`sdca_geom.image_from_bev`) is read from ``features`` by bilinear interpolation
    (``align_corners=True`` pixel centres, zero padding). The output is **zero** outside the image and
    where the plane point's depth (third homogeneous coordinate) is ``≤ 0``: behind the camera, beyond
    the horizon, or on a plane at or above the camera.

    Differentiable in ``features``, ``height``, ``pitch``, ``fu``, ``fv``, ``uc``, ``vc`` and tensor
    ``plane_heights`` (exact autograd). Second derivatives (``create_graph=True``) are exact through the
    feature gradient (e.g. d/dθ of ∂L/∂features) and for the pose gradient in the pose; the cross term
    d(∂L/∂pose)/d(features) raises ``RuntimeError`` (``docs/warp.md``). Finite for any
    finite pose: the pitch is clamped into ``[PITCH_MIN, π/2]`` and the height to ``≥ HEIGHT_MIN``, and
    the gradient of a clamped value is zero.

    Args:
        features: ``(B, C, H, W)`` floating feature map (any strides; channels-last saves a copy).
        height: camera height ``h``, metres, scalar or ``(B,)``.
        pitch: ``θ`` below the horizon, radians, scalar or ``(B,)``.
        fu, fv: focal lengths in pixels **of this feature map** (a stride-8 map takes the image's
            intrinsics times 1/8, paper §4.2), ``> 0``.
        uc, vc: principal point in pixels of this map; default ``W / 2``, ``H / 2``.
        plane_heights: plane heights ``h0`` in metres: a sequence or ``(M,)`` tensor shared by the
            batch, or ``(B, M)``. Default: the ground only.
        bev_size: ``(H_B, W_B)``; default ``(H, W)``. The BEV scale follows from ``H_B``
            (:func:`sdca_geom.bev_scale`).

    Returns:
        ``(B, M, C, H_B, W_B)`` in the dtype of ``features``, with channels-last strides (physically
        ``(B, M, H_B, W_B, C)``; ``reshape(B * M, C, H_B, W_B)`` is a ``torch.channels_last`` view).

    Raises:
        TypeError: non-tensor or integer features, integer camera tensors, a camera dtype different
            from float32/float64 features.
        ValueError: features not 4-D, batch mismatch, an empty plane group, ``bev_size`` not two
            positive integers, non-finite arguments, ``fu`` or ``fv`` not positive.

    Example:
        >>> f = torch.randn(2, 16, 48, 64)
        >>> bev_warp(f, torch.tensor([6.0, 9.0]), 0.5, 60.0, 60.0, plane_heights=(0.0, 1.5)).shape
        torch.Size([2, 2, 16, 48, 64])
    """
    features = _check_features(features)
    size = (features.shape[2], features.shape[3]) if bev_size is None else bev_size_tuple(bev_size)
    camera = (height, pitch, fu, fv, uc, vc, plane_heights)
    X, Y, w, cdt = _bev_geometry(features, tuple(features.shape[2:]), size, camera)
    return _sample(features, X, Y, w, cdt)


class BEVWarpPlan:
    r"""The sampling taps of :func:`bev_warp` for fixed cameras, made once by :func:`bev_warp_plan`.

    ``plan(features)`` equals ``bev_warp(features, height, pitch, ..., plane_heights, bev_size)``
    exactly, for the cameras the plan was made with, but skips the geometry: a fixed (surveillance)
    camera warping many frames pays only the gather. A plan of one camera applies to any batch of
    frames; a plan of ``B`` cameras to batches of ``B``. Differentiable in ``features`` only: the camera
    is fixed (tensors in it are detached). The taps are computed on the first call with features of a
    dtype, as :func:`bev_warp` computes them for that dtype, and kept.

    Attributes:
        image_size: ``(H, W)`` of the feature maps it takes. bev_size: ``(H_B, W_B)`` of its output.
        batch: the number of cameras. num_planes: ``M``. device: where its tensors live.
    """

    def __init__(
        self,
        image_size: tuple[int, int],
        bev_size: tuple[int, int],
        camera: tuple,
        device: torch.device | str | None = None,
    ) -> None:
        self.image_size, self.bev_size = image_size, bev_size
        tensors = [c for c in camera if isinstance(c, Tensor)]
        dev = torch.device(device) if device is not None else (tensors[0].device if tensors else None)
        self._camera = tuple(
            c.detach().to(dev) if isinstance(c, Tensor) and dev is not None else c for c in camera
        )
        # Checked now; the geometry in the camera's own dtype serves half-precision features.
        X, Y, w, cdt = _bev_geometry(None, image_size, bev_size, self._camera)
        self._device = dev if dev is not None else X.device
        self.batch, self.num_planes = X.shape[:2]
        self._own = (X.to(self._device), Y.to(self._device), w.to(self._device), cdt)
        self._taps: dict[torch.dtype, tuple[Tensor, Tensor]] = {}

    @property
    def device(self) -> torch.device:
        return self._device

    def to(self, device: torch.device | str) -> BEVWarpPlan:
        """The same plan on ``device`` (its taps are computed there on first use)."""
        return BEVWarpPlan(self.image_size, self.bev_size, self._camera, device)

    def _taps_for(self, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        taps = self._taps.get(dtype)
        if taps is None:
            if dtype in _REDUCED:
                X, Y, w, cdt = self._own
            else:  # float32/float64 features fix the camera's dtype in bev_warp: the same here
                probe = torch.empty(self.batch, 0, *self.image_size, dtype=dtype, device=self.device)
                X, Y, w, cdt = _bev_geometry(probe, self.image_size, self.bev_size, self._camera)
            u, v = _coords(X, Y, w, self.image_size, cdt)
            taps = self._taps[dtype] = _tap_table(u, v, self.batch, self.image_size, dtype)
        return taps

    def __call__(self, features: Tensor) -> Tensor:
        """``(B, C, H, W)`` features → ``(B, M, C, H_B, W_B)``, channels-last strides, as :func:`bev_warp`."""
        features = _check_features(features)
        B = features.shape[0]
        if tuple(features.shape[2:]) != self.image_size:
            raise ValueError(
                f"features must have spatial size {self.image_size} (the plan's image_size), "
                f"got {tuple(features.shape[2:])}"
            )
        if self.batch not in (1, B):
            raise ValueError(f"features have batch size {B} but the plan was made for {self.batch} cameras")
        if features.device != self.device:
            raise ValueError(f"features are on {features.device} but the plan is on {self.device}")
        with torch.no_grad():
            # Kept taps must be ordinary tensors even when first made in inference mode: a later call
            # with autograd saves them for the backward.
            with torch.inference_mode(False):
                idx, wts = self._taps_for(features.dtype)
            if self.batch != B:  # one camera, B frames: the same taps in each frame's block of pixel rows
                H, W = self.image_size
                offsets = torch.arange(B, device=idx.device, dtype=idx.dtype).view(B, 1, 1) * (H * W)
                idx = (idx.unsqueeze(0) + offsets).view(-1, 4)
                wts = wts.unsqueeze(0).expand(B, *wts.shape).reshape(-1, 4)
        return _gather_rows(features, idx, wts, self.bev_size)

    def __repr__(self) -> str:
        return (
            f"BEVWarpPlan(batch={self.batch}, num_planes={self.num_planes}, image_size={self.image_size}, "
            f"bev_size={self.bev_size}, device={self.device})"
        )


def bev_warp_plan(
    image_size: tuple[int, int],
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike | None = None,
    vc: ArgLike | None = None,
    plane_heights: object = (0.0,),
    bev_size: tuple[int, int] | None = None,
) -> BEVWarpPlan:
    r"""Precompute :func:`bev_warp` for fixed cameras: ``bev_warp_plan(size, *cam)(f) == bev_warp(f, *cam)``.

    The arguments are those of :func:`bev_warp` with ``features`` replaced by its spatial size
    ``image_size = (H, W)`` (intrinsics in pixels of that map; ``uc, vc`` default to ``W / 2, H / 2``),
    checked (and clamped) as there, now.

    Returns:
        A :class:`BEVWarpPlan`: call it on ``(B, C, H, W)`` features of any floating dtype.

    Example:
        >>> plan = bev_warp_plan((48, 64), 8.0, 0.6, 56.0, 56.0, plane_heights=HEAD_PLANE_HEIGHTS)
        >>> f = torch.randn(4, 16, 48, 64)
        >>> torch.equal(plan(f), bev_warp(f, 8.0, 0.6, 56.0, 56.0, plane_heights=HEAD_PLANE_HEIGHTS))
        True
    """
    isize = bev_size_tuple(image_size, name="image_size")
    size = isize if bev_size is None else bev_size_tuple(bev_size)
    return BEVWarpPlan(isize, size, (height, pitch, fu, fv, uc, vc, plane_heights))


def image_warp(
    bev_maps: Tensor,
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike | None = None,
    vc: ArgLike | None = None,
    plane_height: float = 0.0,
    image_size: tuple[int, int] | None = None,
) -> Tensor:
    r"""Back-project BEV maps onto the image view (BEV → image, paper Fig. 1, 7): the inverse warp.

    Every image pixel ``(u, v)`` is mapped by :math:`{}_B H_I = {}_I H_B^{-1}` (closed form,
    :func:`sdca_geom.bev_from_image`) to the BEV pixel of the point where its ray meets the plane
    ``z = h0``, and ``bev_maps`` is read there bilinearly (zero padding). It is **zero** where the ray
    does not meet the plane in front of the camera (above the horizon for planes below the camera).

    Args:
        bev_maps: ``(B, C, H_B, W_B)`` BEV maps (heatmaps, risk maps, features), floating.
        height, pitch, fu, fv: the camera; intrinsics in pixels of the **output image**.
        uc, vc: principal point; default ``W / 2``, ``H / 2`` of ``image_size``.
        plane_height: ``h0`` in metres (a number); must differ from the camera height.
        image_size: ``(H, W)`` of the output; default ``(H_B, W_B)``.

    Returns:
        ``(B, C, H, W)`` with channels-last strides, in the dtype of ``bev_maps``.

    Raises:
        ValueError: as :func:`bev_warp`, and for a plane at the camera height.
    """
    bev_maps = _check_features(bev_maps, "bev_maps")
    bsize = (bev_maps.shape[2], bev_maps.shape[3])
    isize = bsize if image_size is None else bev_size_tuple(image_size, name="image_size")
    if not isinstance(plane_height, int | float) or isinstance(plane_height, bool):
        raise TypeError(f"plane_height must be a number, got {type(plane_height).__name__}")
    cdt, h, th, fu_, fv_, uc_, vc_, ph = _camera(
        bev_maps, height, pitch, fu, fv, uc, vc, (float(plane_height),), isize
    )
    hp = h.unsqueeze(-1) - ph
    if not bool((hp != 0).all()):
        raise ValueError(
            "plane_height must differ from the camera height: a plane through the camera centre is seen "
            "as a line and has no image of its own"
        )
    c = lambda t: t.unsqueeze(-1)
    Hm = _h._BHI(c(h), hp, c(torch.cos(th)), c(torch.sin(th)), c(fu_), c(fv_), c(uc_), c(vc_), bsize)
    # The third coordinate of _B H_I (u, v, 1) is 1 / depth: positive exactly where the ray meets the
    # plane in front of the camera.
    _check_matrices(Hm)
    X, Y, w = _project(Hm, isize)
    return _sample(bev_maps, X, Y, w, cdt)[:, 0]


def bev_roi_mask(
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    image_size: tuple[int, int],
    bev_size: tuple[int, int],
    plane_height: float = 0.0,
    min_depth: float = 1e-2,
) -> tuple[Tensor, list[Tensor]]:
    r"""The BEV pixels seen by the image, and the image-view outline of the BEV region (paper Fig. 3).

    A BEV pixel is *seen* when its point on the plane ``z = h0`` is in front of the camera
    (depth ``> 0``) and projects into the image's pixel-centre rectangle ``[0, W-1] × [0, H-1]``, i.e.
    where :func:`bev_warp` interpolates between image pixels without reading the zero padding.

    The outline is the image of the BEV rectangle ``[0, W_B-1] × [0, H_B-1]`` (pixel centres), the
    "red perspective box" of the paper, clipped to the part at least ``min_depth`` metres in front of
    the camera (where a head plane lies partly behind it); it is not clipped to the image.

    Args:
        height, pitch, fu, fv, uc, vc: the camera, intrinsics in pixels of the image of ``image_size``;
            checked as in :func:`sdca_geom.image_from_bev` (pitch in ``[PITCH_MIN, π/2]``, height ``> 0``).
        image_size: ``(H, W)``. bev_size: ``(H_B, W_B)``.
        plane_height: ``h0`` in metres (a number).
        min_depth: depth in metres at which the outline is clipped, ``> 0``.

    Returns:
        ``(mask, outlines)``: ``mask`` ``(B, H_B, W_B)`` bool; ``outlines`` a list of ``B`` tensors
        ``(K, 2)`` of image ``(u, v)`` polygon vertices in order, ``K`` in ``{0, 3, 4, 5}`` (``0``: no
        part of the region is in front of the camera).

    Example:
        >>> mask, outline = bev_roi_mask(8.0, 0.6, 450.0, 450.0, 256.0, 192.0, (384, 512), (96, 128))
        >>> mask.shape, outline[0].shape
        (torch.Size([1, 96, 128]), torch.Size([4, 2]))
    """
    isize = bev_size_tuple(image_size, name="image_size")
    bsize = bev_size_tuple(bev_size)
    if not isinstance(plane_height, int | float) or isinstance(plane_height, bool):
        raise TypeError(f"plane_height must be a number, got {type(plane_height).__name__}")
    if not (isinstance(min_depth, int | float) and math.isfinite(min_depth) and min_depth > 0):
        raise ValueError(f"min_depth must be a positive finite number, got {min_depth!r}")
    Hm = _h.image_from_bev(height, pitch, fu, fv, uc, vc, bsize, float(plane_height))
    H, W = isize
    X, Y, w = _project(Hm, bsize)
    front = w > 0
    w_safe = torch.where(front, w, torch.ones_like(w))
    u, v = X / w_safe, Y / w_safe
    mask = front & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    outlines = [_outline(Hm[b], bsize, float(min_depth)) for b in range(Hm.shape[0])]
    return mask, outlines


def _outline(Hm: Tensor, bev_size: tuple[int, int], min_depth: float) -> Tensor:
    """Image of the BEV rectangle clipped to the half-plane ``depth ≥ min_depth`` (Sutherland-Hodgman)."""
    Hb, Wb = bev_size
    corners = Hm.new_tensor([[0.0, 0.0], [Wb - 1.0, 0.0], [Wb - 1.0, Hb - 1.0], [0.0, Hb - 1.0]])
    depth = lambda p: float(Hm[2, 0] * p[0] + Hm[2, 1] * p[1] + Hm[2, 2])
    kept: list[Tensor] = []
    for i in range(4):
        p, q = corners[i], corners[(i + 1) % 4]
        dp, dq = depth(p) - min_depth, depth(q) - min_depth
        if dp >= 0:
            kept.append(p)
        if (dp >= 0) != (dq >= 0):
            kept.append(p + (q - p) * (dp / (dp - dq)))
    if not kept:
        return Hm.new_zeros(0, 2)
    pts = torch.stack(kept)
    hom = torch.cat([pts, pts.new_ones(len(pts), 1)], 1) @ Hm.T
    return hom[:, :2] / hom[:, 2:]


# --------------------------------------------------------------------------------------------------
# Modules.
# --------------------------------------------------------------------------------------------------


def _check_camera_arg(camera: object) -> GroundCamera:
    if not isinstance(camera, GroundCamera):
        raise TypeError(f"camera must be a sdca_geom.GroundCamera, got {type(camera).__name__}")
    return camera


class BEVTransform(nn.Module):
    r"""BEV-Transform of one plane (paper §4.2): ``(B, C, H, W)`` features → ``(B, C, H_B, W_B)``.

    Args:
        plane_height: ``h0`` in metres (0: the ground, for the feet features).
        bev_size: ``(H_B, W_B)``; default the feature map's size.

    Forward: ``(features, camera)`` with ``camera`` a :class:`sdca_geom.GroundCamera` whose intrinsics
    are in pixels of ``features`` (e.g. ``camera.scaled(1 / 8)`` for a stride-8 map). See
    :func:`bev_warp`.

    Example:
        >>> cam = GroundCamera.from_fov(8.0, 0.6, (384, 512)).scaled(1 / 8)
        >>> BEVTransform()(torch.randn(1, 8, 48, 64), cam).shape
        torch.Size([1, 8, 48, 64])
    """

    def __init__(self, plane_height: float = 0.0, bev_size: Sequence[int] | None = None) -> None:
        super().__init__()
        if not isinstance(plane_height, int | float) or isinstance(plane_height, bool):
            raise TypeError(f"plane_height must be a number, got {type(plane_height).__name__}")
        if not math.isfinite(plane_height):
            raise ValueError(f"plane_height must be finite, got {plane_height!r}")
        self.plane_height = float(plane_height)
        self.bev_size = None if bev_size is None else bev_size_tuple(tuple(bev_size))

    def forward(self, features: Tensor, camera: GroundCamera) -> Tensor:
        cam = _check_camera_arg(camera)
        return bev_warp(
            features, *cam.as_tuple(), plane_heights=(self.plane_height,), bev_size=self.bev_size
        )[:, 0]

    def extra_repr(self) -> str:
        return f"plane_height={self.plane_height}, bev_size={self.bev_size}"


class GroupBEVTransform(nn.Module):
    r"""Group BEV-Transform (paper §4.3): one feature map warped onto ``M`` planes.

    ``(B, C, H, W)`` → ``(B, M, C, H_B, W_B)``. The spatial-attention fusion of the group belongs to the
    model, not here.

    Args:
        plane_heights: the plane heights in metres; default the paper's head planes 1.1, ..., 1.8 m.
        bev_size: ``(H_B, W_B)``; default the feature map's size.

    Example:
        >>> cam = GroundCamera.from_fov(8.0, 0.6, (384, 512)).scaled(1 / 8)
        >>> GroupBEVTransform()(torch.randn(1, 8, 48, 64), cam).shape
        torch.Size([1, 8, 8, 48, 64])
    """

    def __init__(
        self, plane_heights: Sequence[float] = HEAD_PLANE_HEIGHTS, bev_size: Sequence[int] | None = None
    ) -> None:
        super().__init__()
        if isinstance(plane_heights, Tensor):
            plane_heights = plane_heights.detach().cpu().tolist()
        if isinstance(plane_heights, str) or not isinstance(plane_heights, Sequence):
            raise TypeError(f"plane_heights must be a sequence of numbers, got {plane_heights!r}")
        if len(plane_heights) == 0:
            raise ValueError("plane_heights must hold at least one plane height, got an empty group")
        if not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in plane_heights
        ):
            raise ValueError(f"plane_heights must be finite numbers, got {plane_heights!r}")
        self.plane_heights = tuple(float(v) for v in plane_heights)
        self.bev_size = None if bev_size is None else bev_size_tuple(tuple(bev_size))

    def forward(self, features: Tensor, camera: GroundCamera) -> Tensor:
        cam = _check_camera_arg(camera)
        return bev_warp(features, *cam.as_tuple(), plane_heights=self.plane_heights, bev_size=self.bev_size)

    def extra_repr(self) -> str:
        return f"plane_heights={self.plane_heights}, bev_size={self.bev_size}"
