"""Benchmark of :func:`sdca_geom.bev_warp` against the generic warps, on the CPU (issue 3).

Workloads, float32, torch's default threads:

* ``bevnet``: the BEV-Net workload — B = 8, C = 512, a 48×64 stride-8 feature map of a 384×512 image, the
  9-plane group (the 8 head planes 1.1…1.8 m and the ground), BEV 48×64;
* ``small``: B = 1, C = 64, otherwise the same.

Methods, each timed forward (under ``torch.no_grad``) and forward+backward (gradients for the features
and the pose or grid; the output gradient has the output's own layout):

* ``sdca bev_warp``: the function under test, end to end from the pose (homographies included);
* ``grid_sample (grids concatenated)``: one ``grid_sample`` over a precomputed (B, M·H_B, W_B, 2) grid;
* ``grid_sample (input expanded)``: the input repeated M times, (B·M, H_B, W_B, 2) grid;
* ``kornia warp_perspective per plane``: M calls with the source→BEV matrices (no depth test);
* ``naive gather loop``: per plane, advanced indexing of the four corners and a weighted sum;
* ``memory floor``: allocating and filling a tensor of the output's size (forward only).

Timing: in each of several rounds every method runs in a block (a warm-up call, then a few samples of
``torch.utils.benchmark.Timer.timeit(n)``, ``n`` chosen for ≥ 50 ms per sample), so each is measured in
its own steady state while a load change on a shared machine is spread over all of them; the table
reports the median over the samples (min and max are in the JSON). Peak memory of the forward is read from the
PyTorch profiler's CPU allocator records (``profile_memory=True``: the maximum over the region of the
bytes the c10 allocator holds, minus what it held before), which counts every tensor and kernel workspace
allocated through PyTorch.

Usage: ``python benchmarks/bench_warp.py [--quick] [--no-write]`` or ``sdca bench warp [--quick]``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils import benchmark

import sdca_geom as g
from sdca_models.app import allocator

MARK_BEGIN = "<!-- bench_warp:begin -->"
MARK_END = "<!-- bench_warp:end -->"

WORKLOADS = {
    "bevnet": dict(B=8, C=512, H=48, W=64),
    "small": dict(B=1, C=64, H=48, W=64),
}
PLANES = (*g.HEAD_PLANE_HEIGHTS, 0.0)
OURS = "sdca bev_warp"
FLOOR = "memory floor (alloc + fill)"
OURS_CL = "sdca bev_warp, channels-last input"
OURS_PLAN = "sdca bev_warp_plan (camera fixed, taps precomputed)"
GS_CAT = "grid_sample, grids concatenated"
GS_CL = "grid_sample, grids concatenated, channels-last input"
GS_EXP = "grid_sample, input expanded"
KORNIA = "kornia warp_perspective per plane"
NAIVE = "naive per-plane gather loop"
#: ``--quick`` compares with the best generic path and the floor only (the other baselines take seconds).
QUICK_METHODS = (OURS, GS_CAT, FLOOR)


# --------------------------------------------------------------------------------------------------
# The problem and the methods.
# --------------------------------------------------------------------------------------------------


def make_problem(B: int, C: int, H: int, W: int, seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    # CityUHK-X-like poses; intrinsics of the stride-8 map of a 384x512 image.
    cam = g.GroundCamera.from_fov(
        torch.linspace(3.0, 12.0, B), torch.linspace(0.35, 0.9, B), (8 * H, 8 * W)
    ).scaled(1 / 8)
    feats = torch.randn(B, C, H, W, generator=gen)
    Hm = g.image_from_bev(*cam.as_tuple(), bev_size=(H, W), plane_height=PLANES)  # (B, M, 3, 3)
    M = Hm.shape[1]
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    pts = torch.stack([xs, ys, torch.ones_like(xs)], -1)
    hom = torch.einsum("bmij,hwj->bmhwi", Hm.double(), pts)
    behind = hom[..., 2] <= 0
    wz = torch.where(behind, 1.0, hom[..., 2])
    u, v = hom[..., 0] / wz, hom[..., 1] / wz
    gx = torch.where(behind, -10.0, 2 * u / (W - 1) - 1).clamp(-10, 10)
    gy = torch.where(behind, -10.0, 2 * v / (H - 1) - 1).clamp(-10, 10)
    grid = torch.stack([gx, gy], -1).float()  # (B, M, H_B, W_B, 2)
    pix = torch.stack(
        [torch.where(behind, -10.0, u).clamp(-10, W + 10), torch.where(behind, -10.0, v).clamp(-10, H + 10)],
        -1,
    ).float()
    return dict(B=B, C=C, H=H, W=W, M=M, cam=cam, feats=feats, Hm=Hm, grid=grid, pix=pix)


def _ours(p: dict, x: torch.Tensor, h: torch.Tensor, th: torch.Tensor) -> torch.Tensor:
    cam = p["cam"]
    return g.bev_warp(x, h, th, cam.fu, cam.fv, cam.uc, cam.vc, plane_heights=PLANES)


def _gs_cat(p: dict, x: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    B, M, H, W = p["B"], p["M"], p["H"], p["W"]
    return F.grid_sample(x, grid.reshape(B, M * H, W, 2), align_corners=True, padding_mode="zeros")


def _gs_exp(p: dict, x: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    B, M, C, H, W = p["B"], p["M"], p["C"], p["H"], p["W"]
    xe = x.unsqueeze(1).expand(B, M, C, H, W).reshape(B * M, C, H, W)
    return F.grid_sample(xe, grid.reshape(B * M, H, W, 2), align_corners=True, padding_mode="zeros")


def _kornia(p: dict, x: torch.Tensor, Minv: torch.Tensor) -> torch.Tensor:
    from kornia.geometry.transform import warp_perspective

    dsize = (p["H"], p["W"])
    return torch.stack([warp_perspective(x, Minv[:, m], dsize, align_corners=True) for m in range(p["M"])], 1)


def _naive(p: dict, x: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    B, H, W = p["B"], p["H"], p["W"]
    xp = F.pad(x, (1, 1, 1, 1))  # a zero border: out-of-image corners read 0
    b = torch.arange(B).view(B, 1, 1)
    outs = []
    for m in range(p["M"]):
        u = pix[:, m, ..., 0].clamp(-1, W) + 1
        v = pix[:, m, ..., 1].clamp(-1, H) + 1
        u0, v0 = u.floor().clamp(0, W), v.floor().clamp(0, H)
        au, av = (u - u0).unsqueeze(-1), (v - v0).unsqueeze(-1)
        u0, v0 = u0.long(), v0.long()
        val = lambda vv, uu: xp[b, :, vv, uu]  # (B, H_B, W_B, C)
        o = (1 - av) * ((1 - au) * val(v0, u0) + au * val(v0, u0 + 1)) + av * (
            (1 - au) * val(v0 + 1, u0) + au * val(v0 + 1, u0 + 1)
        )
        outs.append(o.permute(0, 3, 1, 2))
    return torch.stack(outs, 1)


def methods(p: dict) -> dict[str, dict[str, Callable[[], object]]]:
    """``name -> {"fwd": fn, "fb": fn}`` closures over fresh leaves for the problem ``p``."""
    cam, x0 = p["cam"], p["feats"]
    B, M, C, H, W = p["B"], p["M"], p["C"], p["H"], p["W"]
    Minv = torch.linalg.inv(p["Hm"].double()).float()
    out: dict[str, dict[str, Callable[[], object]]] = {}

    def fb(run: Callable[..., torch.Tensor], *leaves: torch.Tensor) -> Callable[[], None]:
        ls = [t.detach().clone().requires_grad_() for t in leaves]
        with torch.no_grad():
            gout = torch.randn_like(run(*ls))  # the output's own layout

        def step() -> None:
            for t in ls:
                t.grad = None
            run(*ls).backward(gout)

        return step

    def fwd(run: Callable[..., torch.Tensor], *args: torch.Tensor) -> Callable[[], torch.Tensor]:
        def step() -> torch.Tensor:
            with torch.no_grad():
                return run(*args)

        return step

    def both(impl: Callable[..., torch.Tensor], *args: torch.Tensor) -> dict[str, Callable[[], object]]:
        run = lambda *a: impl(p, *a)
        return {"fwd": fwd(run, *args), "fb": fb(run, *args)}

    h, th = cam.height, cam.pitch
    # A channels-last backbone hands over NHWC features: bev_warp then skips its one transposed copy.
    xcl = x0.contiguous(memory_format=torch.channels_last)
    out[OURS] = both(_ours, x0, h, th)
    out[GS_CAT] = both(_gs_cat, x0, p["grid"])
    out[OURS_CL] = both(_ours, xcl, h, th)
    # Like grid_sample's precomputed grid: the camera fixed, only the gather per call (features' gradient).
    plan = g.bev_warp_plan((H, W), h, th, cam.fu, cam.fv, cam.uc, cam.vc, plane_heights=PLANES)
    out[OURS_PLAN] = both(lambda p_, x: plan(x), x0)
    out[GS_CL] = both(_gs_cat, xcl, p["grid"])
    out[GS_EXP] = both(_gs_exp, x0, p["grid"])
    out[KORNIA] = both(_kornia, x0, Minv)
    out[NAIVE] = both(_naive, x0, p["pix"])
    out[FLOOR] = {"fwd": lambda: torch.empty(B, M, C, H, W).fill_(1.0)}
    return out


def check_agreement(p: dict, names: list[str] | None = None) -> dict[str, float]:
    """Max |difference| of each method's forward from ``bev_warp`` (kornia has no depth test)."""
    ms = {k: v for k, v in methods(p).items() if names is None or k in names or k == OURS}
    B, M, C, H, W = p["B"], p["M"], p["C"], p["H"], p["W"]
    ref = ms[OURS]["fwd"]()
    res = {}
    for name, fns in ms.items():
        if name in (OURS, FLOOR):
            continue
        o = fns["fwd"]()
        if name in (GS_CAT, GS_CL):
            o = o.reshape(B, C, M, H, W).permute(0, 2, 1, 3, 4)
        elif name == GS_EXP:
            o = o.reshape(B, M, C, H, W)
        res[name] = float((o - ref).abs().max())
    return res


