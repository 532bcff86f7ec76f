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
from ._checks import ArgLike, bev_size_tuple, camera_tensors, check_camera, check_finite

__all__ = [
    "bev_to_image",
    "bev_to_world",
    "image_to_bev",
    "image_to_world",
    "world_to_bev",
    "world_to_image",
]


def _prepare_points(points: Tensor, named: dict[str, ArgLike], plane_height: object = None):
    if not isinstance(points, Tensor):
        raise TypeError(f"points must be a tensor of shape (B, N, 2), got {type(points).__name__}")
    if points.dim() != 3 or points.shape[-1] != 2:
        raise ValueError(f"points must have shape (B, N, 2), got {tuple(points.shape)}")
    extra: dict[str, object] = {"points": points}
    if isinstance(plane_height, Tensor):
        extra["plane_height"] = plane_height
    tensors, batch = camera_tensors(named, extra)
    B, N = points.shape[0], points.shape[1]
    if batch not in (1, B):
        raise ValueError(f"points have batch size {B} but the camera arguments have {batch}")
    tensors = [t.expand(B) for t in tensors]
    cam = dict(zip(named.keys(), tensors, strict=True))
    check_camera(
        cam["height"], cam["pitch"], **{k: v for k, v in cam.items() if k not in ("height", "pitch")}
    )
    ph = None
    if plane_height is not None:
        dtype, device = tensors[0].dtype, tensors[0].device
        if isinstance(plane_height, Tensor):
            if not plane_height.is_floating_point():
                raise TypeError(
                    f"plane_height must be a floating-point tensor, got dtype {plane_height.dtype}"
                )
            if plane_height.dim() == 0:
                ph = plane_height.reshape(1, 1).expand(B, N)
            elif tuple(plane_height.shape) == (B, N):
                ph = plane_height
            else:
                raise ValueError(
                    f"plane_height must be a scalar or one height per point, shape (B, N) = {(B, N)}, "
                    f"got {tuple(plane_height.shape)}"
                )
        elif isinstance(plane_height, int | float) and not isinstance(plane_height, bool):
            ph = torch.full((B, N), float(plane_height), dtype=dtype, device=device)
        else:
            raise TypeError(
                f"plane_height must be a number or a (B, N) tensor, got {type(plane_height).__name__}"
            )
        check_finite(plane_height=ph)
    return points.to(tensors[0].dtype), cam, ph


