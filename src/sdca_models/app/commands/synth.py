"""``sdca synth``: write a synthetic CityUHK-X-BEV-format data set (scene files, splits, summary)."""

from __future__ import annotations

import argparse
import json
import math


def _check_args(args: argparse.Namespace) -> None:
    """Refuse out-of-range options and an OUT_DIR that is a file or holds a data set, one line each."""
    from pathlib import Path

    from sdca_models.app.cli import UsageError
    from sdca_models.data.synthetic.writer import DATASET_FILES, existing_dataset

    for flag, value in (("--num-scenes", args.num_scenes), ("--images-per-scene", args.images_per_scene)):
        if value is not None and value < 1:
            raise UsageError(f"{flag}: expected an integer >= 1, got {value}")
    if args.image_size is not None and min(args.image_size) < 16:
        raise UsageError("--image-size: expected two integers H W >= 16, got {} {}".format(*args.image_size))
    if args.sigma is not None and not (math.isfinite(args.sigma) and args.sigma > 0):
        raise UsageError(f"--sigma: expected a number of pixels > 0, got {args.sigma}")
    if args.seed is not None and args.seed < 0:
        raise UsageError(f"--seed: expected an integer >= 0, got {args.seed}")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers: expected an integer >= 1, got {args.workers}")
    out = Path(args.out_dir)
    if out.exists() and not out.is_dir():
        raise UsageError(f"OUT_DIR: {out} is a file; expected a folder (or a path to create)")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"OUT_DIR: cannot create {out}: {parent} is a file")
            break
    old = existing_dataset(out)
    if old and not args.force:
        kinds = sorted({p.name if not p.name.startswith("scene_") else "scene_*.h5" for p in old})
        raise UsageError(
            f"OUT_DIR: {out} already holds a data set ({len(old)} files: {', '.join(kinds)}); --force "
            f"replaces it (removes its {', '.join(DATASET_FILES)} and preview.png first)"
        )


def _run(args: argparse.Namespace) -> int:
    from dataclasses import replace
    from pathlib import Path

    from sdca_models.app.cli import UsageError
    from sdca_models.data.synthetic import SynthConfig, generate_dataset, preview, with_overrides

    _check_args(args)
    size = None
    if args.image_size is not None:
        size = (args.image_size[0], args.image_size[1])
    try:
        cfg = with_overrides(
            SynthConfig.preset(args.preset),
            num_scenes=args.num_scenes,
            images_per_scene=args.images_per_scene,
            seed=args.seed,
            image_size=size,
            sigma=args.sigma,
        )
    except ValueError as exc:  # a combination the options' own checks do not see
        raise UsageError(str(exc)) from None
    if args.no_compression:
        cfg = replace(cfg, compression=None)
    try:
        summary = generate_dataset(
            args.out_dir, cfg, workers=args.workers, progress=not args.quiet, overwrite=args.force
        )
    except (FileExistsError, NotADirectoryError) as exc:  # the folder changed since the checks
        raise UsageError(f"OUT_DIR: {exc}") from None
    except PermissionError as exc:
        raise UsageError(f"OUT_DIR: cannot write to {args.out_dir}: {exc.strerror}") from None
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
        "train/val/test) and synth_summary.json to OUT_DIR. An OUT_DIR that already holds a data set is "
        "refused unless --force.",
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
    p.add_argument(
        "--force",
        action="store_true",
        help="replace a data set already in OUT_DIR (its scene files, splits.json, synth_summary.json and "
        "preview.png are removed first, so two data sets never mix)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
