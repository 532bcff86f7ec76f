"""``sdca demo``: the main job on the embedded synthetic default."""

from __future__ import annotations

import argparse
import math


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


def _run(args: argparse.Namespace) -> int:
    print(_geometry_report(args.height, args.pitch, (args.image_height, args.image_width)))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    demo = sub.add_parser("demo", help="run the main job on the embedded synthetic default")
    demo.add_argument("--height", type=float, default=8.0, help="camera height in metres (default 8)")
    demo.add_argument(
        "--pitch", type=float, default=35.0, help="pitch below the horizon in degrees (default 35)"
    )
    demo.add_argument("--image-height", type=int, default=384)
    demo.add_argument("--image-width", type=int, default=512)
    demo.set_defaults(func=_run)
