r"""Homographies between the image, the world ground/head planes and the BEV map (paper §3.3, supplement A).

Equations are cited by their printed number: (1)–(13) in the paper, (S1)–(S7) in its supplement (the
list is in ``docs/geometry.md``).

Frames (the public contract; ``docs/geometry.md`` has the figures and derivations):

* **World**: origin at the camera's foot on the ground, ``x`` forward along the viewing direction on the
  ground (yaw 0), ``y`` to the left, ``z`` up, metres. The camera sits at ``(0, 0, h)``, pitched down by
  ``pitch`` = :math:`\theta` radians (``0 < θ ≤ π/2``; ``π/2`` looks straight down), zero roll.
* **Image**: ``u`` = column (right), ``v`` = row (down), pixels; integer values are pixel centres
  (``align_corners=True``). Intrinsics ``fu, fv, uc, vc`` are in pixels of the map they refer to.
* **BEV** of size ``(H_B, W_B)``: pixel ``(u^B, v^B)`` is the ground point
  ``x = x_c + s (H_B/2 - v^B)``, ``y = y_c + s (W_B/2 - u^B)`` (supplement eq. S7), with
  ``(x_c, y_c) = (h cot θ, 0)`` the ground point seen at the image centre and ``s`` metres per BEV
  pixel. The BEV grid is always the ground plane's; a plane at height ``h0`` uses ``h' = h - h0`` in
  ``_I H_W`` and the same ``_W T_B`` (paper §4.2).

Shapes: camera arguments broadcast to ``(B,)`` (Python numbers and 0-d tensors broadcast; all scalars
give ``B = 1``). A scalar ``plane_height`` gives ``(B, 3, 3)``; a 1-d group of ``M`` heights (shared by
the batch) or a ``(B, M)`` tensor gives ``(B, M, 3, 3)``.

Every matrix is built entry by entry in closed form (no ``torch.linalg.inv``), so values and gradients
are exact and cheap, in the dtype and on the device of the tensor arguments.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ._checks import (
    ArgLike,
    PlaneHeightLike,
    camera_args,
    check_finite,
    check_number,
    check_result_finite,
    check_size,
    check_value,
    plane_heights_tensor,
)

__all__ = [
    "bev_center",
    "bev_from_image",
    "bev_from_world",
    "bev_scale",
    "image_from_bev",
    "image_from_bev_jacobian",
    "image_from_world",
    "world_from_bev",
    "world_from_image",
]


# --------------------------------------------------------------------------------------------------
# Unchecked internals on broadcastable tensors of any shape (...,) -> (..., 3, 3).
# The warp and the models call these directly; the public functions below validate, then call them.
# --------------------------------------------------------------------------------------------------


def _mat(rows: list[list[Tensor | float]], like: Tensor) -> Tensor:
    """Stack a 3x3 list of broadcastable entries into a ``(..., 3, 3)`` tensor."""
    shape = torch.broadcast_shapes(*[e.shape for row in rows for e in row if isinstance(e, Tensor)])
    flat = [
        (e.expand(shape) if isinstance(e, Tensor) else like.new_full(shape, float(e)))
        for row in rows
        for e in row
    ]
    return torch.stack(flat, dim=-1).reshape(*shape, 3, 3)


def _scale(h: Tensor, a: Tensor, b: Tensor, fv: Tensor, vc: Tensor, bev_height: int) -> Tensor:
    # s = (2 vc / H_B) h / (sin θ (vc cos θ + fv sin θ)); H_B = 2 vc is the paper's eq. (2).
    return (2.0 * vc / bev_height) * h / (b * (vc * a + fv * b))


def _iHW(hp: Tensor, a: Tensor, b: Tensor, fu: Tensor, fv: Tensor, uc: Tensor, vc: Tensor) -> Tensor:
    # Supplement eq. (S6) with h' = h - h0; rows give u, v and the depth along the optical axis.
    z = torch.zeros_like(a)
    return _mat(
        [
            [uc * a, -fu, uc * hp * b],
            [vc * a - fv * b, z, hp * (fv * a + vc * b)],
            [a, z, hp * b],
        ],
        a,
    )


def _WHI(hp: Tensor, a: Tensor, b: Tensor, fu: Tensor, fv: Tensor, uc: Tensor, vc: Tensor) -> Tensor:
    # Exact inverse of _iHW: (K M)^-1 = M^-1 K^-1 with M^-1 = [[0,-b,a],[-1,0,0],[0,a/h',b/h']].
    # Its w is 1/depth, so w > 0 marks image points whose ray meets the plane in front of the camera.
    z = torch.zeros_like(a)
    return _mat(
        [
            [z, -b / fv, b * vc / fv + a],
            [-1.0 / fu, z, uc / fu],
            [z, a / (hp * fv), (b - a * vc / fv) / hp],
        ],
        a,
    )


def _WTB(h: Tensor, a: Tensor, b: Tensor, fv: Tensor, vc: Tensor, bev_size: tuple[int, int]) -> Tensor:
    H_B, W_B = bev_size
    s = _scale(h, a, b, fv, vc, H_B)
    xc = h * a / b
    z = torch.zeros_like(s)
    return _mat([[z, -s, xc + s * (H_B / 2)], [-s, z, s * (W_B / 2)], [z, z, 1.0]], s)


def _BTW(h: Tensor, a: Tensor, b: Tensor, fv: Tensor, vc: Tensor, bev_size: tuple[int, int]) -> Tensor:
    H_B, W_B = bev_size
    s = _scale(h, a, b, fv, vc, H_B)
    xc = h * a / b
    z = torch.zeros_like(s)
    return _mat([[z, -1.0 / s, W_B / 2 + z], [-1.0 / s, z, H_B / 2 + xc / s], [z, z, 1.0]], s)


def _iHB_primals(
    h: Tensor, hp: Tensor, a: Tensor, b: Tensor, fv: Tensor, vc: Tensor, bev_size: tuple[int, int]
) -> tuple[Tensor, Tensor, Tensor]:
    H_B, W_B = bev_size
    s = _scale(h, a, b, fv, vc, H_B)
    c = h * a / b + s * (H_B / 2)  # x_c + s H_B / 2: the world x of BEV row v^B = 0
    d = s * (W_B / 2)  # y_c + s W_B / 2 with y_c = 0
    return s, c, d


def _iHB_entries(a, b, s, c, d, hp, fu, fv, uc, vc, z) -> list[list[Tensor]]:
    # _I H_B = _I H_W(h') _W T_B (paper eq. 5), multiplied out. Column 0 vanishes in rows 1 and 2:
    # the image row depends on the BEV row only, and along a BEV row u is affine in u^B.
    return [
        [fu * s, -uc * a * s, uc * a * c - fu * d + uc * hp * b],
        [z, -(vc * a - fv * b) * s, (vc * a - fv * b) * c + hp * (fv * a + vc * b)],
        [z, -a * s, a * c + hp * b],
    ]


def _iHB(
    h: Tensor,
    hp: Tensor,
    a: Tensor,
    b: Tensor,
    fu: Tensor,
    fv: Tensor,
    uc: Tensor,
    vc: Tensor,
    bev_size: tuple[int, int],
) -> Tensor:
    s, c, d = _iHB_primals(h, hp, a, b, fv, vc, bev_size)
    z = torch.zeros_like(s * hp)
    return _mat(_iHB_entries(a, b, s, c, d, hp, fu, fv, uc, vc, z), z)


def _BHI(
    h: Tensor,
    hp: Tensor,
    a: Tensor,
    b: Tensor,
    fu: Tensor,
    fv: Tensor,
    uc: Tensor,
    vc: Tensor,
    bev_size: tuple[int, int],
) -> Tensor:
    # Block inverse of [[A, B, C], [0, D, E], [0, F, G]]: [[1/A, -(B, C) N^-1 / A], [0, N^-1]],
    # N = [[D, E], [F, G]], det N = D G - E F = -s h' fv (h' = 0 is singular: the plane holds the camera).
    s, c, d = _iHB_primals(h, hp, a, b, fv, vc, bev_size)
    (A, B, C), (_, D, E), (_, F, G) = _iHB_entries(a, b, s, c, d, hp, fu, fv, uc, vc, 0.0)
    det = D * G - E * F
    n00, n01, n10, n11 = G / det, -E / det, -F / det, D / det
    z = torch.zeros_like(det)
    return _mat(
        [
            [1.0 / A, -(B * n00 + C * n10) / A, -(B * n01 + C * n11) / A],
            [z, n00, n01],
            [z, n10, n11],
        ],
        z,
    )


def _iHB_jacobian(
    h: Tensor,
    hp: Tensor,
    a: Tensor,
    b: Tensor,
    fu: Tensor,
    fv: Tensor,
    uc: Tensor,
    vc: Tensor,
    bev_size: tuple[int, int],
) -> tuple[Tensor, Tensor]:
    H_B, W_B = bev_size
    s, c, _ = _iHB_primals(h, hp, a, b, fv, vc, bev_size)
    z = torch.zeros_like(s * hp)
    q = vc * a + fv * b

    def tangent(da, db, ds, dc, dd, dhp) -> Tensor:
        # Product rule on the entries of _iHB_entries.
        e = [
            [fu * ds, -uc * (da * s + a * ds), uc * (da * c + a * dc) - fu * dd + uc * (dhp * b + hp * db)],
            [
                z,
                -((vc * da - fv * db) * s + (vc * a - fv * b) * ds),
                (vc * da - fv * db) * c
                + (vc * a - fv * b) * dc
                + dhp * (fv * a + vc * b)
                + hp * (fv * da + vc * db),
            ],
            [z, -(da * s + a * ds), da * c + a * dc + dhp * b + hp * db],
        ]
        return _mat(e, z)

    # d/dh: s, x_c, c, d are linear in h and h' = h - h0, so each is divided by h (done without 1/h).
    ds_h = (2.0 * vc / H_B) / (b * q)
    dc_h = a / b + ds_h * (H_B / 2)
    dd_h = ds_h * (W_B / 2)
    zero = torch.zeros_like(a)
    one = torch.ones_like(hp)
    d_height = tangent(zero, zero, ds_h, dc_h, dd_h, one)
    # d/dθ: a = cos θ, b = sin θ; s ∝ 1 / (b q), x_c = h cot θ.
    da, db = -b, a
    ds_t = -s * (a / b + (fv * a - vc * b) / q)
    dc_t = -h / (b * b) + ds_t * (H_B / 2)
    dd_t = ds_t * (W_B / 2)
    d_pitch = tangent(da, db, ds_t, dc_t, dd_t, torch.zeros_like(hp))
    return d_height, d_pitch


# --------------------------------------------------------------------------------------------------
# Public, checked functions.
# --------------------------------------------------------------------------------------------------

#: The arguments named when a matrix overflows its dtype.
_CAMERA_ARGS = "the camera arguments (height, pitch, fu, fv, uc, vc, plane_height)"


class _PlaneCamera(NamedTuple):
    """Checked camera tensors ready for the builders: ``_iHB(*cam, bev_size)``, ``_iHW(*cam[1:])``.

    Shapes ``(B,)``, or ``(B, 1)`` against ``(B, M)`` relative heights for a plane-height group.
    """

    h: Tensor  #: camera height above the ground
    hp: Tensor  #: h' = h - h0, the height above the plane
    a: Tensor  #: cos θ
    b: Tensor  #: sin θ
    fu: Tensor
    fv: Tensor
    uc: Tensor
    vc: Tensor


def _plane_camera(
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    plane_height: PlaneHeightLike,
    inverse: bool = False,
) -> _PlaneCamera:
    """The one setup of every plane homography: check the camera and the plane heights, broadcast them.

    ``inverse``: the caller inverts the plane's homography, so every plane must differ from the camera
    height.
    """
    extra = {"plane_height": plane_height} if isinstance(plane_height, Tensor) else None
    named = {"height": height, "pitch": pitch, "fu": fu, "fv": fv, "uc": uc, "vc": vc}
    c, batch = camera_args(named, extra)
    ph, grouped = plane_heights_tensor(plane_height, batch, c["height"].dtype, c["height"].device)
    check_finite(plane_height=ph)
    th = c["pitch"]
    cam = [c["height"], torch.cos(th), torch.sin(th), c["fu"], c["fv"], c["uc"], c["vc"]]
    if grouped:
        cam = [t.unsqueeze(-1) for t in cam]
        hp = cam[0] - ph
    else:
        hp = cam[0] - ph[:, 0]
    if inverse:
        check_rel_height(hp)
    return _PlaneCamera(cam[0], hp, *cam[1:])


def _ground_camera(
    height: ArgLike, pitch: ArgLike, fv: ArgLike, vc: ArgLike
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Checked ``(h, cos θ, sin θ, fv, vc)``, each ``(B,)``: the arguments of ``_scale``, ``_WTB``,
    ``_BTW``."""
    c, _ = camera_args({"height": height, "pitch": pitch, "fv": fv, "vc": vc})
    th = c["pitch"]
    return c["height"], torch.cos(th), torch.sin(th), c["fv"], c["vc"]


