"""``sdca analyze IMAGE... [--checkpoint CKPT]``: social-distancing analysis of camera images.

For public-health readers with their own camera images: a trained BEV-Net (``--checkpoint``, else the shipped
one, trained on synthetic scenes: it says so once) predicts the camera pose (or takes it from
``--height``/``--pitch`` or ``--calibration``) and the BEV map of people; or the people come from the
user's detections (``--points``) or OpenCV's HOG detector (``--detector hog``). The analysis reports people
in metres, pairs closer than the safe distance, local and global risk and compliance shares, as pictures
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
    DEFAULT_MODEL_SIZE,
    UsageError,
    check_count,
    check_number,
    check_out_dir,
    checkpoint_magnification,
    load_model,
    load_shipped,
    model_image_size,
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


def _load_image(path, size=None, with_native_size=False):
    """``path`` as ``(H, W, 3)`` uint8 RGB of ``size``: rescaled by its dtype's range
    (:func:`_to_unit_range`), grey replicated, alpha composited over white, resized bilinearly (not
    resized when ``size`` is None). With ``with_native_size``: ``(image, (H0, W0))``, the file's own size."""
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
    native = (int(img.shape[0]), int(img.shape[1]))
    if size is not None and tuple(img.shape[:2]) != tuple(size):
        img = transform.resize(img, size, order=1, anti_aliasing=True, preserve_range=True)
    out = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
    return (out, native) if with_native_size else out


#: File suffixes taken for videos (analysed frame by frame with ``--every``).
VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".avi", ".mkv", ".webm", ".mpg", ".mpeg", ".wmv", ".flv")


def _check_args(args: argparse.Namespace) -> None:
    """Every user mistake in the arguments named before a file is read, a model loaded or a file written."""
    from pathlib import Path

    if args.points is not None and args.detector is not None:
        raise UsageError("--points and --detector: give your own detections or a detector, not both")
    points = args.points is not None or args.detector is not None
    if (args.height is None) != (args.pitch is None):
        raise UsageError("give both --height and --pitch, or neither (then the model predicts them)")
    given = args.height is not None
    sources = [
        flag
        for flag, on in (
            ("--height/--pitch", given),
            ("--calibration", args.calibration is not None),
            ("--self-calibrate", args.self_calibrate),
        )
        if on
    ]
    if len(sources) > 1:
        raise UsageError(f"{' and '.join(sources)}: give one source of the camera pose, not several")
    if given:
        check_number(
            "--height", args.height, "the camera height in metres", low=0.0, high=1000.0, low_open=True
        )
        check_number("--pitch", args.pitch, "the camera pitch below the horizon in degrees", low=0.1, high=90)
    if args.fov is not None:
        if args.calibration is not None:
            raise UsageError("--fov: the calibration file gives the intrinsics; leave out --fov")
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
    if args.head_height is not None:
        check_number("--head-height", args.head_height, "metres", low=0.2, high=3.0)
    check_number("--head-height-sd", args.head_height_sd, "metres", low=0.0, high=1.0)
    if args.image_size is not None and (args.image_size[0] < 2 or args.image_size[1] < 2):
        raise UsageError(
            f"--image-size: expected H W, integers >= 2, got {args.image_size[0]} {args.image_size[1]}"
        )
    if args.bev_size is not None and (args.bev_size[0] < 8 or args.bev_size[1] < 8):
        raise UsageError(
            f"--bev-size: expected H_B W_B, integers >= 8, got {args.bev_size[0]} {args.bev_size[1]}"
        )
    check_out_dir("--out", args.out)
    videos = [p for p in args.images if Path(p).suffix.lower() in VIDEO_SUFFIXES]
    if args.every is not None:
        check_number("--every", args.every, "the seconds between analysed frames", low=0.0, low_open=True)
        if len(args.images) != 1:
            raise UsageError(f"--every: expected one video file, got {len(args.images)} inputs")
        if args.points is not None:
            raise UsageError("--every: a video is analysed by a model or --detector hog, not --points")
    elif videos:
        raise UsageError(f"{videos[0]}: a video; give --every SECONDS to analyse its frames")
    if points:
        flag = "--points" if args.points is not None else "--detector"
        if args.checkpoint is not None:
            raise UsageError(f"--checkpoint: {flag} analyses people without a model; leave it out")
        if args.detector is not None:
            hog_upscale(args.hog_upscale, HOG_AUTO_ROWS)  # refuse a bad factor before reading anything
            if not args.images:
                raise UsageError("--detector: give the images (or the video) to detect people in")
            if not sources:  # no pose given: calibrate from the detected people
                args.self_calibrate = True
        elif not sources:
            raise UsageError(
                "--points: give the camera: --calibration calib.json, --height H --pitch DEG, or "
                "--self-calibrate (with boxes or head/feet points)"
            )
        if args.points is not None and not Path(args.points).is_file():
            raise UsageError(f"--points: {args.points}: no such file")
    else:
        if args.self_calibrate:
            raise UsageError(
                "--self-calibrate: needs --points PEOPLE.csv with boxes or head/feet points, or --detector"
            )
        for flag, v in (("--image-size", args.image_size), ("--bev-size", args.bev_size)):
            if v is not None:
                raise UsageError(f"{flag}: only with --points (the model runs at --size)")
        if not args.images:
            raise UsageError("give one or more images (or --points PEOPLE.csv)")
        from sdca_models.network.bevnet import STRIDE

        if args.size is not None:
            H, W = args.size
            if H < 4 * STRIDE or W < 4 * STRIDE or H % STRIDE or W % STRIDE:
                raise UsageError(
                    f"--size: expected H W as multiples of {STRIDE}, at least {4 * STRIDE}, got {H} {W}"
                )
        if args.checkpoint is not None and not Path(args.checkpoint).is_file():
            raise UsageError(f"--checkpoint: {args.checkpoint}: no such checkpoint file")
    if args.min_score is not None:
        if not points:
            raise UsageError("--min-score: only with --points boxes or --detector (a score per box)")
        check_number("--min-score", args.min_score, "a box score", low=-1e9, high=1e9)
    if args.head_height is not None and not args.self_calibrate:
        raise UsageError("--head-height: only with --self-calibrate (the prior of the self-calibration)")
    if args.calibration is not None and not Path(args.calibration).is_file():
        raise UsageError(f"--calibration: {args.calibration}: no such file")
    for path in args.images:
        if not Path(path).is_file():
            what = "a folder" if Path(path).is_dir() else "no such file"
            raise UsageError(f"{path}: {what}; expected an image file (PNG, JPEG, ...)")