# --------------------------------------------------------------------------------------------------
# Measurement.
# --------------------------------------------------------------------------------------------------


def time_blocks(
    fns: dict[str, Callable[[], object]], rounds: int, per_block: int, progress: Callable[[str], None]
) -> dict:
    """Median seconds per call of each function.

    Each round runs every function in a block: one warm-up call (it also sizes ``number``, the calls
    per sample, for samples of at least 50 ms), then ``per_block`` samples of
    ``Timer.timeit(number)``. A block measures the function in its own steady state (as a training loop
    calls it: the allocator and caches as it leaves them); several rounds spread a load change on a
    shared machine over all functions.
    """
    samples: dict[str, list[float]] = {k: [] for k in fns}
    numbers: dict[str, int] = {}
    for r in range(rounds):
        for name, fn in fns.items():
            progress(f"round {r + 1}/{rounds}: {name}")
            t0 = time.perf_counter()
            fn()
            numbers[name] = max(1, math.ceil(0.05 / max(time.perf_counter() - t0, 1e-6)))
            timer = benchmark.Timer("fn()", globals={"fn": fn}, num_threads=torch.get_num_threads())
            samples[name] += [timer.timeit(numbers[name]).mean for _ in range(per_block)]
    return {
        k: {
            "median_s": statistics.median(v),
            "min_s": min(v),
            "max_s": max(v),
            "n": len(v),
            "number": numbers[k],
        }
        for k, v in samples.items()
    }