def check_rel_height(hp: Tensor) -> None:
    """Every plane differs from the camera height (``h' = h - h0 ≠ 0``): a plane through the camera centre
    images to a line, and its homography has no inverse."""
    check_value(
        hp != 0,
        "plane_height must differ from the camera height: the image of a plane through the camera centre "
        "is a line and has no inverse",
    )


#: The name :mod:`sdca_geom.points` used (kept).
_check_rel_height = check_rel_height


def _finite(H: Tensor) -> Tensor:
    check_result_finite(H, _CAMERA_ARGS)
    return H


def image_from_world(
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    plane_height: PlaneHeightLike = 0.0,
) -> Tensor:
    r"""Image-from-world homography :math:`{}_I H_W` of a horizontal plane (supplement eq. S6).

    .. math::
        {}_I H_W = \begin{bmatrix} u_c\alpha & -f_u & u_c h'\beta \\
        v_c\alpha - f_v\beta & 0 & h'(f_v\alpha + v_c\beta) \\ \alpha & 0 & h'\beta \end{bmatrix},
        \quad \alpha = \cos\theta,\ \beta = \sin\theta,\ h' = h - h_0.

    It maps world points ``(x, y, 1)`` on the plane ``z = h0`` to homogeneous image points; the third
    coordinate is the depth along the optical axis (``> 0``: in front of the camera).

    Args:
        height: camera height ``h`` above the ground, metres, ``(B,)`` or scalar, ``> 0``.
        pitch: angle ``θ`` below the horizon, radians, ``(B,)`` or scalar, in ``[1e-3, π/2]``.
        fu: horizontal focal length, pixels, ``> 0``.
        fv: vertical focal length, pixels, ``> 0``.
        uc: principal point column, pixels (the paper uses ``W / 2``).
        vc: principal point row, pixels, ``> 0`` (the paper uses ``H / 2``).
        plane_height: plane height ``h0`` in metres: a scalar, an ``(M,)`` group shared by the batch, or
            ``(B, M)``. Planes above the camera (``h' ≤ 0``) are allowed: the matrix is finite and no point
            of the plane lies in front of the camera with ``h' = 0``.

    Returns:
        ``(B, 3, 3)``, or ``(B, M, 3, 3)`` for a plane-height group.

    Raises:
        TypeError: integer tensors, mixed floating dtypes.
        ValueError: shapes that do not broadcast to ``(B,)``, mixed devices, values outside the domain, a
            matrix that overflows the dtype.

    Example:
        >>> import math
        >>> H = image_from_world(torch.tensor([10.0], dtype=torch.float64), 0.5, 400.0, 450.0, 256.0, 192.0)
        >>> H.shape
        torch.Size([1, 3, 3])
        >>> H[0, 2].tolist() == [math.cos(0.5), 0.0, 10.0 * math.sin(0.5)]  # (α, 0, h β): the depth row
        True
    """
    cam = _plane_camera(height, pitch, fu, fv, uc, vc, plane_height)
    return _finite(_iHW(*cam[1:]))


