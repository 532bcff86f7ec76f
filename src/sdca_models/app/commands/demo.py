"""``sdca demo``: the main job on the embedded synthetic default.

1. the geometry of a default CityUHK-X camera (metres per BEV pixel, the BEV region on the ground, where
   its corners fall in the image);
2. a few synthetic crowd scenes (384×512, exact ground truth) written in the CityUHK-X-BEV format;
3. the social-distancing analysis of every image — people in metres, pairs closer than 1.5 m, local and
   global risk, compliance shares — from the feet positions (what a per-person detector gives), or from a
   trained BEV-Net with ``--checkpoint``;
4. the evaluation protocol of the paper (Table 1 columns) for the CC oracle, a feet oracle and the
   checkpoint if given;
5. pictures, a markdown report, JSON and CSV in ``--out``.
"""

from __future__ import annotations

import argparse
import math
import time

from sdca_models.app.cli import (
    UsageError,
    check_count,
    check_number,
    check_out_dir,
    checkpoint_magnification,
    load_model,
)


def _geometry_report(height: float, pitch_deg: float, image_size: tuple[int, int]) -> str:
    import torch

    import sdca_geom as g

    H, W = image_size
    cam = g.GroundCamera.from_fov(height, math.radians(pitch_deg), image_size, g.CITYUHK_FOV_DEG)
    bev = (H, W)
    s = float(cam.bev_scale(H)[0])
    corners_b = torch.tensor(
        [[[0.0, 0.0], [W - 1.0, 0.0], [W - 1.0, H - 1.0], [0.0, H - 1.0]]], dtype=cam.dtype
    )
    world = cam.bev_to_world(corners_b, bev)[0]
    uv, front = cam.bev_to_image(corners_b, bev)
    xc = float(cam.bev_center()[0, 0])
    lines = [
        f"CityUHK-X camera: height {height:.2f} m, pitch {pitch_deg:.1f} deg below the horizon, "
        f"image {H}x{W}, FoV {g.CITYUHK_FOV_DEG[0]} x {g.CITYUHK_FOV_DEG[1]} deg",
        f"  fu = {float(cam.fu[0]):.2f} px, fv = {float(cam.fv[0]):.2f} px, "
        f"(uc, vc) = ({W / 2:.1f}, {H / 2:.1f})",
        f"  BEV map {H}x{W}: s = {s:.4f} m per BEV pixel, "
        f"covering {s * H:.2f} m (forward) x {s * W:.2f} m (across)",
        f"  BEV centre -> ground point (x_c, y_c) = ({xc:.2f}, 0.00) m, seen at the image centre",
        "  BEV corner pixel (u^B, v^B) -> world (x, y) m -> image (u, v) px",
    ]
    names = ["top-left", "top-right", "bottom-right", "bottom-left"]
    for i, name in enumerate(names):
        ub, vb = corners_b[0, i].tolist()
        x, y = world[i].tolist()
        u, v = uv[0, i].tolist()
        where = "" if front[0, i] else "  (behind the camera)"
        inside = "inside" if (0 <= u <= W - 1 and 0 <= v <= H - 1) else "outside"
        lines.append(
            f"    {name:12s} ({ub:5.0f}, {vb:5.0f}) -> ({x:8.2f}, {y:8.2f}) -> "
            f"({u:9.1f}, {v:8.1f}) {inside}{where}"
        )
    return "\n".join(lines)