def _load_calibration(args: argparse.Namespace):
    from sdca_models.app.calibration_file import load_calibration

    try:
        return load_calibration(args.calibration)
    except UsageError as exc:
        raise UsageError(f"--calibration: {exc}") from None


def _calibration_camera(cal, size: tuple[int, int], what: str):
    """The calibration's camera for images of ``size``: the same size, or a resized copy (same aspect)."""
    if cal.image_size is None or tuple(cal.image_size) == tuple(size):
        return cal.camera()
    H0, W0 = cal.image_size
    H, W = size
    if abs(H / W - H0 / W0) > 0.01 * H0 / W0:
        raise UsageError(
            f"--calibration: it was made for {H0}x{W0} images but {what} is {H}x{W}, another shape; "
            "a calibration holds for its own camera's images (or resized copies of them)"
        )
    return cal.camera(size)


def _intrinsics(args: argparse.Namespace, size: tuple[int, int]) -> tuple[float, float, float, float]:
    import sdca_geom as g

    H, W = size
    fov = args.fov if args.fov is not None else g.CITYUHK_FOV_DEG
    return g.focal_from_fov(W, fov[0]), g.focal_from_fov(H, fov[1]), W / 2.0, H / 2.0


class _Outputs:
    """The output folder, written all at once: every file is made in a hidden folder beside ``--out``
    and moved into it only when all are made, so a failure leaves ``--out`` as it was."""

    def __init__(self, out):
        import os
        import tempfile
        from pathlib import Path

        self.out = Path(out)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(
            tempfile.mkdtemp(prefix=f".{self.out.name}.partial-{os.getpid()}-", dir=self.out.parent)
        )

    def path(self, rel: str):
        p = self.tmp / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def commit(self) -> None:
        import os
        import shutil

        for src in sorted(p for p in self.tmp.rglob("*") if p.is_file()):
            dst = self.out / src.relative_to(self.tmp)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dst)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def discard(self) -> None:
        import shutil

        shutil.rmtree(self.tmp, ignore_errors=True)


