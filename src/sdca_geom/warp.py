r"""The BEV-Transform: differentiable warps of image-view feature maps onto the BEV grid (paper §4.2, 4.3).

Backward sampling (paper eq. 9): every BEV pixel ``(u^B, v^B)`` is mapped by the
image-from-BEV homography :math:`{}_I H_B` of a plane at height ``h0`` to an image point ``(u, v)``, and
the feature map is read there with bilinear interpolation. Conventions (``docs/warp.md``):

* pixel centres are integers (``align_corners=True``), intrinsics are in pixels of the warped map;
* **zero** outside the image (bilinear taps outside the image read zero, as ``grid_sample`` with
  ``padding_mode="zeros"``) and wherever the plane point is not in front of the camera (depth, the third
  homogeneous coordinate of :math:`{}_I H_B [u^B, v^B, 1]^\top`, is ``≤ 0``). A plane at the camera's
  height is in front of it wherever it lies ahead, and every one of its points projects onto the horizon
  row ``v = vc - fv tan θ``: its BEV map repeats that image row (zero where the horizon is outside the
  image); a plane above the camera is seen from below, above the horizon;
* the warp is used with *predicted* poses, so for any finite pose it returns finite values and
  gradients: the pitch is clamped into ``[PITCH_MIN, π/2]`` and the camera height to at least
  :data:`HEIGHT_MIN` (gradients pass where the value was not clamped, as with :func:`torch.clamp`).
  Shapes, dtypes, sizes and non-finite values still raise.

The fast path (:mod:`sdca_geom._sampling`) is a 4-tap gather over the features' pixel rows
(channels-last: a view, NCHW: a tiled transposed copy), :func:`torch.nn.functional.embedding_bag` with
per-tap bilinear weights, which reads each tap's ``C`` contiguous values and writes every output value
once. Its gradient is exact: for the features a gather over the taps sorted by table row, for the
sampling coordinates and hence the pose through the tap weights. The separable structure of ``_I H_B``
(image row and depth depend on the BEV row only) keeps the row quantities ``W_B`` times smaller than
the pixel grid. Results are views with channels-last strides (physically ``(B, M, H_B, W_B, C)``);
``out=`` fills a caller's tensor instead (no autograd), which spares a fresh output's page faults.
Design: ``docs/warp.md``; measurements: ``benchmarks/README.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from . import _sampling
from . import homography as _h
from ._checks import (
    PITCH_MAX,
    PITCH_MIN,
    ArgLike,
    PlaneHeightLike,
    bev_size_tuple,
    camera_tensors,
    check_finite,
    check_positive,
    check_tensor,
    check_value,
    checks_mode,
    plane_heights_tensor,
)
from ._sampling import (
    _REDUCED,
    Projection,
    Scatter,
    Taps,
    _coords,
    _gather_into,
    _gather_rows,
    _project,
    _release_workspaces,
    _sample,
    _steps,
    _tap_table,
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
    "release_workspaces",
    "warp_homography",
]

#: The head planes of the group BEV-Transform (paper §4.3): 1.1 m, 1.2 m, ..., 1.8 m.
HEAD_PLANE_HEIGHTS: tuple[float, ...] = tuple(round(1.1 + 0.1 * i, 1) for i in range(8))

#: Smallest camera height (metres) the warp uses: predicted heights below it are clamped to it (the BEV
#: scale is proportional to the height, so ``h = 0`` would collapse the BEV map onto one image point).
HEIGHT_MIN = 1e-3


def release_workspaces() -> None:
    """Free the memory the warp keeps for reuse on the calling thread.

    Two kinds of CPU tensors are kept between calls (``docs/warp.md``): the ``(B·H·W, C)`` pixel-row
    table of NCHW features of at least 1 MiB (one per thread), and outputs of at least 32 MiB that were
    fresh mappings (glibc's default ``malloc``; at most 4 shapes per thread). Each is handed out again
    only when nothing else holds it, so a result in use is never overwritten; this drops them, e.g.
    before a long phase that warps no more.
    """
    _release_workspaces()


# --------------------------------------------------------------------------------------------------
# Boundary checks.
# --------------------------------------------------------------------------------------------------


class CameraArgs(NamedTuple):
    """The camera arguments of :func:`bev_warp` as given (numbers or tensors), before any check."""

    height: ArgLike
    pitch: ArgLike
    fu: ArgLike
    fv: ArgLike
    uc: ArgLike | None
    vc: ArgLike | None
    plane_heights: PlaneHeightLike


class _Camera(NamedTuple):
    """Checked, clamped camera tensors in the geometry dtype: ``(B,)`` each, plane heights ``(B, M)``.

    ``dtype``: the camera's own dtype (the gradients come back in it).
    """

    dtype: torch.dtype
    height: Tensor
    pitch: Tensor
    fu: Tensor
    fv: Tensor
    uc: Tensor
    vc: Tensor
    plane_heights: Tensor


def _check_features(features: object, name: str = "features") -> Tensor:
    check_tensor(features, name, ["B", "C", "H", "W"], dtype="floating")
    if features.numel() == 0:
        raise ValueError(f"{name} must be non-empty, got shape {tuple(features.shape)}")
    return features


_CAMERA_NAMES = ("height", "pitch", "fu", "fv", "uc", "vc")
#: Per camera argument (rows of the stacked ``(6, B)`` camera): the open lower bound of the check
#: (``fu, fv, vc > 0``; ``-inf`` only excludes ``-inf`` and NaN), and the clamp of the warp.
_CHECK_LOW = (-math.inf, -math.inf, 0.0, 0.0, -math.inf, 0.0)
_CLAMP_LOW = (HEIGHT_MIN, PITCH_MIN, -math.inf, -math.inf, -math.inf, -math.inf)
_CLAMP_HIGH = (math.inf, PITCH_MAX, math.inf, math.inf, math.inf, math.inf)
_constants: dict[tuple, Tensor] = {}


def _constant(values: tuple, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device) -> Tensor:
    """``torch.tensor(values).view(shape)``, made once per dtype and device (outside inference mode, so
    that autograd may save it); under :func:`torch.compile` made in the graph."""
    if torch.compiler.is_compiling():
        return torch.tensor(values, dtype=dtype, device=device).view(shape)
    key = (values, shape, dtype, device)
    t = _constants.get(key)
    if t is None:
        with torch.inference_mode(False):
            t = _constants[key] = torch.tensor(values, dtype=dtype, device=device).view(shape)
    return t


def _check_camera_values(vals: Tensor) -> None:
    """All finite, ``fu, fv, vc > 0`` on the stacked ``(6, B)`` camera: one check; the per-argument
    checks name the culprit.

    In eager mode on the CPU a failure of the stacked check reruns the per-argument checks, which raise
    the ``ValueError`` naming the argument; elsewhere (accelerators, :func:`torch.compile`) the stacked
    check goes to :func:`sdca_geom._checks.check_value`, which does not wait on the device.
    """
    if checks_mode() == "off":
        return
    low = _constant(_CHECK_LOW, (6, 1), vals.dtype, vals.device)
    ok = (vals > low) & (vals < math.inf)  # False for NaN, ±inf and where a positive one is ≤ 0
    if torch.compiler.is_compiling() or vals.device.type != "cpu":
        check_value(ok, "the camera arguments must be finite, with fu, fv and vc > 0")
        return
    if bool(ok.all()):
        return
    cam = dict(zip(_CAMERA_NAMES, vals.unbind(0), strict=True))
    check_finite(**cam)
    check_positive(fu=cam["fu"], fv=cam["fv"], vc=cam["vc"])


def _geometry_dtype(device: torch.device) -> torch.dtype:
    # Sampling coordinates are computed in float64 whatever the feature dtype: they are tiny next to the
    # gather, and float32 coordinates (a float32 homography, grid_sample's normalisation round trip)
    # alone cost up to 1e-4 on unit-variance features near the horizon. MPS has no float64.
    return torch.float32 if device.type == "mps" else torch.float64


def _camera(features: Tensor | None, args: CameraArgs, image_size: tuple[int, int]) -> _Camera:
    """The checked, clamped camera of ``args`` in the geometry dtype (float64 but on MPS).

    ``features`` (or ``None``) fixes the batch and, for float32/float64, the camera's dtype.
    """
    H, W = image_size
    plane_heights = args.plane_heights
    named = {
        "height": args.height,
        "pitch": args.pitch,
        "fu": args.fu,
        "fv": args.fv,
        "uc": W / 2.0 if args.uc is None else args.uc,
        "vc": H / 2.0 if args.vc is None else args.vc,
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
    # One (6, B) tensor: the conversion, the check and both clamps are one op each, not one per argument.
    vals = torch.stack(tensors).to(gdt).expand(6, B)
    # vc > 0 keeps the BEV scale s = (2 vc / H_B) h / (sin θ (vc cos θ + fv sin θ)) finite and positive.
    _check_camera_values(vals)
    ph, _ = plane_heights_tensor(plane_heights, B, gdt, vals.device, name="plane_heights")
    check_finite(plane_heights=ph)
    low = _constant(_CLAMP_LOW, (6, 1), gdt, vals.device)
    high = _constant(_CLAMP_HIGH, (6, 1), gdt, vals.device)
    h, th, fu_, fv_, uc_, vc_ = torch.clamp(vals, low, high).unbind(0)  # h ≥ HEIGHT_MIN, θ in the range
    return _Camera(cdt, h, th, fu_, fv_, uc_, vc_, ph)


#: Homography entries must stay below this magnitude, so that the projected coordinates are finite.
_MAX_ENTRY = 1e100


def _check_matrices(Hm: Tensor, name: str | None = None) -> None:
    what = name or "the camera arguments give a homography that"
    check_value(
        Hm.abs() < _MAX_ENTRY,  # False for NaN too
        f"{what} must be finite with entries below {_MAX_ENTRY:g} in magnitude"
        + ("" if name else " (check the intrinsics and plane heights)"),
    )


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


def _bev_geometry(
    features: Tensor | None, image_size: tuple[int, int], size: tuple[int, int], args: CameraArgs
) -> Projection:
    """The checked camera's projected BEV grid (row-shaped ``Y, w``), for :func:`bev_warp` and the plan.

    ``features`` (or ``None``) fixes the dtype and batch as in :func:`_camera`.
    """
    ph = args.plane_heights
    if isinstance(ph, int | float) and not isinstance(ph, bool):
        args = args._replace(plane_heights=(float(ph),))
    cam = _camera(features, args, image_size)
    if cam.plane_heights.dim() == 2 and cam.plane_heights.shape[1] == 0:
        raise ValueError("plane_heights must hold at least one plane height, got an empty group")
    return _bev_grid(cam, size)


def _bev_grid(cam: _Camera, size: tuple[int, int]) -> Projection:
    """``_I H_B (u^B, v^B, 1)`` over the BEV grid (paper eq. 5 and 9), from the matrix entries directly.

    The entries of :func:`sdca_geom.homography.image_from_bev` multiplied out (``a = cos θ``,
    ``b = sin θ``, BEV scale ``s``, ``h' = h - h0``): row ``r`` of ``_I H_B`` is
    ``(e_r, R_r, P_r + h' Q_r)`` with ``e_1 = e_2 = 0`` (the separable case), where ``e_0, R, P, Q`` are
    per camera and only the last column depends on the plane. So the three rows of all planes are one
    broadcast ``R v^B + (P + h' Q)``, and ``X`` adds ``e_0 u^B``: a few dozen small ops instead of
    building, checking and applying ``(B, M, 3, 3)`` matrices. Values agree with
    ``_project(image_from_bev(...))`` to rounding. Returns ``X (B, M, H_B, W_B)``, ``Y, w (B, M, H_B, 1)``.

    On the CPU in eager mode the per-camera coefficients ``e_0, R, P + h' Q`` are computed in Python
    floats, with their derivatives in closed form (:class:`_CameraGrid`); elsewhere, and for second
    derivatives, by the tensor ops of :func:`_coefficients`. Both give the same values.
    """
    cam_args = (cam.height, cam.pitch, cam.fu, cam.fv, cam.uc, cam.vc, cam.plane_heights)
    if (
        cam.height.device.type == "cpu"
        and cam.height.dtype == torch.float64
        and not torch.compiler.is_compiling()
    ):
        X, Y, w = _CameraGrid.apply(*cam_args, size)
    else:
        X, Y, w = _grid_rows(*_coefficients(*cam_args, size), size)
    return Projection(X, Y, w, cam.dtype)


_ENTRY_MESSAGE = (
    f"the camera arguments give a homography that must be finite with entries below {_MAX_ENTRY:g} in "
    "magnitude (check the intrinsics and plane heights)"
)


def _coefficients(
    h: Tensor, th: Tensor, fu: Tensor, fv: Tensor, uc: Tensor, vc: Tensor, ph: Tensor, size: tuple[int, int]
) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`_bev_grid`'s per-camera coefficients in tensor ops: ``e0 (B,)``, ``R (3, B)`` and
    ``const = P + h' Q (3, B, M)``, checked finite and below :data:`_MAX_ENTRY` in magnitude."""
    Hb, Wb = size
    a, b = torch.cos(th), torch.sin(th)
    s = (2.0 / Hb) * (vc * h) / (b * (vc * a + fv * b))  # the BEV scale (homography._scale)
    c = h * a / b + s * (Hb / 2)  # world x of BEV row v^B = 0
    d = s * (Wb / 2)  # world y of BEV column u^B = 0 (y_c = 0)
    g = vc * a - fv * b
    # Rows (X, Y, w): the v^B coefficient R, the constant P + h' Q; each (3, B).
    R = torch.stack([uc * a, g, a]) * -s
    P = torch.stack([uc * a * c - fu * d, g * c, a * c])
    Q = torch.stack([uc * b, fv * a + vc * b, b])
    hp = h.unsqueeze(-1) - ph  # (B, M)
    const = P.unsqueeze(-1) + Q.unsqueeze(-1) * hp  # (3, B, M)
    e0 = fu * s
    # Finite entries below _MAX_ENTRY: the check _check_matrices makes of the (B, M, 3, 3) matrices.
    check_value((torch.cat([const.flatten(), R.flatten(), e0]).abs() < _MAX_ENTRY), _ENTRY_MESSAGE)
    return e0, R, const


def _grid_rows(e0: Tensor, R: Tensor, const: Tensor, size: tuple[int, int]) -> tuple[Tensor, Tensor, Tensor]:
    """``X = e0 u^B + R_0 v^B + const_0`` ``(B, M, H_B, W_B)``; ``Y, w``: rows 1, 2 ``(B, M, H_B, 1)``."""
    Hb, Wb = size
    ub = _steps(Wb, 1, e0.dtype, e0.device)
    vb = _steps(Hb, 1, e0.dtype, e0.device).unsqueeze(-1)
    rows = R[:, :, None, None, None] * vb + const[..., None, None]  # (3, B, M, H_B, 1)
    X, Y, w = rows.unbind(0)
    X = e0[:, None, None, None] * ub + X
    return X, Y, w


class _CameraGrid(torch.autograd.Function):
    """``(h, θ, fu, fv, uc, vc, h0) -> (X, Y, w)`` of :func:`_bev_grid`, the coefficients in Python floats.

    :func:`_coefficients` is ~35 tensor ops on ``(B,)`` tensors, and autograd through them as many
    nodes again: for a small warp (B = 1) that was an eighth of forward+backward, all of it per-op
    overhead. Here each camera's coefficients are the same arithmetic on Python floats (IEEE doubles,
    the same operations in the same order; ``math.cos`` and ``math.sin`` may differ from ATen's
    vectorised ones in the last bit), and the backward is their derivative in closed form
    (:func:`_coefficient_grads`) after the grid's own reductions. Under ``create_graph`` the backward
    runs :func:`_coefficients` and :func:`_grid_rows` through autograd, so second derivatives are
    autograd's own.
    """

    @staticmethod
    def forward(ctx, h, th, fu, fv, uc, vc, ph, size: tuple[int, int]):
        cams = torch.stack([h, th, fu, fv, uc, vc], 1).tolist()  # B lists of 6
        phs = ph.tolist()  # B lists of M
        terms = [_camera_terms(*cam, size) for cam in cams]
        coef = [_camera_coefficients(*c) for c in zip(cams, phs, terms, strict=True)]
        if checks_mode() != "off" and not all(abs(x) < _MAX_ENTRY for row in coef for x in row):
            raise ValueError(_ENTRY_MESSAGE)
        M = ph.shape[1]
        t = torch.tensor(coef, dtype=h.dtype, device=h.device)  # (B, 4 + 3 M): e0, R, const
        e0, R, const = t[:, 0], t[:, 1:4].t(), t[:, 4:].view(-1, 3, M).transpose(0, 1)
        ctx.size, ctx.cams, ctx.phs, ctx.terms = size, cams, phs, terms
        ctx.save_for_backward(h, th, fu, fv, uc, vc, ph)
        return _grid_rows(e0, R, const, size)

    @staticmethod
    def backward(ctx, gX: Tensor, gY: Tensor, gw: Tensor):
        need = ctx.needs_input_grad[:7]
        if torch.is_grad_enabled() and not torch.compiler.is_compiling():
            # create_graph: autograd through the tensor ops
            ins = ctx.saved_tensors
            wrt = [t for t, n in zip(ins, need, strict=True) if n]
            with torch.enable_grad():
                outs = _grid_rows(*_coefficients(*ins, ctx.size), ctx.size)
                got = list(torch.autograd.grad(outs, wrt, (gX, gY, gw), create_graph=True, allow_unused=True))
            return (*(got.pop(0) if n else None for n in need), None)
        Hb, Wb = ctx.size
        # The grid's adjoints: of e0, the sum of gX u^B; per row, of const the row's sum (X summed over
        # its columns), of R that times v^B.
        ge0 = gX.sum(dim=(1, 2)) @ _steps(Wb, 1, gX.dtype, gX.device)  # (B,)
        grows = torch.stack([gX.sum(-1), gY.squeeze(-1), gw.squeeze(-1)], 1)  # (B, 3, M, H_B)
        gR = (grows @ _steps(Hb, 1, gX.dtype, gX.device)).sum(-1)  # (B, 3)
        gconst = grows.sum(-1)  # (B, 3, M)
        grads = [
            _coefficient_grads(cam, hs, t, e, r, c, ctx.size)
            for cam, hs, t, e, r, c in zip(
                ctx.cams, ctx.phs, ctx.terms, ge0.tolist(), gR.tolist(), gconst.tolist(), strict=True
            )
        ]
        gcam = torch.tensor([cg for cg, _ in grads], dtype=gX.dtype, device=gX.device)  # (B, 6)
        gph = torch.tensor([pg for _, pg in grads], dtype=gX.dtype, device=gX.device)  # (B, M)
        return (*(gcam[:, i] if need[i] else None for i in range(6)), gph if need[6] else None, None)


class _Terms(NamedTuple):
    """One camera's intermediate values in :func:`_coefficients` (floats): ``a = cos θ``, ``b = sin θ``,
    ``D = vc a + fv b``, the BEV scale ``s``, ``c``, ``d``, ``g``, and ``P``, ``Q`` (3 each)."""

    a: float
    b: float
    D: float
    s: float
    c: float
    d: float
    g: float
    P: tuple[float, float, float]
    Q: tuple[float, float, float]


def _camera_terms(
    h: float, th: float, fu: float, fv: float, uc: float, vc: float, size: tuple[int, int]
) -> _Terms:
    """:func:`_coefficients`'s intermediates for one camera, the same operations in the same order."""
    Hb, Wb = size
    a, b = math.cos(th), math.sin(th)
    D = vc * a + fv * b
    s = (2.0 / Hb) * (vc * h) / (b * D)
    c = h * a / b + s * (Hb / 2)
    d = s * (Wb / 2)
    g = vc * a - fv * b
    return _Terms(a, b, D, s, c, d, g, (uc * a * c - fu * d, g * c, a * c), (uc * b, fv * a + vc * b, b))


def _camera_coefficients(cam: list[float], phs: list[float], t: _Terms) -> list[float]:
    """One camera's ``[e0, R_0, R_1, R_2, const_0 (M), const_1 (M), const_2 (M)]`` from its terms, as
    :func:`_coefficients` computes them (the same operations in the same order)."""
    h, _, fu, _, uc, _ = cam
    hp = [h - x for x in phs]
    R = (uc * t.a * -t.s, t.g * -t.s, t.a * -t.s)
    return [fu * t.s, *R, *(t.P[i] + t.Q[i] * y for i in range(3) for y in hp)]


def _coefficient_grads(
    cam: list[float],
    phs: list[float],
    terms: _Terms,
    ge0: float,
    gR: list[float],
    gconst: list[list[float]],
    size: tuple[int, int],
) -> tuple[list[float], list[float]]:
    """The reverse sweep of :func:`_camera_coefficients`: from the adjoints of ``e0``, ``R (3,)`` and
    ``const (3, M)`` to those of ``(h, θ, fu, fv, uc, vc)`` and of the plane heights ``(M,)``, with the
    forward's intermediates ``terms`` (:func:`_camera_terms`).

    With ``a = cos θ``, ``b = sin θ``, ``D = vc a + fv b``, ``s = (2 / H_B) vc h / (b D)``,
    ``c = h a / b + s H_B / 2``, ``d = s W_B / 2``, ``g = vc a - fv b``, ``R = -s (uc a, g, a)``,
    ``P = (uc a c - fu d, g c, a c)``, ``Q = (uc b, fv a + vc b, b)``, ``const = P + Q (h - h0)`` and
    ``e0 = fu s``, each block below reads one of these backwards (``A, S``: the adjoints of ``a, b``;
    ``Gs, Gc, Gd, Gg``: of ``s, c, d, g``). ``h ≥ HEIGHT_MIN``, ``θ ≥ PITCH_MIN`` and ``vc, fv > 0``
    keep every quotient finite.
    """
    Hb, Wb = size
    h, _, fu, fv, uc, vc = cam
    a, b, D, s, c, d, g, _, Q = terms
    hp = [h - x for x in phs]
    gP = [sum(row) for row in gconst]
    gQ = [sum(x * y for x, y in zip(row, hp, strict=True)) for row in gconst]
    ghp = [gconst[0][m] * Q[0] + gconst[1][m] * Q[1] + gconst[2][m] * Q[2] for m in range(len(phs))]
    gh = sum(ghp)  # const = P + Q (h - h0)
    # P = (uc a c - fu d, g c, a c)
    guc = gP[0] * a * c
    gfu = -gP[0] * d
    A = gP[0] * uc * c + gP[2] * c
    Gc = gP[0] * uc * a + gP[1] * g + gP[2] * a
    Gd = -gP[0] * fu
    Gg = gP[1] * c
    # Q = (uc b, fv a + vc b, b)
    guc += gQ[0] * b
    gfv = gQ[1] * a
    gvc = gQ[1] * b
    A += gQ[1] * fv
    S = gQ[0] * uc + gQ[1] * vc + gQ[2]
    # R = -s (uc a, g, a), e0 = fu s
    Gs = ge0 * fu - (gR[0] * uc * a + gR[1] * g + gR[2] * a)
    gfu += ge0 * s
    guc -= gR[0] * s * a
    A -= (gR[0] * uc + gR[2]) * s
    Gg -= gR[1] * s
    # d = s W_B / 2, c = h a / b + s H_B / 2
    Gs += Gd * (Wb / 2) + Gc * (Hb / 2)
    gh += Gc * a / b
    A += Gc * h / b
    S -= Gc * h * a / (b * b)
    # g = vc a - fv b
    gvc += Gg * a
    gfv -= Gg * b
    A += Gg * vc
    S -= Gg * fv
    # s = (2 / H_B) vc h / (b D), D = vc a + fv b
    k = (2.0 / Hb) / (b * D)
    gh += Gs * k * vc
    gvc += Gs * k * h
    S -= Gs * s / b
    GD = -Gs * s / D
    gvc += GD * a
    gfv += GD * b
    A += GD * vc
    S += GD * fv
    return [gh, S * a - A * b, gfu, gfv, guc, gvc], [-x for x in ghp]


def _check_out(out: object, shape: tuple[int, ...], features: Tensor, needs_grad: bool) -> Tensor:
    """``out=``: a tensor of the result's shape, dtype and device; refused where autograd would record."""
    check_tensor(out, "out", None)
    if tuple(out.shape) != shape:
        raise ValueError(f"out must have shape {shape} (B, M, C, H_B, W_B), got {tuple(out.shape)}")
    if out.dtype != features.dtype:
        raise TypeError(f"out must have the features' dtype {features.dtype}, got {out.dtype}")
    if out.device != features.device:
        raise ValueError(f"out is on {out.device} but features are on {features.device}")
    if needs_grad or (torch.is_grad_enabled() and out.requires_grad):
        raise RuntimeError(
            "bev_warp: out= does not support automatic differentiation (as PyTorch's out= arguments); "
            "call it without out=, or under torch.no_grad() / with inputs that do not require grad"
        )
    return out


def _records_graph(*args: object) -> bool:
    """Whether autograd would record a call on ``args`` (grad mode on and a tensor requiring grad)."""
    return torch.is_grad_enabled() and any(isinstance(a, Tensor) and a.requires_grad for a in args)


def bev_warp(
    features: Tensor,
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike | None = None,
    vc: ArgLike | None = None,
    plane_heights: PlaneHeightLike = (0.0,),
    bev_size: tuple[int, int] | None = None,
    *,
    out: Tensor | None = None,
) -> Tensor:
    r"""BEV-Transform of an image-view feature map onto a group of horizontal planes (paper §4.2-4.3).

    For each plane ``h0`` and BEV pixel ``(u^B, v^B)``, the image point
    :math:`[u, v, 1]^\top \sim {}_I H_B(h - h_0, \theta) [u^B, v^B, 1]^\top` (paper eq. 9,
    :func:`sdca_geom.image_from_bev`) is read from ``features`` by bilinear interpolation
    (``align_corners=True`` pixel centres, zero padding). The output is **zero** outside the image and
    where the plane point's depth (third homogeneous coordinate) is ``≤ 0``: behind the camera or, for a
    plane below it, beyond the horizon. A plane at the camera's height projects onto the horizon row
    ``vc - fv tan θ`` (each of its BEV rows repeats that row, zero if it is outside the image); a plane
    above the camera is seen from below.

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
        out: a ``(B, M, C, H_B, W_B)`` tensor of the features' dtype and device (any strides) to write
            the result into, as PyTorch's ``out=``: a caller that warps repeatedly reuses its pages
            instead of a fresh output's. Not differentiable: refused where autograd would record.

    Returns:
        ``(B, M, C, H_B, W_B)`` in the dtype of ``features``, with channels-last strides (physically
        ``(B, M, H_B, W_B, C)``; ``reshape(B * M, C, H_B, W_B)`` is a ``torch.channels_last`` view);
        ``out`` itself when given.

    Raises:
        TypeError: non-tensor or integer features, integer camera tensors, a camera dtype different
            from float32/float64 features, ``out`` of another dtype.
        ValueError: features not 4-D, batch mismatch, an empty plane group, ``bev_size`` not two
            positive integers, non-finite arguments, ``fu`` or ``fv`` not positive, ``out`` of another
            shape or device.
        RuntimeError: ``out`` where autograd would record the call.

    Example:
        >>> f = torch.randn(2, 16, 48, 64)
        >>> bev_warp(f, torch.tensor([6.0, 9.0]), 0.5, 60.0, 60.0, plane_heights=(0.0, 1.5)).shape
        torch.Size([2, 2, 16, 48, 64])
    """
    features = _check_features(features)
    size = (features.shape[2], features.shape[3]) if bev_size is None else bev_size_tuple(bev_size)
    args = CameraArgs(height, pitch, fu, fv, uc, vc, plane_heights)
    grid = _bev_geometry(features, tuple(features.shape[2:]), size, args)
    if out is not None:
        shape = (features.shape[0], grid.X.shape[1], features.shape[1], *size)
        needs_grad = _records_graph(features, height, pitch, fu, fv, uc, vc, plane_heights)
        out = _check_out(out, shape, features, needs_grad)
    return _sample(features, grid.X, grid.Y, grid.w, grid.grad_dtype, out=out)


def _per_frame(t: Tensor, step: int, frames: int) -> Tensor:
    """``t`` repeated for ``frames`` frames, frame ``b``'s copy shifted by ``b * step``, concatenated."""
    shift = torch.arange(frames, device=t.device, dtype=t.dtype).view(frames, *(1,) * t.dim()) * step
    return (t.unsqueeze(0) + shift).flatten(0, 1)


class BEVWarpPlan:
    r"""The sampling taps of :func:`bev_warp` for fixed cameras, made once by :func:`bev_warp_plan`.

    ``plan(features)`` equals ``bev_warp(features, height, pitch, ..., plane_heights, bev_size)``
    exactly, for the cameras the plan was made with, but skips the geometry: a fixed (surveillance)
    camera warping many frames pays only the gather. A plan of one camera applies to any batch of
    frames; a plan of ``B`` cameras to batches of ``B``. Differentiable in ``features`` only: the camera
    is fixed (tensors in it are detached). The taps are computed on the first call with features of a
    dtype, as :func:`bev_warp` computes them for that dtype, and kept (under :func:`torch.compile`
    taps not yet kept are computed in the graph). ``plan(features, out=t)`` writes into ``t`` as
    :func:`bev_warp`'s ``out=``.

    Attributes:
        image_size: ``(H, W)`` of the feature maps it takes. bev_size: ``(H_B, W_B)`` of its output.
        batch: the number of cameras. num_planes: ``M``. device: where its tensors live.
    """

    def __init__(
        self,
        image_size: tuple[int, int],
        bev_size: tuple[int, int],
        camera: CameraArgs,
        device: torch.device | str | None = None,
    ) -> None:
        self.image_size, self.bev_size = image_size, bev_size
        tensors = [c for c in camera if isinstance(c, Tensor)]
        dev = torch.device(device) if device is not None else (tensors[0].device if tensors else None)
        self._camera = CameraArgs(
            *(c.detach().to(dev) if isinstance(c, Tensor) and dev is not None else c for c in camera)
        )
        # Checked now; the geometry in the camera's own dtype serves half-precision features.
        own = _bev_geometry(None, image_size, bev_size, self._camera)
        if dev is not None:
            own = own._replace(X=own.X.to(dev), Y=own.Y.to(dev), w=own.w.to(dev))
        self._device = own.X.device  # as tensors report it ("cuda" becomes "cuda:0"), for the checks below
        self.batch, self.num_planes = own.X.shape[:2]
        self._own = own
        self._taps: dict[torch.dtype, Taps] = {}
        self._scatters: dict[torch.dtype, Scatter] = {}

    @property
    def device(self) -> torch.device:
        return self._device

    def to(self, device: torch.device | str) -> BEVWarpPlan:
        """The same plan on ``device`` (its taps are computed there on first use)."""
        return BEVWarpPlan(self.image_size, self.bev_size, self._camera, device)

    def _make_taps(self, dtype: torch.dtype) -> Taps:
        if dtype in _REDUCED:
            grid = self._own
        else:  # float32/float64 features fix the camera's dtype in bev_warp: the same here
            probe = torch.empty(self.batch, 0, *self.image_size, dtype=dtype, device=self.device)
            grid = _bev_geometry(probe, self.image_size, self.bev_size, self._camera)
        u, v = _coords(grid.X, grid.Y, grid.w, self.image_size, grid.grad_dtype)
        return _tap_table(u, v, self.batch, self.image_size, dtype)

    def _taps_for(self, dtype: torch.dtype) -> Taps:
        taps = self._taps.get(dtype)
        if taps is None:
            if torch.compiler.is_compiling():  # computed in the graph, not kept
                with torch.no_grad():
                    return self._make_taps(dtype)
            # Kept tensors must be ordinary ones even when first made in inference mode: a later call
            # with autograd saves them for the backward.
            with torch.no_grad(), torch.inference_mode(False):
                taps = self._taps[dtype] = self._make_taps(dtype)
        return taps

    def _scatter_for(self, dtype: torch.dtype, frames: int, wide: bool) -> Scatter:
        """The table gradient's bags (:func:`_sampling._scatter_plan`) of the taps, kept like them.

        For one camera and ``frames`` frames: frame ``b``'s table rows all follow frame ``b - 1``'s, so
        the stable order of the batch is each frame's order shifted, the bags a sort would give.
        ``wide``: the batch's indices are int64.
        """
        idx = self._taps_for(dtype).idx
        scatter = self._scatters.get(dtype)
        if scatter is None:
            rows = self.batch * self.image_size[0] * self.image_size[1]
            if torch.compiler.is_compiling():
                with torch.no_grad():
                    scatter = _sampling._scatter_plan(idx, rows)
            else:
                with torch.no_grad(), torch.inference_mode(False):
                    scatter = self._scatters[dtype] = _sampling._scatter_plan(idx, rows)
        if frames == self.batch:
            return scatter
        order, bags, offsets = scatter
        if wide:
            bags, offsets = bags.long(), offsets.long()
        return Scatter(
            _per_frame(order, idx.numel(), frames),  # positions in the batch's flattened taps
            _per_frame(bags, idx.shape[0], frames),  # the batch's output rows
            _per_frame(offsets, idx.numel(), frames),  # bag starts
        )

    def __call__(self, features: Tensor, *, out: Tensor | None = None) -> Tensor:
        """``(B, C, H, W)`` features → ``(B, M, C, H_B, W_B)``, channels-last strides, as :func:`bev_warp`.

        ``out``: as :func:`bev_warp`'s (a tensor to write into; refused where autograd would record).
        """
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
        taps = self._taps_for(features.dtype)
        if out is not None:
            shape = (B, self.num_planes, features.shape[1], *self.bev_size)
            out = _check_out(out, shape, features, _records_graph(features))
            return _gather_into(features, taps, self.batch != B, out)
        idx, wts = taps
        H, W = self.image_size
        wide = B * H * W > _sampling._INT32_ROWS and idx.dtype == torch.int32
        if self.batch != B:  # one camera, B frames: the same taps in each frame's block of pixel rows
            # int64 where one frame's int32 rows would overflow the batch's
            idx = _per_frame(idx.long() if wide else idx, H * W, B)
            wts = wts.unsqueeze(0).expand(B, *wts.shape).reshape(-1, 4)
        scatter = lambda: self._scatter_for(features.dtype, B, wide)  # called only if a backward will need it
        return _gather_rows(features, idx, wts, self.bev_size, scatter)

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
    plane_heights: PlaneHeightLike = (0.0,),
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
    return BEVWarpPlan(isize, size, CameraArgs(height, pitch, fu, fv, uc, vc, plane_heights))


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
    cam = _camera(bev_maps, CameraArgs(height, pitch, fu, fv, uc, vc, (float(plane_height),)), isize)
    c = lambda t: t.unsqueeze(-1)
    h = c(cam.height)
    hp = h - cam.plane_heights
    check_value(
        hp != 0,
        "plane_height must differ from the camera height: a plane through the camera centre is seen "
        "as a line and has no image of its own",
    )
    th = c(cam.pitch)
    Hm = _h._BHI(h, hp, torch.cos(th), torch.sin(th), c(cam.fu), c(cam.fv), c(cam.uc), c(cam.vc), bsize)
    # The third coordinate of _B H_I (u, v, 1) is 1 / depth: positive exactly where the ray meets the
    # plane in front of the camera.
    _check_matrices(Hm)
    X, Y, w = _project(Hm, isize, separable=True)  # _B H_I's first column is (·, 0, 0) too
    return _sample(bev_maps, X, Y, w, cam.dtype)[:, 0]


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
    X, Y, w = _project(Hm, bsize, separable=True)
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