def _check_args(args: argparse.Namespace) -> None:
    """Every user mistake named before anything is generated or written."""
    from pathlib import Path

    from sdca_models.network.bevnet import STRIDE

    check_count("--scenes", args.scenes, 1, "the number of synthetic scenes")
    check_count("--images-per-scene", args.images_per_scene, 1, "the number of images per scene")
    check_count("--seed", args.seed, 0, "a random seed")
    check_count("--pictures", args.pictures, 0, "the number of pictures to draw")
    for flag, size in (("--image-height", args.image_height), ("--image-width", args.image_width)):
        if size < 4 * STRIDE or size % STRIDE:
            raise UsageError(f"{flag}: expected a multiple of {STRIDE}, at least {4 * STRIDE}, got {size}")
    check_number("--height", args.height, "the camera height in metres", low=0.0, high=1000.0, low_open=True)
    check_number("--pitch", args.pitch, "the camera pitch below the horizon in degrees", low=0.1, high=90)
    check_out_dir("--out", args.out)
    if args.predicted_pose and not args.checkpoint:
        raise UsageError("--predicted-pose: needs --checkpoint (the pose is the model's prediction)")
    if args.checkpoint and not Path(args.checkpoint).is_file():
        raise UsageError(f"--checkpoint: {args.checkpoint}: no such checkpoint file")


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np
    import torch
    from tqdm import tqdm

    from sdca_models.app import analytics as A
    from sdca_models.app.pairs import PairUncertainty
    from sdca_models.data import CityUHKBEV, camera_from_batch, collate_sdca
    from sdca_models.data.synthetic import SynthConfig, generate_dataset

    _check_args(args)
    model = None
    if args.checkpoint:  # before anything is written: a bad checkpoint leaves no data behind
        model, ckpt = load_model("--checkpoint", args.checkpoint)
        magnification = checkpoint_magnification(ckpt)
        model.eval()
    t0 = time.perf_counter()
    out = Path(args.out)
    quiet = args.quiet
    say = (lambda *a: None) if quiet else print
    say(_geometry_report(args.height, args.pitch, (args.image_height, args.image_width)))

    # 1. data
    data_dir = out / "data"
    if (data_dir / "splits.json").exists() and not args.regenerate:
        say(f"\nsynthetic scenes: reusing {data_dir} (--regenerate to write them again)")
    else:
        say(f"\nsynthetic scenes: {args.scenes} scenes x {args.images_per_scene} images -> {data_dir}")
        cfg = SynthConfig.preset(
            "default",
            num_scenes=args.scenes,
            images_per_scene=args.images_per_scene,
            image_size=(args.image_height, args.image_width),
            bev_size=(args.image_height, args.image_width),
            seed=args.seed,
        )
        generate_dataset(data_dir, cfg, progress=not quiet, overwrite=True)  # --regenerate or unfinished
    try:
        raw = CityUHKBEV(data_dir, split=None, normalize=False)
    except (OSError, ValueError, KeyError) as exc:
        raise UsageError(
            f"--out: cannot read the demo's data in {data_dir} ({exc}); try --regenerate"
        ) from None
    names = [f"{s}/{i}" for s, i in raw.entries]

    # 2. analysis of every image
    if model is not None:
        norm = CityUHKBEV(data_dir, split=None, normalize=True)
    source = "BEV-Net " + Path(args.checkpoint).name if model is not None else "the annotated feet positions"
    say(f"analysing {len(raw)} images from {source}")
    reports, pictures = [], []
    for i in tqdm(range(len(raw)), desc="analyse", disable=quiet, leave=False):
        batch = collate_sdca([raw[i]])
        cam = camera_from_batch(batch)
        if model is None:
            k = int(batch["num_people"][0])
            (rep,), bev = A.analyze_world_points(
                [batch["world_points"][0, :k]], cam, tuple(batch["bev_map"].shape[-2:]), names=[names[i]]
            )
        else:
            from sdca_models.network.bevnet import density

            with torch.no_grad():
                pred = model(collate_sdca([norm[i]])["image"], cam.to(torch.float32))
            bev = density(pred["bev_map"], magnification)
            if args.predicted_pose:
                # The BEV grid the model was trained on is the true camera's; with the predicted pose the
                # metres follow what the network believes, as they must on images without a known pose.
                cam = cam.to(torch.float64).with_pose(pred["height"].double(), pred["pitch"].double())
            (rep,) = A.analyze_bev_maps(bev, cam, names=[names[i]])
        reports.append(rep)
        if len(pictures) < args.pictures:
            img = (batch["image"][0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            pictures.append(
                A.save_analysis_picture(
                    img, cam, bev, rep, out / "pictures" / f"{i:03d}_{names[i].replace('/', '_')}.png"
                )
            )
    summary = A.summarize(reports)
    A.write_json(out / "summary.json", summary.to_dict())
    A.write_json(out / "images.json", [r.to_dict() for r in reports])
    A.write_text(out / "people.csv", A.people_csv(reports))
    # The true pose is known exactly (sd 0); a predicted one has no known uncertainty (empty sd, p_closer).
    unknown = [PairUncertainty(None, None)] * len(reports) if args.predicted_pose else None
    A.write_text(out / "pairs.csv", A.pairs_csv(reports, unknown))
    hist = A.save_risk_histogram(summary, out / "risk_histogram.png")

    # 3. the evaluation protocol on the same images (Table 1 columns)
    table = ""
    if not args.no_eval:
        from sdca_models.evaluation.evaluate import (
            baseline_predictor,
            evaluate,
            markdown_table,
            model_predictor,
        )

        ds = CityUHKBEV(data_dir, split=None, normalize=True)
        results = [
            evaluate(baseline_predictor(b), ds, name=b, batch_size=4) for b in ("cc-oracle", "feet-oracle")
        ]
        if model is not None:
            results.append(
                evaluate(
                    model_predictor(model, magnification=magnification), ds, name="BEV-Net", batch_size=4
                )
            )
        table = markdown_table(results)

    lines = [
        "# sdca demo",
        "",
        f"{len(reports)} synthetic images, analysed from {source}. Safe distance 1.5 m, risk threshold 1.8.",
        "",
        "## Summary",
        "",
        summary.markdown(),
        "",
        "## Per image",
        "",
        "| image | camera h (m) / pitch (°) | m per BEV px | people | closer than 1.5 m to someone | "
        "violating pairs | global risk (1/m²) |",
        "|---|---|---:|---:|---:|---:|---:|",
        *[
            f"| {r.image} | {r.camera_height_m:.1f} / {r.camera_pitch_deg:.1f} | {r.metres_per_bev_px:.3f} | "
            f"{r.num_people} | {r.num_in_violation} | {len(r.violating_pairs)} | {r.global_risk_per_m2:.4f} |"
            for r in reports
        ],
    ]
    if table:
        lines += ["", "## Evaluation protocol (paper Table 1 columns) on these images", "", table]
    lines += ["", "Pictures: " + ", ".join(p.name for p in pictures), f"Risk histogram: {hist.name}", ""]
    report_md = A.write_text(out / "report.md", "\n".join(lines))

    say("")
    say(summary.markdown())
    if table:
        say("")
        say(table)
    say(
        f"\nwrote {report_md}, summary.json, images.json, people.csv, pairs.csv, {hist.name} and "
        f"{len(pictures)} pictures in {out} ({time.perf_counter() - t0:.1f} s)"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    demo = sub.add_parser(
        "demo",
        help="run the main job on the embedded synthetic default",
        description="Generate a few synthetic crowd scenes, assess social distancing in each (metres, risk "
        "maps, violating pairs, compliance), score the paper's protocol, and write pictures and reports.",
    )
    demo.add_argument("--out", default="sdca-demo", help="output folder (default ./sdca-demo)")
    demo.add_argument("--scenes", type=int, default=2, help="synthetic scenes (default 2)")
    demo.add_argument("--images-per-scene", type=int, default=3, help="images per scene (default 3)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--regenerate", action="store_true", help="write the synthetic scenes again")
    demo.add_argument("--checkpoint", help="a trained BEV-Net checkpoint (sdca train) to analyse with")
    demo.add_argument(
        "--predicted-pose",
        action="store_true",
        help="with --checkpoint: convert to metres with the predicted camera pose instead of the true one",
    )
    demo.add_argument("--pictures", type=int, default=3, help="analysis pictures to draw (default 3)")
    demo.add_argument("--no-eval", action="store_true", help="skip the evaluation-protocol table")
    demo.add_argument("--height", type=float, default=8.0, help="camera height for the geometry summary (m)")
    demo.add_argument("--pitch", type=float, default=35.0, help="camera pitch for the geometry summary (deg)")
    demo.add_argument("--image-height", type=int, default=384, help="multiple of 8, at least 32")
    demo.add_argument("--image-width", type=int, default=512, help="multiple of 8, at least 32")
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(func=_run)