def _write_reports(
    outputs: _Outputs, reports, uncertainty, pictures, header: list[str], table_head: str, rows, lines=None
):
    """The files every analysis writes: pictures, summary.json, images.json, people.csv, pairs.csv,
    risk_histogram.png, report.md; returns the report's text."""
    from sdca_models.app import analytics as A

    for draw, rel in pictures:
        draw(outputs.path(rel))
    summary = A.summarize(reports)
    A.write_json(outputs.path("summary.json"), summary.to_dict())
    A.write_json(outputs.path("images.json"), [r.to_dict() for r in reports])
    A.write_text(outputs.path("people.csv"), A.people_csv(reports, source_lines=lines))
    A.write_text(outputs.path("pairs.csv"), A.pairs_csv(reports, uncertainty))
    A.save_risk_histogram(summary, outputs.path("risk_histogram.png"))
    text = "\n".join([*header, "", summary.markdown(), "", table_head, *rows, ""])
    A.write_text(outputs.path("report.md"), text)
    return text


def _run_model(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    import torch
    from tqdm import tqdm

    import sdca_geom as g
    from sdca_models.app import analytics as A
    from sdca_models.app import pairs as P
    from sdca_models.data import IMAGENET_MEAN, IMAGENET_STD
    from sdca_models.network.bevnet import density

    cal = _load_calibration(args) if args.calibration is not None else None
    if args.checkpoint is not None:
        model, ckpt = load_model("--checkpoint", args.checkpoint)
        model_name = f"BEV-Net {Path(args.checkpoint).name}"
        notes = []
    else:  # no model of the user's: the one that ships, and plainly what it is
        from sdca_models.app.shipped import SYNTHETIC_NOTE

        model, ckpt = load_shipped()
        model_name = "the shipped BEV-Net (trained on synthetic scenes)"
        notes = [SYNTHETIC_NOTE]
    model.eval()
    magnification = checkpoint_magnification(ckpt)
    H, W = args.size if args.size is not None else (model_image_size(ckpt) or DEFAULT_MODEL_SIZE)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(3, 1, 1)
    fu, fv, uc, vc = _intrinsics(args, (H, W))
    given = args.height is not None or cal is not None
    if cal is not None:
        pose = P.PoseUncertainty.from_calibration(cal)
    elif args.height is not None:
        pose = P.KNOWN_POSE
    else:
        pose = P.UNKNOWN

    def camera_for(native, what):
        if cal is not None:
            if cal.image_size is None and native != (H, W):
                raise UsageError(
                    f"--calibration: it records no image size, so it holds only for {H}x{W} images; {what} "
                    f"is {native[0]}x{native[1]}"
                )
            _calibration_camera(cal, native, what)  # refuses an image of another shape
            # The model sees the image resized to --size: the calibration's intrinsics follow it.
            return cal.camera((H, W) if cal.image_size is not None else None, dtype=torch.float32)
        return g.GroundCamera.create(
            args.height if args.height is not None else 8.0,
            math.radians(args.pitch) if args.pitch is not None else 0.6,
            fu,
            fv,
            uc,
            vc,
        )

    frames, times = _model_inputs(args, (H, W))
    video = args.every is not None
    if video and not given:
        # One fixed camera: the median of the pose the model predicts on each frame is every frame's pose.
        frames = list(frames)
        with torch.no_grad():
            poses = torch.stack(
                [torch.cat(model.pose(_normalise(img, mean, std))) for _, img, _ in frames]
            )  # (F, 2): height, pitch
        height, pitch = poses.median(0).values.tolist()
        fixed = g.GroundCamera.create(height, pitch, fu, fv, uc, vc)
        given = True
        notes.append(
            f"camera pose: the median of the model's predictions over the {len(frames)} frames, "
            f"{height:.2f} m and {math.degrees(pitch):.1f} deg"
        )
    else:
        fixed = None
    reports, cameras, to_draw = [], [], []
    for i, (name, img, native) in enumerate(tqdm(frames, desc="analyse", disable=args.quiet, leave=False)):
        x = _normalise(img, mean, std)
        cam = fixed if fixed is not None else camera_for(native, name)
        with torch.no_grad():
            pred = model(x, cam, teacher_forcing=given)
        if not given:
            cam = cam.with_pose(pred["height"], pred["pitch"])
        bev = density(pred["bev_map"], magnification)
        stem = Path(name).stem if not video else name.replace("@", "_")
        (rep,) = A.analyze_bev_maps(
            bev, cam, names=[name], safe_distance=args.safe_distance, risk_threshold=args.risk_threshold
        )
        reports.append(rep)
        cameras.append(cam.to(torch.float64))
        if len(to_draw) < args.pictures:
            item = (img, cam, bev.double(), rep)
            to_draw.append(
                (
                    lambda p, item=item: A.save_analysis_picture(*item, p),
                    f"pictures/{i:03d}_{stem}.png",
                )
            )
    uncertainty = P.uncertainties(reports, cameras, pose)
    if cal is not None:
        how = f"camera pose from {Path(args.calibration).name} ({cal.method})"
    elif args.height is not None:
        how = "camera pose given"
    else:
        how = "camera pose predicted by the model" + (" (the median over the frames)" if video else "")
    extra = [lambda o: _write_timeseries(o, reports, [times[r.image] for r in reports])] if video else None
    header = [
        "# sdca analyze",
        "",
        f"{len(reports)} images, {model_name} at {H}x{W}, {how}, safe distance {args.safe_distance:g} m.",
        *[f"\n**Note:** {n}." for n in notes],
    ]
    warnings = [f"{Path(args.calibration).name}: {w}" for w in cal.warnings] if cal is not None else []
    if pose is P.UNKNOWN:
        header += [
            "",
            "pairs.csv: the predicted pose's uncertainty is not known, so distance_sd_m and "
            "p_closer are left empty.",
        ]
    rc = _finish(args, reports, uncertainty, to_draw, header, extra=extra, warnings=warnings)
    if args.checkpoint is None and not args.quiet:  # once, beside the results (they are in report.md too)
        print(f"sdca analyze: note: {notes[0]}", file=sys.stderr)
    return rc


def _video_frames(args: argparse.Namespace):
    """The frames of ``--every``'s video as ``(name, frame, time_s)``: the file is opened and checked now
    (one-line :class:`UsageError`), the frames are decoded lazily."""
    from pathlib import Path

    from sdca_models.app.video import read_frames

    video = args.images[0]
    try:
        frames = read_frames(video, args.every)
    except ImportError as exc:
        raise UsageError(f"--every: {exc}") from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    stem = Path(video).stem

    def items():
        try:
            for t, frame in frames:
                yield f"{stem}@{t:09.3f}s", frame, float(t)
        except ValueError as exc:
            raise UsageError(str(exc)) from None

    return items()


def _normalise(img, mean, std):
    """``(H, W, 3)`` uint8 RGB -> the network's ``(1, 3, H, W)`` normalised input."""
    import torch

    return ((torch.from_numpy(img).permute(2, 0, 1).float() / 255 - mean) / std)[None]


def _model_inputs(args: argparse.Namespace, size: tuple[int, int]):
    """What the model analyses: ``(name, image resized to size, native size)`` for each image, or each
    frame of the video (``--every``), and the frames' times (``{name: seconds}``, empty for images)."""
    from pathlib import Path

    from skimage import transform

    times: dict[str, float] = {}
    if args.every is None:
        bare = [Path(p).name for p in args.images]

        def images():
            for p in args.images:
                img, native = _load_image(p, size, with_native_size=True)
                yield (Path(p).name if bare.count(Path(p).name) == 1 else str(p)), img, native

        return images(), times
    import numpy as np

    frames = _video_frames(args)

    def decoded():
        n = 0
        for name, frame, t in frames:
            times[name] = t
            native = (int(frame.shape[0]), int(frame.shape[1]))
            img = frame
            if native != tuple(size):
                img = transform.resize(frame / 255.0, size, order=1, anti_aliasing=True)
                img = np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)
            n += 1
            yield name, img, native
        if n == 0:
            raise UsageError(f"{args.images[0]}: no frames (is --every longer than the video?)")

    return decoded(), times


