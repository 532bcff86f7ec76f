"""``sdca analyze IMAGE... --checkpoint CKPT``: social-distancing analysis of camera images.

For public-health readers with their own camera images: a trained BEV-Net predicts the camera pose (or
takes it from ``--height``/``--pitch``) and the BEV map of people; the analysis reports people in metres,
pairs closer than the safe distance, local and global risk and compliance shares, as pictures
(``pictures/*.png``), ``report.md``, ``summary.json``, ``images.json``, ``people.csv`` and ``pairs.csv``.

``images.json`` lists at most :data:`sdca_models.app.analytics.MAX_JSON_PAIRS` violating pairs per image
(the closest) with their total, ``pairs.csv`` every pair; pictures draw at most
:data:`~sdca_models.app.analytics.MAX_DRAWN_PAIRS` and say so. Images are scaled by their pixel type's
range (8 or 16 bits, floats in [0, 1]); user mistakes are one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import math

from sdca_models.app.cli import (
    UsageError,
    check_count,
    check_number,
    check_out_dir,
    checkpoint_magnification,
    load_model,
)

#: Errors that reading an image may raise for a file that is not a readable image (PIL, imageio).
_READ_ERRORS: tuple[type[BaseException], ...] = (OSError, ValueError, SyntaxError, RuntimeError)


def _to_unit_range(img, path):
    """Pixels as float64 in ``[0, 1]``, scaled by the dtype's range: unsigned integers by their maximum
    (``uint8`` by 255, ``uint16`` by 65535 = 257 × 255), booleans as 0/1, floats as they are if they lie in
    ``[0, 1]``. Anything else is refused: its range is unknown, and clipping it gives a wrong image."""
    import numpy as np

    if img.dtype == np.bool_:
        return img.astype(np.float64)
    if np.issubdtype(img.dtype, np.unsignedinteger):
        return img.astype(np.float64) / float(np.iinfo(img.dtype).max)
    if np.issubdtype(img.dtype, np.floating):
        lo, hi = (float(img.min()), float(img.max())) if img.size else (0.0, 0.0)
        if not (math.isfinite(lo) and math.isfinite(hi)) or lo < 0.0 or hi > 1.0:
            raise UsageError(
                f"{path}: a floating-point image must hold values in [0, 1], got values in [{lo:g}, {hi:g}]"
            )
        return img.astype(np.float64)
    raise UsageError(
        f"{path}: pixels of type {img.dtype} are not supported; expected unsigned integers (8 or 16 bits) "
        "or floating point in [0, 1]"
    )


def _load_image(path, size):
    """``path`` as ``(H, W, 3)`` uint8 RGB of ``size``: rescaled by its dtype's range
    (:func:`_to_unit_range`), grey replicated, alpha composited over white, resized bilinearly."""
    import numpy as np
    from PIL import Image
    from skimage import io, transform

    try:
        raw = io.imread(path)
    except Image.DecompressionBombError as exc:
        raise UsageError(f"{path}: refused to decode a very large image ({exc})") from None
    except _READ_ERRORS as exc:
        raise UsageError(f"{path}: cannot read the image: {exc}") from None
    img = _to_unit_range(np.asarray(raw), path)
    if img.ndim == 3 and img.shape[-1] in (2, 4):  # grey or colour with alpha: over a white background
        alpha = img[..., -1:]
        img = img[..., :-1] * alpha + (1.0 - alpha)
    if img.ndim == 3 and img.shape[-1] == 1:
        img = img[..., 0]
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=-1)
    if img.ndim != 3 or img.shape[-1] != 3 or 0 in img.shape:
        raise UsageError(
            f"{path}: expected a grey, RGB or RGBA image, got an array of shape {tuple(np.shape(raw))}"
        )
    if tuple(img.shape[:2]) != tuple(size):
        img = transform.resize(img, size, order=1, anti_aliasing=True, preserve_range=True)
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


def _check_args(args: argparse.Namespace) -> None:
    """Every user mistake named before a model is loaded or a file written."""
    from pathlib import Path

    if (args.height is None) != (args.pitch is None):
        raise UsageError("give both --height and --pitch, or neither (then the model predicts them)")
    if args.height is not None:
        check_number(
            "--height", args.height, "the camera height in metres", low=0.0, high=1000.0, low_open=True
        )
        check_number("--pitch", args.pitch, "the camera pitch below the horizon in degrees", low=0.1, high=90)
    from sdca_models.network.bevnet import STRIDE

    H, W = args.size
    if H < 4 * STRIDE or W < 4 * STRIDE or H % STRIDE or W % STRIDE:
        raise UsageError(f"--size: expected H W as multiples of {STRIDE}, at least {4 * STRIDE}, got {H} {W}")
    for name, deg in zip(("horizontal", "vertical"), args.fov, strict=True):
        check_number(
            "--fov",
            deg,
            f"the {name} field of view in degrees",
            low=0.0,
            high=180.0,
            low_open=True,
            high_open=True,
        )
    check_number("--safe-distance", args.safe_distance, "a distance in metres", low=0.0, low_open=True)
    check_number("--risk-threshold", args.risk_threshold, "a risk level", low=0.0, low_open=True)
    check_count("--pictures", args.pictures, 0, "the number of pictures to draw")
    check_out_dir("--out", args.out)
    if not Path(args.checkpoint).is_file():
        raise UsageError(f"--checkpoint: {args.checkpoint}: no such checkpoint file")
    for path in args.images:
        if not Path(path).is_file():
            what = "a folder" if Path(path).is_dir() else "no such file"
            raise UsageError(f"{path}: {what}; expected an image file (PNG, JPEG, ...)")


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import torch
    from tqdm import tqdm

    import sdca_geom as g
    from sdca_models.app import analytics as A
    from sdca_models.data import IMAGENET_MEAN, IMAGENET_STD
    from sdca_models.network.bevnet import density

    _check_args(args)
    model, ckpt = load_model("--checkpoint", args.checkpoint)
    model.eval()
    magnification = checkpoint_magnification(ckpt)
    H, W = args.size
    out = Path(args.out)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(3, 1, 1)
    fu = g.focal_from_fov(W, args.fov[0])
    fv = g.focal_from_fov(H, args.fov[1])
    reports, to_draw = [], []
    for i, path in enumerate(tqdm(args.images, desc="analyse", disable=args.quiet, leave=False)):
        img = _load_image(path, (H, W))
        x = ((torch.from_numpy(img).permute(2, 0, 1).float() / 255 - mean) / std)[None]
        given = args.height is not None
        cam = g.GroundCamera.create(
            args.height if given else 8.0, math.radians(args.pitch) if given else 0.6, fu, fv, W / 2, H / 2
        )
        with torch.no_grad():
            pred = model(x, cam, teacher_forcing=given)
        if not given:
            cam = cam.with_pose(pred["height"], pred["pitch"])
        bev = density(pred["bev_map"], magnification)
        name = Path(path).name
        (rep,) = A.analyze_bev_maps(
            bev, cam, names=[name], safe_distance=args.safe_distance, risk_threshold=args.risk_threshold
        )
        reports.append(rep)
        if len(to_draw) < args.pictures:
            to_draw.append((img, cam, bev.double(), rep, f"{i:03d}_{Path(path).stem}.png"))
    # Written once every image is read and analysed: a bad image leaves no half-written folder.
    pictures = [A.save_analysis_picture(*item[:4], out / "pictures" / item[4]) for item in to_draw]
    summary = A.summarize(reports)
    A.write_json(out / "summary.json", summary.to_dict())
    A.write_json(out / "images.json", [r.to_dict() for r in reports])
    A.write_text(out / "people.csv", A.people_csv(reports))
    A.write_text(out / "pairs.csv", A.pairs_csv(reports))
    A.save_risk_histogram(summary, out / "risk_histogram.png")
    pose = "given" if args.height is not None else "predicted by the model"
    rows = [
        f"| {r.image} | {r.camera_height_m:.2f} / {r.camera_pitch_deg:.1f} | {r.num_people} | "
        f"{r.num_in_violation} | {r.global_risk_per_m2:.4f} |"
        for r in reports
    ]
    text = "\n".join(
        [
            "# sdca analyze",
            "",
            f"{len(reports)} images, BEV-Net {Path(args.checkpoint).name}, camera pose {pose}, "
            f"safe distance {args.safe_distance:g} m.",
            "",
            summary.markdown(),
            "",
            "| image | camera h (m) / pitch (°) | people | closer than d0 to someone | global risk (1/m²) |",
            "|---|---|---:|---:|---:|",
            *rows,
            "",
        ]
    )
    A.write_text(out / "report.md", text)
    if not args.quiet:
        print(text)
        print(
            f"wrote {out}/report.md, summary.json, images.json, people.csv, pairs.csv and "
            f"{len(pictures)} pictures"
        )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "analyze",
        help="assess social distancing in camera images with a trained BEV-Net",
        description="Predict the camera pose and the BEV map of people in each image, then report people in "
        "metres, pairs closer than the safe distance, local/global risk and compliance, with pictures.",
    )
    p.add_argument("images", nargs="+", help="image files (PNG, JPEG, ...)")
    p.add_argument("--checkpoint", required=True, help="a BEV-Net checkpoint written by sdca train")
    p.add_argument("--out", default="sdca-analysis", help="output folder (default ./sdca-analysis)")
    p.add_argument(
        "--size",
        type=int,
        nargs=2,
        default=(384, 512),
        metavar=("H", "W"),
        help="image size the model runs at (default 384 512; multiples of 8, at least 32)",
    )
    p.add_argument(
        "--fov",
        type=float,
        nargs=2,
        default=(57.7, 44.6),
        metavar=("H_DEG", "V_DEG"),
        help="camera field of view, horizontal and vertical (default CityUHK-X's 57.7 44.6)",
    )
    p.add_argument("--height", type=float, help="known camera height in metres (with --pitch)")
    p.add_argument(
        "--pitch", type=float, help="known camera pitch below the horizon in degrees (with --height)"
    )
    p.add_argument("--safe-distance", type=float, default=1.5, help="metres (default 1.5)")
    p.add_argument("--risk-threshold", type=float, default=1.8, help="risk-mask threshold (default 1.8)")
    p.add_argument("--pictures", type=int, default=20, help="pictures to draw (default 20)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=_run)