def world_from_image(
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    plane_height: PlaneHeightLike = 0.0,
) -> Tensor:
    r"""World-from-image homography :math:`{}_W H_I = {}_I H_W^{-1}` of a horizontal plane, in closed form.

    The exact inverse (not up to scale) of supplement eq. (S6): for an image point the third coordinate is
    ``1 / depth``, so a positive value means the pixel's ray meets the plane in front of the camera.

    Args: as :func:`image_from_world`; every plane must differ from the camera height (``h' ≠ 0``).

    Returns:
        ``(B, 3, 3)`` or ``(B, M, 3, 3)``.

    Example:
        >>> args = (10.0, 0.5, 400.0, 450.0, 256.0, 192.0)
        >>> eye = world_from_image(*args) @ image_from_world(*args)
        >>> torch.allclose(eye, torch.eye(3), atol=1e-5)
        True
    """
    cam = _plane_camera(height, pitch, fu, fv, uc, vc, plane_height, inverse=True)
    return _finite(_WHI(*cam[1:]))


def bev_center(height: ArgLike, pitch: ArgLike) -> Tensor:
    r"""Ground point seen at the image centre, :math:`(x_c, y_c) = (h \cot\theta, 0)`, metres.

    Args:
        height: camera height, metres, ``(B,)`` or scalar.
        pitch: pitch below the horizon, radians, ``(B,)`` or scalar.

    Returns:
        ``(B, 2)``.

    Example:
        >>> import math
        >>> bev_center(10.0, math.pi / 4)
        tensor([[10.,  0.]])
    """
    c, _ = camera_args({"height": height, "pitch": pitch})
    xc = c["height"] * torch.cos(c["pitch"]) / torch.sin(c["pitch"])
    return _finite(torch.stack([xc, torch.zeros_like(xc)], dim=-1))


