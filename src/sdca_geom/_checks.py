"""The one check layer of :mod:`sdca_geom` (modelled on Kornia's ``kornia/core/check.py``).

Every public function of the package validates its arguments here, once, at the boundary, and then calls
unchecked internals. There are two kinds of checks (the policy is ``docs/geometry.md``, "Validation"):

* **Structure** — types, shapes by dimension names (:func:`check_shape`, ``["B", "1", "H", "W"]``),
  dtypes, devices and Python-number arguments (:func:`check_number`, :func:`check_size`). They read Python
  attributes only: nothing waits on the device, and under :func:`torch.compile` they are evaluated once,
  while tracing. They always run, since without them a wrong shape fails far away or broadcasts silently.
* **Values** — finiteness, signs, ranges of tensor *contents* (:func:`check_value` and the helpers built
  on it). They never wait on an accelerator:

  ===============================  ===========================================================================
  where                            what a failing check does
  ===============================  ===========================================================================
  eager, tensor on the CPU         read on the host (nothing to wait for): ``ValueError`` naming the argument,
                                   what was expected and the offending values, during the call
  eager, tensor on CUDA (or MPS,   ``torch._assert_async`` with the sentence: the call returns at once; a
  torch >= 2.13)                   failing check raises ``RuntimeError`` at the next synchronisation (on CUDA
                                   a device-side assert, after which the CUDA context is unusable; run with
                                   ``SDCA_CHECKS=sync`` for the ``ValueError``); other devices: host read
  ``torch.compile``                ``torch._assert_async`` inside the graph (no graph break) on the CPU, CUDA
                                   and MPS (>= 2.13); the compiled CPU call raises ``RuntimeError`` with the
                                   sentence; on a device without the assert kernel nothing is checked
  ===============================  ===========================================================================

The switch (process-wide): the environment variable ``SDCA_CHECKS`` read at import — ``1``/``on`` (the
default), ``0``/``off`` (value checks skipped), ``sync`` (value checks read on the host on every device in
eager mode, for the full ``ValueError`` on CUDA while debugging) — and at run time :func:`set_checks` or the
context manager :func:`checks`. Only the value checks are switched; under ``torch.compile`` a change of mode
recompiles (Dynamo guards on it).

Camera arguments (the public contract):

* height, pitch, fu, fv, uc, vc are Python numbers, 0-d tensors or 1-d tensors of length ``B`` (or 1). They
  broadcast to a common ``(B,)``; with no batched argument ``B = 1``.
* The floating dtype and device of the result come from the tensor arguments; Python numbers adopt them.
  With no tensor argument the default dtype on the CPU is used. Integer or boolean tensors, two different
  floating dtypes, or two devices are rejected (a silent promotion usually hides a bug).
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from numbers import Real
from typing import Literal

import torch
from torch import Tensor

ArgLike = float | int | Tensor
#: A plane-height argument: a number, a sequence of numbers (a group) or a tensor.
PlaneHeightLike = float | int | Sequence[float] | Tensor
CheckMode = Literal["on", "off", "sync"]

#: Smallest pitch (radians) accepted by the checked functions: below it ``cot(pitch)`` and the BEV scale
#: grow past 1e3 * height and the geometry stops being meaningful (and float32 products can overflow).
PITCH_MIN = 1e-3
#: Largest pitch accepted: the nadir view, looking straight down (the homography stays finite there).
PITCH_MAX = math.pi / 2
# float32(pi/2) rounds up by 4.4e-8, so a float32 tensor holding math.pi/2 must still pass.
_PITCH_TOL = 1e-6

# --------------------------------------------------------------------------------------------------
# The switch.
# --------------------------------------------------------------------------------------------------

#: Environment variable read at import: ``1``/``on`` (default), ``0``/``off``, ``sync``.
CHECKS_ENV = "SDCA_CHECKS"
_MODES: dict[str, CheckMode] = {
    "1": "on",
    "on": "on",
    "true": "on",
    "yes": "on",
    "0": "off",
    "off": "off",
    "false": "off",
    "no": "off",
    "sync": "sync",
}


def _mode_from(value: object, name: str) -> CheckMode:
    if isinstance(value, bool):
        return "on" if value else "off"
    mode = _MODES.get(str(value).strip().lower()) if isinstance(value, str) else None
    if mode is None:
        raise ValueError(f"{name} must be one of 'on', 'off', 'sync' (or True/False), got {value!r}")
    return mode


def _mode_from_env() -> CheckMode:
    raw = os.environ.get(CHECKS_ENV)
    if raw is None or raw.strip() == "":
        return "on"
    try:
        return _mode_from(raw, CHECKS_ENV)
    except ValueError as err:
        warnings.warn(f"{err}; keeping the checks on", RuntimeWarning, stacklevel=2)
        return "on"


_MODE: CheckMode = _mode_from_env()


def checks_mode() -> CheckMode:
    """The current mode of the value checks: ``"on"``, ``"off"`` or ``"sync"``."""
    return _MODE


def set_checks(mode: CheckMode | bool) -> CheckMode:
    """Set the mode of the value checks process-wide (``True`` is ``"on"``, ``False`` ``"off"``).

    Returns:
        the previous mode, to restore it.
    """
    global _MODE
    previous, _MODE = _MODE, _mode_from(mode, "mode")
    return previous


@contextmanager
def checks(mode: CheckMode | bool) -> Iterator[None]:
    """Run a block with the value checks in ``mode`` (e.g. ``with checks(False):``), then restore them.

    Example:
        >>> import sdca_geom
        >>> with sdca_geom.checks(False):
        ...     sdca_geom.checks_mode()
        'off'
    """
    previous = set_checks(mode)
    try:
        yield
    finally:
        set_checks(previous)


# --------------------------------------------------------------------------------------------------
# Value checks: never wait on an accelerator.
# --------------------------------------------------------------------------------------------------


# aten::_assert_async has a CUDA kernel, and an MPS kernel from torch 2.13 on.
_MPS_ASYNC_ASSERT = torch.__version__ >= (2, 13)


def _has_async_assert(kind: str) -> bool:
    """Whether an accelerator of this kind checks ``torch._assert_async`` on the device."""
    return kind == "cuda" or (kind == "mps" and _MPS_ASYNC_ASSERT)


def _describe(values: Tensor, ok: Tensor) -> str:
    """The offending values in one short phrase (all values when there are few)."""
    v = values.detach()
    if v.numel() <= 8:
        return f"got {v.cpu().tolist()}"
    bad = v[~ok.broadcast_to(v.shape)]
    first = bad.reshape(-1)[0].item() if bad.numel() else None
    return f"got {bad.numel()} such values of {v.numel()}, the first {first}"


def check_value(
    ok: Tensor,
    message: str,
    got: Tensor | Callable[[], str] | None = None,
    error: type[Exception] = ValueError,
) -> None:
    """Require every element of the bool tensor ``ok``; ``message`` says which argument and what it must be.

    ``got`` (the checked values, same shape as ``ok``, or a function returning the phrase) is only used to
    build the eager CPU message, after a failure. See the module docstring for what each mode and device
    does; an empty ``ok`` passes.
    """
    if _MODE == "off":
        return
    kind = ok.device.type
    if torch.compiler.is_compiling():
        if kind == "cpu" or _has_async_assert(kind):  # elsewhere the graph cannot hold the assert
            torch._assert_async(ok.all(), message)
        return
    if kind == "meta":  # no values to check
        return
    if kind == "cpu" or _MODE == "sync" or not _has_async_assert(kind):
        if not bool(ok.all()):
            if got is None:
                raise error(message)
            tail = got() if callable(got) else _describe(got, ok)
            raise error(f"{message}, {tail}")
        return
    torch._assert_async(ok.all(), message)


def check_finite(**tensors: Tensor) -> None:
    """Each named tensor holds finite values only (``"{name} must be finite, got [...]"``)."""
    for name, t in tensors.items():
        check_value(torch.isfinite(t), f"{name} must be finite", t)


def check_positive(**tensors: Tensor) -> None:
    """Each named tensor is ``> 0`` everywhere (``"{name} must be > 0, got [...]"``)."""
    for name, t in tensors.items():
        check_value(t > 0, f"{name} must be > 0", t)


def check_nonnegative(what: str = "", **tensors: Tensor) -> None:
    """Each named tensor is ``>= 0`` everywhere; ``what`` explains why (appended to the message)."""
    for name, t in tensors.items():
        check_value(t >= 0, f"{name} must be non-negative{what}", lambda t=t: f"got a minimum of {t.min():g}")


def check_pitch(pitch: Tensor, name: str = "pitch") -> None:
    """``pitch`` lies in ``[PITCH_MIN, PITCH_MAX]`` radians."""
    ok = (pitch >= PITCH_MIN) & (pitch <= PITCH_MAX + _PITCH_TOL)
    check_value(
        ok, f"{name} must lie in [{PITCH_MIN:g}, pi/2] radians (below the horizon, positive downwards)", pitch
    )


def check_camera(height: Tensor, pitch: Tensor, **intrinsics: Tensor) -> None:
    """Domain checks shared by the public geometry functions: all finite, ``height > 0``, the pitch in
    ``[PITCH_MIN, PITCH_MAX]``, the focal lengths ``fu``, ``fv`` ``> 0``."""
    check_finite(height=height, pitch=pitch, **intrinsics)
    check_positive(height=height)
    check_pitch(pitch)
    focal = {k: v for k, v in intrinsics.items() if k in ("fu", "fv")}
    if focal:
        check_positive(**focal)


def check_result_finite(result: Tensor, arguments: str) -> None:
    """A computed matrix or map is finite: inputs too large for the dtype overflow it silently otherwise."""
    check_value(
        torch.isfinite(result),
        f"{arguments} give a non-finite result in {result.dtype}: their magnitudes overflow the dtype "
        "(use float64 or realistic values)",
    )


# --------------------------------------------------------------------------------------------------
# Structure checks: Python attributes only.
# --------------------------------------------------------------------------------------------------


def shape_spec(shape: Sequence[str]) -> str:
    """``["B", "N", "2"]`` → ``"(B, N, 2)"``."""
    return "(" + ", ".join(shape) + ")"


def check_shape(
    x: Tensor, name: str, shape: Sequence[str], sizes: dict[str, int] | None = None
) -> dict[str, int]:
    """Match ``x.shape`` against a pattern of dimension names and fixed sizes, e.g. ``["B", "1", "H", "W"]``.

    A digit entry must equal its dimension; a named entry takes the size of its dimension and must agree
    with an earlier entry of the same name in this pattern or in ``sizes`` (names bound by earlier checks,
    e.g. the batch size of another argument); a trailing ``"..."`` matches any number of dimensions.

    Returns:
        ``sizes`` updated with the names bound here (a new dict).

    Raises:
        ValueError: ``"{name} must have shape (B, N, 2), got (3, 2)"``, with the bound sizes spelled out
        (``"(B, N) = (2, 3)"``) where a name disagrees.
    """
    bound = dict(sizes or {})
    dims = list(shape)
    rest = bool(dims) and dims[-1] == "..."
    if rest:
        dims = dims[:-1]
    got = tuple(x.shape)
    spec = shape_spec(shape)
    if (len(got) < len(dims)) if rest else (len(got) != len(dims)):
        raise ValueError(f"{name} must have shape {spec}, got {got}")
    new = dict(bound)
    for dim, size in zip(dims, got, strict=False):
        if dim.isdigit():
            if size != int(dim):
                raise ValueError(f"{name} must have shape {spec}, got {got}")
        elif dim in new and new[dim] != size:
            want = shape_spec([str(new.get(d, d)) for d in dims] + (["..."] if rest else []))
            raise ValueError(f"{name} must have shape {spec} = {want}, got {got}")
        else:
            new[dim] = size
    return new


def check_tensor(
    x: object,
    name: str,
    shape: Sequence[str] | None = None,
    *,
    dtype: Literal["floating", "bool"] | torch.dtype | None = None,
    sizes: dict[str, int] | None = None,
) -> dict[str, int]:
    """``x`` is a tensor (``TypeError``), of ``shape`` (:func:`check_shape`, ``ValueError``) and ``dtype``
    (``"floating"``, ``"bool"`` or a dtype; ``TypeError``).

    Returns:
        the dimension sizes bound by ``shape`` (see :func:`check_shape`).
    """
    if not isinstance(x, Tensor):
        what = f" of shape {shape_spec(shape)}" if shape is not None else ""
        kind = "a bool tensor" if dtype == "bool" else "a tensor"
        raise TypeError(f"{name} must be {kind}{what}, got {type(x).__name__}")
    if dtype == "floating":
        if not x.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    elif dtype == "bool":
        if x.dtype != torch.bool:
            raise TypeError(f"{name} must be a bool tensor, got dtype {x.dtype}")
    elif dtype is not None and x.dtype != dtype:
        raise TypeError(f"{name} must have dtype {dtype}, got {x.dtype}")
    return check_shape(x, name, shape, sizes) if shape is not None else dict(sizes or {})


def check_same(**tensors: Tensor) -> None:
    """The named tensors share one dtype (``TypeError``) and one device (``ValueError``)."""
    items = list(tensors.items())
    (n0, t0), rest = items[0], items[1:]
    for name, t in rest:
        if t.dtype != t0.dtype:
            raise TypeError(f"{name} has dtype {t.dtype} but {n0} has {t0.dtype}: pass both in one dtype")
        if t.device != t0.device:
            raise ValueError(f"{name} is on {t.device} but {n0} is on {t0.device}: pass both on one device")


def check_number(
    value: object,
    name: str,
    *,
    integer: bool = False,
    gt: float | None = None,
    ge: float | None = None,
    odd: bool = False,
    finite: bool = True,
    what: str | None = None,
) -> float:
    """A Python number argument (not a bool, not a tensor): finite (unless ``finite=False``, which still
    refuses NaN), optionally an integer, ``> gt``, ``>= ge``, odd.

    ``what`` is the expectation in words (default: built from the constraints); the message is
    ``"{name} must be {what}, got {value!r}"`` — ``TypeError`` for a wrong type, ``ValueError`` for a wrong
    value.

    Returns:
        the value as ``float`` (``int`` when ``integer``).
    """
    if what is None:
        parts = ["an odd integer" if odd else "an integer" if integer else "a finite number"]
        if gt is not None:
            parts.append(f"> {gt:g}")
        if ge is not None:
            parts.append(f">= {ge:g}")
        what = " ".join(parts)
    kinds = (int,) if integer else (Real,)
    if isinstance(value, bool) or not isinstance(value, kinds) or isinstance(value, Tensor):
        raise TypeError(f"{name} must be {what}, got {value!r}")
    ok = math.isfinite(value) if finite else not math.isnan(value)
    ok = ok and (gt is None or value > gt) and (ge is None or value >= ge) and (not odd or value % 2 == 1)
    if not ok:
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return int(value) if integer else float(value)


def check_size(size: object, name: str = "bev_size") -> tuple[int, int]:
    """``(H, W)``: two positive Python integers (or integer tensors of one element each)."""
    if isinstance(size, Tensor):
        size = size.tolist()
    if (
        not isinstance(size, Sequence)
        or isinstance(size, str)
        or len(size) != 2
        or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)
    ):
        hw = "(H_B, W_B)" if name == "bev_size" else "(H, W)"
        raise ValueError(f"{name} must be two positive integers {hw}, got {size!r}")
    return int(size[0]), int(size[1])


#: The name used by :mod:`sdca_geom.warp` (kept).
bev_size_tuple = check_size


# --------------------------------------------------------------------------------------------------
# Camera arguments.
# --------------------------------------------------------------------------------------------------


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
    """Convert camera arguments to tensors of a common shape ``(B,)`` (structure checks only).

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


