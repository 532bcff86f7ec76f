"""Throughput of BEV-Net on the CPU: training images/s and inference ms/image (issue 6 acceptance).

For each preset (default ``bevnet-small`` and ``bevnet``), in one run so the ratios compare like with
like:

* **train**: ``model.train()``, forward with the predicted pose, ``bevnet_loss``
  on a fixed synthetic batch (the data layer's keys), backward and an AdamW step — images/s;
* **infer**: ``model.eval()`` under ``torch.inference_mode()`` — ms/image;
* optionally (``--channels-last``) the same with the model and images in ``torch.channels_last``.

Each measurement is the median of ``torch.utils.benchmark.Timer.timeit(iters)`` (which runs two warm-up
calls first; a training step of the paper model at B = 8 takes minutes on two cores, so
``blocked_autorange`` would run far too long). The CPU time per image is measured too: with
``--threads 1`` it hardly depends on other processes' load and gives an optimistic idle-machine
projection (CPU time / ``--project-cores``). ``--quick`` runs one iteration and caps the batch of the
paper model at 2.

Usage::

    python benchmarks/bench_model.py [--presets bevnet-small bevnet] [--batch 8] [--size 384 512]
        [--iters 3] [--quick] [--channels-last] [--threads N] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time

import torch
from torch.utils import benchmark

import sdca_geom
from sdca_models.app import allocator
from sdca_models.network.bevnet import build_bevnet
from sdca_models.network.losses import bevnet_loss


def make_batch(B: int, size: tuple[int, int], seed: int = 0) -> tuple[dict, sdca_geom.GroundCamera]:
    g = torch.Generator().manual_seed(seed)
    H, W = size
    cam = sdca_geom.GroundCamera.from_fov(
        2.2 + 13.8 * torch.rand(B, generator=g), 0.17 + 0.96 * torch.rand(B, generator=g), size
    )

    def heat():
        m = (torch.rand(B, 1, H, W, generator=g) > 0.9995).float()
        return torch.nn.functional.avg_pool2d(m, 9, 1, 4, count_include_pad=False) / 81

    batch = {
        "image": torch.randn(B, 3, H, W, generator=g),
        "head_map": heat(),
        "feet_map": heat(),
        "bev_map": heat(),
        "camera_height": cam.height,
        "camera_angle": cam.pitch,
    }
    return batch, cam


def measure(preset: str, B: int, size, iters: int, channels_last: bool, cores: int = 2) -> dict:
    torch.manual_seed(0)
    net = build_bevnet(preset)
    batch, cam = make_batch(B, size)
    image = batch["image"]
    if channels_last:
        net = net.to(memory_format=torch.channels_last)
        image = image.contiguous(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(net.parameters(), lr=8e-4)

    def train_step():
        out = net(image, cam)
        loss = bevnet_loss(out, batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def infer():
        with torch.inference_mode():
            net(image, cam)

    res = {"preset": preset, "batch": B, "size": list(size), "channels_last": channels_last}
    threads = torch.get_num_threads()
    for what, fn, mode in (("train", train_step, True), ("infer", infer, False)):
        net.train(mode)
        # Timer.timeit runs two warm-up calls first (allocations, oneDNN primitive creation); the CPU
        # time is therefore accumulated inside the timed function, per call.
        cpu = {"s": 0.0, "n": 0}

        def timed(fn=fn, cpu=cpu):
            c0 = time.process_time()
            fn()
            cpu["s"] += time.process_time() - c0
            cpu["n"] += 1

        m = benchmark.Timer("f()", globals={"f": timed}, num_threads=threads).timeit(iters)
        cpu_per_image = cpu["s"] / (cpu["n"] * B)
        # With one thread the CPU time per image hardly depends on the load of other processes; divided
        # by the core count it gives an optimistic (perfect-scaling) idle-machine wall time. With more
        # threads the CPU time includes OpenMP spin-waiting, so no projection is made.
        proj = cpu_per_image / cores if threads == 1 else None
        if what == "train":
            res["train_step_s"] = m.median
            res["train_images_per_s"] = B / m.median
            res["train_cpu_s_per_image"] = cpu_per_image
            res["train_images_per_s_idle_projection"] = None if proj is None else 1.0 / proj
        else:
            res["infer_ms_per_image"] = 1e3 * m.median / B
            res["infer_cpu_ms_per_image"] = 1e3 * cpu_per_image
            res["infer_ms_per_image_idle_projection"] = None if proj is None else 1e3 * proj
    res["load_average"] = os.getloadavg()[0]
    res["threads"], res["cores"] = threads, cores
    res["params"] = sum(p.numel() for p in net.parameters())
    res["max_rss_gib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    return res


def _proj(r: dict, what: str, bare: bool = False) -> str:
    v = r[
        f"{what}_images_per_s_idle_projection" if what == "train" else f"{what}_ms_per_image_idle_projection"
    ]
    if v is None:
        return "n/a" if bare else ""
    text = f"{v:.2f}" if what == "train" else f"{v:.0f}"
    return text if bare else f", idle-{r['cores']}-core projection {text}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["bevnet-small", "bevnet"])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--size", type=int, nargs=2, default=(384, 512), metavar=("H", "W"))
    ap.add_argument("--iters", type=int, default=3, help="timed iterations per measurement (median)")
    ap.add_argument("--quick", action="store_true", help="1 iteration; batch of the paper preset at most 2")
    ap.add_argument("--channels-last", action="store_true", help="also measure channels_last")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument(
        "--project-cores",
        type=int,
        default=2,
        help="with --threads 1: project idle wall time to this many cores",
    )
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    iters = 1 if args.quick else args.iters
    print(
        f"# bench_model: torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"{torch.get_num_threads()} threads, input {args.size[0]}x{args.size[1]}, float32; "
        f"{allocator.describe()}"
    )
    results = []
    for preset in args.presets:
        B = min(args.batch, 2) if (args.quick and preset == "bevnet") else args.batch
        for cl in (False, True) if args.channels_last else (False,):
            r = measure(preset, B, tuple(args.size), iters, cl, args.project_cores)
            results.append(r)
            print(
                f"{preset:>13} B={B} {'channels_last' if cl else 'contiguous   '} "
                f"train {r['train_images_per_s']:7.3f} img/s ({r['train_step_s']:.2f} s/step, "
                f"{r['train_cpu_s_per_image']:.2f} CPU s/img{_proj(r, 'train')})  "
                f"infer {r['infer_ms_per_image']:8.1f} ms/img{_proj(r, 'infer')}  params {r['params']:,}  "
                f"peak RSS {r['max_rss_gib']:.1f} GiB  load {r['load_average']:.1f}",
                flush=True,
            )
    base = next((r for r in results if r["preset"] == "bevnet-small" and not r["channels_last"]), None)
    if base is not None:
        print(
            "\n| preset | B | layout | train img/s | infer ms/img | train CPU s/img | idle projection: "
            "train img/s, infer ms/img | train time/img vs bevnet-small contiguous |"
        )
        print("|---|---|---|---|---|---|---|---|")
        for r in results:
            ratio = base["train_images_per_s"] / r["train_images_per_s"]
            layout = "channels_last" if r["channels_last"] else "contiguous"
            print(
                f"| {r['preset']} | {r['batch']} | {layout} | {r['train_images_per_s']:.3f} | "
                f"{r['infer_ms_per_image']:.1f} | {r['train_cpu_s_per_image']:.2f} | "
                f"{_proj(r, 'train', True)}, {_proj(r, 'infer', True)} | {ratio:.2f}x |"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    allocator.configure_or_exit("bench_model.py")  # as the sdca commands run; SDCA_MALLOC=system opts out
    main()
