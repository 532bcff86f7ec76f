"""``sdca synth``: write a synthetic CityUHK-X-BEV-format data set (scene files, splits, summary)."""

from __future__ import annotations

import argparse
import json


def _run(args: argparse.Namespace) -> int:
    from dataclasses import replace
    from pathlib import Path

    from sdca_models.data.synthetic import SynthConfig, generate_dataset, preview, with_overrides

    cfg = SynthConfig.preset(args.preset)
    size = None
    if args.image_size is not None:
        size = (args.image_size[0], args.image_size[1])
    cfg = with_overrides(
        cfg,
        num_scenes=args.num_scenes,
        images_per_scene=args.images_per_scene,
        seed=args.seed,
        image_size=size,
        sigma=args.sigma,
    )
    if args.no_compression:
        cfg = replace(cfg, compression=None)
    summary = generate_dataset(args.out_dir, cfg, workers=args.workers, progress=not args.quiet)
    print(json.dumps({k: v for k, v in summary.items() if k != "config"}, indent=2))
    if args.preview:
        png = preview(Path(args.out_dir) / "preview.png", args.out_dir)
        print(f"preview: {png}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="generate synthetic crowd scenes in the CityUHK-X-BEV format",
        description="Write scene_NNN.h5 files (CityUHK-X-BEV keys), splits.json (mixed and scene-disjoint "
        "train/val/test) and synth_summary.json to OUT_DIR.",
    )
    p.add_argument("out_dir", metavar="OUT_DIR")
    p.add_argument(
        "--preset",
        choices=["small", "default"],
        default="default",
        help="default: 384x512, 20 scenes x 50 images; small: 96x128, 8 x 12",
    )
    p.add_argument("--num-scenes", type=int, default=None)
    p.add_argument("--images-per-scene", type=int, default=None)
    p.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"), default=None)
    p.add_argument("--sigma", type=float, default=None, help="Gaussian sigma of the maps, pixels (5)")
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--workers", type=int, default=None, help="processes (default: up to 2)")
    p.add_argument(
        "--no-compression", action="store_true", help="write uncompressed HDF5 (faster, ~7x larger)"
    )
    p.add_argument("--preview", action="store_true", help="also write OUT_DIR/preview.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