#: Lines the profiler's C++ side (libkineto) writes to stderr on every start and stop, whatever
#: KINETO_LOG_LEVEL says.
_PROFILER_NOISE = ("USDT:", "STAGE:")


@contextlib.contextmanager
def _quiet_profiler_log():
    """Capture file descriptor 2 while profiling and pass on every line but libkineto's chatter."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real stderr (an embedded interpreter): nothing to filter
        yield
        return
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            kept = [
                ln
                for ln in sink.read().decode(errors="replace").splitlines(True)
                if not ln.startswith(_PROFILER_NOISE)
            ]
            if kept:
                sys.stderr.write("".join(kept))


def forward_peak_bytes(fn: Callable[[], object]) -> int:
    """Peak extra bytes held by the CPU allocator while ``fn`` runs (profiler memory records)."""
    from torch.profiler import ProfilerActivity, profile

    with _quiet_profiler_log(), profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        out = fn()
        del out
    fd, path = tempfile.mkstemp(suffix=".json")
    os.close(fd)
    try:
        prof.export_chrome_trace(path)
        with open(path) as fh:
            events = json.load(fh)["traceEvents"]
    finally:
        os.remove(path)
    mem = [e["args"] for e in events if e.get("name") == "[memory]" and e["args"].get("Device Type", 0) == 0]
    if not mem:
        return 0
    start = mem[0]["Total Allocated"] - mem[0]["Bytes"]
    return int(max(m["Total Allocated"] for m in mem) - start)


def run(quick: bool = False, workloads: list[str] | None = None, progress: bool = True) -> dict:
    from tqdm import tqdm

    results: dict = {
        "machine": machine_info(),
        "quick": quick,
        "load_before": os.getloadavg(),
        "workloads": {},
    }
    names = workloads or list(WORKLOADS)
    for wl in names:
        p = make_problem(**WORKLOADS[wl])
        ms = methods(p)
        if quick:
            ms = {k: v for k, v in ms.items() if k in QUICK_METHODS}
        # (rounds, samples per block): forward, forward+backward.
        (rf, bf), (rb, bb) = ((1, 3), (1, 2)) if quick else ((2, 4), (2, 2))
        n_f, n_b = len(ms), sum("fb" in v for v in ms.values())
        bar = tqdm(
            total=rf * n_f + rb * n_b + n_f,
            desc=f"bench_warp {wl}",
            disable=not progress,
            leave=False,
        )

        def say(msg: str, bar=bar) -> None:
            bar.set_postfix_str(msg[:60])
            bar.update(1)

        fwd = time_blocks({k: v["fwd"] for k, v in ms.items()}, rf, bf, say)
        fb = time_blocks({k: v["fb"] for k, v in ms.items() if "fb" in v}, rb, bb, say)
        peaks = {}
        for k, v in ms.items():
            say(f"peak memory: {k}")
            peaks[k] = forward_peak_bytes(v["fwd"])
        bar.close()
        out_bytes = p["B"] * p["M"] * p["C"] * p["H"] * p["W"] * 4
        results["workloads"][wl] = {
            "shape": {k: p[k] for k in ("B", "C", "H", "W", "M")},
            "output_bytes": out_bytes,
            "fwd": fwd,
            "fwd_bwd": fb,
            "fwd_peak_bytes": peaks,
            "max_abs_diff_vs_ours": check_agreement(p, list(ms)),
        }
    results["load_after"] = os.getloadavg()
    return results


def machine_info() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "capability": torch.backends.cpu.get_cpu_capability(),
        "python": platform.python_version(),
        "allocator": allocator_info(),
    }


def allocator_info() -> str:
    """How large CPU allocations get their pages: it moves every forward time here (docs/warp.md)."""
    names = ("THP_MEM_ALLOC_ENABLE", "LD_PRELOAD")
    knobs = [f"{k}={os.environ[k]}" for k in names if os.environ.get(k)]
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as fh:
            mode = fh.read().split("[", 1)[1].split("]", 1)[0]
    except (OSError, IndexError):
        mode = "unknown"
    return ", ".join([allocator.describe(), *knobs]) + f"; THP mode {mode}"


# --------------------------------------------------------------------------------------------------
# Reporting.
# --------------------------------------------------------------------------------------------------


def table(results: dict) -> str:
    mi = results["machine"]
    lines = [
        f"Machine: {mi['cpu']}, {mi['cores']} cores, torch {mi['torch']} ({mi['capability']}), "
        f"{mi['threads']} threads, {mi.get('allocator', 'allocator not recorded')}; "
        f"load average {results['load_before'][0]:.1f} before, "
        f"{results['load_after'][0]:.1f} after{' (--quick)' if results['quick'] else ''}.",
        "",
    ]
    # The run itself adds about `threads` to the 1-minute load average it ends with.
    spare = 0.5 * (mi["cores"] or 1)
    if results["load_before"][0] > spare or results["load_after"][0] > (mi["threads"] or 1) + spare:
        lines += [
            "*Measured on a shared machine (other jobs were running): absolute times and the ratios are "
            "noisy; re-run on a quiet machine for reference numbers.*",
            "",
        ]
    for wl, r in results["workloads"].items():
        s = r["shape"]
        lines += [
            f"**{wl}**: B = {s['B']}, C = {s['C']}, {s['H']}×{s['W']} map → {s['M']} planes × "
            f"{s['H']}×{s['W']} BEV, float32; output {r['output_bytes'] / 2**20:.0f} MiB.",
            "",
            "| method | forward ms | fwd ratio | fwd+bwd ms | fwd+bwd ratio | forward peak MiB "
            "| max abs diff |",
            "|---|---:|---:|---:|---:|---:|---:|",
        ]
        of, ob = r["fwd"][OURS]["median_s"], r["fwd_bwd"][OURS]["median_s"]
        for name, t in r["fwd"].items():
            f_ms = t["median_s"] * 1e3
            fratio = t["median_s"] / of
            b = r["fwd_bwd"].get(name)
            b_ms = f"{b['median_s'] * 1e3:.1f}" if b else "—"
            bratio = f"{b['median_s'] / ob:.2f}×" if b else "—"
            peak = r["fwd_peak_bytes"][name] / 2**20
            diff = r["max_abs_diff_vs_ours"].get(name)
            dtxt = "—" if diff is None else f"{diff:.1e}"
            lines.append(f"| {name} | {f_ms:.1f} | {fratio:.2f}× | {b_ms} | {bratio} | {peak:.0f} | {dtxt} |")
        lines.append("")
    lines += [
        "Ratios are each method's median time over `sdca bev_warp`'s (> 1: bev_warp is faster; for the "
        "memory floor < 1 is expected). Forward under `torch.no_grad`; fwd+bwd computes the gradients of the "
        "features and of the pose (bev_warp), grid (grid_sample, naive) or matrices (kornia); of the "
        "features only for bev_warp_plan, whose camera is fixed. "
        "Kornia's warp has no depth test, hence its difference behind the camera. Forward peak: the PyTorch "
        "profiler's CPU allocator records (`profile_memory=True`), the most bytes held during the call minus "
        "those held before (inputs excluded, every output, temporary and kernel workspace included). "
        "Max abs diff: each method's forward against bev_warp's on unit-variance features (the float32 "
        "grid_sample paths are off by ~1e-4 themselves; bev_warp is within 1e-5 of the float64 reference).",
    ]
    if "bevnet" in results["workloads"]:
        lines += ["", targets(results["workloads"]["bevnet"])]
    lines += ["", "Design, decisions and the alternatives measured: `docs/warp.md`."]
    return "\n".join(lines)


def targets(r: dict) -> str:
    """Issue 3's targets at the BEV-Net workload, evaluated on this run (NCHW features)."""
    of, ob = r["fwd"][OURS]["median_s"], r["fwd_bwd"][OURS]["median_s"]
    best_f = min(r["fwd"][k]["median_s"] for k in (GS_CAT, GS_EXP) if k in r["fwd"])
    best_b = min(r["fwd_bwd"][k]["median_s"] for k in (GS_CAT, GS_EXP) if k in r["fwd_bwd"])
    floor = r["fwd"][FLOOR]["median_s"]
    verdict = lambda ok: "met" if ok else "**not met**"
    text = (
        f"Targets (issue 3, BEV-Net workload, NCHW features, this run): forward ≥ 2.5× faster than the "
        f"best grid_sample path — {best_f / of:.2f}× ({verdict(best_f / of >= 2.5)}); forward+backward "
        f"≥ 3× — {best_b / ob:.2f}× ({verdict(best_b / ob >= 3)}); forward within 2× of the memory floor "
        f"— {of / floor:.2f}× ({verdict(of / floor <= 2)}). The floor bounds every method: no warp that "
        f"allocates its output can be more than {best_f / floor:.2f}× faster than grid_sample here."
    )
    if OURS_CL in r["fwd"] and GS_CL in r["fwd"]:
        cf, cb = r["fwd"][OURS_CL]["median_s"], r["fwd_bwd"][OURS_CL]["median_s"]
        gf = min(best_f, r["fwd"][GS_CL]["median_s"])
        gb = min(best_b, r["fwd_bwd"][GS_CL]["median_s"])
        text += (
            f" With channels-last features, against the best grid_sample path of either layout: forward "
            f"{gf / cf:.2f}×, forward+backward {gb / cb:.2f}×."
        )
    return text


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


