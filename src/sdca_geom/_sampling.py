r"""The sampling core of the BEV warp (unchecked): coordinates -> 4 bilinear taps -> one gather.

Every output value is a weighted sum of 4 rows of a ``(B·H·W, C)`` table of pixel rows,
:func:`torch.nn.functional.embedding_bag` with per-tap bilinear weights, which reads each tap's ``C``
contiguous values and writes every output value once. NCHW features reach the table through a tiled
transpose (:func:`_transpose_rows`); channels-last features are the table. The coordinates and taps
are one autograd node with a closed-form backward (:class:`_ProjectedTaps`). The gradients are exact:
for the table a gather over the taps sorted by table row (:class:`_GatherGrad`), for the tap weights
(and through them the coordinates and the pose) the taps' dot products with the output gradient
(:func:`_tap_dots`). Callers (:mod:`sdca_geom.warp`) check their inputs first. :func:`_gather_into`
writes the same gather into a caller's tensor (``out=``), a few MiB at a time. Design:
``docs/warp.md``; measurements: ``benchmarks/README.md``.
"""

from __future__ import annotations

import ctypes
import functools
import math
import sys
import threading
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

#: Half-precision dtypes: gathered in their dtype, with float32/float64 geometry.
_REDUCED = (torch.float16, torch.bfloat16)

#: Tables of at most this many pixel rows are indexed with int32 (half the index memory), larger ones
#: with int64.
_INT32_ROWS = 2**31 - 1
#: Tables of at most this many rows have their taps sorted as int16 keys (:func:`_scatter_plan`).
_INT16_ROWS = 2**15 - 1


#: At most this many index ranges are kept (:func:`_steps`).
_KEPT_STEPS = 16
_steps_kept: dict[tuple, Tensor] = {}