def _finish(args, reports, uncertainty, to_draw, header, lines=None, extra=None, warnings=()) -> int:
    import sys

    table_head = (
        "| image | camera h (m) / pitch (°) | people | closer than d0 to someone | global risk (1/m²) |\n"
        "|---|---|---:|---:|---:|"
    )
    rows = [
        f"| {r.image} | {r.camera_height_m:.2f} / {r.camera_pitch_deg:.1f} | {r.num_people} | "
        f"{r.num_in_violation} | {r.global_risk_per_m2:.4f} |"
        for r in reports
    ]
    if warnings:
        header = [*header, "", *[f"- warning: {w}" for w in warnings]]
    outputs = _Outputs(args.out)
    try:
        for write in extra or ():
            write(outputs)
        text = _write_reports(outputs, reports, uncertainty, to_draw, header, table_head, rows, lines)
        outputs.commit()
    except BaseException:
        outputs.discard()
        raise
    for w in warnings:
        print(f"sdca analyze: warning: {w}", file=sys.stderr)
    if not args.quiet:
        print(text)
        print(
            f"wrote {args.out}/report.md, summary.json, images.json, people.csv, pairs.csv and "
            f"{len(to_draw)} pictures"
        )
    return 0


def _keep_scores(people, min_score: float):
    """The people whose box score is at least ``min_score`` (``--min-score``); the rows keep their CSV
    lines, so every report still names the line a person came from."""
    import dataclasses

    if people.score is None:
        raise UsageError(
            f"--min-score: {people.path} has no score column; it needs boxes with scores "
            "(image,x1,y1,x2,y2,score)"
        )
    keep = people.score >= min_score
    cut = lambda a: None if a is None else a[keep]
    return dataclasses.replace(
        people,
        feet=people.feet[keep],
        head=cut(people.head),
        score=people.score[keep],
        image=people.image[keep],
        lines=people.lines[keep],
        calibrate=cut(people.calibrate),
    )


