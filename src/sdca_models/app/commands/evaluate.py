"""``sdca evaluate [CHECKPOINT] --data DIR --split test [--baseline NAME]``: the Table 1 columns."""

from __future__ import annotations

import argparse
import json

from sdca_models.app.cli import (
    UsageError,
    check_count,
    check_device,
    check_number,
    check_out_dir,
    checkpoint_magnification,
    load_model,
)


def _check_args(args: argparse.Namespace, needs_model: bool) -> None:
    """Every user mistake named before a model or data set is loaded."""
    from pathlib import Path

    if needs_model and args.checkpoint is None:
        what = f"baseline {args.baseline!r}" if args.baseline else "evaluating a model"
        raise UsageError(f"CHECKPOINT: {what} needs a CHECKPOINT (a file written by sdca train)")
    if needs_model and not Path(args.checkpoint).is_file():
        raise UsageError(f"CHECKPOINT: {args.checkpoint}: no such checkpoint file")
    check_count("--batch-size", args.batch_size, 1, "images per batch")
    check_count("--max-images", args.max_images, 0, "the number of images to score, 0 for all")
    check_count("--pictures", args.pictures, 0, "the number of pictures to draw")
    check_number("--plane-height", args.plane_height, "the head plane in metres", low=0.0, high=10.0)
    check_number("--sigma", args.sigma, "a Gaussian sigma in BEV pixels", low=0.0, high=1000.0, low_open=True)
    check_number("--det-recall", args.det_recall, "a share of people", low=0.0, high=1.0)
    check_number("--det-occluded-recall", args.det_occluded_recall, "a share of people", low=0.0, high=1.0)
    check_number("--det-false-positives", args.det_false_positives, "boxes per image", low=0.0, high=1e4)
    check_number("--det-noise", args.det_noise, "a share of the box height", low=0.0, high=10.0)
    check_device("--device", args.device)
    if args.out is not None:
        check_out_dir("--out", args.out)
    if not Path(args.data).is_dir():
        raise UsageError(f"--data: {args.data} is not a folder (expected scene_NNN.h5 files and splits.json)")


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from sdca_models.data import CityUHKBEV
    from sdca_models.evaluation.baselines import BASELINES, MODEL_BASELINES, PseudoDetector
    from sdca_models.evaluation.evaluate import (
        baseline_predictor,
        evaluate,
        markdown_table,
        model_predictor,
        write_report,
    )
    from sdca_models.training.config import ConfigError, EvalConfig

    needs_model = args.baseline is None or args.baseline in MODEL_BASELINES
    _check_args(args, needs_model)
    hog = _det_hog(args) if args.baseline == "det-hog" else None
    detector = PseudoDetector(
        recall=args.det_recall,
        occluded_recall=args.det_occluded_recall,
        false_positives=args.det_false_positives,
        noise=args.det_noise,
        seed=args.det_seed,
    )
    try:
        cfg = EvalConfig(teacher_forcing=args.teacher_forcing, gt_from=args.gt_from)
        ds = CityUHKBEV(args.data, split=args.split, protocol=args.protocol, split_file=args.split_file)
    except (ConfigError, OSError, ValueError, KeyError) as exc:
        raise UsageError(f"--data: {exc}") from None
    if len(ds) == 0:
        raise UsageError(
            f"--split: the {args.protocol!r} protocol's part {args.split!r} of {args.data} holds no image"
        )
    model, ckpt, magnification = None, None, 100.0
    if needs_model:
        model, ckpt = load_model("CHECKPOINT", args.checkpoint, device=args.device)
        magnification = checkpoint_magnification(ckpt)
    if args.baseline is None:
        name = args.name or f"BEV-Net ({Path(args.checkpoint).name})"
        predictor = model_predictor(model, teacher_forcing=args.teacher_forcing, magnification=magnification)
    else:
        name = args.name or args.baseline
        opts = {"plane_height": args.plane_height, "sigma": args.sigma}
        if args.baseline in MODEL_BASELINES:
            opts["magnification"] = magnification
        if args.baseline.startswith("det-pseudo"):
            opts["detector"] = detector
        predictor = hog or baseline_predictor(args.baseline, model, **opts)
    if args.out is not None:
        out = Path(args.out)
    elif args.checkpoint is not None:
        out = (
            Path(args.checkpoint).parent
            / f"eval-{args.split}"
            / (args.baseline or Path(args.checkpoint).stem)
        )
    else:
        out = Path("eval") / f"{args.baseline}-{args.split}"
    result = evaluate(
        predictor,
        ds,
        name=name,
        cfg=cfg,
        batch_size=args.batch_size,
        max_images=args.max_images,
        pictures=args.pictures,
        picture_dir=out / "pictures",
        progress=not args.quiet,
    )
    info = {
        "checkpoint": str(args.checkpoint) if args.checkpoint else None,
        "baseline": args.baseline,
        "baseline_description": _baselines(BASELINES).get(args.baseline) if args.baseline else None,
        "data": str(args.data),
        "split": args.split,
        "protocol": args.protocol,
        "eval": {"teacher_forcing": cfg.teacher_forcing, "gt_from": cfg.gt_from},
    }
    if ckpt is not None:
        info["checkpoint_progress"] = {
            k: ckpt["progress"].get(k) for k in ("epoch", "step", "wall_time_s", "train_time_s", "finished")
        }
    write_report(result, out, info)
    if args.json:
        print(json.dumps({**result.to_json(), **info}, indent=2))
    else:
        print(markdown_table([result]), end="")
        extra = {k: v for k, v in result.extra.items() if k != "num_images"}
        if extra:
            print(" ".join(f"{k}={v:.4g}" for k, v in extra.items()))
        print(
            f"reports in {out}/ (metrics.json, table.md, per_image.csv"
            + (", pictures/)" if args.pictures else ")")
        )
    return 0


