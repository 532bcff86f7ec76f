"""The ``sdca`` commands' memory policy: glibc's ``malloc`` keeps freed memory instead of unmapping it.

Why. glibc serves every request above its mmap threshold (at most 32 MiB) with a fresh ``mmap`` and
returns it with ``munmap`` on free. PyTorch's CPU allocator does not cache, so every large tensor
(BEV-Net's 432 MiB BEV feature maps, their gradients, the backbone's activations) is faulted in page
by page, 4 KiB at a time, at every step, and the first touch of those pages costs several times the
writing of them. With ``M_MMAP_MAX = 0`` every request comes from the heap, and with
a large ``M_TRIM_THRESHOLD`` freed memory stays there for the next step (what the caching allocators
PyTorch uses on GPUs, or a preloaded jemalloc/tcmalloc, do too).

The training and warp timings with and without it are in ``benchmarks/README.md`` and
``docs/training.md``.

Cost. Freed blocks are reused, not returned, so the peak resident memory grows: PyTorch allocates
with ``posix_memalign(64)``, which asks glibc for slightly more than a freed block of the same size
holds, so a repeated allocation takes fresh heap until freed neighbours coalesce (the peaks measured
are in ``docs/training.md``). Where memory is tight, ``SDCA_MALLOC=system`` keeps glibc's defaults.

Scope. It is a process-wide choice, so only the programs apply it: the ``sdca`` console command and
the benchmark scripts call :func:`configure` once at start; importing ``sdca_geom`` or
``sdca_models`` never changes the allocator. A library user can get the same with
``GLIBC_TUNABLES=glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647`` or by calling
:func:`configure` in their own program, or pass ``out=`` to :func:`sdca_geom.bev_warp` to reuse one
output tensor. Other C libraries (musl, macOS) are left as they are.
"""

from __future__ import annotations

import ctypes
import os
import platform
import sys

#: Environment variable that chooses the policy: ``retain`` (the default) or ``system``.
ENV = "SDCA_MALLOC"
POLICIES = ("retain", "system")

# <malloc.h> parameter numbers.
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
#: mallopt takes an int: the largest trim threshold it can set, 2 GiB - 1.
_TRIM_MAX = 2**31 - 1

_applied: str | None = None  # the policy configure() was given
_active = False  # whether mallopt took it


def _mallopt():
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return None
    try:
        fn = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return fn


def configure(policy: str | None = None) -> str:
    """Apply the memory policy ``policy`` (default: ``$SDCA_MALLOC``, else ``"retain"``) to this process.

    Call it once, early, from a program's entry point. ``"retain"`` sets glibc's ``M_MMAP_MAX = 0``
    and ``M_TRIM_THRESHOLD = 2 GiB - 1``; ``"system"`` leaves the allocator untouched. Returns the
    description :func:`describe` gives. A second call with another policy raises ``RuntimeError``
    (glibc's dynamic defaults cannot be restored once set).
    """
    global _applied, _active
    if policy is None:
        policy = os.environ.get(ENV, "").strip() or "retain"
        source = ENV
    else:
        source = "policy"
    if policy not in POLICIES:
        raise ValueError(f"{source} must be one of {', '.join(POLICIES)}, got {policy!r}")
    if _applied is not None and _applied != policy:
        raise RuntimeError(
            f"the memory policy is already {_applied!r} in this process; cannot switch to {policy!r}"
        )
    if _applied is None and policy == "retain":
        fn = _mallopt()
        if fn is not None:
            if fn(_M_MMAP_MAX, 0) != 1 or fn(_M_TRIM_THRESHOLD, _TRIM_MAX) != 1:
                raise RuntimeError("glibc mallopt refused M_MMAP_MAX / M_TRIM_THRESHOLD")
            _active = True
    _applied = policy
    return describe()


def configure_or_exit(prog: str) -> None:
    """:func:`configure` from ``$SDCA_MALLOC`` at a program's start; a bad value exits with status 2."""
    try:
        configure()
    except ValueError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def describe() -> str:
    """One line for benchmark tables: which memory policy this process runs with."""
    if _active:
        return "malloc retains freed memory (SDCA_MALLOC=retain: glibc mmap_max=0, trim_threshold=2 GiB)"
    tunables = os.environ.get("GLIBC_TUNABLES")
    extra = f", GLIBC_TUNABLES={tunables}" if tunables else ""
    note = " (SDCA_MALLOC=retain needs glibc)" if _applied == "retain" else ""
    return f"system malloc{extra}{note}"


def retaining() -> bool:
    """Whether freed memory is being kept in this process (``"retain"`` applied and taken by glibc)."""
    return _active


def current() -> str | None:
    """The policy :func:`configure` applied in this process, or ``None`` before it is called."""
    return _applied