def _inputs_from_csv(args: argparse.Namespace):
    """People, image names, image size and the images to draw on, from ``--points`` (and the images)."""
    from sdca_models.app import points_analysis as PA
    from sdca_models.app.people_file import read_people_csv

    people = read_people_csv(args.points)
    source = people.path
    paths = list(args.images)
    names = PA.match_images(people.images, paths, source) if paths else list(people.images)
    # The image size the pixels refer to: the images' (one camera: one size), else --image-size or the
    # calibration's.
    images: dict[str, object] = {}
    size = None
    for path, name in zip(paths, names if paths else [], strict=True):
        img = _load_image(path)
        size = _same_size(size, img, path, paths[0])
        if len(images) < args.pictures:
            images[name] = img
    return people, names, _resolve_size(args, size), images, None, []


def _same_size(size, img, path, first):
    if size is not None and tuple(img.shape[:2]) != size:
        raise UsageError(
            f"{path}: is {img.shape[0]}x{img.shape[1]} but {first} is {size[0]}x{size[1]}; the images of one "
            "camera share a size"
        )
    return (int(img.shape[0]), int(img.shape[1]))


def _resolve_size(args: argparse.Namespace, size):
    if args.image_size is not None:
        want = (int(args.image_size[0]), int(args.image_size[1]))
        if size is not None and want != size:
            raise UsageError(f"--image-size: {want[0]} {want[1]} but the images are {size[0]}x{size[1]}")
        size = want
    if size is None and args.calibration is not None:
        size = _load_calibration(args).image_size
    if size is None:
        raise UsageError(
            "--image-size: give the size H W of the images the pixels of --points refer to (or the images)"
        )
    return size


#: ``--hog-upscale auto`` enlarges an image to about this many rows (never more than 3×): HOG's window
#: finds people of roughly 100 px and up, and the recall measured on the synthetic scenes
#: (docs/application.md) rises from 4 % at 1× to 34 % at 3× on 384-row images.
HOG_AUTO_ROWS = 1152
HOG_AUTO_MAX = 3.0


def hog_upscale(option: str, image_rows: int) -> float:
    """The HOG detector's upscale factor: ``"auto"`` → ``clip(HOG_AUTO_ROWS / rows, 1, HOG_AUTO_MAX)``."""
    if option == "auto":
        return float(min(max(HOG_AUTO_ROWS / image_rows, 1.0), HOG_AUTO_MAX))
    try:
        value = float(option)
    except ValueError:
        value = float("nan")
    if not (1.0 <= value <= 8.0):
        raise UsageError(f"--hog-upscale: expected 'auto' or a factor from 1 to 8, got {option!r}")
    return value


def _detect(img, path, upscale: str = "auto"):
    from sdca_models.app.detectors.hog import detect_people

    try:
        return detect_people(img, upscale=hog_upscale(upscale, img.shape[0]))
    except ImportError as exc:
        raise UsageError(f"--detector hog: {exc}") from None
    except ValueError as exc:
        raise UsageError(f"--detector hog: {path}: {exc}") from None