#: The two memory policies a run can be made under, in the order of the README's parts.
POLICY_PARTS = {
    "retain": (
        "### 1. The sdca commands' memory policy (`SDCA_MALLOC=retain`)",
        "python benchmarks/bench_warp.py",
        "bench_warp",
    ),
    "system": (
        "### 2. glibc's default (`SDCA_MALLOC=system`)",
        "SDCA_MALLOC=system python benchmarks/bench_warp.py",
        "bench_warp_system",
    ),
}


def run_policy() -> str:
    """``"retain"`` when this process keeps freed memory (the allocator module), else ``"system"``."""
    return "retain" if allocator.retaining() else "system"


def _part_marks(policy: str) -> tuple[str, str]:
    return f"<!-- bench_warp:{policy}:begin -->", f"<!-- bench_warp:{policy}:end -->"


def _split(text: str, begin: str, end: str) -> tuple[str, str, str] | None:
    """``(before, between, after)`` the first ``begin`` marker and the ``end`` after it, else ``None``."""
    if begin not in text:
        return None
    head, rest = text.split(begin, 1)
    if end not in rest:
        return None
    inner, tail = rest.split(end, 1)
    return head, inner, tail


def _parts(section: str) -> dict[str, str]:
    """The per-policy parts (marker to marker, inclusive) found in an existing section."""
    found = {}
    for policy in POLICY_PARTS:
        begin, end = _part_marks(policy)
        split = _split(section, begin, end)
        if split is not None:
            found[policy] = begin + split[1] + end
    return found


