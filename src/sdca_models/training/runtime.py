"""Runtime choices of a training run that depend on the machine (CPU instruction set, device).

The channels-last memory format on the CPU: with torch 2.13.0+cpu (oneDNN 3.12), the AVX2 JIT kernel of a
1×1 convolution's weight gradient (``jit_avx2_1x1_convolution_bwd_weights_t``) writes past its buffer
for some channels-last inputs (stride 2, a few input channels: the 1×1 downsampling convolutions of
``bevnet-tiny``'s ResNet). The heap is corrupted and the process dies later ("corrupted double-linked
list", a segfault) or runs on with damaged memory. oneDNN's AVX-512 kernels and the contiguous format
are not affected. :func:`use_channels_last` therefore refuses channels-last where oneDNN takes its AVX2
path; docs/upstream-issues.md has a stand-alone reproduction, docs/training.md the user's side.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping

import torch

__all__ = ["onednn_cpu_isa", "use_channels_last"]

# oneDNN's ISA names (its ONEDNN_MAX_CPU_ISA values) by family, lowest first.
_FAMILIES: dict[str, tuple[str, ...]] = {
    "sse41": ("SSE41",),
    "avx": ("AVX",),
    "avx2": ("AVX2", "AVX2_VNNI", "AVX2_VNNI_2"),
    "avx512": (
        "AVX512_CORE",
        "AVX512_CORE_VNNI",
        "AVX512_CORE_BF16",
        "AVX512_CORE_FP16",
        "AVX512_CORE_AMX",
        "AVX512_CORE_AMX_FP16",
        "AVX10_1_512",
        "AVX10_1_512_AMX",
        "AVX10_1_512_AMX_FP16",
        "AVX10_2_512",
        "AVX10_2_512_AMX_2",
    ),
}
_ORDER = ("none", "sse41", "avx", "avx2", "avx512")


def _hardware_family() -> str:
    """The best oneDNN ISA family this CPU supports, from cpuinfo (as ATen sees the hardware).

    ``torch.cpu._is_avx512_supported`` tests AVX512-F/BW/VL/DQ, oneDNN's ``avx512_core``. It reads the
    hardware, unlike ``torch.backends.cpu.get_cpu_capability()``, which ``ATEN_CPU_CAPABILITY`` lowers for
    ATen's own kernels only (oneDNN ignores that variable); the latter is the fallback if the private
    helpers are missing.
    """
    cpu = torch.cpu
    if hasattr(cpu, "_is_avx512_supported") and hasattr(cpu, "_is_avx2_supported"):
        if cpu._is_avx512_supported():
            return "avx512"
        return "avx2" if cpu._is_avx2_supported() else "none"
    capability = torch.backends.cpu.get_cpu_capability().upper()
    if capability.startswith("AVX512"):
        return "avx512"
    return "avx2" if capability.startswith("AVX2") else "none"


def onednn_cpu_isa(env: Mapping[str, str] | None = None, hardware: str | None = None) -> str:
    """The ISA family oneDNN dispatches to on this CPU: ``"avx512"``, ``"avx2"``, ``"avx"``, ``"sse41"``
    or ``"none"`` (no x86 JIT: another architecture, or oneDNN is absent).

    It is the lower of the hardware's best family and the cap in ``ONEDNN_MAX_CPU_ISA`` (or its old name
    ``DNNL_MAX_CPU_ISA``); ``ALL``, ``DEFAULT``, an empty or unknown value set no cap.

    Args:
        env: the environment to read the cap from (default ``os.environ``, as oneDNN reads it).
        hardware: the hardware's family (default: detected, see ``_hardware_family``).
    """
    env = os.environ if env is None else env
    if hardware is None:
        hardware = _hardware_family() if torch.backends.mkldnn.is_available() else "none"
    if hardware not in _ORDER:
        raise ValueError(f"hardware: expected one of {list(_ORDER)}, got {hardware!r}")
    cap = (env.get("ONEDNN_MAX_CPU_ISA") or env.get("DNNL_MAX_CPU_ISA") or "").strip().upper()
    capped = next((fam for fam, names in _FAMILIES.items() if cap in names), None)
    if capped is None:
        return hardware
    return min(hardware, capped, key=_ORDER.index)


def use_channels_last(
    requested: bool,
    device: torch.device,
    *,
    isa: str | None = None,
    mkldnn_enabled: bool | None = None,
) -> bool:
    """Whether the run may put the model and images in ``torch.channels_last`` memory format.

    ``requested`` (``runtime.channels_last``) is granted, except on the CPU where oneDNN would train with its
    AVX2 kernels (:func:`onednn_cpu_isa` is ``"avx2"``) and oneDNN is enabled: there the channels-last
    1×1-convolution weight gradient corrupts the heap (module docstring), so the run stays in the
    contiguous format and says so in one ``UserWarning``. CUDA, AVX-512, AVX/SSE4.1 (oneDNN uses GEMM
    there, not the faulty kernel) and ``torch.backends.mkldnn.enabled = False`` keep the request.

    Args:
        requested: the config's ``runtime.channels_last``.
        device: the training device.
        isa: oneDNN's ISA family (default :func:`onednn_cpu_isa`), for tests.
        mkldnn_enabled: whether oneDNN runs the convolutions (default ``torch.backends.mkldnn.enabled``).
    """
    if not requested or torch.device(device).type != "cpu":
        return requested
    if mkldnn_enabled is None:
        mkldnn_enabled = bool(torch.backends.mkldnn.enabled) and torch.backends.mkldnn.is_available()
    if not mkldnn_enabled:
        return True
    isa = onednn_cpu_isa() if isa is None else isa
    if isa != "avx2":
        return True
    cap = os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA")
    where = f"ONEDNN_MAX_CPU_ISA={cap}" if cap else "this CPU has AVX2 but not AVX-512"
    warnings.warn(
        f"runtime.channels_last = true ignored: oneDNN uses its AVX2 kernels here ({where}), whose "
        "channels-last 1x1-convolution weight gradient corrupts memory in torch "
        f"{torch.__version__} (docs/upstream-issues.md); training in the contiguous format instead "
        "(same results, slower steps); set runtime.channels_last = false to silence this",
        UserWarning,
        stacklevel=2,
    )
    return False