def bev_scale(height: ArgLike, pitch: ArgLike, fv: ArgLike, vc: ArgLike, bev_height: int) -> Tensor:
    r"""Metres per BEV pixel (paper eq. 2, generalised to any BEV height).

    .. math:: s = \frac{2 v_c}{H_B}\, \frac{h}{\beta (v_c \alpha + f_v \beta)}

    It puts the BEV centre ``(W_B/2, H_B/2)`` on the image centre ``(u_c, v_c)`` and the BEV
    bottom-centre ``(W_B/2, H_B)`` on the image bottom-centre ``(u_c, 2 v_c)``; with ``H_B = 2 v_c`` it
    is the paper's :math:`s = h / [\beta(v_c\alpha + f_v\beta)]` (derivation in ``docs/geometry.md``).

    Args:
        height: camera height, metres. pitch: radians. fv, vc: pixels, ``> 0``.
        bev_height: ``H_B``, the BEV map's number of rows.

    Returns:
        ``(B,)`` metres per BEV pixel, ``> 0``.

    Example:
        >>> import math
        >>> bev_scale(10.0, math.pi / 2, 400.0, 192.0, 384)  # nadir: s = h / fv
        tensor([0.0250])
    """
    cam = _ground_camera(height, pitch, fv, vc)
    bev_height = check_number(bev_height, "bev_height", integer=True, gt=0, what="a positive integer")
    return _finite(_scale(*cam, bev_height))


