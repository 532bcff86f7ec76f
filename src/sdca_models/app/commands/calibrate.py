"""``sdca calibrate head-feet|ground-points|model``: a camera's height and pitch, with their uncertainty.

* ``head-feet PAIRS.csv``: from the heads and feet of the people in the images of one fixed camera
  (CityUHK-X-BEV annotation CSV or ``image,head_u,head_v,feet_u,feet_v``), assuming a head height.
* ``ground-points POINTS.csv``: from four or more ground points with metric coordinates (``u,v,x_m,y_m``).
* ``model IMAGE... --checkpoint CKPT``: BEV-Net's pose branch over several frames, pooled (median).

Each writes the calibration file (``--out``, JSON, ``docs/calibration.md``) and a picture next to it (the
metric ground grid and 1.5 m circles around people's feet drawn through the calibration, with the
fitted heads against the annotated ones), and prints a summary. ``sdca analyze --calibration`` reads
the file.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from sdca_models.app.cli import UsageError

SAFE_DISTANCE = 1.5


# --------------------------------------------------------------------------------------------------
# Arguments shared by the subcommands.
# --------------------------------------------------------------------------------------------------


def _intrinsics(args: argparse.Namespace, image_size: tuple[int, int]) -> tuple[float, float, float, float]:
    import sdca_geom as g

    H, W = image_size
    if args.focal is not None:
        fu, fv = args.focal
        if not all(math.isfinite(f) and f > 0 for f in (fu, fv)):
            raise UsageError(f"--focal: expected two focal lengths in pixels > 0, got {fu:g} {fv:g}")
    else:
        fov = args.fov if args.fov is not None else g.CITYUHK_FOV_DEG
        if not all(math.isfinite(a) and 0 < a < 180 for a in fov):
            raise UsageError(f"--fov: expected two angles in degrees in (0, 180), got {fov[0]:g} {fov[1]:g}")
        fu, fv = g.focal_from_fov(W, fov[0]), g.focal_from_fov(H, fov[1])
    if args.principal is not None:
        uc, vc = args.principal
        if not all(math.isfinite(c) for c in (uc, vc)):
            raise UsageError("--principal: expected two finite pixel coordinates")
    else:
        uc, vc = W / 2.0, H / 2.0
    return float(fu), float(fv), float(uc), float(vc)


def _image_size(args: argparse.Namespace) -> tuple[int, int]:
    H, W = args.image_size
    if H < 2 or W < 2:
        raise UsageError(f"--image-size: expected two integers H W >= 2, got {H} {W}")
    return int(H), int(W)


def _out_path(args: argparse.Namespace, inputs: list[Path]) -> Path:
    out = Path(args.out)
    if out.exists() and out.is_dir():
        raise UsageError(f"--out: {out} is a folder; expected a file name such as calib.json")
    for p in inputs:
        if p.exists() and out.exists() and out.resolve() == p.resolve():
            raise UsageError(f"--out: {out} is an input file; choose another name")
    return out


def _load_rgb(path: str | Path, size: tuple[int, int] | None = None):
    import numpy as np
    from skimage import io, transform
    from skimage.color import gray2rgb, rgba2rgb

    try:
        img = io.imread(path)
    except (OSError, ValueError) as exc:
        raise UsageError(f"{path}: cannot read the image: {exc}") from None
    if img.ndim == 2:
        img = gray2rgb(img)
    elif img.ndim == 3 and img.shape[-1] == 4:
        img = (rgba2rgb(img) * 255).round().astype(np.uint8)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise UsageError(f"{path}: expected an RGB image, got an array of shape {img.shape}")
    if size is not None and tuple(img.shape[:2]) != tuple(size):
        img = transform.resize(img, size, order=1, anti_aliasing=True, preserve_range=True)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _background(args: argparse.Namespace, image_size: tuple[int, int]):
    """The ``--image`` (checked against ``--image-size``) or None for a plain canvas."""
    if getattr(args, "image", None) is None:
        return None
    img = _load_rgb(args.image)
    if tuple(img.shape[:2]) != tuple(image_size):
        raise UsageError(
            f"--image: {args.image} is {img.shape[0]}x{img.shape[1]} but --image-size is "
            f"{image_size[0]}x{image_size[1]}"
        )
    return img


# --------------------------------------------------------------------------------------------------
# The picture.
# --------------------------------------------------------------------------------------------------


def _visible_ground(cam, image_size: tuple[int, int]) -> tuple[float, float, float, float]:
    """A box ``(x0, x1, y0, y1)`` in metres that covers the ground seen by the image (capped far away)."""
    import torch

    H, W = image_size
    h, th = float(cam.height[0]), float(cam.pitch[0])
    fv, vc = float(cam.fv[0]), float(cam.vc[0])
    v_hor = vc - fv * math.tan(th) if th < math.pi / 2 - 1e-9 else -math.inf  # the horizon's row
    v_far = max(v_hor + 0.08 * H, -0.5)  # stop where the 1 m lines would crowd the horizon
    corners = torch.tensor(
        [[[-0.5, H - 0.5], [W - 0.5, H - 0.5], [-0.5, v_far], [W - 0.5, v_far], [W / 2, v_far]]],
        dtype=torch.float64,
    )
    xy, ok = cam.image_to_world(corners)
    xy = xy[0][ok[0]]
    if xy.numel() == 0:
        return 0.0, 10.0 * h, -5.0 * h, 5.0 * h
    cap = max(60.0, 8.0 * h)
    x0 = max(0.0, float(xy[:, 0].min()))
    x1 = min(float(xy[:, 0].max()), x0 + cap)
    ylim = min(float(xy[:, 1].abs().max()), cap)
    return math.floor(x0), math.ceil(x1), -math.ceil(ylim), math.ceil(ylim)


def save_calibration_picture(
    calibration,
    path: str | Path,
    image_size: tuple[int, int],
    image=None,
    head=None,
    feet=None,
    title: str | None = None,
    safe_distance: float = SAFE_DISTANCE,
) -> Path:
    """Draw the calibration over the image (or a plain canvas) and save a PNG.

    The metric ground grid (1 m lines, labels every 5 m), a ``safe_distance`` circle on the ground around
    each person's feet, and, for head/feet pairs, the annotated heads (circles) against the heads the
    calibration predicts from the feet (crosses, joined to the feet) — a wrong calibration shows as bent
    circles, a skewed grid and heads off their marks.

    Args:
        calibration: a :class:`sdca_geom.Calibration` for pixels of ``image_size``.
        image: ``(H, W, 3)`` uint8 or None. head, feet: ``(N, 2)`` pixels ``(u, v)`` or None.
    """
    import numpy as np
    import torch

    import sdca_geom as g
    from sdca_models.plotting import plt, save_figure

    H, W = image_size
    cam = calibration.camera()
    P = plt()
    fig, ax = P.subplots(figsize=(9.0, 9.0 * H / W))
    if image is not None:
        ax.imshow(image, extent=(-0.5, W - 0.5, H - 0.5, -0.5))
    else:
        ax.add_patch(P.Rectangle((-0.5, -0.5), W, H, color="0.93", zorder=0))

    def project(xy: np.ndarray) -> np.ndarray:
        uv, ok = cam.world_to_image(torch.as_tensor(xy, dtype=torch.float64)[None])
        uv = uv[0].numpy().copy()
        uv[~ok[0].numpy()] = np.nan
        return uv

    x0, x1, y0, y1 = _visible_ground(cam, image_size)
    # All grid lines in one projection: lines of constant x (forward), then of constant y (across).
    n = 200
    gx = np.arange(int(x0), int(x1) + 1)
    gy = np.arange(int(y0), int(y1) + 1)
    ys, xs = np.linspace(y0, y1, n), np.linspace(x0, x1, n)
    lines_x = np.stack([np.repeat(gx[:, None], n, 1), np.broadcast_to(ys, (len(gx), n))], -1)
    lines_y = np.stack([np.broadcast_to(xs, (len(gy), n)), np.repeat(gy[:, None], n, 1)], -1)
    uv = project(np.concatenate([lines_x, lines_y]).reshape(-1, 2)).reshape(-1, n, 2)
    for k, value in enumerate(np.concatenate([gx, gy])):
        major = value % 5 == 0
        ax.plot(
            uv[k, :, 0], uv[k, :, 1], color="tab:cyan", lw=1.0 if major else 0.4, alpha=0.9 if major else 0.6
        )
    labels = gx[gx % 5 == 0]
    if len(labels):
        at = project(np.stack([labels, np.zeros(len(labels))], -1).astype(np.float64))
        for x, (u, v) in zip(labels, at, strict=True):
            if np.isfinite(u) and -0.5 <= u <= W - 0.5 and -0.5 <= v <= H - 0.5:
                ax.text(u, v, f"{x} m", color="tab:cyan", fontsize=7, ha="left", va="bottom")
    if feet is not None and len(feet):
        ft = torch.as_tensor(np.asarray(feet), dtype=torch.float64)
        ground, ok = cam.image_to_world(ft[None])
        ground, ok = ground[0].numpy(), ok[0].numpy()
        a = np.linspace(0, 2 * math.pi, 49)
        ring = np.stack([np.cos(a), np.sin(a)], -1) * safe_distance
        if ok.any():
            circles = project((ground[ok][:, None, :] + ring[None]).reshape(-1, 2)).reshape(-1, len(a), 2)
            for c in circles:
                ax.plot(c[:, 0], c[:, 1], color="tab:orange", lw=0.8)
        ax.plot(ft[:, 0], ft[:, 1], ".", color="tab:orange", ms=3)
        if head is not None:
            hd = np.asarray(head)
            pred = g.predict_heads(calibration, ft).numpy()
            for f, p in zip(ft.numpy(), pred, strict=True):
                ax.plot([f[0], p[0]], [f[1], p[1]], color="tab:red", lw=0.6, alpha=0.7)
            ax.plot(hd[:, 0], hd[:, 1], "o", mfc="none", mec="yellow", ms=6, label="annotated head")
            ax.plot(pred[:, 0], pred[:, 1], "x", color="tab:red", ms=5, label="head from feet (fit)")
            ax.legend(loc="lower right", fontsize=7, framealpha=0.7)
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    c = calibration
    ax.set_title(
        title
        or (
            f"{c.method}: height {c.height:.2f} ± {c.height_sd:.2f} m, pitch {math.degrees(c.pitch):.2f} ± "
            f"{math.degrees(c.pitch_sd):.2f}°; grid 1 m, circles {safe_distance:g} m"
        ),
        fontsize=9,
    )
    return save_figure(fig, path)


# --------------------------------------------------------------------------------------------------
# Subcommands.
# --------------------------------------------------------------------------------------------------


def _summary(c, out: Path, picture: Path) -> str:
    lines = [
        f"sdca calibrate {c.method}: height {c.height:.3f} ± {c.height_sd:.3f} m, pitch "
        f"{math.degrees(c.pitch):.2f} ± {math.degrees(c.pitch_sd):.2f}° (correlation {c.correlation:+.2f}); "
        f"{c.n_inliers}/{c.n_pairs} inliers, rms {c.rms_px:.2f} px",
    ]
    spread = c.extra.get("per_image_spread")
    if spread:
        lines.append(
            f"  per image ({spread['n_images']} images): height sd {spread['height_sd_m']:.3f} m, "
            f"pitch sd {spread['pitch_sd_deg']:.2f}°"
        )
    lines += [f"  warning: {w}" for w in c.warnings]
    lines.append(f"wrote {out} and {picture}")
    return "\n".join(lines)


def _picture_path(args: argparse.Namespace, out: Path) -> Path:
    return Path(args.picture) if getattr(args, "picture", None) else out.with_suffix(".png")


def _run_head_feet(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np
    import torch

    import sdca_geom as g
    from sdca_models.app.calibration_file import check_inside, read_pairs_csv, save_calibration

    size = _image_size(args)
    fu, fv, uc, vc = _intrinsics(args, size)
    src = Path(args.pairs)
    out = _out_path(args, [src])
    if not (math.isfinite(args.head_height) and 0.2 <= args.head_height <= 3.0):
        raise UsageError(f"--head-height: expected metres in [0.2, 3], got {args.head_height:g}")
    if not (math.isfinite(args.head_height_sd) and 0 <= args.head_height_sd <= 1.0):
        raise UsageError(f"--head-height-sd: expected metres in [0, 1], got {args.head_height_sd:g}")
    pairs = read_pairs_csv(src, all_types=args.all_types)
    check_inside(pairs.head, pairs.lines, size, src, "head")
    check_inside(pairs.feet, pairs.lines, size, src, "feet")
    background = _background(args, size)
    kw = {"head_height": args.head_height, "head_height_sd": args.head_height_sd}
    head = torch.from_numpy(pairs.head)
    feet = torch.from_numpy(pairs.feet)
    try:
        cal = g.calibrate_head_feet(head, feet, fu, fv, uc, vc, groups=pairs.image, **kw)
    except ValueError as exc:
        raise UsageError(f"{src}: {exc}") from None
    extra = dict(cal.extra)
    extra["source"] = src.name
    extra["n_images"] = len(pairs.images)
    if pairs.kind == "cityuhk":
        extra["types"] = "Valid and Estimation" if args.all_types else "Valid"
    if args.per_image:
        counts = np.bincount(pairs.image, minlength=len(pairs.images))
        keep = [i for i, n in enumerate(counts) if n >= 2]
        if keep:
            K = int(counts.max())
            hb = torch.zeros(len(keep), K, 2, dtype=torch.float64)
            fb = torch.zeros(len(keep), K, 2, dtype=torch.float64)
            vb = torch.zeros(len(keep), K, dtype=torch.bool)
            for j, i in enumerate(keep):
                sel = pairs.image == i
                n = int(sel.sum())
                hb[j, :n], fb[j, :n], vb[j, :n] = head[sel], feet[sel], True
            per = g.calibrate_head_feet_batch(hb, fb, fu, fv, uc, vc, valid=vb, **kw)
            rows = [
                {
                    "image": pairs.images[i],
                    "n_pairs": c.n_pairs,
                    "height_m": c.height,
                    "pitch_deg": math.degrees(c.pitch),
                    "height_sd_m": c.height_sd,
                    "pitch_sd_deg": math.degrees(c.pitch_sd),
                    "rms_px": c.rms_px,
                }
                for i, c in zip(keep, per, strict=True)
            ]
            hs = np.array([r["height_m"] for r in rows])
            ps = np.array([r["pitch_deg"] for r in rows])
            extra["per_image"] = rows
            extra["per_image_spread"] = {
                "n_images": len(rows),
                "height_median_m": float(np.median(hs)),
                "pitch_median_deg": float(np.median(ps)),
                "height_sd_m": float(hs.std(ddof=1)) if len(rows) > 1 else 0.0,
                "pitch_sd_deg": float(ps.std(ddof=1)) if len(rows) > 1 else 0.0,
            }
    cal = dataclasses.replace(cal, image_size=size, extra=extra)
    save_calibration(out, cal)
    # The picture shows one image's people: the --image's own (by file name) or the first image's.
    pick = 0
    if args.image is not None and Path(args.image).name in pairs.images:
        pick = pairs.images.index(Path(args.image).name)
    sel = pairs.image == pick
    picture = save_calibration_picture(
        cal, _picture_path(args, out), size, background, pairs.head[sel], pairs.feet[sel]
    )
    if not args.quiet:
        print(_summary(cal, out, picture))
    return 0


def _run_ground_points(args: argparse.Namespace) -> int:
    import dataclasses

    import torch

    import sdca_geom as g
    from sdca_models.app.calibration_file import check_inside, read_ground_points_csv, save_calibration

    size = _image_size(args)
    fu, fv, uc, vc = _intrinsics(args, size)
    src = Path(args.points)
    out = _out_path(args, [src])
    pts = read_ground_points_csv(src)
    if len(pts.uv) < 4:
        raise UsageError(f"{src}: at least 4 ground points are needed, got {len(pts.uv)}")
    check_inside(pts.uv, pts.lines, size, src, "point")
    background = _background(args, size)
    try:
        cal = g.calibrate_ground_points(torch.from_numpy(pts.uv), torch.from_numpy(pts.xy), fu, fv, uc, vc)
    except ValueError as exc:
        raise UsageError(f"{src}: {exc}") from None
    cal = dataclasses.replace(cal, image_size=size, extra={**cal.extra, "source": src.name})
    save_calibration(out, cal)
    picture = save_calibration_picture(cal, _picture_path(args, out), size, background, None, pts.uv)
    if not args.quiet:
        print(_summary(cal, out, picture))
    return 0


def _run_model(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    import sdca_geom as g
    from sdca_geom.calibration import STATED_PITCH_RANGE_DEG
    from sdca_models.app.calibration_file import save_calibration
    from sdca_models.app.cli import load_model
    from sdca_models.data import IMAGENET_MEAN, IMAGENET_STD

    out = _out_path(args, [Path(p) for p in args.images])
    H, W = args.size
    if H % 8 or W % 8 or H < 8 or W < 8:
        raise UsageError(f"--size: expected multiples of 8, got {H} {W}")
    model, _ = load_model("--checkpoint", args.checkpoint)
    model.eval()
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(3, 1, 1)
    native = None
    heights, pitches, first = [], [], None
    for p in args.images:
        raw = _load_rgb(p)
        if native is None:
            native, first = tuple(raw.shape[:2]), raw
        elif tuple(raw.shape[:2]) != native:
            raise UsageError(
                f"{p}: is {raw.shape[0]}x{raw.shape[1]} but {args.images[0]} is {native[0]}x{native[1]}; "
                "the frames of one camera share a size"
            )
        img = _load_rgb(p, (H, W)) if tuple(raw.shape[:2]) != (H, W) else raw
        x = ((torch.from_numpy(img).permute(2, 0, 1).float() / 255 - mean) / std)[None]
        with torch.no_grad():
            h, th = model.pose(x)
        heights.append(float(h[0]))
        pitches.append(float(th[0]))
    size = (int(native[0]), int(native[1]))
    fu, fv, uc, vc = _intrinsics(args, size)
    hs, ts = np.array(heights), np.array(pitches)
    n = len(hs)
    if n > 1:
        # Spread of the per-frame predictions (robust: 1.4826 MAD, never below the plain sd's tenth).
        def spread(x):
            return max(1.4826 * float(np.median(np.abs(x - np.median(x)))), 0.1 * float(x.std(ddof=1)))

        sd_h, sd_t = spread(hs), spread(ts)
        corr = float(np.corrcoef(hs, ts)[0, 1]) if hs.std() > 0 and ts.std() > 0 else 0.0
    else:
        sd_h = sd_t = corr = 0.0
    warns = []
    if n < 3:
        warns.append(f"only {n} frame(s): the spread of the pose branch is not known")
    else:
        warns.append("sd is the spread of the per-frame predictions, not the model's error on this camera")
    hm, tm = float(np.median(hs)), float(np.median(ts))
    lo, hi = STATED_PITCH_RANGE_DEG
    if not lo <= math.degrees(tm) <= hi:
        warns.append(f"pitch {math.degrees(tm):.1f}° is outside the CityUHK-X stated range {lo:g}°–{hi:g}°")
    c = corr * sd_h * sd_t
    cal = g.Calibration(
        height=hm,
        pitch=tm,
        covariance=torch.tensor([[sd_h**2, c], [c, sd_t**2]], dtype=torch.float64),
        fu=fu,
        fv=fv,
        uc=uc,
        vc=vc,
        image_size=size,
        method="model",
        n_pairs=n,
        inliers=torch.ones(n, dtype=torch.bool),
        rms_px=0.0,
        warnings=tuple(warns),
        extra={
            "checkpoint": Path(args.checkpoint).name,
            "per_image": [
                {"image": Path(p).name, "height_m": a, "pitch_deg": math.degrees(b)}
                for p, a, b in zip(args.images, heights, pitches, strict=True)
            ],
        },
    )
    save_calibration(out, cal)
    picture = save_calibration_picture(cal, _picture_path(args, out), size, first)
    if not args.quiet:
        print(_summary(cal, out, picture))
    return 0


def _common(p: argparse.ArgumentParser, image_size: bool = True) -> None:
    if image_size:
        p.add_argument(
            "--image-size",
            type=int,
            nargs=2,
            required=True,
            metavar=("H", "W"),
            help="rows and columns of the images the pixel coordinates refer to (CityUHK-X: 1536 2048)",
        )
    k = p.add_mutually_exclusive_group()
    k.add_argument(
        "--fov",
        type=float,
        nargs=2,
        metavar=("FU_DEG", "FV_DEG"),
        help="field of view, horizontal and vertical, degrees (default CityUHK-X's 57.7 44.6)",
    )
    k.add_argument("--focal", type=float, nargs=2, metavar=("FU", "FV"), help="focal lengths in pixels")
    p.add_argument(
        "--principal", type=float, nargs=2, metavar=("UC", "VC"), help="principal point (default the centre)"
    )
    p.add_argument("--out", required=True, help="the calibration file to write (JSON)")
    p.add_argument("--picture", help="the picture to write (default: --out with .png)")
    p.add_argument("--quiet", action="store_true")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="estimate a camera's height and pitch (with uncertainty) from people, ground points or a model",
        description="Calibrate a fixed camera: height and pitch with their standard deviations, written as "
        "a calibration file (docs/calibration.md) that sdca analyze --calibration uses, and a picture.",
    )
    how = p.add_subparsers(dest="method", metavar="METHOD", required=True)

    hf = how.add_parser(
        "head-feet",
        help="from people's heads and feet (one fixed camera, all images of the file pooled)",
        description="Fit the camera so that a point --head-height above each person's feet projects onto "
        "their head. Reads the CityUHK-X-BEV annotation CSV (url,source,head,feet,type with '(row, col)' "
        "tuples; Valid pairs unless --all-types) or image,head_u,head_v,feet_u,feet_v.",
    )
    hf.add_argument("pairs", metavar="PAIRS.csv")
    _common(hf)
    from sdca_geom.calibration import HEAD_CENTRE_HEIGHT_M  # the one definition, shared with sdca analyze

    hf.add_argument(
        "--head-height",
        type=float,
        default=HEAD_CENTRE_HEIGHT_M,
        help="height of the annotated head points above the ground, metres (default "
        f"{HEAD_CENTRE_HEIGHT_M:.2f}: head centres; 1.75 for the paper's pedestrian-height convention)",
    )
    hf.add_argument(
        "--head-height-sd", type=float, default=0.07, help="spread of people's head heights, metres (0.07)"
    )
    hf.add_argument("--all-types", action="store_true", help="include pairs with estimated (occluded) feet")
    hf.add_argument(
        "--per-image", action="store_true", help="also fit each image alone and report the spread"
    )
    hf.add_argument("--image", help="an image of the camera to draw on (default a plain canvas)")
    hf.set_defaults(func=_run_head_feet)

    gp = how.add_parser(
        "ground-points",
        help="from 4 or more ground points with metric coordinates (u,v,x_m,y_m)",
        description="Fit the camera to ground points whose coordinates are known in metres in any planar "
        "frame (a floor plan: origin, rotation and handedness are free).",
    )
    gp.add_argument("points", metavar="POINTS.csv")
    _common(gp)
    gp.add_argument("--image", help="an image of the camera to draw on (default a plain canvas)")
    gp.set_defaults(func=_run_ground_points)

    md = how.add_parser(
        "model",
        help="from BEV-Net's pose branch over several frames of one camera (median)",
        description="Predict the pose of every frame with a trained BEV-Net and pool them (median, with the "
        "spread of the frames).",
    )
    md.add_argument("images", nargs="+", metavar="IMAGE")
    md.add_argument("--checkpoint", required=True, help="a BEV-Net checkpoint written by sdca train")
    md.add_argument(
        "--size",
        type=int,
        nargs=2,
        default=(384, 512),
        metavar=("H", "W"),
        help="size the model runs at (default 384 512)",
    )
    _common(md, image_size=False)
    md.set_defaults(func=_run_model)
