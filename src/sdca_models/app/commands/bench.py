"""``sdca bench warp``: time :func:`sdca_geom.bev_warp` against ``grid_sample`` and print the table.

A short user-facing timing of the warp on this machine (forward under ``torch.no_grad`` and
forward+backward, medians of ``torch.utils.benchmark`` samples at torch's threads). It writes nothing
unless asked: ``--out FILE`` saves the results as JSON there. The full benchmark (Kornia, a naive
gather, memory, accuracy, both allocator policies, the README tables) is ``benchmarks/bench_warp.py`` in
a checkout; it builds on the problem and methods defined here.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path

#: name -> (B, C, H, W) of the feature map; 9 planes (the 8 head planes and the ground), BEV = map size.
WORKLOADS = {"bevnet": (8, 512, 48, 64), "small": (1, 64, 48, 64)}
OURS = "sdca bev_warp"
OURS_OUT = "sdca bev_warp, out= (a reused output)"
OURS_PLAN = "sdca bev_warp_plan (camera fixed, taps precomputed)"
GS_CAT = "grid_sample, grids concatenated"
GS_EXP = "grid_sample, input expanded"
FLOOR = "memory floor (alloc + fill)"


def planes() -> tuple[float, ...]:
    import sdca_geom as g

    return (*g.HEAD_PLANE_HEIGHTS, 0.0)


def make_problem(B: int, C: int, H: int, W: int, seed: int = 0) -> dict:
    """CityUHK-X-like cameras (stride-8 map of a 384x512 image), unit-variance features, sampling grids.

    ``grid`` is float32 (what a grid_sample user passes), ``grid64`` float64 (the reference's), both
    ``(B, M, H_B, W_B, 2)`` in grid_sample's normalised coordinates, far outside where not in front.
    """
    import torch

    import sdca_geom as g

    gen = torch.Generator().manual_seed(seed)
    cam = g.GroundCamera.from_fov(
        torch.linspace(3.0, 12.0, B), torch.linspace(0.35, 0.9, B), (8 * H, 8 * W)
    ).scaled(1 / 8)
    feats = torch.randn(B, C, H, W, generator=gen)
    # The homographies from the float64 camera: what bev_warp computes, and an exact reference grid.
    Hm = g.image_from_bev(*(t.double() for t in cam.as_tuple()), bev_size=(H, W), plane_height=planes())
    ys, xs = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    hom = torch.einsum("bmij,hwj->bmhwi", Hm.double(), torch.stack([xs, ys, torch.ones_like(xs)], -1))
    behind = hom[..., 2] <= 0
    wz = torch.where(behind, 1.0, hom[..., 2])
    u, v = hom[..., 0] / wz, hom[..., 1] / wz
    gx = torch.where(behind, -10.0, 2 * u / (W - 1) - 1).clamp(-10, 10)
    gy = torch.where(behind, -10.0, 2 * v / (H - 1) - 1).clamp(-10, 10)
    grid64 = torch.stack([gx, gy], -1)
    pix = torch.stack(
        [torch.where(behind, -10.0, u).clamp(-10, W + 10), torch.where(behind, -10.0, v).clamp(-10, H + 10)],
        -1,
    ).float()
    M = Hm.shape[1]
    return dict(
        B=B, C=C, H=H, W=W, M=M, cam=cam, feats=feats, Hm=Hm, grid=grid64.float(), grid64=grid64, pix=pix
    )


def ours(p: dict, x, h, th, out=None):
    import sdca_geom as g

    cam = p["cam"]
    return g.bev_warp(x, h, th, cam.fu, cam.fv, cam.uc, cam.vc, plane_heights=planes(), out=out)


def gs_cat(p: dict, x, grid):
    import torch.nn.functional as F

    B, M, H, W = p["B"], p["M"], p["H"], p["W"]
    out = F.grid_sample(x, grid.reshape(B, M * H, W, 2), align_corners=True, padding_mode="zeros")
    return out.reshape(B, -1, M, H, W).transpose(1, 2)  # (B, M, C, H_B, W_B), a view


def gs_exp(p: dict, x, grid):
    import torch.nn.functional as F

    B, M, C, H, W = p["B"], p["M"], p["C"], p["H"], p["W"]
    xe = x.unsqueeze(1).expand(B, M, C, H, W).reshape(B * M, C, H, W)
    out = F.grid_sample(xe, grid.reshape(B * M, H, W, 2), align_corners=True, padding_mode="zeros")
    return out.view(B, M, C, H, W)


def closures(run: Callable, *leaves) -> dict[str, Callable[[], object]]:
    """``{"fwd": ..., "fb": ...}``: the forward under no_grad, and forward+backward on fresh leaves.

    The backward's output gradient has the output's own layout (as a following layer would give).
    """
    import torch

    ls = [t.detach().clone().requires_grad_() for t in leaves]
    with torch.no_grad():
        gout = torch.randn_like(run(*ls))

    def fwd():
        with torch.no_grad():
            return run(*leaves)

    def fb():
        for t in ls:
            t.grad = None
        run(*ls).backward(gout)

    return {"fwd": fwd, "fb": fb}


def methods(p: dict) -> dict[str, dict[str, Callable[[], object]]]:
    """The basic methods: ``name -> {"fwd": fn[, "fb": fn]}`` for the problem ``p``."""
    import torch

    import sdca_geom as g

    cam, x = p["cam"], p["feats"]
    B, M, C, H, W = p["B"], p["M"], p["C"], p["H"], p["W"]
    h, th = cam.height, cam.pitch
    plan = g.bev_warp_plan((H, W), h, th, cam.fu, cam.fv, cam.uc, cam.vc, plane_heights=planes())
    kept = ours(p, x, h, th).detach().clone()  # an output tensor the caller keeps and reuses (out=)

    def into():
        with torch.no_grad():
            return ours(p, x, h, th, out=kept)

    return {
        OURS: closures(lambda *a: ours(p, *a), x, h, th),
        OURS_OUT: {"fwd": into},
        OURS_PLAN: closures(lambda f: plan(f), x),
        GS_CAT: closures(lambda *a: gs_cat(p, *a), x, p["grid"]),
        GS_EXP: closures(lambda *a: gs_exp(p, *a), x, p["grid"]),
        FLOOR: {"fwd": lambda: torch.empty(B, M, C, H, W).fill_(1.0)},
    }


def _calls_for(
    fn: Callable[[], object], seconds: float, clock: Callable[[], float] = time.perf_counter
) -> int:
    """How many calls of ``fn`` take at least ``seconds``, from the time of one call (made here)."""
    t0 = clock()
    fn()
    return max(1, math.ceil(seconds / max(clock() - t0, 1e-6)))


def time_blocks(
    fns: dict[str, Callable[[], object]], rounds: int, per_block: int, progress: Callable[[str], None]
) -> dict:
    """Median seconds per call of each function.

    Each round runs every function in a block: one warm-up call (it also sizes ``number``, the calls
    per sample, for samples of at least 50 ms), then ``per_block`` samples of ``Timer.timeit(number)``
    at torch's thread count. Several rounds spread a load change over all functions.
    """
    import torch
    from torch.utils import benchmark

    samples: dict[str, list[float]] = {k: [] for k in fns}
    numbers: dict[str, int] = {}
    for r in range(rounds):
        for name, fn in fns.items():
            progress(f"round {r + 1}/{rounds}: {name}")
            numbers[name] = _calls_for(fn, 0.05)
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


def paired_ratio(
    a: Callable[[], object],
    b: Callable[[], object],
    pairs: int,
    block_s: float = 0.2,
    clock: Callable[[], float] = time.perf_counter,
) -> dict:
    """The ratio of ``a``'s time per call over ``b``'s, from ``pairs`` pairs of adjacent blocks.

    A ratio of two medians taken minutes apart (:func:`time_blocks` times every method of a round in
    turn) carries any drift in the machine's speed between them (a virtual machine's shared host); two
    blocks run back to back share any drift slower than the pair. Swings within a pair still spread the
    single ratios, the more where ``a`` and ``b`` differ in how much of their time is compute: the
    quartiles show that spread. Each block is a few calls of at least ``block_s`` seconds together
    (sized by one call of each after a warm-up call); the order alternates (``a`` first in even pairs,
    ``b`` first in odd ones), so neither always runs on the other's leftovers. Returns the median ratio,
    its quartiles and every ratio.
    """
    if pairs < 1:
        raise ValueError(f"pairs: expected a positive number of pairs, got {pairs}")
    a(), b()

    def block(fn: Callable[[], object], n: int) -> float:
        t0 = clock()
        for _ in range(n):
            fn()
        return (clock() - t0) / n

    na, nb = _calls_for(a, block_s, clock), _calls_for(b, block_s, clock)
    ratios = []
    for i in range(pairs):
        if i % 2:
            tb = block(b, nb)
            ta = block(a, na)
        else:
            ta = block(a, na)
            tb = block(b, nb)
        ratios.append(ta / tb)
    q1, _, q3 = statistics.quantiles(ratios, n=4, method="inclusive") if pairs > 1 else ratios * 3
    return {"median": statistics.median(ratios), "q1": q1, "q3": q3, "ratios": ratios}


def table(timings: dict) -> str:
    """A markdown table per workload: median ms and each method's time over bev_warp's."""
    lines = []
    for wl, r in timings.items():
        of, ob = r["fwd"][OURS]["median_s"], r["fwd_bwd"][OURS]["median_s"]
        lines += [
            f"**{wl}**: B, C, H, W = {', '.join(map(str, r['shape']))}, 9 planes, float32",
            "",
            "| method | forward ms | fwd ratio | fwd+bwd ms | fwd+bwd ratio |",
            "|---|---:|---:|---:|---:|",
        ]
        for name, t in r["fwd"].items():
            b = r["fwd_bwd"].get(name)
            bcols = f"{b['median_s'] * 1e3:.1f} | {b['median_s'] / ob:.2f}×" if b else "— | —"
            lines.append(f"| {name} | {t['median_s'] * 1e3:.1f} | {t['median_s'] / of:.2f}× | {bcols} |")
        lines.append("")
    lines.append("Ratios: each method's median time over `sdca bev_warp`'s (> 1: bev_warp is faster).")
    return "\n".join(lines)


def _run_warp(args: argparse.Namespace) -> int:
    import torch

    from sdca_models.app.cli import UsageError

    if args.threads is not None and args.threads < 1:
        raise UsageError(f"--threads: expected a positive number of threads, got {args.threads}")
    if args.out is not None and args.out.is_dir():
        raise UsageError(f"--out: expected a file name for the JSON results, got the folder {args.out}")
    if args.threads:
        torch.set_num_threads(args.threads)
    rounds, per_block = (1, 2) if args.quick else (3, 3)
    timings = {}
    for wl in args.workloads:
        p = make_problem(*WORKLOADS[wl])
        ms = methods(p)
        fwd = time_blocks({k: v["fwd"] for k, v in ms.items()}, rounds, per_block, lambda _: None)
        fb = time_blocks({k: v["fb"] for k, v in ms.items() if "fb" in v}, rounds, per_block, lambda _: None)
        timings[wl] = {"shape": WORKLOADS[wl], "fwd": fwd, "fwd_bwd": fb}
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU capability "
        f"{torch.backends.cpu.get_cpu_capability()}\n"
    )
    print(table(timings))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(timings, indent=1) + "\n")
        print(f"\nwrote {args.out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="time a part of the package on this machine")
    which = bench.add_subparsers(dest="benchmark", metavar="BENCHMARK", required=True)
    warp = which.add_parser("warp", help="time sdca_geom.bev_warp against grid_sample; print the table")
    warp.add_argument("--quick", action="store_true", help="fewer samples (a smoke run)")
    warp.add_argument("--workloads", nargs="+", choices=list(WORKLOADS), default=list(WORKLOADS))
    warp.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    warp.add_argument("--out", type=Path, default=None, help="also write the timings as JSON to this file")
    warp.set_defaults(func=_run_warp)