def _apply(H: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
    """Apply ``(B, 3, 3)`` or per-point ``(B, N, 3, 3)`` homographies; return ``(points, w)``."""
    if H.dim() == 4:
        out = transform_points(H, points.unsqueeze(-2)).squeeze(-2)
        w = (H[..., 2, :2] * points).sum(-1) + H[..., 2, 2]
    else:
        out = transform_points(H, points)
        w = points @ H[:, 2, :2].unsqueeze(-1)
        w = w.squeeze(-1) + H[:, 2, 2:3]
    return out, w


def _cam_for(ph: Tensor, *ts: Tensor) -> list[Tensor]:
    # Broadcast (B,) camera values against per-point (B, N) plane heights.
    return [t.unsqueeze(-1).expand_as(ph) for t in ts]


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
    r"""Project world points ``(x, y)`` on the plane ``z = plane_height`` to image pixels (eq. iHW).

    Args:
        points: ``(B, N, 2)`` world ``(x, y)`` in metres.
        height, pitch, fu, fv, uc, vc: the camera (see :func:`sdca_geom.image_from_world`).
        plane_height: metres, scalar or ``(B, N)``.

    Returns:
        ``(uv, in_front)``: ``(B, N, 2)`` pixels and ``(B, N)`` bool, True where the point's depth is
        positive.
    """
    pts, c, ph = _prepare_points(
        points, {"height": height, "pitch": pitch, "fu": fu, "fv": fv, "uc": uc, "vc": vc}, plane_height
    )
    h, th, fu_, fv_, uc_, vc_ = _cam_for(ph, c["height"], c["pitch"], c["fu"], c["fv"], c["uc"], c["vc"])
    H = _h._iHW(h - ph, torch.cos(th), torch.sin(th), fu_, fv_, uc_, vc_)
    uv, w = _apply(H, pts)
    return uv, w > 0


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
    r"""Back-project image pixels onto the plane ``z = plane_height`` (inverse of eq. iHW).

    Args:
        points: ``(B, N, 2)`` image ``(u, v)`` pixels.
        plane_height: metres, scalar or ``(B, N)``; must differ from the camera height.

    Returns:
        ``(xy, in_front)``: ``(B, N, 2)`` world metres and ``(B, N)`` bool, True where the pixel's ray
        meets the plane in front of the camera (for the ground: pixels below the horizon).
    """
    pts, c, ph = _prepare_points(
        points, {"height": height, "pitch": pitch, "fu": fu, "fv": fv, "uc": uc, "vc": vc}, plane_height
    )
    h, th, fu_, fv_, uc_, vc_ = _cam_for(ph, c["height"], c["pitch"], c["fu"], c["fv"], c["uc"], c["vc"])
    _h._check_rel_height(h - ph)
    H = _h._WHI(h - ph, torch.cos(th), torch.sin(th), fu_, fv_, uc_, vc_)
    xy, w = _apply(H, pts)
    return xy, w > 0


def world_to_bev(
    points: Tensor, height: ArgLike, pitch: ArgLike, fv: ArgLike, vc: ArgLike, bev_size: tuple[int, int]
) -> Tensor:
    r"""Ground-plane world points ``(x, y)`` metres → BEV pixels ``(u^B, v^B)`` (inverse of eq. wTB).

    Returns:
        ``(B, N, 2)``.
    """
    pts, c, _ = _prepare_points(points, {"height": height, "pitch": pitch, "fv": fv, "vc": vc})
    th = c["pitch"]
    H = _h._BTW(c["height"], torch.cos(th), torch.sin(th), c["fv"], c["vc"], bev_size_tuple(bev_size))
    return transform_points(H, pts)


def bev_to_world(
    points: Tensor, height: ArgLike, pitch: ArgLike, fv: ArgLike, vc: ArgLike, bev_size: tuple[int, int]
) -> Tensor:
    r"""BEV pixels ``(u^B, v^B)`` → ground-plane world points ``(x, y)`` in metres (eq. wTB, BEVh).

    Returns:
        ``(B, N, 2)``.
    """
    pts, c, _ = _prepare_points(points, {"height": height, "pitch": pitch, "fv": fv, "vc": vc})
    th = c["pitch"]
    H = _h._WTB(c["height"], torch.cos(th), torch.sin(th), c["fv"], c["vc"], bev_size_tuple(bev_size))
    return transform_points(H, pts)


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
    r"""BEV pixels → image pixels of the point ``plane_height`` above their ground point (eq. iHB).

    Returns:
        ``(uv, in_front)``: ``(B, N, 2)`` and ``(B, N)`` bool.
    """
    pts, c, ph = _prepare_points(
        points, {"height": height, "pitch": pitch, "fu": fu, "fv": fv, "uc": uc, "vc": vc}, plane_height
    )
    h, th, fu_, fv_, uc_, vc_ = _cam_for(ph, c["height"], c["pitch"], c["fu"], c["fv"], c["uc"], c["vc"])
    H = _h._iHB(h, h - ph, torch.cos(th), torch.sin(th), fu_, fv_, uc_, vc_, bev_size_tuple(bev_size))
    uv, w = _apply(H, pts)
    return uv, w > 0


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
    pts, c, ph = _prepare_points(
        points, {"height": height, "pitch": pitch, "fu": fu, "fv": fv, "uc": uc, "vc": vc}, plane_height
    )
    h, th, fu_, fv_, uc_, vc_ = _cam_for(ph, c["height"], c["pitch"], c["fu"], c["fv"], c["uc"], c["vc"])
    _h._check_rel_height(h - ph)
    H = _h._BHI(h, h - ph, torch.cos(th), torch.sin(th), fu_, fv_, uc_, vc_, bev_size_tuple(bev_size))
    uvb, w = _apply(H, pts)
    return uvb, w > 0
