"""``sdca demo``: the main job on the embedded synthetic default, with the shipped BEV-Net.

1. the geometry of a default CityUHK-X camera (metres per BEV pixel, the BEV region on the ground, where
   its corners fall in the image);
2. a few fresh synthetic crowd scenes (exact ground truth, seeds the shipped model never saw) written in the
   CityUHK-X-BEV format, at the model's resolution;
3. the social-distancing analysis of every image by the shipped BEV-Net (or ``--checkpoint``'s) — people in
   metres, pairs closer than 1.5 m, local and global risk, compliance shares — beside the same analysis of
   the annotated feet positions (the ground truth, ``truth/``); ``--no-model`` runs the latter only;
4. the evaluation protocol of the paper (Table 1 columns) for the model beside the CC oracles, the
   pseudo-detector and the feet oracle on the same images;
5. pictures (the model's analysis; predicted vs true BEV and risk maps), a markdown report, JSON and CSV in
   ``--out``.
"""

from __future__ import annotations

import argparse
import math
import time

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
        if size is not None and (size < 4 * STRIDE or size % STRIDE):
            raise UsageError(f"{flag}: expected a multiple of {STRIDE}, at least {4 * STRIDE}, got {size}")
    check_number("--height", args.height, "the camera height in metres", low=0.0, high=1000.0, low_open=True)
    check_number("--pitch", args.pitch, "the camera pitch below the horizon in degrees", low=0.1, high=90)
    check_out_dir("--out", args.out)
    if args.no_model and args.checkpoint:
        raise UsageError("--no-model and --checkpoint: give one or the other")
    if args.predicted_pose and args.no_model:
        raise UsageError(
            "--predicted-pose: needs a model (the pose is the model's prediction); drop --no-model"
        )
    if args.checkpoint and not Path(args.checkpoint).is_file():
        raise UsageError(f"--checkpoint: {args.checkpoint}: no such checkpoint file")


def _training_seed(ckpt: dict) -> int | None:
    seed = (ckpt.get("config") or {}).get("synth", {}).get("seed")
    return seed if isinstance(seed, int) else None


def _write_heads_feet(raw, folder) -> None:
    """``truth/scene_NNN_heads_feet.csv``: the annotated people of each scene (one fixed camera) in the
    head/feet layout of ``sdca analyze --points`` — what a head/feet detector would give — for people whose
    head and visible feet are both inside the image."""
    from sdca_models.app import analytics as A

    rows: dict[str, list[str]] = {}
    for k, (scene, idx) in enumerate(raw.entries):
        item = raw[k]
        H, W = item["image"].shape[-2:]
        lines = rows.setdefault(scene, ["image,head_u,head_v,feet_u,feet_v"])
        people = zip(
            item["head_points"].tolist(),
            item["feet_points"].tolist(),
            item["feet_visible"].tolist(),
            strict=True,
        )
        for (hu, hv), (fu, fv), vis in people:
            if vis and all(0 <= u <= W - 1 for u in (hu, fu)) and all(0 <= v <= H - 1 for v in (hv, fv)):
                lines.append(f"{scene}_{idx},{hu:.2f},{hv:.2f},{fu:.2f},{fv:.2f}")
    for scene, lines in rows.items():
        A.write_text(folder / f"{scene}_heads_feet.csv", "\n".join(lines) + "\n")


def _pair(a: float, b: float, fmt: str) -> str:
    return f"{a:{fmt}} / {b:{fmt}}"


