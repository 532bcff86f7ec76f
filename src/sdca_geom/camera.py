"""``GroundCamera``: a batch of pitched, zero-roll cameras above a ground plane.

A thin container over the functions of :mod:`sdca_geom.homography` and :mod:`sdca_geom.points`; the
functions stay primary, the container saves passing six arguments around.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from . import homography as _h
from . import points as _p
from ._checks import ArgLike, PlaneHeightLike, camera_args, check_number, check_size

__all__ = ["CITYUHK_FOV_DEG", "GroundCamera", "focal_from_fov"]

#: CityUHK-X field of view in degrees, (horizontal, vertical).
CITYUHK_FOV_DEG = (57.7, 44.6)


_FOV = "an angle in (0, 180) degrees"


def focal_from_fov(size: float, fov_deg: float) -> float:
    """Focal length in pixels of a map ``size`` pixels across that spans ``fov_deg`` degrees (pinhole).

    ``size / (2 tan(fov_deg / 2))``; ``size`` must be ``> 0`` and ``fov_deg`` in ``(0, 180)``.

    Example:
        >>> round(focal_from_fov(512, 90.0), 9)  # tan(45°) = 1: half the width
        256.0
    """
    size = check_number(size, "size", gt=0, what="a positive number of pixels")
    fov_deg = check_number(fov_deg, "fov_deg", gt=0, what=_FOV)
    if fov_deg >= 180:
        raise ValueError(f"fov_deg must be {_FOV}, got {fov_deg!r}")
    return size / (2.0 * math.tan(math.radians(fov_deg) / 2.0))


# eq=False: the generated __eq__ compares tensor fields with ``==`` and raises for a batch of more than
# one camera; __eq__ below compares them exactly and returns a bool.
@dataclass(frozen=True, eq=False)
class GroundCamera:
    """Cameras at height ``height`` (m) pitched ``pitch`` (rad) below the horizon, zero roll and yaw.

    All fields are tensors of shape ``(B,)`` in one dtype and on one device; intrinsics are in pixels of
    the map they refer to (see ``docs/geometry.md``).

    Equality is exact: two cameras are equal when they have the same batch size, dtype and device and
    bit-equal fields (``torch.equal``); the result is a Python bool. Cameras are not hashable (their
    fields are tensors, which may change in place).

    Example:
        >>> cam = GroundCamera.from_fov(height=[6.0, 10.0], pitch=[0.4, 0.7], image_size=(384, 512))
        >>> cam.batch_size
        2
        >>> cam.scaled(1 / 8).fu.shape
        torch.Size([2])
        >>> cam == GroundCamera.from_fov([6.0, 10.0], [0.4, 0.7], (384, 512)), cam == cam[0]
        (True, False)
    """

    height: Tensor
    pitch: Tensor
    fu: Tensor
    fv: Tensor
    uc: Tensor
    vc: Tensor

    @staticmethod
    def create(
        height: ArgLike | Sequence[float],
        pitch: ArgLike | Sequence[float],
        fu: ArgLike | Sequence[float],
        fv: ArgLike | Sequence[float],
        uc: ArgLike | Sequence[float],
        vc: ArgLike | Sequence[float],
    ) -> GroundCamera:
        """Build from numbers or tensors (broadcast to ``(B,)``, checked against the domain)."""
        named = {"height": height, "pitch": pitch, "fu": fu, "fv": fv, "uc": uc, "vc": vc}
        # Lists of numbers become tensors; their dtype is taken from a tensor argument if there is one.
        like = next((v for v in named.values() if isinstance(v, Tensor) and v.is_floating_point()), None)
        opts = {} if like is None else {"dtype": like.dtype, "device": like.device}
        named = {
            k: (torch.tensor([float(x) for x in v], **opts) if isinstance(v, list | tuple) else v)
            for k, v in named.items()
        }
        c, _ = camera_args(named)
        return GroundCamera(c["height"], c["pitch"], c["fu"], c["fv"], c["uc"], c["vc"])

    @staticmethod
    def from_fov(
        height: ArgLike | Sequence[float],
        pitch: ArgLike | Sequence[float],
        image_size: tuple[int, int],
        fov_deg: tuple[float, float] = CITYUHK_FOV_DEG,
    ) -> GroundCamera:
        """Cameras whose intrinsics follow from a field of view, principal point at ``(W/2, H/2)``.

        Args:
            height: metres. pitch: radians.
            image_size: ``(H, W)`` of the image the intrinsics refer to.
            fov_deg: ``(horizontal, vertical)`` field of view in degrees; CityUHK-X's 57.7° × 44.6° by
                default, i.e. ``fu = W / (2 tan(57.7°/2))``, ``fv = H / (2 tan(44.6°/2))``.
        """
        H, W = check_size(image_size, "image_size")
        if not isinstance(fov_deg, Sequence) or isinstance(fov_deg, str) or len(fov_deg) != 2:
            raise ValueError(f"fov_deg must be two angles (horizontal, vertical) in degrees, got {fov_deg!r}")
        try:
            fu, fv = focal_from_fov(W, fov_deg[0]), focal_from_fov(H, fov_deg[1])
        except (TypeError, ValueError) as err:
            raise type(err)(
                f"fov_deg must be two angles (horizontal, vertical) in (0, 180) degrees, got {fov_deg!r}"
            ) from None
        return GroundCamera.create(height, pitch, fu, fv, W / 2.0, H / 2.0)

    # -- container behaviour ---------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return int(self.height.shape[0])

    @property
    def dtype(self) -> torch.dtype:
        return self.height.dtype

    @property
    def device(self) -> torch.device:
        return self.height.device

    def _map(self, fn: Callable[[Tensor], Tensor]) -> GroundCamera:
        return GroundCamera(*(fn(t) for t in self.as_tuple()))

    def as_tuple(self) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
        return (self.height, self.pitch, self.fu, self.fv, self.uc, self.vc)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GroundCamera):
            return NotImplemented
        return all(
            a.shape == b.shape and a.dtype == b.dtype and a.device == b.device and torch.equal(a, b)
            for a, b in zip(self.as_tuple(), other.as_tuple(), strict=True)
        )

    __hash__ = None  # type: ignore[assignment]  # equal cameras need equal hashes; tensors give none

    def to(self, *args: object, **kwargs: object) -> GroundCamera:
        """``Tensor.to`` on every field."""
        return self._map(lambda t: t.to(*args, **kwargs))

    def detach(self) -> GroundCamera:
        return self._map(Tensor.detach)

    def __getitem__(self, index: int | slice | Tensor) -> GroundCamera:
        """Select cameras of the batch; an integer keeps a batch axis of 1 (``IndexError`` outside
        ``[-B, B)``, as for a list); slices and index tensors select as on the fields."""
        if isinstance(index, int) and not isinstance(index, bool):
            B = self.batch_size
            if not -B <= index < B:
                raise IndexError(f"camera index {index} is out of range for a batch of {B} cameras")
            index = index % B
            index = slice(index, index + 1)
        return self._map(lambda t: t[index])

    def __len__(self) -> int:
        return self.batch_size

    def scaled(self, factor: float) -> GroundCamera:
        """The same cameras for a map resized by ``factor`` (intrinsics scale with the map, paper §4.2).

        A stride-8 feature map of the image uses ``scaled(1 / 8)``. Pose (height, pitch) is unchanged.
        """
        try:
            factor = check_number(factor, "factor", gt=0, what="a positive finite number")
        except TypeError as err:  # one error type for every bad factor, as before
            raise ValueError(str(err)) from None
        return GroundCamera(
            self.height, self.pitch, self.fu * factor, self.fv * factor, self.uc * factor, self.vc * factor
        )

    def with_pose(self, height: Tensor, pitch: Tensor) -> GroundCamera:
        """The same intrinsics with another (e.g. predicted) pose."""
        return GroundCamera.create(height, pitch, self.fu, self.fv, self.uc, self.vc)

    # -- geometry (delegates to the functions) ---------------------------------------------------
    def image_from_world(self, plane_height: PlaneHeightLike = 0.0) -> Tensor:
        return _h.image_from_world(*self.as_tuple(), plane_height=plane_height)

    def world_from_image(self, plane_height: PlaneHeightLike = 0.0) -> Tensor:
        return _h.world_from_image(*self.as_tuple(), plane_height=plane_height)

    def bev_center(self) -> Tensor:
        return _h.bev_center(self.height, self.pitch)

    def bev_scale(self, bev_height: int) -> Tensor:
        return _h.bev_scale(self.height, self.pitch, self.fv, self.vc, bev_height)

    def world_from_bev(self, bev_size: tuple[int, int]) -> Tensor:
        return _h.world_from_bev(self.height, self.pitch, self.fv, self.vc, bev_size)

    def bev_from_world(self, bev_size: tuple[int, int]) -> Tensor:
        return _h.bev_from_world(self.height, self.pitch, self.fv, self.vc, bev_size)

    def image_from_bev(self, bev_size: tuple[int, int], plane_height: PlaneHeightLike = 0.0) -> Tensor:
        return _h.image_from_bev(*self.as_tuple(), bev_size=bev_size, plane_height=plane_height)

    def bev_from_image(self, bev_size: tuple[int, int], plane_height: PlaneHeightLike = 0.0) -> Tensor:
        return _h.bev_from_image(*self.as_tuple(), bev_size=bev_size, plane_height=plane_height)

    def image_from_bev_jacobian(
        self, bev_size: tuple[int, int], plane_height: PlaneHeightLike = 0.0
    ) -> tuple[Tensor, Tensor]:
        return _h.image_from_bev_jacobian(*self.as_tuple(), bev_size=bev_size, plane_height=plane_height)

    def world_to_image(self, points: Tensor, plane_height: float | Tensor = 0.0) -> tuple[Tensor, Tensor]:
        return _p.world_to_image(points, *self.as_tuple(), plane_height=plane_height)

    def image_to_world(self, points: Tensor, plane_height: float | Tensor = 0.0) -> tuple[Tensor, Tensor]:
        return _p.image_to_world(points, *self.as_tuple(), plane_height=plane_height)

    def world_to_bev(self, points: Tensor, bev_size: tuple[int, int]) -> Tensor:
        return _p.world_to_bev(points, self.height, self.pitch, self.fv, self.vc, bev_size)

    def bev_to_world(self, points: Tensor, bev_size: tuple[int, int]) -> Tensor:
        return _p.bev_to_world(points, self.height, self.pitch, self.fv, self.vc, bev_size)

    def bev_to_image(
        self, points: Tensor, bev_size: tuple[int, int], plane_height: float | Tensor = 0.0
    ) -> tuple[Tensor, Tensor]:
        return _p.bev_to_image(points, *self.as_tuple(), bev_size=bev_size, plane_height=plane_height)

    def image_to_bev(
        self, points: Tensor, bev_size: tuple[int, int], plane_height: float | Tensor = 0.0
    ) -> tuple[Tensor, Tensor]:
        return _p.image_to_bev(points, *self.as_tuple(), bev_size=bev_size, plane_height=plane_height)
