"""Speed of the SDCA protocol on a Table 1-sized batch: 8 BEV maps of 384×512.

Measures, in one run (so the ratios compare like with like):

* ``evaluate_sdca`` end to end (MSE, peaks of both maps, both risk maps, IoU, global risk, Chamfer);
* ``risk_map`` (batched FFT disc sum) against a direct ``conv2d`` with each image's disc kernel (one
  grouped convolution for the batch), on a batch whose discs are all 91×91 (r = 45 px, s = 1.5/45.5 m)
  and on a batch spanning CityUHK-X's camera range (radii from a few pixels to hundreds; FFT only — the
  direct convolution would take minutes there);
* ``heatmap_peaks`` against a plain ``max_pool2d`` NMS (which keeps plateaus whole), and
  ``render_heatmap``.

Usage::

    python benchmarks/bench_metrics.py [--threads N] [--min-run-time SECONDS]
"""

from __future__ import annotations

import argparse
import math
import platform

import torch
import torch.nn.functional as F
from torch.utils import benchmark

from sdca_geom import (
    GroundCamera,
    evaluate_sdca,
    heatmap_peaks,
    render_bev_map,
    render_heatmap,
    risk_map,
    world_to_image,
)

B, BEV = 8, (384, 512)


def make_batch(seed: int = 0, people: int = 60):
    """CityUHK-like cameras, people uniform on each BEV canvas, a prediction with errors."""
    g = torch.Generator().manual_seed(seed)
    u = lambda lo, hi, *shape: lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)
    cam = GroundCamera.from_fov(u(2.2, 16.0, B), u(math.radians(10), math.radians(65), B), BEV)
    H, W = BEV
    uvb = torch.stack([u(0, W, B, people), u(0, H, B, people)], -1)
    feet, _ = world_to_image(cam.bev_to_world(uvb, BEV), *cam.as_tuple())
    target = render_bev_map(feet, cam, BEV).float()
    jitter = uvb + 2.0 * torch.randn(uvb.shape, generator=g, dtype=torch.float64)
    keep = torch.rand(B, people, generator=g) > 0.15
    pred = render_heatmap(jitter, BEV, valid=keep).float()
    pred = pred + 3e-4 * torch.rand(pred.shape, generator=g)
    return cam, pred, target


def disc_kernels(radius: torch.Tensor) -> torch.Tensor:
    """(B, 1, 2R+1, 2R+1) discs du² + dv² <= r², R the largest radius of the batch."""
    R = math.floor(float(radius.max()))
    d = torch.arange(-R, R + 1, dtype=torch.float64)
    d2 = d[:, None] ** 2 + d[None, :] ** 2
    return (d2 <= radius.view(-1, 1, 1) ** 2).to(torch.float32).unsqueeze(1)


def direct_risk(bev_map: torch.Tensor, kernels: torch.Tensor) -> torch.Tensor:
    """Reference: one grouped conv2d, each image with its own disc (zero padding).

    Padded with ``F.pad`` first: ``conv2d(..., padding=45)`` takes a path about 20× slower on the CPU
    (12.7 s instead of 0.65 s for one 384×512 map and a 91×91 kernel, torch 2.13, one thread).
    """
    R = kernels.shape[-1] // 2
    out = F.conv2d(F.pad(bev_map, (R, R, R, R)).transpose(0, 1), kernels, groups=bev_map.shape[0])
    return out.transpose(0, 1)


def maxpool_nms(m: torch.Tensor) -> list[torch.Tensor]:
    keep = (m == F.max_pool2d(m, 5, 1, 2)) & (m > 1e-3)
    nz = torch.nonzero(keep[:, 0])
    return list(torch.split(nz[:, [2, 1]], torch.bincount(nz[:, 0], minlength=m.shape[0]).tolist()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--min-run-time", type=float, default=1.0)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    cam, pred, target = make_batch()
    s_city = cam.bev_scale(BEV[0])
    s_45 = torch.full((B,), 1.5 / 45.5, dtype=torch.float64)  # r = 45.5 px: 91×91 discs
    kernels = disc_kernels(1.5 / s_45)
    pts = torch.rand(B, 121, 2, dtype=torch.float32) * torch.tensor([BEV[1], BEV[0]], dtype=torch.float32)

    # Agreement of the FFT path with the direct convolution (float32 conv sums vs the float64 FFT).
    diff = (risk_map(pred, s_45) - direct_risk(pred, kernels)).abs().max().item()

    cases = [
        ("evaluate_sdca, CityUHK-like cameras (radii {:.0f}-{:.0f} px)", "evaluate_sdca(pred, target, cam)"),
        ("risk_map FFT, r = 45 px (91×91 disc)", "risk_map(pred, s_45)"),
        ("direct conv2d reference, r = 45 px (91×91 disc)", "direct_risk(pred, kernels)"),
        ("risk_map FFT, CityUHK-like radii", "risk_map(pred, s_city)"),
        ("heatmap_peaks (ties once, border)", "heatmap_peaks(pred)"),
        ("max_pool2d NMS (plateaus whole)", "maxpool_nms(pred)"),
        ("render_heatmap, 121 people per image", "render_heatmap(pts, BEV)"),
    ]
    env = {
        "evaluate_sdca": evaluate_sdca,
        "risk_map": risk_map,
        "direct_risk": direct_risk,
        "heatmap_peaks": heatmap_peaks,
        "maxpool_nms": maxpool_nms,
        "render_heatmap": render_heatmap,
        "pred": pred,
        "target": target,
        "cam": cam,
        "s_45": s_45,
        "s_city": s_city,
        "kernels": kernels,
        "pts": pts,
        "BEV": BEV,
    }
    radii = (1.5 / s_city).tolist()
    rows = []
    for label, stmt in cases:
        label = label.format(min(radii), max(radii))
        t = benchmark.Timer(stmt=stmt, globals=env, num_threads=args.threads, label=label)
        m = t.blocked_autorange(min_run_time=args.min_run_time)
        rows.append((label, m.median * 1e3))
    ref = {label: ms for label, ms in rows}
    conv = ref["direct conv2d reference, r = 45 px (91×91 disc)"]
    print(f"torch {torch.__version__}, {platform.processor() or platform.machine()}, threads={args.threads}")
    print(f"B = {B}, BEV {BEV[0]}×{BEV[1]}; max |FFT - direct conv| = {diff:.2e}\n")
    print("| operation | median ms | vs direct conv |")
    print("|---|---:|---:|")
    for label, ms in rows:
        ratio = f"{conv / ms:.1f}× faster" if "risk_map FFT, r = 45" in label else ""
        print(f"| {label} | {ms:.1f} | {ratio} |")


if __name__ == "__main__":
    main()