def camera_args(
    named: dict[str, ArgLike],
    extra: dict[str, object] | None = None,
    batch: int | None = None,
    batch_of: str = "points",
) -> tuple[dict[str, Tensor], int]:
    """:func:`camera_tensors` followed by :func:`check_camera`: the checked ``(B,)`` camera tensors by name.

    With ``batch`` (the batch size of the tensor argument ``batch_of``) a camera batch of 1 broadcasts to
    it and any other size raises ``"points have batch size 2 but the camera arguments have 3"``. ``vc``
    must be ``> 0`` wherever it is given: the image is ``2 vc`` rows high, which fixes the BEV scale
    (``docs/geometry.md``), and the warp requires the same.
    """
    tensors, b = camera_tensors(named, extra)
    if batch is not None:
        if b not in (1, batch):
            raise ValueError(f"{batch_of} have batch size {batch} but the camera arguments have {b}")
        tensors = [t.expand(batch) for t in tensors]
        b = batch
    cam = dict(zip(named.keys(), tensors, strict=True))
    rest = {k: v for k, v in cam.items() if k not in ("height", "pitch")}
    check_camera(cam["height"], cam["pitch"], **rest)
    if "vc" in cam:
        check_value(
            cam["vc"] > 0,
            "vc must be > 0 (the principal point row; the image is 2 vc rows high, the BEV scale needs it)",
            cam["vc"],
        )
    return cam, b


def plane_heights_tensor(
    plane_height: PlaneHeightLike,
    batch: int,
    dtype: torch.dtype,
    device: torch.device,
    name: str = "plane_height",
) -> tuple[Tensor, bool]:
    """Normalise a plane-height argument (structure checks only; see :func:`check_finite`).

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
