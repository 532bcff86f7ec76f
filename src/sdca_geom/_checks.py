"""Input checks used at the public boundary of :mod:`sdca_geom`.

Every public function validates its arguments once, here, and then calls unchecked internals. The
rules (the public contract, see ``docs/geometry.md``):

* Camera arguments (height, pitch, fu, fv, uc, vc) are Python numbers, 0-d tensors or 1-d tensors of
  length ``B`` (or 1). They broadcast to a common ``(B,)``; with no batched argument ``B = 1``.
* The floating dtype and device of the result come from the tensor arguments; Python numbers adopt
  them. With no tensor argument the default dtype on the CPU is used. Integer or boolean tensors, two
  different floating dtypes, or two devices are rejected (a silent promotion usually hides a bug).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Real

import torch
from torch import Tensor

ArgLike = float | int | Tensor

#: Smallest pitch (radians) accepted by the checked functions: below it ``cot(pitch)`` and the BEV scale
#: grow past 1e3 * height and the geometry stops being meaningful (and float32 products can overflow).
PITCH_MIN = 1e-3
#: Largest pitch accepted: the nadir view, looking straight down (the homography stays finite there).
PITCH_MAX = math.pi / 2
# float32(pi/2) rounds up by 4.4e-8, so a float32 tensor holding math.pi/2 must still pass.
_PITCH_TOL = 1e-6


def resolve_dtype_device(named: dict[str, object]) -> tuple[torch.dtype, torch.device]:
    """Return the common floating dtype and device of the tensor arguments in ``named``."""
    dtype: torch.dtype | None = None
    device: torch.device | None = None
    first_dtype = first_device = ""
    for name, value in named.items():
        if value is None or not isinstance(value, Tensor):
            continue
        if not value.is_floating_point():
            raise TypeError(
                f"{name} must be a floating-point tensor or a Python number, got dtype {value.dtype}"
            )
        if dtype is None:
            dtype, first_dtype = value.dtype, name
        elif value.dtype != dtype:
            raise TypeError(
                f"{name} has dtype {value.dtype} but {first_dtype} has {dtype}: pass all tensors in one dtype"
            )
        if device is None:
            device, first_device = value.device, name
        elif value.device != device:
            raise ValueError(
                f"{name} is on {value.device} but {first_device} is on {device}: "
                "pass all tensors on one device"
            )
    if dtype is None:
        dtype = torch.get_default_dtype()
    if device is None:
        device = torch.device("cpu")
    return dtype, device


def camera_tensors(
    named: dict[str, ArgLike], extra: dict[str, object] | None = None
) -> tuple[list[Tensor], int]:
    """Convert camera arguments to tensors of a common shape ``(B,)``.

    Args:
        named: ordered mapping ``name -> value`` of the camera arguments.
        extra: further tensor arguments (e.g. plane heights) that take part in the dtype/device
            resolution but are not broadcast here.

    Returns:
        the tensors in the order of ``named`` and the batch size ``B``.
    """
    allv = dict(named)
    if extra:
        allv.update(extra)
    dtype, device = resolve_dtype_device(allv)
    batch = 1
    batch_from = ""
    for name, value in named.items():
        if isinstance(value, Tensor):
            if value.dim() > 1:
                raise ValueError(
                    f"{name} must be a scalar or a tensor of shape (B,), got shape {tuple(value.shape)}"
                )
            if value.dim() == 1 and value.shape[0] != 1:
                if batch != 1 and value.shape[0] != batch:
                    raise ValueError(
                        f"{name} has batch size {value.shape[0]} but {batch_from} has {batch}: "
                        "camera arguments must have shape (B,) with one B, or be scalars"
                    )
                batch, batch_from = value.shape[0], name
        elif not isinstance(value, Real) or isinstance(value, bool):
            raise TypeError(f"{name} must be a Python number or a tensor, got {type(value).__name__}")
    out = []
    for value in named.values():
        t = torch.as_tensor(value, dtype=dtype, device=device)
        out.append(t.reshape(-1).expand(batch) if t.numel() == 1 else t)
    return out, batch


def _stacked(tensors: dict[str, Tensor]) -> Tensor | None:
    """The tensors stacked into one when they share a shape, dtype and device (one check, one sync)."""
    ts = list(tensors.values())
    first = ts[0] if ts else None
    if len(ts) < 2 or any(
        (t.shape, t.dtype, t.device) != (first.shape, first.dtype, first.device) for t in ts
    ):
        return None
    return torch.stack([t.detach() for t in ts])


def check_finite(**tensors: Tensor) -> None:
    both = _stacked(tensors)
    if both is not None and bool(torch.isfinite(both).all()):
        return
    for name, t in tensors.items():
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite, got {t.detach().cpu().tolist()}")


def check_positive(**tensors: Tensor) -> None:
    both = _stacked(tensors)
    if both is not None and bool((both > 0).all()):
        return
    for name, t in tensors.items():
        if not bool((t > 0).all()):
            raise ValueError(f"{name} must be > 0, got {t.detach().cpu().tolist()}")


def check_pitch(pitch: Tensor, name: str = "pitch") -> None:
    ok = (pitch >= PITCH_MIN) & (pitch <= PITCH_MAX + _PITCH_TOL)
    if not bool(ok.all()):
        raise ValueError(
            f"{name} must lie in [{PITCH_MIN:g}, pi/2] radians (below the horizon, positive downwards), "
            f"got {pitch.detach().cpu().tolist()}"
        )


def check_camera(height: Tensor, pitch: Tensor, **intrinsics: Tensor) -> None:
    """Domain checks shared by the public geometry functions (one host sync per call)."""
    check_finite(height=height, pitch=pitch, **intrinsics)
    check_positive(height=height)
    check_pitch(pitch)
    focal = {k: v for k, v in intrinsics.items() if k in ("fu", "fv")}
    if focal:
        check_positive(**focal)


def bev_size_tuple(bev_size: object, name: str = "bev_size") -> tuple[int, int]:
    """Validate ``(H_B, W_B)``: two positive Python integers (or integer tensors of one element)."""
    if isinstance(bev_size, Tensor):
        bev_size = bev_size.tolist()
    if (
        not isinstance(bev_size, Sequence)
        or isinstance(bev_size, str)
        or len(bev_size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in bev_size)
    ):
        raise ValueError(f"{name} must be two positive integers (H_B, W_B), got {bev_size!r}")
    return int(bev_size[0]), int(bev_size[1])


def plane_heights_tensor(
    plane_height: object, batch: int, dtype: torch.dtype, device: torch.device, name: str = "plane_height"
) -> tuple[Tensor, bool]:
    """Normalise a plane-height argument.

    Returns:
        ``(heights, grouped)``: ``heights`` of shape ``(B, 1)`` when ``grouped`` is False (a scalar was
        given), else ``(B, M)``. A 1-d sequence or tensor of ``M`` heights is a group shared by the batch,
        even when ``M == B``; a ``(B, M)`` tensor gives each image its own group.
    """
    if isinstance(plane_height, Tensor):
        if not plane_height.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {plane_height.dtype}")
        t = plane_height.to(device=device, dtype=dtype)
    elif isinstance(plane_height, Real) and not isinstance(plane_height, bool):
        t = torch.tensor(float(plane_height), dtype=dtype, device=device)
    elif isinstance(plane_height, Sequence) and not isinstance(plane_height, str):
        if not all(isinstance(v, Real) and not isinstance(v, bool) for v in plane_height):
            raise TypeError(
                f"{name} must be a number, a sequence of numbers or a tensor, got {plane_height!r}"
            )
        t = torch.tensor([float(v) for v in plane_height], dtype=dtype, device=device)
    else:
        raise TypeError(
            f"{name} must be a number, a sequence of numbers or a tensor, got {type(plane_height)}"
        )
    if t.dim() == 0:
        return t.reshape(1, 1).expand(batch, 1), False
    if t.dim() == 1:
        if t.shape[0] == 0:
            raise ValueError(f"{name} must hold at least one plane height, got an empty group")
        return t.unsqueeze(0).expand(batch, -1), True
    if t.dim() == 2:
        if t.shape[0] not in (1, batch) or t.shape[1] == 0:
            raise ValueError(
                f"{name} of shape (B, M) must have B = {batch} (the camera batch) and M >= 1, "
                f"got shape {tuple(t.shape)}"
            )
        return t.expand(batch, -1), True
    raise ValueError(f"{name} must be a scalar, (M,) or (B, M), got shape {tuple(t.shape)}")