def _run(args: argparse.Namespace) -> int:
    import json
    import sys
    from pathlib import Path

    import numpy as np
    import torch
    from tqdm import tqdm

    from sdca_models.app import analytics as A
    from sdca_models.app.pairs import PairUncertainty
    from sdca_models.data import CityUHKBEV, camera_from_batch, collate_sdca
    from sdca_models.data.synthetic import SynthConfig, generate_dataset

    _check_args(args)
    model = ckpt = None
    # The model is loaded before anything is written: a bad checkpoint leaves no data behind.
    if args.checkpoint:
        model, ckpt = load_model("--checkpoint", args.checkpoint)
        model_name = "BEV-Net " + Path(args.checkpoint).name
    elif not args.no_model:
        model, ckpt = load_shipped()
        model_name = "BEV-Net (shipped)"
    quiet = args.quiet
    say = (lambda *a: None) if quiet else print
    notes: list[str] = []
    if model is not None:
        model.eval()
        magnification = checkpoint_magnification(ckpt)
        trained_at = model_image_size(ckpt)
        seed0 = _training_seed(ckpt)
    else:
        model_name, trained_at, seed0 = "", None, None
    size = trained_at or DEFAULT_MODEL_SIZE
    t0 = time.perf_counter()
    out = Path(args.out)

    # 1. data: fresh scenes at the model's resolution, or the ones an earlier run wrote
    data_dir = out / "data"
    reuse = (data_dir / "splits.json").exists() and not args.regenerate
    seed = args.seed
    if reuse:
        try:
            raw = CityUHKBEV(data_dir, split=None, normalize=False)
            got = tuple(raw[0]["image"].shape[-2:])
        except (OSError, ValueError, KeyError, IndexError) as exc:
            raise UsageError(
                f"--out: cannot read the demo's data in {data_dir} ({exc}); try --regenerate"
            ) from None
        H, W = args.image_height or got[0], args.image_width or got[1]
        if (H, W) != got:
            raise UsageError(
                f"--out: {data_dir} holds {got[0]}x{got[1]} images, not {H}x{W}; add --regenerate to write "
                "new ones"
            )
        try:  # the seed the reused scenes were drawn with
            seed = int(json.loads((data_dir / "synth_summary.json").read_text())["config"]["seed"])
        except (OSError, ValueError, KeyError, TypeError):
            seed = None
    else:
        H, W = args.image_height or size[0], args.image_width or size[1]
    if seed0 is not None and seed == seed0:
        notes.append(
            f"seed {seed} is the seed of the model's training data: these scenes are the ones it was trained "
            "on, not fresh ones"
        )
    if model is not None and trained_at is not None and (H, W) != trained_at:
        notes.append(f"the model was trained on {trained_at[0]}x{trained_at[1]} images; these are {H}x{W}")
    for note in notes:
        print(f"sdca demo: warning: {note}", file=sys.stderr)
    say(_geometry_report(args.height, args.pitch, (H, W)))
    if reuse:
        say(f"\nsynthetic scenes: reusing {data_dir} (--regenerate to write them again)")
    else:
        say(f"\nsynthetic scenes: {args.scenes} scenes x {args.images_per_scene} images -> {data_dir}")
        cfg = SynthConfig.preset(
            "default",
            num_scenes=args.scenes,
            images_per_scene=args.images_per_scene,
            image_size=(H, W),
            bev_size=(H, W),
            seed=seed,
        )
        generate_dataset(data_dir, cfg, progress=not quiet, overwrite=True)  # --regenerate or unfinished
    try:
        raw = CityUHKBEV(data_dir, split=None, normalize=False)
        norm = CityUHKBEV(data_dir, split=None, normalize=True)
    except (OSError, ValueError, KeyError) as exc:
        raise UsageError(
            f"--out: cannot read the demo's data in {data_dir} ({exc}); try --regenerate"
        ) from None
    names = [f"{s}/{i}" for s, i in raw.entries]

    # 2. analysis of every image: the ground truth (annotated feet) and the model
    say(f"analysing {len(raw)} images" + (f" with {model_name}" if model is not None else " (ground truth)"))
    truth, predicted, pictures = [], [], []
    for i in tqdm(range(len(raw)), desc="analyse", disable=quiet, leave=False):
        batch = collate_sdca([raw[i]])
        cam = camera_from_batch(batch)
        k = int(batch["num_people"][0])
        (rep_true,), bev_true = A.analyze_world_points(
            [batch["world_points"][0, :k]], cam, tuple(batch["bev_map"].shape[-2:]), names=[names[i]]
        )
        truth.append(rep_true)
        rep, bev, cam_used = rep_true, bev_true, cam
        if model is not None:
            from sdca_models.network.bevnet import density

            with torch.no_grad():
                # The true pose is known here: the warp uses it, as `sdca analyze` does with a given pose,
                # unless --predicted-pose asks for what the network believes (metres then follow it).
                pred = model(
                    collate_sdca([norm[i]])["image"],
                    cam.to(torch.float32),
                    teacher_forcing=not args.predicted_pose,
                )
            bev = density(pred["bev_map"], magnification)
            if args.predicted_pose:
                # The BEV grid the model was trained on is the true camera's; with the predicted pose the
                # metres follow what the network believes, as they must on images without a known pose.
                cam_used = cam.to(torch.float64).with_pose(pred["height"].double(), pred["pitch"].double())
            (rep,) = A.analyze_bev_maps(bev, cam_used, names=[names[i]])
            predicted.append(rep)
        if len(pictures) < args.pictures:
            stem = f"{i:03d}_{names[i].replace('/', '_')}"
            img = (batch["image"][0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            drawn = A.save_analysis_picture(img, cam_used, bev, rep, out / "pictures" / f"{stem}.png")
            pictures.append(drawn)
            if model is not None:
                from sdca_models.evaluation.pictures import save_sdca_picture

                pictures.append(
                    save_sdca_picture(
                        out / "pictures" / f"{stem}_vs_truth.png", batch, 0, bev.float(), title=model_name
                    )
                )
    _write_heads_feet(raw, out / "truth")
    reports = predicted if model is not None else truth
    summary = A.summarize(reports)
    A.write_json(out / "summary.json", summary.to_dict())
    A.write_json(out / "images.json", [r.to_dict() for r in reports])
    A.write_text(out / "people.csv", A.people_csv(reports))
    # The true pose is known exactly (sd 0); a predicted one has no known uncertainty (empty sd, p_closer).
    unknown = [PairUncertainty(None, None)] * len(reports) if args.predicted_pose else None
    A.write_text(out / "pairs.csv", A.pairs_csv(reports, unknown))
    hist = A.save_risk_histogram(summary, out / "risk_histogram.png")
    if model is not None:
        true_summary = A.summarize(truth)
        A.write_json(out / "truth" / "summary.json", true_summary.to_dict())
        A.write_json(out / "truth" / "images.json", [r.to_dict() for r in truth])
        A.write_text(out / "truth" / "people.csv", A.people_csv(truth))
        A.write_text(out / "truth" / "pairs.csv", A.pairs_csv(truth))

    # 3. the evaluation protocol on the same images (Table 1 columns)
    table = ""
    if not args.no_eval:
        from sdca_models.evaluation.evaluate import (
            baseline_predictor,
            evaluate,
            markdown_table,
            model_predictor,
        )

        results = [
            evaluate(baseline_predictor(b), norm, name=b, batch_size=4)
            for b in ("cc-oracle", "cc-oracle-plain", "det-pseudo", "feet-oracle")
        ]
        if model is not None:
            # Table 1's BEV-Net predicts the pose; beside it the same model warping with the true pose.
            for name, teacher in ((model_name, False), (f"{model_name}, true pose", True)):
                predictor = model_predictor(model, teacher_forcing=teacher, magnification=magnification)
                results.append(evaluate(predictor, norm, name=name, batch_size=4))
        table = markdown_table(results)

    source = model_name if model is not None else "the annotated feet positions"
    lines = [
        "# sdca demo",
        "",
        f"{len(reports)} synthetic {H}x{W} images (seed {seed}), analysed by {source}. "
        "Safe distance 1.5 m, risk threshold 1.8.",
        *[f"\n**Warning:** {n}." for n in notes],
        "",
        "## Summary",
        "",
    ]
    if model is not None:
        lines += [
            f"### {model_name}",
            "",
            summary.markdown(),
            "",
            "### Ground truth (the annotated feet; truth/)",
            "",
            true_summary.markdown(),
            "",
            "## Per image: ground truth / model",
            "",
            "| image | camera h (m) / pitch (°) | people | closer than 1.5 m to someone | violating pairs | "
            "global risk (1/m²) |",
            "|---|---|---:|---:|---:|---:|",
            *[
                f"| {t.image} | {t.camera_height_m:.1f} / {t.camera_pitch_deg:.1f} | "
                f"{t.num_people} / {p.num_people} | {t.num_in_violation} / {p.num_in_violation} | "
                f"{len(t.violating_pairs)} / {len(p.violating_pairs)} | "
                f"{_pair(t.global_risk_per_m2, p.global_risk_per_m2, '.4f')} |"
                for t, p in zip(truth, predicted, strict=True)
            ],
        ]
    else:
        lines += [
            summary.markdown(),
            "",
            "## Per image",
            "",
            "| image | camera h (m) / pitch (°) | m per BEV px | people | closer than 1.5 m to someone | "
            "violating pairs | global risk (1/m²) |",
            "|---|---|---:|---:|---:|---:|---:|",
            *[
                f"| {r.image} | {r.camera_height_m:.1f} / {r.camera_pitch_deg:.1f} | "
                f"{r.metres_per_bev_px:.3f} | "
                f"{r.num_people} | {r.num_in_violation} | {len(r.violating_pairs)} | "
                f"{r.global_risk_per_m2:.4f} |"
                for r in reports
            ],
        ]
    if table:
        lines += [
            "",
            "## Evaluation protocol (paper Table 1 columns) on these images",
            "",
            "cc-oracle is the paper's CC oracle (GT head map and pose, count renormalised inside the ground "
            "region); det-pseudo boxes the annotations as a fine-tuned detector would (docs/baselines.md).",
            "",
            table,
        ]
    lines += ["", "Pictures: " + ", ".join(p.name for p in pictures), f"Risk histogram: {hist.name}", ""]
    report_md = A.write_text(out / "report.md", "\n".join(lines))

    say("")
    say(summary.markdown())
    if table:
        say("")
        say(table)
    say(
        f"\nwrote {report_md}, summary.json, images.json, people.csv, pairs.csv, {hist.name}"
        + (", truth/" if model is not None else "")
        + f" and {len(pictures)} pictures in {out} ({time.perf_counter() - t0:.1f} s)"
    )
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    demo = sub.add_parser(
        "demo",
        help="run the main job on the embedded synthetic default",
        description="Generate a few fresh synthetic crowd scenes, assess social distancing in each with the "
        "shipped BEV-Net beside the ground truth (metres, risk maps, violating pairs, compliance), score the "
        "paper's protocol against the CC and DET baselines, and write pictures and reports.",
        epilog="examples:\n  sdca demo\n  sdca demo --scenes 4 --images-per-scene 5 --out demo4\n"
        "  sdca demo --checkpoint runs/bevnet-shipped/best.pt --predicted-pose\n  sdca demo --no-model "
        "--image-height 384 --image-width 512",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    demo.add_argument("--out", default="sdca-demo", help="output folder (default ./sdca-demo)")
    demo.add_argument("--scenes", type=int, default=2, help="synthetic scenes (default 2)")
    demo.add_argument("--images-per-scene", type=int, default=3, help="images per scene (default 3)")
    demo.add_argument(
        "--seed", type=int, default=1, help="data seed (default 1; the shipped model was trained on seed 0)"
    )
    demo.add_argument("--regenerate", action="store_true", help="write the synthetic scenes again")
    demo.add_argument(
        "--checkpoint", help="a BEV-Net checkpoint (sdca train) to analyse with instead of the shipped model"
    )
    demo.add_argument(
        "--no-model", action="store_true", help="analyse the annotated feet only (no BEV-Net is run)"
    )
    demo.add_argument(
        "--predicted-pose",
        action="store_true",
        help="convert to metres with the model's predicted camera pose instead of the true one",
    )
    demo.add_argument("--pictures", type=int, default=3, help="analysis pictures to draw (default 3)")
    demo.add_argument("--no-eval", action="store_true", help="skip the evaluation-protocol table")
    demo.add_argument("--height", type=float, default=8.0, help="camera height for the geometry summary (m)")
    demo.add_argument("--pitch", type=float, default=35.0, help="camera pitch for the geometry summary (deg)")
    demo.add_argument(
        "--image-height",
        type=int,
        help="multiple of 8, at least 32 (default the model's, 192; 384 with --no-model)",
    )
    demo.add_argument(
        "--image-width",
        type=int,
        help="multiple of 8, at least 32 (default the model's, 256; 512 with --no-model)",
    )
    demo.add_argument("--quiet", action="store_true")
    demo.set_defaults(func=_run)