def _steps(end: int, step: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``torch.arange(0, end, step)``, kept (the newest :data:`_KEPT_STEPS` of them) for reuse.

    The CSR row pointers, bag offsets and batch bases of the gather, and the BEV grid's column and row
    indices, are ranges of the problem's size: made fresh, they were ~10 % of a small warp's
    forward+backward (B 1, C 64). Callers never write into them. Made outside inference mode, so that
    autograd may save them; under :func:`torch.compile` in the graph.
    """
    if torch.compiler.is_compiling():
        return torch.arange(0, end, step, dtype=dtype, device=device)
    key = (end, step, dtype, device)
    t = _steps_kept.pop(key, None)
    if t is None:
        with torch.inference_mode(False):
            t = torch.arange(0, end, step, dtype=dtype, device=device)
        while len(_steps_kept) >= _KEPT_STEPS:
            _steps_kept.pop(next(iter(_steps_kept)), None)
    _steps_kept[key] = t  # the most recently used last
    return t


class Projection(NamedTuple):
    """A projected destination grid: homogeneous source coordinates and the gradients' dtype.

    ``X``: ``(B, M, H_d, W_d)``; ``Y`` and ``w``: the same, or row-shaped ``(B, M, H_d, 1)`` in the
    separable case; in the geometry dtype. ``grad_dtype``: the dtype of the camera or homography the
    gradients come back in (it fixes the depth floor).
    """

    X: Tensor
    Y: Tensor
    w: Tensor
    grad_dtype: torch.dtype


class Taps(NamedTuple):
    """The 4 bilinear taps of every destination pixel: ``idx (N, 4)`` table rows, ``wts (N, 4)`` weights."""

    idx: Tensor
    wts: Tensor


class Scatter(NamedTuple):
    """The table gradient's bags (:func:`_scatter_plan`): taps sorted by table row.

    ``order``: tap positions (into the flattened taps) in the sorted order; ``bags``: the output row of
    each; ``offsets``: where each table row's bag starts.
    """

    order: Tensor
    bags: Tensor
    offsets: Tensor


def _depth_floor(dtype: torch.dtype) -> float:
    """Depths in ``(0, floor]`` count as "not in front" (``finfo(dtype).tiny ** 0.25``).

    ``dtype`` is the caller's (camera/homography) dtype, in which the gradients come back. The
    coordinate derivatives grow like ``W / depth``; the floor keeps them, and the quotient rule's
    ``X / (w * w)`` of masked-out pixels, many orders below overflow (3e-10 m for float32).
    """
    if dtype in _REDUCED:
        dtype = torch.float32
    return torch.finfo(dtype).tiny ** 0.25


def _project(
    homography: Tensor, dsize: tuple[int, int], separable: bool | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Apply ``(..., 3, 3)`` destination->source homographies to the pixel grid of ``dsize``.

    Returns the homogeneous ``(X, Y, w)``: ``X`` is ``(..., H_d, W_d)``; ``Y`` and ``w`` are
    ``(..., H_d, 1)`` when the first column is ``(·, 0, 0)`` for every matrix (the separable case of
    ``_I H_B`` and ``_B H_I``: the source row and the depth depend on the destination row only), else
    ``(..., H_d, W_d)``. Row-shaped tensors make every row quantity below ``W_d`` times cheaper.
    ``separable``: whether that holds, if the caller knows it by construction (no host read; what
    :func:`torch.compile` needs); ``None`` looks at the matrices.
    """
    Hd, Wd = dsize
    ub = torch.arange(Wd, dtype=homography.dtype, device=homography.device)
    vb = torch.arange(Hd, dtype=homography.dtype, device=homography.device).unsqueeze(-1)
    h = homography[..., None, None, :, :]
    X = h[..., 0, 0] * ub + (h[..., 0, 1] * vb + h[..., 0, 2])
    Y = h[..., 1, 1] * vb + h[..., 1, 2]
    w = h[..., 2, 1] * vb + h[..., 2, 2]
    if separable is None:
        separable = bool((homography[..., 1:, 0] == 0).all())
    if not separable:
        Y = Y + h[..., 1, 0] * ub
        w = w + h[..., 2, 0] * ub
    return X, Y, w


def _taps(coord: Tensor, size: int, dtype: torch.dtype, index_dtype: torch.dtype):
    """The two linear-interpolation taps along one axis: ``(j0, j1), (w0, w1), (m0, m1)``, shaped like coord.

    ``coord`` lies in ``[-1, size]`` (clamped: beyond it every tap is outside anyway). Taps outside
    ``[0, size)`` get weight 0 (and zero derivative) and a clamped, valid index: grid_sample's zero
    padding without a padded copy. ``m``: 1 where the tap is inside (the weights' derivatives in the
    fractional coordinate are ``-m0`` and ``m1``). Weights and masks come in ``dtype``, indices in
    ``index_dtype``; the weights are differentiable in ``coord`` (``floor`` has zero derivative).
    """
    c0 = torch.floor(coord.detach())
    frac = (coord - c0).to(dtype)
    i0 = c0.to(index_dtype)  # in [-1, size]
    i1 = i0 + 1
    j0, j1 = i0.clamp(0, size - 1), i1.clamp(0, size - 1)
    m0, m1 = (i0 == j0).to(dtype), (i1 == j1).to(dtype)
    return (j0, j1), ((1 - frac) * m0, frac * m1), (m0, m1)


#: Bytes in the blocks of the tiled transpose: one cache line.
_TILE_BYTES = 64
#: The tiled transpose goes through a reused buffer of about this many bytes, a few images at a time.
_CHUNK_BYTES = 1 << 22
#: Tables of at most this many bytes fit in cache: one permuted copy is faster there (B 1, C 64, 48×64,
#: 1 thread: 0.33 vs 0.64 ms; 1.5 MiB: 0.82 vs 1.23 ms; 3 MiB: 2.8 vs 2.4 ms; 6 MiB: 9.4 vs 5.3 ms).
_TILED_MIN_BYTES = 1 << 21


def _transpose_rows(x: Tensor, B: int, R: int, K: int, out: Tensor | None = None) -> Tensor:
    """``(B, R, K)`` from a contiguous ``(B, K, R)`` buffer ``x``: a tiled transpose in two copies.

    A one-copy transpose reads (or writes) one element per cache line: ATen's 2-D transposed copy is
    scalar and single-threaded, the generic permuted copy no better. With blocks of ``k`` elements (64
    bytes), the first copy transposes ``k``-row strips (``(K/k, k, R) -> (K/k, R, k)``: ``k`` source
    rows streamed side by side, the destination written in full lines) and the second moves whole
    blocks (``(K/k, R, k) -> (R, K/k, k)``), so each copy reads and writes full cache lines, and ATen
    shares both between torch's threads. The strips go through one reused buffer of a few MiB, a chunk
    of images at a time, which stays in cache and keeps the workspace O(1) (with glibc's default malloc
    an input-sized temporary would be a fresh mmap, faulted in on every call). When ``k`` divides only
    ``R`` the blocks are taken along ``R`` (the same two copies in the other order); when it divides
    neither, or the whole fits in cache (:data:`_TILED_MIN_BYTES`), one permuted copy. ``out``: a
    contiguous ``(B, R, K)`` tensor to write into (else a new one).
    """
    src = x.detach()  # never recorded by autograd: _PixelRows is the op
    if out is None:
        out = torch.empty(B, R, K, dtype=src.dtype, device=src.device)
    k = max(1, _TILE_BYTES // src.element_size())
    if B * R * K * src.element_size() <= _TILED_MIN_BYTES:
        return out.copy_(src.view(B, K, R).transpose(1, 2))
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


#: Tables of NCHW input of at least this many bytes are written into a kept workspace (:func:`_workspace`).
_WORKSPACE_MIN_BYTES = 1 << 20
_workspaces = threading.local()


def _workspace(shape: tuple[int, ...], like: Tensor) -> Tensor | None:
    """A kept CPU tensor of ``shape`` for the pixel-row table, reused while nothing else holds it.

    With glibc's default ``malloc`` every allocation above its ``mmap`` threshold (at most 32 MiB) is a
    fresh mapping whose pages fault in on first touch: 50 MiB of table, ~12 800 page faults per call at
    the BEV-Net workload. Each thread keeps its last table tensor and hands it out again when no other
    tensor shares its storage (e.g. autograd has saved the table of a graph not yet run backward, or a
    caller still holds a previous result): then a new tensor is made and kept instead. One table per
    thread is kept, of the shape, dtype and device last used. ``None`` (a fresh table) under
    :func:`torch.compile` and for tables under :data:`_WORKSPACE_MIN_BYTES` (those come from the heap).
    """
    if torch.compiler.is_compiling() or like.device.type != "cpu":
        return None
    if math.prod(shape) * like.element_size() < _WORKSPACE_MIN_BYTES:
        return None
    kept = getattr(_workspaces, "table", None)
    if kept is not None and tuple(kept.shape) == shape and kept.dtype == like.dtype and _unshared(kept):
        return kept
    # An ordinary tensor even when first made in inference mode: later calls write into it outside it.
    with torch.inference_mode(False):
        kept = _workspaces.table = torch.empty(shape, dtype=like.dtype, device=like.device)
    return kept


def _release_workspaces() -> None:
    """Drop this thread's kept table (:func:`_workspace`) and kept outputs (:func:`_kept_output`)."""
    _workspaces.table = None
    _workspaces.outputs = {}


#: At most this many outputs (of different shapes) are kept per thread for reuse (:func:`_kept_output`).
_KEPT_OUTPUTS = 4


def _unshared(t: Tensor) -> bool:
    """Whether no tensor but ``t`` holds its storage (its use count is 2 here: ``t`` and the temporary
    storage object)."""
    return torch._C._storage_Use_Count(t.untyped_storage()._cdata) <= 2


def _kept_output(n: int, c: int, like: Tensor) -> Tensor | None:
    """A kept ``(n, c)`` output of ``like``'s dtype and device that nothing else holds any more, or None.

    Only outputs that were fresh mappings are kept (:func:`_forward_sum`): with glibc's default
    ``malloc`` every output of at least :data:`_HUGE_MIN_BYTES` is a fresh ``mmap`` whose pages fault in
    on first touch, and on a virtual machine that hands freed memory back to its host (free page
    reporting) even huge pages fault in slowly when the calls are a second or more apart
    (``benchmarks/bench_warp_spaced.py``). A kept tensor is handed out again only when no tensor
    shares its storage (the caller dropped the previous result, autograd saved nothing of it): a result
    still in use is never overwritten. Under the ``sdca`` commands' retained heap an output is a fresh
    mapping only while the heap grows (the first calls); the one kept then is reused like any other.
    """
    kept = getattr(_workspaces, "outputs", None)
    if not kept:
        return None
    key = (n, c, like.dtype, like.device)
    t = kept.get(key)
    if t is None or not _unshared(t):
        return None
    kept[key] = kept.pop(key)  # the most recently used last
    return t.view(t.shape)  # a view: the caller's tensor is not the kept one, so its use is counted


def _keep_output(t: Tensor) -> None:
    """Keep ``t`` for :func:`_kept_output` (the newest of its shape; at most :data:`_KEPT_OUTPUTS`).

    Callers hand out views of ``t``, never ``t`` itself: the use count of its storage then tells
    whether anything still holds a result.
    """
    kept = getattr(_workspaces, "outputs", None)
    if kept is None:
        kept = _workspaces.outputs = {}
    key = (*t.shape, t.dtype, t.device)
    kept.pop(key, None)
    kept[key] = t
    while len(kept) > _KEPT_OUTPUTS:
        kept.pop(next(iter(kept)))


class _PixelRows(torch.autograd.Function):
    """Contiguous NCHW ``(B, C, H, W)`` -> ``(B·H·W, C)`` pixel rows; the backward is :class:`_Planes`.

    The rows are written into a kept workspace (:func:`_workspace`) where one is free.
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        B, C, H, W = x.shape
        ctx.shape = (B, C, H, W)
        ws = _workspace((B, H * W, C), x)
        return _transpose_rows(x.contiguous(), B, H * W, C, ws).view(B * H * W, C)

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
    would send embedding_bag down a much slower path, so other layouts are copied.
    """
    B, C, H, W = features.shape
    rows = features.permute(0, 2, 3, 1)
    if rows.is_contiguous():
        return rows.reshape(B * H * W, C)
    if features.is_contiguous() and features.device.type == "cpu":
        return _PixelRows.apply(features)
    return rows.reshape(B * H * W, C).contiguous()


def _bag_offsets(rows: Tensor, n: int, dtype: torch.dtype | None = None) -> Tensor:
    """Start of each of the ``n`` bags in the sorted row indices ``rows`` (empty bags included).

    A binary search (``searchsorted``) of the sorted rows: deterministic on every device (on CUDA
    ``bincount`` raises under ``torch.use_deterministic_algorithms(True)``), of a size that does not
    depend on the data (what :func:`torch.compile` needs), and on the CPU faster than counting with
    ``bincount`` + ``cumsum`` (B 1: 0.18 vs 0.33 ms; the BEV-Net workload: 1.6 vs 2.5 ms).
    ``dtype``: the offsets' (default ``rows``'s).
    """
    dtype = rows.dtype if dtype is None else dtype
    starts = _steps(n, 1, rows.dtype, rows.device)
    return torch.searchsorted(rows, starts, out_int32=dtype == torch.int32).to(dtype)


def _scatter_plan(idx: Tensor, rows: int) -> Scatter:
    """The table gradient's bags for the taps ``idx (N, k)`` into a table of ``rows`` rows.

    Returns ``(order, bags, offsets)``: the tap positions sorted (stably) by table row, the output row of
    each, and where each table row's bag starts. They depend on the taps only, so fixed taps
    (:class:`sdca_geom.BEVWarpPlan`) keep them.
    """
    flat = idx.reshape(-1)
    if rows <= _INT16_ROWS and flat.device.type == "cpu" and not torch.compiler.is_compiling():
        # The radix sort's passes and memory halve with 16-bit keys (110 592 taps: 0.9 vs 1.6 ms).
        keys, order = torch.sort(flat.to(torch.int16), stable=True)  # stable: a fixed order per row
    else:
        keys, order = torch.sort(flat, stable=True)
    k = idx.shape[1]
    if k & (k - 1) == 0:  # a shift: integer division is ~5× slower (B 1: 0.05 vs 0.26 ms)
        bags = order.to(flat.dtype, copy=True).bitwise_right_shift_(k.bit_length() - 1)
    else:
        bags = torch.div(order, k, rounding_mode="floor").to(flat.dtype)
    return Scatter(order, bags, _bag_offsets(keys, rows, dtype=flat.dtype))


class _GatherGrad(torch.autograd.Function):
    """Identity on the gathered rows; its backward gives the gradients of the table and the tap weights.

    The forward gather runs on detached inputs: ``embedding_bag`` with per-sample weights that require
    grad takes a path that also records what its own backward needs, 3× slower than its forward-only
    kernel at B = 1, C = 64 (the same at the BEV-Net workload). The backward computes:

    * the table's gradient (the gather's scatter) as a gather too: ``embedding_bag``'s own table
      gradient sorts the taps and then adds one scaled output-gradient row per tap (an ``axpy`` of
      ``C`` values each); sorted by table row, the taps of each row form a bag of output-gradient rows
      with the taps' weights, so the forward kernel computes the same sum (``docs/warp.md``).
    * the tap weights' gradient ``<grad_out, tap row>`` with ``embedding_bag``'s own kernel
      (``_embedding_bag_per_sample_weights_backward``, what its autograd calls; PyTorch does not
      differentiate it, so a second derivative through it raises).

    ``scatter``: the taps' :func:`_scatter_plan`, if kept; else made in the backward, only when the
    table's gradient is needed.
    """

    @staticmethod
    def forward(ctx, out: Tensor, table: Tensor, idx: Tensor, wts: Tensor, scatter) -> Tensor:
        ctx.rows = table.shape[0]
        ctx.has_scatter = scatter is not None
        # wts itself, not detached: under create_graph the table gradient stays differentiable in the pose.
        ctx.save_for_backward(idx, wts, table.detach() if ctx.needs_input_grad[3] else None, *(scatter or ()))
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        idx, wts, table, *scatter = ctx.saved_tensors
        grad = grad.contiguous()
        grad_table = grad_wts = None
        if ctx.needs_input_grad[1]:
            order, bags, offsets = scatter if ctx.has_scatter else _scatter_plan(idx, ctx.rows)
            grad_table = F.embedding_bag(
                bags, grad, offsets, mode="sum", per_sample_weights=wts.reshape(-1).index_select(0, order)
            )
        if ctx.needs_input_grad[3]:
            grad_wts = _tap_dots(grad, table, idx, wts)
        return grad, grad_table, None, grad_wts, None


#: Tables of at most this many channels get the tap weights' gradient from ATen's sampled product
#: (:func:`_tap_dots`): B 1, C 64: 1.0-1.3 against 2.6-2.9 ms for embedding_bag's kernel; B 8, C 512
#: (the BEV-Net workload): 52-65 against 44-55 ms.
_SAMPLED_MAX_CHANNELS = 128


def _tap_dots(grad: Tensor, table: Tensor, idx: Tensor, wts: Tensor) -> Tensor:
    """The tap weights' gradient ``<grad[n], table[idx[n, k]]>``: ``(N, k)``.

    ``embedding_bag``'s own kernel (``_embedding_bag_per_sample_weights_backward``, what its autograd
    calls) makes one BLAS dot call per tap, whose fixed cost dominates at few channels. There the same
    dots are the sampled product ``(grad @ table^T)`` at the taps' positions
    (:func:`torch.sparse.sampled_addmm` on a CSR pattern of the taps, built without copies: ATen's own
    loop over the rows, shared between torch's threads). Under ``create_graph`` or
    :func:`torch.compile`, on accelerators, for reduced precision and for wide tables,
    ``embedding_bag``'s kernel (PyTorch does not differentiate it, so a second derivative through it
    raises, as documented).
    """
    n, k = idx.shape
    flat = idx.reshape(-1)
    if (
        not torch.is_grad_enabled()
        and not torch.compiler.is_compiling()
        and table.device.type == "cpu"
        and table.dtype in (torch.float32, torch.float64)
        and grad.dtype == table.dtype
        and table.shape[1] <= _SAMPLED_MAX_CHANNELS
        and n > 0
    ):
        crow = _steps(n * k + 1, k, flat.dtype, flat.device)
        with warnings.catch_warnings():  # "sparse CSR support is in beta": a stable op for this use
            warnings.simplefilter("ignore", UserWarning)
            pattern = torch.sparse_csr_tensor(
                crow, flat, wts.detach().reshape(-1), size=(n, table.shape[0]), check_invariants=False
            )
            return torch.sparse.sampled_addmm(pattern, grad, table.t(), beta=0.0).values().view(n, k)
    offsets = _steps(n * k, k, flat.dtype, flat.device)
    bag_of = torch.arange(n * k, dtype=flat.dtype, device=flat.device).div_(k, rounding_mode="floor")
    return torch.ops.aten._embedding_bag_per_sample_weights_backward(
        grad, table, flat, offsets, bag_of, 0, -1
    ).view(n, k)


class _WeightGradGuard(torch.autograd.Function):
    """Identity on the tap weights that keeps unsupported second derivatives loud.

    The gather runs on the detached table (its gradients are :class:`_GatherGrad`'s), so the weights'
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


#: Outputs of at least this many bytes are written in place onto transparent huge pages (:func:`_fresh_rows`).
_HUGE_MIN_BYTES = 1 << 25
_MADV_HUGEPAGE = 14  # <sys/mman.h> on Linux
_PAGE = 4096


@functools.cache
def _madvise() -> Callable[[int, int], int] | None:
    """libc's ``madvise`` when transparent huge pages are on request (``[madvise]`` or ``[always]``)."""
    if sys.platform != "linux":
        return None
    try:
        mode = Path("/sys/kernel/mm/transparent_hugepage/enabled").read_text()
        if "[never]" in mode:
            return None
        fn = ctypes.CDLL(None, use_errno=True).madvise
    except (OSError, AttributeError):
        return None
    fn.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    fn.restype = ctypes.c_int
    return lambda start, length: fn(start, length, _MADV_HUGEPAGE)


@functools.cache
def _mincore() -> Callable[[int], bool | None] | None:
    """``resident(page_address)``: whether that page is in memory (libc's ``mincore``), or None off Linux."""
    if sys.platform != "linux":
        return None
    try:
        fn = ctypes.CDLL(None, use_errno=True).mincore
    except (OSError, AttributeError):
        return None
    fn.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p)
    fn.restype = ctypes.c_int
    vec = ctypes.c_ubyte(0)

    def resident(page: int) -> bool | None:
        if fn(page, _PAGE, ctypes.byref(vec)) != 0:
            return None
        return bool(vec.value & 1)

    return resident


def _fresh_rows(n: int, c: int, like: Tensor) -> Tensor | None:
    """A new ``(n, c)`` CPU tensor of at least :data:`_HUGE_MIN_BYTES` whose pages are not in memory yet
    (a fresh mapping, as glibc's default ``malloc`` gives every block that large), advised onto
    transparent huge pages before first touch; None where the block is already resident (a reused heap
    block, as under the ``sdca`` commands' retained heap) or residency cannot be told: there
    ``embedding_bag`` into its own output is the faster gather (no faults to save; MKL's product is ~15 %
    slower at the BEV-Net workload).

    Why: a fresh mapping's 4 KiB pages fault in one by one on first touch — for the 432 MiB output of the
    BEV-Net workload 110 000 faults, most of the warp's time under glibc's default ``malloc``. Advised
    (``MADV_HUGEPAGE``) before it is touched, it faults in 2 MiB pages, 512 times fewer. Advice is only
    advice: where the kernel declines, nothing changes. Not under :func:`torch.compile` (no host calls).
    """
    if like.device.type != "cpu" or n * c * like.element_size() < _HUGE_MIN_BYTES:
        return None
    if torch.compiler.is_compiling():
        return None
    resident = _mincore()
    if resident is None:
        return None
    # An ordinary tensor even in inference mode: it is kept and written into by later calls.
    with torch.inference_mode(False):
        out = torch.empty(n, c, dtype=like.dtype, device=like.device)
    start, end = _whole_pages(out)
    if end <= start or resident(start) is not False:
        return None
    advise = _madvise()
    if advise is not None:
        advise(start, end - start)
    return out


def _whole_pages(t: Tensor) -> tuple[int, int]:
    """``(start, end)`` addresses of the whole pages inside a contiguous tensor's memory."""
    start = -(-t.data_ptr() // _PAGE) * _PAGE
    end = (t.data_ptr() + t.numel() * t.element_size()) // _PAGE * _PAGE
    return start, end


#: Whether this build of torch has MKL (its sparse-dense product; read once, not under torch.compile).
_MKL = torch.backends.mkl.is_available()


def _direct_ok(table: Tensor) -> bool:
    """Whether :func:`_bag_sum` can write its output in place: the CPU, MKL's sparse product, float32/64,
    eager mode."""
    return (
        not torch.compiler.is_compiling()
        and _MKL
        and table.device.type == "cpu"
        and table.dtype in (torch.float32, torch.float64)
    )


def _bag_sum(idx: Tensor, table: Tensor, wts: Tensor, out: Tensor) -> Tensor:
    """``out[n] = Σ_k wts[n, k] · table[idx[n, k]]`` written into ``out (N, C)`` in place (no autograd).

    ``embedding_bag`` allocates its output, so a caller's tensor (``out=``) or a huge-page one
    (:func:`_fresh_rows`) could only be filled by a second pass over it. The same sum is the product of a
    sparse ``(N, rows)`` matrix with ``k`` entries per row — the taps' weights at their table rows, in CSR
    form, built without copies from ``idx`` and ``wts`` — with the table, which ``addmm`` writes into
    ``out`` (MKL's sparse-dense product, each output row summed by one thread in tap order: the
    bits of ``embedding_bag``'s sum). Callers check :func:`_direct_ok` and that ``out`` is contiguous.
    """
    n, k = idx.shape
    if n == 0:
        return out
    crow = _steps(n * k + 1, k, idx.dtype, idx.device)
    with warnings.catch_warnings():  # "sparse CSR support is in beta": a stable op for this use
        warnings.simplefilter("ignore", UserWarning)
        A = torch.sparse_csr_tensor(
            crow, idx.reshape(-1), wts.reshape(-1), size=(n, table.shape[0]), check_invariants=False
        )
        return torch.addmm(out, A, table, beta=0, out=out)


def _forward_sum(idx: Tensor, table: Tensor, wts: Tensor) -> Tensor:
    """The gather's value (no autograd). A large output that would be a fresh mapping is written in
    place by :func:`_bag_sum`: into a kept output that nothing holds any more (:func:`_kept_output`),
    else into a fresh one advised onto huge pages (:func:`_fresh_rows`), which is then kept; everything
    else is ``embedding_bag``'s (its output from the heap: nothing to save). The two kernels may round
    the last bit differently."""
    if _direct_ok(table) and wts.dtype == table.dtype:
        n, c = idx.shape[0], table.shape[1]
        out = _kept_output(n, c, table) if n * c * table.element_size() >= _HUGE_MIN_BYTES else None
        if out is None:
            out = _fresh_rows(n, c, table)
            if out is not None:
                _keep_output(out)
                out = out.view(out.shape)  # hand out a view (see _kept_output)
        if out is not None:
            return _bag_sum(idx, table, wts, out)
    return F.embedding_bag(idx, table, mode="sum", per_sample_weights=wts)


def _gather(idx: Tensor, table: Tensor, wts: Tensor, scatter: Callable[[], Scatter] | None = None) -> Tensor:
    """``embedding_bag(idx, table, per_sample_weights=wts)``; the gradients by :class:`_GatherGrad`.

    ``scatter``: ``None`` or a callable returning the taps' :func:`_scatter_plan` (called only when the
    table's gradient will be needed).
    """
    if not (torch.is_grad_enabled() and (table.requires_grad or wts.requires_grad)):
        return _forward_sum(idx, table, wts)
    if wts.requires_grad and table.requires_grad:
        wts = _WeightGradGuard.apply(wts, table)
    out = _forward_sum(idx, table.detach(), wts.detach())
    kept = None if scatter is None or not table.requires_grad else scatter()
    return _GatherGrad.apply(out, table, idx, wts, kept)


def _coords(
    X: Tensor, Y: Tensor, w: Tensor, size: tuple[int, int], grad_dtype: torch.dtype, min_depth: float = 0.0
) -> tuple[Tensor, Tensor]:
    """Source coordinates ``(X / w, Y / w)`` clamped into ``[-1, W] × [-1, H]``; -1 where ``w ≤ min_depth``.

    Clamping keeps the integer conversion in range; pixels not in front go to -1, where both taps are
    outside. X and Y are finite (checked homographies), so no NaN can arise.
    """
    return _coords_at(X, Y, w, size, _min_depth(grad_dtype, min_depth))


def _min_depth(grad_dtype: torch.dtype, min_depth: float = 0.0) -> float:
    """Depths at or below this count as not in front: ``min_depth`` or the dtype's floor."""
    return max(float(min_depth), _depth_floor(grad_dtype))


def _coords_at(X: Tensor, Y: Tensor, w: Tensor, size: tuple[int, int], thr: float) -> tuple[Tensor, Tensor]:
    """:func:`_coords` with the depth threshold ``thr`` given."""
    u, v, _, _, _ = _front_coords(X, Y, w, size, thr)
    return u, v


def _front_coords(X: Tensor, Y: Tensor, w: Tensor, size: tuple[int, int], thr: float):
    """:func:`_coords_at`'s ``(u, v)`` and its parts: ``front`` (depth above ``thr``), the safe depth
    ``w_safe`` and the unclamped quotients ``(X / w_safe, Y / w_safe)``."""
    H, W = size
    front = w > thr
    w_safe = torch.where(front, w, 1.0)
    ur, vr = X / w_safe, Y / w_safe
    u = torch.where(front, ur, -1.0).clamp(-1, W)
    v = torch.where(front, vr, -1.0).clamp(-1, H)
    return u, v, front, w_safe, (ur, vr)


def _tap_table(u: Tensor, v: Tensor, B: int, size: tuple[int, int], dtype: torch.dtype) -> Taps:
    """``(N, 4)`` row indices into the ``(B·H·W, C)`` pixel table and bilinear weights in ``dtype``.

    ``u``: ``(B, M, H_d, W_d)``; ``v``: the same or row-shaped ``(B, M, H_d, 1)``. ``N = B·M·H_d·W_d``.
    No autograd (fixed taps, :class:`sdca_geom.BEVWarpPlan`); :class:`_ProjectedTaps` is the
    differentiable path, with the same values.
    """
    H, W = size
    with torch.no_grad():
        idx, wts, _ = _tap_parts(u, v, B, size, dtype, _index_dtype(B, H, W))
    return Taps(idx, wts)


def _index_dtype(B: int, H: int, W: int) -> torch.dtype:
    return torch.int32 if B * H * W <= _INT32_ROWS else torch.int64


def _tap_parts(u: Tensor, v: Tensor, B: int, size: tuple[int, int], dtype: torch.dtype, itype: torch.dtype):
    """The taps of ``(u, v)``: ``idx (N, 4)``, ``wts (N, 4)`` and the parts the weights' derivative needs,
    ``(wu0, wu1, mu0, mu1, wv0, wv1, mv0, mv1)`` (the linear weights and inside masks of each axis)."""
    H, W = size
    (u0, u1), (wu0, wu1), (mu0, mu1) = _taps(u, W, dtype, itype)
    (v0, v1), (wv0, wv1), (mv0, mv1) = _taps(v, H, dtype, itype)
    base = _steps(B * H * W, H * W, itype, u.device).view(B, 1, 1, 1)
    r0, r1 = v0 * W + base, v1 * W + base  # row-shaped in the separable case
    # Four taps per pixel (dv, du); stacking full tensors beats broadcasting over size-2 inner dims.
    idx = torch.stack([r0 + u0, r0 + u1, r1 + u0, r1 + u1], dim=-1).reshape(-1, 4)
    wts = torch.stack([wv0 * wu0, wv0 * wu1, wv1 * wu0, wv1 * wu1], dim=-1).reshape(-1, 4)
    return idx, wts, (wu0, wu1, mu0, mu1, wv0, wv1, mv0, mv1)


def _projected_taps(
    X: Tensor, Y: Tensor, w: Tensor, B: int, size: tuple[int, int], dtype: torch.dtype, thr: float
) -> Taps:
    """The taps of the projection ``(X, Y, w)`` (:func:`_coords` then :func:`_tap_table`), differentiable
    in ``X``, ``Y`` and ``w`` through one autograd node (:class:`_ProjectedTaps`)."""
    H, W = size
    if not (torch.is_grad_enabled() and (X.requires_grad or Y.requires_grad or w.requires_grad)):
        # Nothing to differentiate: the same values without what the node keeps for its backward.
        return _tap_table(*_coords_at(X, Y, w, size, thr), B, size, dtype)
    idx, wts = _ProjectedTaps.apply(X, Y, w, B, size, dtype, _index_dtype(B, H, W), thr)
    return Taps(idx, wts)


class _ProjectedTaps(torch.autograd.Function):
    """``(X, Y, w) -> (idx, wts)``: :func:`_coords` and the taps of :func:`_tap_table` as one autograd node.

    Autograd through the ~30 per-pixel ops of the coordinates and taps records as many nodes, and their
    backward is as many small ops again; for a small warp (B = 1, C = 64) that was a third of
    forward+backward (``docs/warp.md``). The backward here is the derivative in closed form. With the
    tap weights' gradients ``g = (g00, g01, g10, g11)`` (taps ``(dv, du)``) and, along each axis, the
    linear weights ``w0 = (1 - f) m0``, ``w1 = f m1`` (``f`` the fractional coordinate, ``m`` 1 for a
    tap inside the image; ``floor`` has zero derivative)::

        dL/du = m1 (wv0 g01 + wv1 g11) - m0 (wv0 g00 + wv1 g10)        (u's m; per pixel)
        dL/dv = m1 (wu0 g10 + wu1 g11) - m0 (wu0 g00 + wu1 g01)        (v's m; summed over a row)

    and through ``u = X / w``, ``v = Y / w`` where the point is in front and not clamped (``k`` = 1/w
    there, else 0): ``dL/dX = k dL/du``, ``dL/dY = k dL/dv``, ``dL/dw = -(k u dL/du + k v dL/dv)``, each
    summed to its input's (row) shape. Values are those of the composed ops bit for bit; under
    ``create_graph`` the backward runs the composed ops, so second derivatives are autograd's own.
    """

    @staticmethod
    def forward(ctx, X, Y, w, B: int, size: tuple[int, int], dtype: torch.dtype, itype, thr: float):
        H, W = size
        u, v, front, w_safe, (ur, vr) = _front_coords(X, Y, w, size, thr)
        idx, wts, parts = _tap_parts(u, v, B, size, dtype, itype)
        inv = torch.where(front, 1.0 / w_safe, 0.0)
        ku = inv * ((ur >= -1) & (ur <= W))  # torch.clamp passes the gradient at its bounds
        kv = inv * ((vr >= -1) & (vr <= H))
        ctx.mark_non_differentiable(idx)
        ctx.args = (B, size, dtype, itype, thr)
        ctx.shape = u.shape
        ctx.save_for_backward(X, Y, w, ur, vr, ku, kv, *parts)
        return idx, wts

    @staticmethod
    def backward(ctx, _grad_idx, grad: Tensor):
        X, Y, w, ur, vr, ku, kv, wu0, wu1, mu0, mu1, wv0, wv1, mv0, mv1 = ctx.saved_tensors
        if torch.is_grad_enabled() and not torch.compiler.is_compiling():
            return (*_composed_grads(ctx, X, Y, w, grad), None, None, None, None, None)  # create_graph
        g00, g01, g10, g11 = grad.view(*ctx.shape, 4).unbind(-1)
        du = (mu1 * (wv0 * g01 + wv1 * g11) - mu0 * (wv0 * g00 + wv1 * g10)).to(X.dtype) * ku
        dv = mv1 * (wu0 * g10 + wu1 * g11) - mv0 * (wu0 * g00 + wu1 * g01)
        if vr.shape[-1] == 1 and du.shape[-1] != 1:  # v constant along a row: sum there first
            dv = dv.sum(-1, keepdim=True)
        dv = dv.to(X.dtype) * kv
        need = ctx.needs_input_grad
        gX = du.sum_to_size(X.shape) if need[0] else None
        gY = dv.sum_to_size(Y.shape) if need[1] else None
        gw = -((du * ur).sum_to_size(w.shape) + (dv * vr).sum_to_size(w.shape)) if need[2] else None
        return gX, gY, gw, None, None, None, None, None


def _composed_grads(ctx, X: Tensor, Y: Tensor, w: Tensor, grad: Tensor) -> list[Tensor | None]:
    """:class:`_ProjectedTaps`'s backward under ``create_graph``: autograd through the composed ops."""
    B, size, dtype, itype, thr = ctx.args
    need = ctx.needs_input_grad[:3]
    ins = [t for t, n in zip((X, Y, w), need, strict=True) if n]
    with torch.enable_grad():
        u, v = _coords_at(X, Y, w, size, thr)
        got = list(
            torch.autograd.grad(_composed_weights(u, v, B, size, dtype, itype), ins, grad, create_graph=True)
        )
    return [got.pop(0) if n else None for n in need]


def _composed_weights(
    u: Tensor, v: Tensor, B: int, size: tuple[int, int], dtype: torch.dtype, itype: torch.dtype
) -> Tensor:
    """The tap weights of :func:`_tap_parts`, recorded by autograd (the ``create_graph`` backward)."""
    return _tap_parts(u, v, B, size, dtype, itype)[1]


def _gather_rows(
    features: Tensor,
    idx: Tensor,
    wts: Tensor,
    dsize: tuple[int, int],
    scatter: Callable[[], Scatter] | None = None,
) -> Tensor:
    """The gather of ``features (B, C, H, W)`` at the taps: ``(B, M, C, H_d, W_d)``, channels-last strides."""
    B, C = features.shape[:2]
    out = _gather(idx, _pixel_rows(features), wts, scatter)
    return out.view(B, -1, *dsize, C).permute(0, 1, 4, 2, 3)


#: ``out=`` is filled a piece of about this many bytes at a time: each piece's gather result is small
#: enough to come from (and go back to) the heap, whatever the C library's allocator policy, so no
#: output-sized temporary is allocated or faulted in.
_OUT_PIECE_BYTES = 1 << 23


def _gather_into(features: Tensor, taps: Taps, shared: bool, out: Tensor) -> Tensor:
    """The gather of :func:`_gather_rows` written into ``out (B, M, C, H_d, W_d)``, any strides; no autograd.

    ``taps``: the batch's taps (rows offset into each image's block of pixel rows), or with ``shared``
    one image's taps (rows of its own block) used for every image. Image by image: the image's pixel
    rows (a view, or a transposed copy of one image), then pieces of whole planes, or of rows of one
    plane, of about :data:`_OUT_PIECE_BYTES`, each gathered and copied into its place in ``out``.
    """
    B, C, H, W = features.shape
    M, Hd, Wd = out.shape[1], out.shape[3], out.shape[4]
    P = M * Hd * Wd  # taps per image
    dst = out.permute(0, 1, 3, 4, 2)  # (B, M, H_d, W_d, C), a view of out
    big = out.numel() * out.element_size() >= _HUGE_MIN_BYTES
    if big and dst.is_contiguous() and _direct_ok(features) and taps.wts.dtype == features.dtype:
        # out's own layout (channels-last strides, as bev_warp returns): the sum goes straight into it.
        if not shared:
            _bag_sum(taps.idx, _pixel_rows(features), taps.wts, dst.view(-1, C))
            return out
        for b in range(B):
            _bag_sum(taps.idx, _pixel_rows(features[b : b + 1]), taps.wts, dst[b].view(-1, C))
        return out
    row_bytes = Wd * C * out.element_size()
    plane_rows = max(1, _OUT_PIECE_BYTES // row_bytes)
    for b in range(B):
        table = _pixel_rows(features[b : b + 1])
        idx, wts = taps if shared else (taps.idx[b * P : (b + 1) * P], taps.wts[b * P : (b + 1) * P])
        if not shared and b:
            idx = idx - b * H * W
        if plane_rows >= Hd:  # whole planes per piece
            step = max(1, plane_rows // Hd)
            pieces = [(m, min(m + step, M), 0, Hd) for m in range(0, M, step)]
        else:  # rows of one plane per piece
            rows = range(0, Hd, plane_rows)
            pieces = [(m, m + 1, r, min(r + plane_rows, Hd)) for m in range(M) for r in rows]
        for m0, m1, r0, r1 in pieces:
            if r0 == 0 and r1 == Hd:
                lo, hi, dst_piece = m0 * Hd * Wd, m1 * Hd * Wd, dst[b, m0:m1]
            else:
                lo, hi, dst_piece = (m0 * Hd + r0) * Wd, (m0 * Hd + r1) * Wd, dst[b, m0, r0:r1]
            piece = F.embedding_bag(idx[lo:hi], table, mode="sum", per_sample_weights=wts[lo:hi])
            dst_piece.copy_(piece.view(dst_piece.shape))
    return out


def _sample(
    features: Tensor,
    X: Tensor,
    Y: Tensor,
    w: Tensor,
    grad_dtype: torch.dtype,
    min_depth: float = 0.0,
    out: Tensor | None = None,
) -> Tensor:
    """Bilinear sampling of ``features (B, C, H, W)`` at ``(X / w, Y / w)``; zero where ``w ≤ min_depth``.

    ``X``: ``(B, M, H_d, W_d)``; ``Y, w``: the same or row-shaped ``(B, M, H_d, 1)``; geometry dtype.
    Returns ``(B, M, C, H_d, W_d)`` in the dtype of ``features``, a view of ``(B, M, H_d, W_d, C)``;
    with ``out`` (checked by the caller), ``out`` filled (:func:`_gather_into`).
    """
    B, _, H, W = features.shape
    taps = _projected_taps(X, Y, w, B, (H, W), features.dtype, _min_depth(grad_dtype, min_depth))
    if out is not None:
        return _gather_into(features, taps, False, out)
    return _gather_rows(features, taps.idx, taps.wts, tuple(X.shape[2:]))
