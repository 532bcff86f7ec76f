r"""Point maps between the image, a world plane and the BEV map, with in-front-of-camera flags.

All functions take ``(B, N, 2)`` points and camera arguments that broadcast to ``(B,)`` (a camera
batch of 1 broadcasts to the points' batch). They apply the closed-form homographies of
:mod:`sdca_geom.homography` with :func:`kornia.geometry.linalg.transform_points`, which divides by the
homogeneous ``w`` without looking at its sign; the flags returned here do look at it, so mirrored
points (behind the camera, or on a plane above it) are never mistaken for valid ones. Where a flag is
False the returned coordinates are finite but meaningless.

``plane_height`` is a scalar (one plane for all points) or a ``(B, N)`` tensor giving each point its
own plane, e.g. each person's head height.
"""

from __future__ import annotations

import torch
from kornia.geometry.linalg import transform_points
from torch import Tensor

from . import homography as _h
from ._checks import ArgLike, camera_args, check_finite, check_number, check_size, check_tensor

__all__ = [
    "bev_to_image",
    "bev_to_world",
    "image_to_bev",
    "image_to_world",
    "world_to_bev",
    "world_to_image",
]


def _check_points(points: Tensor, extra: dict[str, object] | None = None) -> dict[str, int]:
    check_tensor(points, "points", ["B", "N", "2"], dtype="floating")
    return {"B": points.shape[0], "N": points.shape[1]}


def _point_planes(plane_height: float | Tensor, B: int, N: int, like: Tensor) -> Tensor:
    """``plane_height`` as ``(B, N)``: one plane for all points, or each point its own."""
    if isinstance(plane_height, Tensor):
        if not plane_height.is_floating_point():
            raise TypeError(f"plane_height must be a floating-point tensor, got dtype {plane_height.dtype}")
        if plane_height.dim() == 0:
            ph = plane_height.reshape(1, 1).expand(B, N)
        elif tuple(plane_height.shape) == (B, N):
            ph = plane_height
        else:
            raise ValueError(
                f"plane_height must be a scalar or one height per point, shape (B, N) = {(B, N)}, "
                f"got {tuple(plane_height.shape)}"
            )
    else:
        value = check_number(plane_height, "plane_height", what="a number or a (B, N) tensor")
        ph = like.new_full((B, N), value)
    check_finite(plane_height=ph)
    return ph


def _points_and_camera(
    points: Tensor,
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    plane_height: float | Tensor,
    inverse: bool = False,
) -> tuple[Tensor, _h._PlaneCamera]:
    """The one setup of the plane point maps: checked points and a camera broadcast to ``(B, N)`` points,
    each on its plane. ``inverse``: the map inverts the plane's homography (``h' ≠ 0`` required)."""
    dims = _check_points(points)
    B, N = dims["B"], dims["N"]
    extra: dict[str, object] = {"points": points}
    if isinstance(plane_height, Tensor):
        extra["plane_height"] = plane_height
    named = {"height": height, "pitch": pitch, "fu": fu, "fv": fv, "uc": uc, "vc": vc}
    c, _ = camera_args(named, extra, batch=B)
    ph = _point_planes(plane_height, B, N, c["height"])
    th = c["pitch"]
    cam = [
        t.unsqueeze(-1).expand_as(ph)
        for t in (c["height"], torch.cos(th), torch.sin(th), c["fu"], c["fv"], c["uc"], c["vc"])
    ]
    hp = cam[0] - ph
    if inverse:
        _h.check_rel_height(hp)
    return points, _h._PlaneCamera(cam[0], hp, *cam[1:])


def _ground_points(
    points: Tensor, height: ArgLike, pitch: ArgLike, fv: ArgLike, vc: ArgLike
) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor, Tensor, Tensor]]:
    """Checked ground-plane points and ``(h, cos θ, sin θ, fv, vc)`` broadcast to their batch ``(B,)``."""
    B = _check_points(points)["B"]
    named = {"height": height, "pitch": pitch, "fv": fv, "vc": vc}
    c, _ = camera_args(named, {"points": points}, batch=B)
    th = c["pitch"]
    return points, (c["height"], torch.cos(th), torch.sin(th), c["fv"], c["vc"])


