"""``sdca model-info [--preset NAME] [--ablation NAME]``: parameter counts of BEV-Net per branch and
component."""

from __future__ import annotations

import argparse
import json

#: Independently known sizes printed next to the counted ones (paper configuration).
KNOWN = {
    "VGG-16-BN conv1_1..conv4_3 (7,635,264 conv + 5,376 BN)": 7_640_640,
    "ResNet-101 without fc (44,549,160 with the 1000-way fc)": 42_500_160,
}


def parameter_table(net) -> list[tuple[str, int]]:
    """``[(name, parameters)]``: each branch, its components, and the total."""

    def n(m) -> int:
        return 0 if m is None else sum(p.numel() for p in m.parameters())

    rows: list[tuple[str, int]] = []
    for name in ("head", "feet"):
        branch = getattr(net, name)
        if branch is not None:
            rows += [
                (name, n(branch)),
                (f"  {name}.encoder", n(branch.encoder)),
                (f"  {name}.decoder", n(branch.decoder)),
            ]
    rows += [
        ("pose", n(net.pose)),
        ("  pose.backbone", n(net.pose.backbone)),
        ("  pose.fc", n(net.pose.head)),
    ]
    rows += [("bev", n(net.attention) + n(net.bev_decoder))]
    if net.attention is not None:
        rows.append(("  bev.attention", n(net.attention)))
    rows += [("  bev.decoder", n(net.bev_decoder)), ("total", n(net))]
    return rows


def _run(args: argparse.Namespace) -> int:
    from sdca_models.network.bevnet import ABLATIONS, BEVNet, bevnet_config

    overrides: dict[str, object] = {}
    if args.feet_only:
        overrides["use_head"] = False
    if args.head_only:
        overrides["use_feet"] = False
    if args.no_group:
        overrides["group_transform"] = False
    if args.no_attention:
        overrides["plane_fusion"] = "mean"
    from sdca_models.app.cli import UsageError

    if args.feet_only and args.head_only:
        raise UsageError("--feet-only, --head-only: give one of them (a BEV-Net needs one branch or both)")
    if args.ablation is not None:
        if args.ablation not in ABLATIONS:
            raise UsageError(f"--ablation: expected one of {', '.join(ABLATIONS)}, got {args.ablation!r}")
        overrides = {**ABLATIONS[args.ablation], **overrides}
    try:
        cfg = bevnet_config(args.preset, **overrides)
    except ValueError as err:
        raise UsageError(f"--preset: {err}") from None
    net = BEVNet(cfg)
    rows = parameter_table(net)
    if args.json:
        print(
            json.dumps(
                {
                    "preset": args.preset,
                    "config": cfg.to_dict(),
                    "parameters": dict((name.strip(), count) for name, count in rows),
                },
                indent=2,
            )
        )
        return 0
    print(f"BEV-Net preset {args.preset!r}" + (f" with {overrides}" if overrides else ""))
    print(
        f"  VGG widths x{cfg.vgg_width:g}, pose backbone {cfg.pose_backbone} (width {cfg.pose_width}), "
        f"head planes {list(cfg.planes)} m"
        + (f" fused by {cfg.plane_fusion}" if len(cfg.planes) > 1 and cfg.use_head else "")
    )
    width = max(len(r[0]) for r in rows)
    for name, count in rows:
        print(f"  {name:<{width}}  {count:>12,}")
    if args.preset == "bevnet" and not overrides:
        print("  known sizes:")
        for what, count in KNOWN.items():
            print(f"    {what}: {count:,}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model-info", help="parameter counts of BEV-Net per branch")
    # Presets are validated in _run: importing the model here would import torch for every command.
    p.add_argument(
        "--preset", default="bevnet", help="bevnet (the paper's, default), bevnet-small or bevnet-tiny"
    )
    p.add_argument("--feet-only", action="store_true", help='ablation "Feet only" (no head branch)')
    p.add_argument("--head-only", action="store_true", help='ablation "Head only" (no feet branch)')
    p.add_argument(
        "--no-group", action="store_true", help='ablation "No group transf." (one head plane at 1.75 m)'
    )
    p.add_argument(
        "--no-attention", action="store_true", help="ablation: the head planes' mean instead of attention"
    )
    p.add_argument(
        "--ablation",
        metavar="NAME",
        help="a named ablation (feet-only, head-only, no-group-1.5675m, no-group-1.75m, no-attention), "
        "as in configs/ablations/",
    )
    p.add_argument("--json", action="store_true", help="print JSON (config and counts) instead of a table")
    p.set_defaults(func=_run)
