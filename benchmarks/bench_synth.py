"""Speed of the synthetic crowd-scene generator (sdca_models.data.synthetic).

Two measurements:

1. End to end: ``generate_dataset`` of ``--images`` images (scenes of 50) with 1 and/or 2 worker
   processes, wall clock including process start-up, the maps, the ROI and the compressed HDF5 writes.
2. Per image, single process, with ``torch.utils.benchmark``: the stages (background, people, the whole
   image, the maps + ROI of a scene, the HDF5 write with gzip / lzf / no compression) as times and as
   ratios to the whole image, measured in the same run.

Run (the target: 1,000 images of 384x512 in under a minute on 2 cores):

    python benchmarks/bench_synth.py --images 1000 --workers 2
    python benchmarks/bench_synth.py --images 200 --workers 1 2 --stages
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils import benchmark

from sdca_models.data import synthetic as S
from sdca_models.data.h5io import write_scene


def end_to_end(images: int, workers: int, preset: str, compression: str | None) -> dict:
    per_scene = 50 if images >= 50 else images
    cfg = S.SynthConfig.preset(
        preset, num_scenes=max(1, images // per_scene), images_per_scene=per_scene, compression=compression
    )
    out = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        t0 = time.perf_counter()
        summary = S.generate_dataset(out, cfg, workers=workers, progress=False)
        wall = time.perf_counter() - t0
        size = sum(p.stat().st_size for p in out.glob("scene_*.h5"))
    finally:
        shutil.rmtree(out, ignore_errors=True)
    n = summary["images"]
    return {
        "images": n,
        "workers": workers,
        "wall_s": wall,
        "images_per_s": n / wall,
        "projected_1000_images_s": 1000 * wall / n,
        "in_worker_generate_ms_per_image": 1e3 * summary["generate_s_per_image_in_worker"],
        "in_worker_write_ms_per_image": 1e3 * summary["write_s_per_image_in_worker"],
        "in_worker_cpu_ms_per_image": 1e3 * summary["cpu_s_per_image_in_worker"],
        "idle_machine_projection_1000_images_s": 1000 * summary["cpu_s_per_image_in_worker"] / workers,
        "mb_per_image": size / n / 1e6,
        "people_per_image": summary["people_per_image"],
        "feet_visible_share": summary["feet_visible_share"],
        "violating_share": summary["violating_share"],
    }


def stages(preset: str) -> dict:
    torch.set_num_threads(1)
    cfg = S.SynthConfig.preset(preset, images_per_scene=10)
    scene = S.sample_scene(cfg, 3)
    im = S.render_image(cfg, scene, 0)
    cam = S.make_camera(im.height, im.pitch, cfg.image_size)
    P = S.projection_matrix(cam)[0]
    bg = S.render_background(cam, P, scene, cfg)
    images = [S.render_image(cfg, scene, j) for j in range(cfg.images_per_scene)]
    arrays = S.scene_arrays(images, cfg)
    tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    env = {
        "S": S,
        "cfg": cfg,
        "scene": scene,
        "cam": cam,
        "P": P,
        "bg": bg,
        "im": im,
        "images": images,
        "arrays": arrays,
        "write_scene": write_scene,
        "tmp": tmp,
    }
    jobs = {
        "image (whole)": "S.render_image(cfg, scene, 1)",
        "background": "S.render_background(cam, P, scene, cfg)",
        "people (draw)": "S.draw_people(bg['image'].copy(), P, im.people, scene, cfg)",
        "maps + roi (per image)": "S.scene_arrays(images, cfg)",
        "write gzip (per image)": "write_scene(tmp / 'a.h5', arrays, compression='gzip')",
        "write lzf (per image)": "write_scene(tmp / 'b.h5', arrays, compression='lzf')",
        "write none (per image)": "write_scene(tmp / 'c.h5', arrays, compression=None)",
    }
    per = {
        "maps + roi (per image)",
        "write gzip (per image)",
        "write lzf (per image)",
        "write none (per image)",
    }
    out = {}
    try:
        for name, stmt in jobs.items():
            m = benchmark.Timer(stmt=stmt, globals=env, num_threads=1).blocked_autorange(min_run_time=1.0)
            ms = 1e3 * m.median / (cfg.images_per_scene if name in per else 1)
            out[name] = ms
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    whole = out["image (whole)"]
    return {k: {"ms": v, "ratio_to_image": v / whole} for k, v in out.items()} | {
        "people_in_image": im.people.n
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--images", type=int, default=1000)
    ap.add_argument("--workers", type=int, nargs="+", default=[2])
    ap.add_argument("--preset", default="default")
    ap.add_argument("--compression", default="gzip", help="gzip, lzf or none")
    ap.add_argument("--stages", action="store_true", help="also time the stages in one process")
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args()
    comp = None if args.compression == "none" else args.compression
    res = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"load average {os.getloadavg()[0]:.1f} at start",
        "command": "python benchmarks/bench_synth.py "
        + " ".join(
            [
                f"--images {args.images}",
                "--workers " + " ".join(map(str, args.workers)),
                f"--preset {args.preset}",
                f"--compression {args.compression}",
            ]
            + (["--stages"] if args.stages else [])
        ),
        "end_to_end": [end_to_end(args.images, w, args.preset, comp) for w in args.workers],
    }
    if args.stages:
        res["stages_single_process"] = stages(args.preset)
    res["load_average_at_end"] = os.getloadavg()[0]
    text = json.dumps(res, indent=2, default=lambda x: float(x) if isinstance(x, np.floating) else str(x))
    print(text)
    if args.json:
        args.json.write_text(text)


if __name__ == "__main__":
    main()