def world_from_bev(
    height: ArgLike, pitch: ArgLike, fv: ArgLike, vc: ArgLike, bev_size: tuple[int, int]
) -> Tensor:
    r"""World-from-BEV transform :math:`{}_W T_B` (supplement eq. S7), ground plane, metres.

    .. math:: {}_W T_B = \begin{bmatrix} 0 & -s & x_c + s H_B/2 \\ -s & 0 & y_c + s W_B/2 \\ 0 & 0 & 1
        \end{bmatrix}

    Args:
        height, pitch, fv, vc: as :func:`image_from_world`.
        bev_size: ``(H_B, W_B)``.

    Returns:
        ``(B, 3, 3)``.
    """
    return _finite(_WTB(*_ground_camera(height, pitch, fv, vc), check_size(bev_size)))


def bev_from_world(
    height: ArgLike, pitch: ArgLike, fv: ArgLike, vc: ArgLike, bev_size: tuple[int, int]
) -> Tensor:
    r"""BEV-from-world transform :math:`{}_B T_W = {}_W T_B^{-1}` (inverse of supplement eq. S7), closed form.

    ``u^B = W_B/2 - (y - y_c)/s``, ``v^B = H_B/2 - (x - x_c)/s``.

    Returns:
        ``(B, 3, 3)``.
    """
    return _finite(_BTW(*_ground_camera(height, pitch, fv, vc), check_size(bev_size)))