def write_readme(readme: Path, text: str, command: str, policy: str = "retain") -> None:
    """Write this run's table into its policy's part of the bench_warp section of ``readme``.

    The section holds one part per memory policy (:data:`POLICY_PARTS`); a run replaces its own part
    and keeps the other's, so the two runs the README compares are made by two commands. Text outside
    the section's markers (the notes on reading the runs) is left as it is.
    """
    if policy not in POLICY_PARTS:
        raise ValueError(f"policy must be one of {', '.join(POLICY_PARTS)}, got {policy!r}")
    old = readme.read_text() if readme.exists() else "# Benchmarks\n"
    split = _split(old, MARK_BEGIN, MARK_END)
    parts = _parts(split[1]) if split is not None else {}
    title, _, _ = POLICY_PARTS[policy]
    begin, end = _part_marks(policy)
    parts[policy] = "\n".join([begin, title, "", f"Command: `{command}`", "", text, end])
    lines = [
        MARK_BEGIN,
        "## BEV warp (`bench_warp.py`, issue 3)",
        "",
        "One run per memory policy, each written by its own command into its own part below (a run "
        "replaces only its part): how large allocations get their pages moves every forward time here "
        "(`docs/warp.md`). Raw results and plots: `results/<name>.json` and `.png`.",
        "",
    ]
    for i, (_, pcommand, stem) in enumerate(POLICY_PARTS.values(), 1):
        lines.append(f"{i}. `{pcommand}` → `results/{stem}.json`")
    for pol, (ptitle, pcommand, _) in POLICY_PARTS.items():
        lines += ["", parts.get(pol) or f"{ptitle}\n\nNot run yet: `{pcommand}`."]
    lines.append(MARK_END)
    section = "\n".join(lines)
    if split is not None:
        new = split[0] + section + split[2]
    else:
        new = old.rstrip("\n") + "\n\n" + section + "\n"
    _atomic_write(readme, new)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    wls = list(results["workloads"])
    fig, axes = plt.subplots(1, len(wls), figsize=(6.5 * len(wls), 4.2), squeeze=False)
    for ax, wl in zip(axes[0], wls, strict=True):
        r = results["workloads"][wl]
        names = list(r["fwd"])
        y = range(len(names))
        f_ms = [r["fwd"][n]["median_s"] * 1e3 for n in names]
        b_ms = [r["fwd_bwd"][n]["median_s"] * 1e3 if n in r["fwd_bwd"] else 0.0 for n in names]
        ax.barh([i + 0.2 for i in y], f_ms, height=0.4, label="forward")
        ax.barh([i - 0.2 for i in y], b_ms, height=0.4, label="forward+backward")
        ax.set_yticks(list(y), names, fontsize=8)
        ax.invert_yaxis()
        ax.set_xscale("log")
        ax.set_xlabel("median ms (log)")
        ax.set_title(f"{wl}: " + ", ".join(f"{k}={v}" for k, v in r["shape"].items()), fontsize=9)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".png")
    os.close(fd)
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, path)