def _baselines(evaluation_rows: dict[str, str]) -> dict[str, str]:
    """The evaluation room's baselines and the application room's (``det-hog``: a detector's boxes)."""
    from sdca_models.app.detectors.baseline import APP_BASELINES

    return {**evaluation_rows, **APP_BASELINES}


def _det_hog(args: argparse.Namespace):
    """The det-hog predictor (sdca_models.app.detectors.baseline), or one line when OpenCV is missing."""
    from sdca_models.app.detectors.baseline import det_hog_predictor

    check_number("--hog-upscale", args.hog_upscale, "an image scale factor", low=0.0, high=8.0, low_open=True)
    try:
        return det_hog_predictor(sigma=args.sigma, upscale=args.hog_upscale)
    except ImportError as exc:
        raise UsageError(f"--baseline det-hog: {exc}") from None


def register(sub: argparse._SubParsersAction) -> None:
    from sdca_models.evaluation import baselines

    rows = _baselines(baselines.BASELINES)

    p = sub.add_parser(
        "evaluate",
        help="score a checkpoint or a baseline on a split: Table 1 columns (markdown, JSON, per-image CSV)",
        description="Run a BEV-Net checkpoint or a baseline over a split and report BEV MSE, Chamfer D, "
        "local risk IoU and global risk MSE (sdca_geom.evaluate_sdca). Baselines: "
        + "; ".join(f"{k}: {v}" for k, v in rows.items()),
    )
    p.add_argument(
        "checkpoint",
        metavar="CHECKPOINT",
        nargs="?",
        default=None,
        help="a checkpoint (last.pt, best.pt, epoch_NNNN.pt); optional for model-free baselines",
    )
    p.add_argument("--data", required=True, help="folder of scene_NNN.h5 files and splits.json")
    p.add_argument("--split", default="test", help="part of the split file (default test)")
    p.add_argument("--protocol", default="mixed", choices=["mixed", "scene"])
    p.add_argument("--split-file", default=None)
    p.add_argument("--baseline", default=None, choices=sorted(rows))
    p.add_argument("--plane-height", type=float, default=1.75, help="head plane of the CC baselines (m)")
    p.add_argument(
        "--sigma", type=float, default=5.0, help="BEV sigma (px) of cc-oracle-points and the det rows"
    )
    det = p.add_argument_group("pseudo-detector of the det-pseudo rows (docs/training.md)")
    det.add_argument("--det-recall", type=float, default=0.85, help="share of people found (0.85)")
    det.add_argument(
        "--det-occluded-recall", type=float, default=0.5, help="share found when the feet are hidden (0.5)"
    )
    det.add_argument(
        "--det-false-positives", type=float, default=0.5, help="false boxes per image, mean (0.5)"
    )
    det.add_argument(
        "--det-noise", type=float, default=0.05, help="box-edge noise, share of the box height (0.05)"
    )
    det.add_argument("--det-seed", type=int, default=0, help="random seed (0)")
    p.add_argument("--hog-upscale", type=float, default=3.0, help="det-hog: scale the image before HOG (3)")
    p.add_argument("--teacher-forcing", action="store_true", help="warp with the GT pose (diagnostic)")
    p.add_argument(
        "--gt-from",
        default="points",
        choices=["points", "peaks"],
        help="Chamfer ground truth: annotated feet points (default) or GT map peaks",
    )
    p.add_argument("--pictures", type=int, default=0, metavar="N", help="draw the first N images")
    p.add_argument("--out", default=None, help="report folder")
    p.add_argument("--name", default=None, help="method name in the table")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--max-images", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", action="store_true", help="print JSON instead of the markdown row")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_run)