def _inputs_from_detector(args: argparse.Namespace):
    """People (boxes) found by ``--detector`` in the images or the video's frames, as a people file."""
    from pathlib import Path

    import numpy as np
    from tqdm import tqdm

    from sdca_models.app.people_file import People

    if args.every is not None:
        frames = _video_frames(args)  # opened and checked now, decoded lazily
        items = lambda: frames
        source = Path(args.images[0])
    else:
        bare = [Path(p).name for p in args.images]

        def items():
            for p in args.images:
                name = Path(p).name if bare.count(Path(p).name) == 1 else str(p)
                yield name, _load_image(p), None

        source = Path(args.images[0])
    boxes, image, names, images, times = [], [], [], {}, {}
    size = None
    for name, img, t in tqdm(items(), desc="detect", disable=args.quiet, leave=False):
        size = _same_size(size, img, name, names[0] if names else name)
        b = _detect(img, name, args.hog_upscale)
        boxes.append(np.asarray(b, dtype=np.float64).reshape(-1, 5))
        image += [len(names)] * len(b)
        names.append(name)
        if t is not None:
            times[name] = float(t)
        if len(images) < args.pictures:
            images[name] = img
    if not names:
        raise UsageError(f"{source}: no frames (is --every longer than the video?)")
    allb = np.concatenate(boxes)
    x = 0.5 * (allb[:, 0] + allb[:, 2])
    people = People(
        feet=np.stack([x, allb[:, 3]], -1),
        head=np.stack([x, allb[:, 1]], -1),
        score=allb[:, 4],
        image=np.asarray(image, dtype=np.int64),
        images=list(names),
        lines=np.arange(2, 2 + len(allb), dtype=np.int64),  # each box's line in boxes.csv (written below)
        kind="boxes",
        path=Path("boxes.csv"),
    )
    text = _boxes_csv(people, allb)
    write = [lambda o: _write_text(o.path("boxes.csv"), text)]
    return people, names, _resolve_size(args, size), images, times, write


def _write_text(path, text):
    from sdca_models.app import analytics as A

    return A.write_text(path, text)


def _boxes_csv(people, boxes) -> str:
    """The detections as a people file (boxes layout): ``--points boxes.csv`` analyses them again."""
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["image", "x1", "y1", "x2", "y2", "score"])
    for k in range(people.n):
        w.writerow(
            [people.images[people.image[k]], *boxes[k, :4].round(2).tolist(), round(float(boxes[k, 4]), 4)]
        )
    return buf.getvalue()