def default_out_dir() -> Path:
    """``benchmarks/`` of the checkout this module lives in, else ``./benchmarks``."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / "benchmarks").is_dir() and (parent / "pyproject.toml").exists():
            return parent / "benchmarks"
    return Path.cwd() / "benchmarks"


def main_from_args(args: argparse.Namespace, command: str) -> int:
    if args.threads:
        torch.set_num_threads(args.threads)
    results = run(quick=args.quick, workloads=args.workloads, progress=sys.stderr.isatty())
    text = table(results)
    print(text)
    write = (not args.quick or args.write) and not args.no_write
    if write:
        out = args.out_dir or default_out_dir()
        policy = run_policy()
        stem = POLICY_PARTS[policy][2]
        write_readme(out / "README.md", text, command, policy)
        _atomic_write(out / "results" / f"{stem}.json", json.dumps(results, indent=1) + "\n")
        plot(results, out / "results" / f"{stem}.png")
        print(f"\nwrote {out / 'README.md'} (its {policy} part), {out / 'results' / stem}.json and .png")
    return 0


def main(argv: list[str] | None = None) -> int:
    from sdca_models.app.commands.bench import add_warp_arguments

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_warp_arguments(ap)
    args = ap.parse_args(argv)
    argv = sys.argv[1:] if argv is None else argv
    return main_from_args(args, " ".join(["python benchmarks/bench_warp.py", *argv]))


if __name__ == "__main__":
    sys.exit(main())