def _apply(H: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
    """Apply per-point ``(B, N, 3, 3)`` homographies; return ``(points, in_front)`` (``w > 0``)."""
    H = _h._finite(H)
    out = transform_points(H, points.unsqueeze(-2)).squeeze(-2)
    w = (H[..., 2, :2] * points).sum(-1) + H[..., 2, 2]
    return out, w > 0


def world_to_image(
    points: Tensor,
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    plane_height: float | Tensor = 0.0,
) -> tuple[Tensor, Tensor]:
    r"""Project world points ``(x, y)`` on the plane ``z = plane_height`` to image pixels (supplement eq. S6).

    Args:
        points: ``(B, N, 2)`` world ``(x, y)`` in metres.
        height, pitch, fu, fv, uc, vc: the camera (see :func:`sdca_geom.image_from_world`).
        plane_height: metres, scalar or ``(B, N)``.

    Returns:
        ``(uv, in_front)``: ``(B, N, 2)`` pixels and ``(B, N)`` bool, True where the point's depth is
        positive.
    """
    pts, cam = _points_and_camera(points, height, pitch, fu, fv, uc, vc, plane_height)
    return _apply(_h._iHW(*cam[1:]), pts)


def image_to_world(
    points: Tensor,
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    plane_height: float | Tensor = 0.0,
) -> tuple[Tensor, Tensor]:
    r"""Back-project image pixels onto the plane ``z = plane_height`` (inverse of supplement eq. S6).

    Args:
        points: ``(B, N, 2)`` image ``(u, v)`` pixels.
        plane_height: metres, scalar or ``(B, N)``; must differ from the camera height.

    Returns:
        ``(xy, in_front)``: ``(B, N, 2)`` world metres and ``(B, N)`` bool, True where the pixel's ray
        meets the plane in front of the camera (for the ground: pixels below the horizon).

    Example:
        >>> cam = (5.0, torch.tensor([0.5], dtype=torch.float64), 400.0, 400.0, 256.0, 192.0)
        >>> uv = torch.tensor([[[256.0, 192.0], [300.0, -400.0]]], dtype=torch.float64)
        >>> xy, in_front = image_to_world(uv, *cam)
        >>> in_front.tolist()  # the second pixel is above the horizon
        [[True, False]]
        >>> torch.allclose(world_to_image(xy[:, :1], *cam)[0], uv[:, :1])
        True
    """
    pts, cam = _points_and_camera(points, height, pitch, fu, fv, uc, vc, plane_height, inverse=True)
    return _apply(_h._WHI(*cam[1:]), pts)


def world_to_bev(
    points: Tensor, height: ArgLike, pitch: ArgLike, fv: ArgLike, vc: ArgLike, bev_size: tuple[int, int]
) -> Tensor:
    r"""Ground-plane world points ``(x, y)`` metres → BEV pixels ``(u^B, v^B)`` (inverse of supplement eq.
    S7).

    Returns:
        ``(B, N, 2)``.
    """
    pts, cam = _ground_points(points, height, pitch, fv, vc)
    return transform_points(_h._finite(_h._BTW(*cam, check_size(bev_size))), pts)


def bev_to_world(
    points: Tensor, height: ArgLike, pitch: ArgLike, fv: ArgLike, vc: ArgLike, bev_size: tuple[int, int]
) -> Tensor:
    r"""BEV pixels ``(u^B, v^B)`` → ground-plane world points ``(x, y)`` in metres (supplement eq. S7, paper
    eq. 3).

    Returns:
        ``(B, N, 2)``.
    """
    pts, cam = _ground_points(points, height, pitch, fv, vc)
    return transform_points(_h._finite(_h._WTB(*cam, check_size(bev_size))), pts)


def bev_to_image(
    points: Tensor,
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    bev_size: tuple[int, int],
    plane_height: float | Tensor = 0.0,
) -> tuple[Tensor, Tensor]:
    r"""BEV pixels → image pixels of the point ``plane_height`` above their ground point (paper eq. 5).

    Returns:
        ``(uv, in_front)``: ``(B, N, 2)`` and ``(B, N)`` bool.
    """
    pts, cam = _points_and_camera(points, height, pitch, fu, fv, uc, vc, plane_height)
    return _apply(_h._iHB(*cam, check_size(bev_size)), pts)


def image_to_bev(
    points: Tensor,
    height: ArgLike,
    pitch: ArgLike,
    fu: ArgLike,
    fv: ArgLike,
    uc: ArgLike,
    vc: ArgLike,
    bev_size: tuple[int, int],
    plane_height: float | Tensor = 0.0,
) -> tuple[Tensor, Tensor]:
    r"""Image pixels on the plane ``z = plane_height`` → BEV pixels of their ground point (§3.3).

    With ``plane_height = 0`` this is the paper's :math:`{}_I H_B^{-1} q` for annotated feet ``q``;
    with a head height it places a head's vertical projection.

    Returns:
        ``(uvB, in_front)``: ``(B, N, 2)`` and ``(B, N)`` bool.
    """
    pts, cam = _points_and_camera(points, height, pitch, fu, fv, uc, vc, plane_height, inverse=True)
    return _apply(_h._BHI(*cam, check_size(bev_size)), pts)