def _run_points(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np
    import torch

    import sdca_geom as g
    from sdca_models.app import analytics as A
    from sdca_models.app import pairs as P
    from sdca_models.app import points_analysis as PA

    if args.detector is not None:
        people, names, size, images, times, extra = _inputs_from_detector(args)
        title = f"# sdca analyze --detector {args.detector}"
    else:
        people, names, size, images, times, extra = _inputs_from_csv(args)
        title = "# sdca analyze --points"
    source = people.path
    if args.min_score is not None:
        people = _keep_scores(people, args.min_score)
    cal = _load_calibration(args) if args.calibration is not None else None
    PA.check_points_inside(people.feet, people.lines, size, source, "feet")

    warnings: list[str] = []
    calibration_used = cal
    if cal is not None:
        cam = _calibration_camera(cal, size, "the image" if images or args.images else "--image-size")
        pose = P.PoseUncertainty.from_calibration(cal)
        how = f"camera from {Path(args.calibration).name} ({cal.method})"
        warnings += [f"{Path(args.calibration).name}: {w}" for w in cal.warnings]
    elif args.height is not None:
        fu, fv, uc, vc = _intrinsics(args, size)
        # float64 from the start: the given pose is exact, and so are the distances derived from it
        t = lambda x: torch.tensor([float(x)], dtype=torch.float64)
        cam = g.GroundCamera.create(t(args.height), t(math.radians(args.pitch)), t(fu), t(fv), t(uc), t(vc))
        pose = P.KNOWN_POSE
        how = "camera pose given"
    else:
        if people.head is None:
            raise UsageError(
                f"--self-calibrate: {source} has feet points only (image,u,v); it needs person boxes "
                "(image,x1,y1,x2,y2) or head/feet points (image,head_u,head_v,feet_u,feet_v)"
            )
        PA.check_points_inside(people.head, people.lines, size, source, "head")
        hh = args.head_height if args.head_height is not None else PA.head_height_for(people.kind)
        # The people of the given images (all of them when no images are given): one camera.
        use = np.isin(people.image, [people.images.index(n) for n in names if n in people.images])
        if people.calibrate is not None:  # estimated (occluded) feet are people, not calibration targets
            use &= people.calibrate
        calibration_used = PA.self_calibrate(
            people.head[use],
            people.feet[use],
            _intrinsics(args, size),
            size,
            hh,
            args.head_height_sd,
            source=f"--self-calibrate: {source}",
            columns_from_fit=people.kind == "boxes",
            groups=people.image[use],
        )
        cam = calibration_used.camera()
        pose = P.PoseUncertainty.from_calibration(calibration_used)
        what = "top of the head (box tops)" if people.kind == "boxes" else "head centre"
        how = (
            f"camera self-calibrated from {int(use.sum())} people ({what} at {hh:g} m): "
            f"{PA.pose_text(calibration_used, cam)}"
        )
        warnings += [f"self-calibration: {w}" for w in calibration_used.warnings]
        from sdca_models.app.calibration_file import save_calibration

        extra.append(lambda o, c=calibration_used: save_calibration(o.path("calibration.json"), c))

    cam = cam.to(torch.float64)
    bev_size = tuple(args.bev_size) if args.bev_size is not None else PA.default_bev_size(size)
    reports, cameras, to_draw, lines = [], [], [], []
    for k, name in enumerate(names):
        rows = people.of_image(name)
        res = PA.analyze_points(
            people.feet[rows],
            cam,
            bev_size,
            name,
            safe_distance=args.safe_distance,
            risk_threshold=args.risk_threshold,
        )
        if len(res.dropped):
            bad = ", ".join(str(int(people.lines[rows[i]])) for i in res.dropped[:5])
            warnings.append(
                f"{name}: {len(res.dropped)} people with their feet above the horizon have no ground point "
                f"and are left out ({source} line(s) {bad}{', ...' if len(res.dropped) > 5 else ''})"
            )
        reports.append(res.report)
        cameras.append(cam)
        lines.append([int(people.lines[rows[i]]) for i in res.rows])
        if len(to_draw) < args.pictures:
            img = images.get(name)
            if img is None:
                img = np.full((size[0], size[1], 3), 255, dtype=np.uint8)
            item = (img, cam, res.bev_map, res.report)
            to_draw.append(
                (
                    lambda p, item=item: A.save_analysis_picture(*item, p),
                    f"pictures/{k:03d}_{Path(name).stem}.png",
                )
            )
    uncertainty = P.uncertainties(reports, cameras, pose)
    if times:
        extra.append(lambda o: _write_timeseries(o, reports, [times[n] for n in names]))
    header = [
        title,
        "",
        f"{len(reports)} images, {people.n} people from {source.name} ({people.kind}), {how}; "
        f"safe distance {args.safe_distance:g} m. Ground positions are the exact back-projections of the "
        "feet points.",
    ]
    return _finish(args, reports, uncertainty, to_draw, header, lines=lines, extra=extra, warnings=warnings)


def _write_timeseries(outputs, reports, times) -> None:
    """``timeseries.csv`` and ``timeseries.png``: compliance and global risk over the video's frames."""
    import csv
    import io

    from sdca_models.app import analytics as A
    from sdca_models.plotting import plt, save_figure

    keys = [f"risk<{k}" for k in A.COMPLIANCE_RULES]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(
        ["time_s", "image", "num_people", "num_in_violation"]
        + [f"compliance_risk_lt_{k}" for k in A.COMPLIANCE_RULES]
        + ["global_risk_per_m2"]
    )
    for t, r in zip(times, reports, strict=True):
        w.writerow(
            [round(t, 3), r.image, r.num_people, r.num_in_violation]
            + [round(r.compliance[k], 4) for k in keys]
            + [round(r.global_risk_per_m2, 6)]
        )
    A.write_text(outputs.path("timeseries.csv"), buf.getvalue())
    P = plt()
    fig, (ax1, ax2) = P.subplots(2, 1, figsize=(8, 5), sharex=True)
    for k in keys:
        ax1.plot(times, [100 * r.compliance[k] for r in reports], marker=".", label=f"comply with {k}")
    ax1.set_ylabel("% of people")
    ax1.set_ylim(-5, 105)
    ax1.legend(fontsize=8)
    ax2.plot(times, [r.global_risk_per_m2 for r in reports], marker=".", color="tab:red")
    ax2.set_ylabel("global risk (1/m²)")
    ax2.set_xlabel("time (s)")
    ax1.set_title(f"{len(reports)} frames", fontsize=9)
    save_figure(fig, outputs.path("timeseries.png"))


def _run(args: argparse.Namespace) -> int:
    _check_args(args)
    if args.points is not None or args.detector is not None:
        return _run_points(args)
    return _run_model(args)


EXAMPLES = """\
examples:
  sdca analyze cam1.jpg cam2.jpg --out analysis             # the shipped BEV-Net
  sdca analyze cam1.jpg --height 6 --pitch 30 --checkpoint run/best.pt --out analysis
  sdca analyze --points people.csv --height 6 --pitch 30 --image-size 1536 2048 --out analysis
  sdca analyze --points boxes.csv --self-calibrate frame1.jpg frame2.jpg --out analysis
  sdca analyze --points people.csv --calibration calib.json --out analysis
  sdca analyze frame1.jpg frame2.jpg --detector hog --out analysis
  sdca analyze clip.mp4 --every 2 --detector hog --calibration calib.json --out analysis
  sdca analyze clip.mp4 --every 2 --out analysis              # the shipped BEV-Net, one pose for all frames

people.csv is image,u,v (feet pixels), image,x1,y1,x2,y2[,score] (person boxes) or
image,head_u,head_v,feet_u,feet_v; see docs/application.md.
"""


def register(sub: argparse._SubParsersAction) -> None:
    from sdca_geom.calibration import HEAD_CENTRE_HEIGHT_M, HEAD_TOP_HEIGHT_M  # the help text's defaults

    p = sub.add_parser(
        "analyze",
        help="assess social distancing in camera images (a trained BEV-Net, or your own detections)",
        description="Report people in metres, pairs closer than the safe distance (with the distance's "
        "uncertainty), local/global risk and compliance, with pictures: from a trained BEV-Net's BEV map of "
        "each image, or from your own detections (--points) placed exactly on the ground by the camera.",
        epilog=EXAMPLES,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "images",
        nargs="*",
        help="image files (PNG, JPEG, ...), optional with --points; or one video with --every",
    )
    p.add_argument(
        "--checkpoint",
        help="a BEV-Net checkpoint written by sdca train (default: the shipped model, trained on synthetic "
        "scenes; docs/model.md)",
    )
    p.add_argument(
        "--points",
        metavar="PEOPLE.csv",
        help="your own detections: image,u,v (feet) or image,x1,y1,x2,y2[,score] (boxes) or "
        "image,head_u,head_v,feet_u,feet_v; no model is run",
    )
    p.add_argument(
        "--min-score",
        type=float,
        metavar="S",
        help="with --points boxes that have a score column, or --detector: keep the boxes scoring at least S",
    )
    p.add_argument(
        "--detector",
        choices=["hog"],
        help="detect people with OpenCV's HOG detector (the [detect] extra), then as --points boxes; "
        "self-calibrates when no pose is given",
    )
    p.add_argument(
        "--hog-upscale",
        default="auto",
        metavar="FACTOR",
        help="with --detector hog: enlarge each image by FACTOR before detecting (1-8; default auto: to "
        f"about {HOG_AUTO_ROWS} rows, at most {HOG_AUTO_MAX:g}x — small people are missed otherwise)",
    )
    p.add_argument(
        "--every",
        type=float,
        metavar="SECONDS",
        help="the input is a video: analyse a frame every SECONDS (the [video] extra), with one camera pose "
        "for all frames, and write timeseries.csv/.png",
    )
    p.add_argument(
        "--calibration", metavar="CALIB.json", help="camera pose and intrinsics from sdca calibrate's file"
    )
    p.add_argument(
        "--self-calibrate",
        action="store_true",
        help="with --points boxes or head/feet points: calibrate the camera from all the given images' "
        "people first (one fixed camera)",
    )
    p.add_argument(
        "--head-height",
        type=float,
        help=f"with --self-calibrate: height of the head points in metres (default {HEAD_TOP_HEIGHT_M:g} "
        f"for the tops of boxes, {HEAD_CENTRE_HEIGHT_M:g} for head centres)",
    )
    p.add_argument(
        "--head-height-sd", type=float, default=0.07, help="spread of people's head heights, m (0.07)"
    )
    p.add_argument("--out", default="sdca-analysis", help="output folder (default ./sdca-analysis)")
    p.add_argument(
        "--size",
        type=int,
        nargs=2,
        metavar=("H", "W"),
        help="image size the model runs at (multiples of 8, at least 32; default the size the model was "
        "trained at: 192 256 for the shipped model, else 384 512)",
    )
    p.add_argument(
        "--image-size",
        type=int,
        nargs=2,
        metavar=("H", "W"),
        help="with --points and no images: the size of the images the pixels refer to",
    )
    p.add_argument(
        "--bev-size",
        type=int,
        nargs=2,
        metavar=("H_B", "W_B"),
        help="with --points: the BEV map's size (default the image's, at most 512 on its long side)",
    )
    p.add_argument(
        "--fov",
        type=float,
        nargs=2,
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