def image_from_bev(
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    bev_size: tuple[int, int],
    plane_height: PlaneHeightLike = 0.0,
) -> Tensor:
    r"""Image-from-BEV homography :math:`{}_I H_B = {}_I H_W(h - h_0)\,{}_W T_B(h)` (paper eq. 5).

    Maps BEV pixels ``(u^B, v^B, 1)`` to homogeneous image pixels of the point at height ``h0`` above
    the BEV pixel's ground point; the third coordinate is that point's depth (``> 0``: in front). This
    is the sampling grid of the BEV-Transform (paper eq. 9). Multiplied out,

    .. math::
        {}_I H_B = \begin{bmatrix} f_u s & -u_c\alpha s & u_c\alpha c - f_u d + u_c h'\beta \\
        0 & -(v_c\alpha - f_v\beta) s & (v_c\alpha - f_v\beta) c + h'(f_v\alpha + v_c\beta) \\
        0 & -\alpha s & \alpha c + h'\beta \end{bmatrix},
        \quad c = x_c + s H_B/2,\ d = y_c + s W_B/2,

    so the image row depends on the BEV row only and, along a BEV row, ``u`` is affine in ``u^B``.

    Args:
        height: camera height ``h``, metres, ``(B,)`` or scalar, ``> 0``.
        pitch: ``θ`` below the horizon, radians, in ``[1e-3, π/2]``.
        fu, fv: focal lengths, pixels of the image map, ``> 0``.
        uc, vc: principal point, pixels of the image map, ``vc > 0``.
        bev_size: ``(H_B, W_B)``; the scale ``s`` follows from ``H_B`` (:func:`bev_scale`).
        plane_height: ``h0``, metres: scalar, ``(M,)`` group or ``(B, M)``. Head planes use
            ``h' = h - h0`` in ``_I H_W`` and the ground plane's ``_W T_B``.

    Returns:
        ``(B, 3, 3)``, or ``(B, M, 3, 3)`` for a plane-height group.

    Example:
        >>> H = image_from_bev(10.0, 0.5, 400.0, 450.0, 256.0, 192.0, (384, 512), [0.0, 1.75])
        >>> H.shape
        torch.Size([1, 2, 3, 3])
        >>> centre = H[0, 0] @ torch.tensor([256.0, 192.0, 1.0])  # the BEV centre ...
        >>> [round(float(x), 3) for x in centre[:2] / centre[2]]  # ... sees the image centre
        [256.0, 192.0]
    """
    cam = _plane_camera(height, pitch, fu, fv, uc, vc, plane_height)
    return _finite(_iHB(*cam, check_size(bev_size)))


def bev_from_image(
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    bev_size: tuple[int, int],
    plane_height: PlaneHeightLike = 0.0,
) -> Tensor:
    r"""BEV-from-image homography :math:`{}_B H_I = {}_I H_B^{-1}` (inverse of paper eq. 5), closed form
    (block inverse).

    The exact inverse: the third coordinate of a mapped image point is ``1 / depth``. The paper maps
    annotated feet ``q`` to the BEV with it (§3.3, :math:`{}_I H_B^{-1} q`).

    Args: as :func:`image_from_bev`; every plane must differ from the camera height (``h' ≠ 0``).

    Returns:
        ``(B, 3, 3)`` or ``(B, M, 3, 3)``.
    """
    cam = _plane_camera(height, pitch, fu, fv, uc, vc, plane_height, inverse=True)
    return _finite(_BHI(*cam, check_size(bev_size)))


def image_from_bev_jacobian(
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    bev_size: tuple[int, int],
    plane_height: PlaneHeightLike = 0.0,
) -> tuple[Tensor, Tensor]:
    r"""Closed-form derivatives of :math:`{}_I H_B` (paper eq. 5) with respect to the camera height and
    pitch.

    Every entry of :math:`{}_I H_B` is linear in ``h`` (``s``, ``x_c`` and ``h' = h - h0`` all are), and
    the pitch enters through ``α = cos θ``, ``β = sin θ``, ``s ∝ 1/(β(v_cα + f_vβ))`` and
    ``x_c = h cot θ``; the product rule on the entries of :func:`image_from_bev` gives both
    derivatives without autograd, as a pose-fitting caller (Gauss-Newton on point residuals) needs.

    Args: as :func:`image_from_bev`.

    Returns:
        ``(dH/dh, dH/dθ)``, each ``(B, 3, 3)`` or ``(B, M, 3, 3)``; units 1/m and 1/rad of the entries.
    """
    cam = _plane_camera(height, pitch, fu, fv, uc, vc, plane_height)
    d_height, d_pitch = _iHB_jacobian(*cam, check_size(bev_size))
    return _finite(d_height), _finite(d_pitch)
