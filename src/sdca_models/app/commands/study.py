"""``sdca study --data DIR --budget MINUTES [--resolution H W] [--out DIR]``: Table 1 on a data set.

Trains BEV-Net and its ablations within the budget (resumable), evaluates every row on the test split of
both protocols, writes ``study.md``, ``study.json`` and ``study_maps.png`` (:mod:`sdca_models.app.study`).
"""

from __future__ import annotations

import argparse
import shlex
from pathlib import Path

from sdca_models.app.cli import UsageError, check_count, check_device, check_number, check_out_dir


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this study (the options that were given, spelled out)."""
    parts = [
        "sdca",
        "study",
        "--data",
        str(args.data),
        "--budget",
        f"{args.budget:g}",
        "--out",
        str(args.out),
    ]
    if args.resolution:
        parts += ["--resolution", *map(str, args.resolution)]
    if args.config:
        parts += ["--config", str(args.config)]
    if args.preset != "bevnet-small":
        parts += ["--preset", args.preset]
    if args.device != "auto":
        parts += ["--device", args.device]
    if args.pictures != 4:
        parts += ["--pictures", str(args.pictures)]
    if args.ablations is not None:
        parts += ["--ablations", *args.ablations]
    if args.no_scene_ablations:
        parts += ["--no-scene-ablations"]
    if args.recipes:
        parts += ["--recipes"]
    for s in args.set or []:
        parts += ["--set", s]
    return shlex.join(parts)


def _image_size(root: Path) -> tuple[int, int]:
    from sdca_models.data import CityUHKBEV

    item = CityUHKBEV(root)[0]
    return tuple(int(v) for v in item["image"].shape[-2:])


def _run(args: argparse.Namespace) -> int:
    from sdca_models.app import study
    from sdca_models.data import SceneFormatError
    from sdca_models.training.checkpoint import CheckpointError
    from sdca_models.training.config import ConfigError, apply_overrides, read_config_file
    from sdca_models.training.datasets import has_scenes

    check_number("--budget", args.budget, "the training minutes", low=0.0, low_open=True, high=1e6)
    check_count("--pictures", args.pictures, 0, "test images in the figure")
    if args.device != "auto":
        check_device("--device", args.device)
    data = Path(args.data)
    synth = None
    if args.resolution is not None:
        h, w = args.resolution
        if h < 16 or w < 16:
            raise UsageError(f"--resolution: expected H W of at least 16 pixels each, got {h} {w}")
    if data.exists() and not data.is_dir():
        raise UsageError(f"--data: {data} is not a folder (expected scene_NNN.h5 files and splits.json)")
    if not has_scenes(data):
        if args.resolution is None:
            what = "does not exist" if not data.exists() else "holds no scene_NNN.h5 file"
            raise UsageError(
                f"--data: {data} {what}; make a data set with `sdca synth {data}`, or give --resolution H W "
                "to have the study generate the default synthetic benchmark there at that size"
            )
        synth = {"preset": "default", "image_size": list(args.resolution)}
    elif args.resolution is not None and _image_size(data) != tuple(args.resolution):
        got = _image_size(data)
        raise UsageError(
            f"--resolution: {data} holds {got[0]}x{got[1]} images, not {args.resolution[0]}x"
            f"{args.resolution[1]}; give another --data folder (the study generates it) or drop --resolution"
        )
    out = check_out_dir("--out", args.out)
    try:
        study.bevnet_rows(args.ablations)
    except ValueError as exc:
        raise UsageError(f"--ablations: {exc}") from None
    try:
        base = read_config_file(args.config) if args.config else study.study_recipe(args.preset)
        if args.config and args.preset != "bevnet-small":
            base.setdefault("model", {})["preset"] = args.preset
        base = apply_overrides(base, args.set or [])
        study.run_config(base, "bevnet", "mixed", data, out, 1.0, synth=synth)  # check it before training
    except ConfigError as exc:
        raise UsageError(
            f"{args.config or '--set'}: {exc}" if args.config or args.set else str(exc)
        ) from None
    if synth is None:  # the data exist: refuse a table it cannot make before writing anything
        try:
            study.check_test_parts(data)
        except study.StudyDataError as exc:
            raise UsageError(f"--data: {exc}") from None
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.quiet
    try:
        result = study.run_study(
            data,
            out,
            args.budget,
            base=base,
            ablations=args.ablations,
            scene_ablations=not args.no_scene_ablations,
            recipes=args.recipes,
            device=args.device,
            pictures=args.pictures,
            synth=synth,
            progress=progress,
        )
    except study.StudyDataError as exc:
        raise UsageError(f"--data: {exc}") from None
    except (ConfigError, CheckpointError, SceneFormatError) as exc:
        raise UsageError(str(exc)) from None
    machine = study.machine_description(args.device, args.machine_note)
    jpath, mpath = study.write_outputs(result, out, machine, _command(args), args.budget)
    print(mpath.read_text(), end="")
    print(f"wrote {mpath}, {jpath}" + (f", {out / 'study_maps.png'}" if args.pictures else ""))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "study",
        help="Table 1 in one command: train BEV-Net and its ablations within a budget, score every row",
        description="Train BEV-Net and its ablations (one run per row and protocol, the budget split "
        "equally, resumable), evaluate them and every `sdca evaluate --baseline` on the test split of the "
        "mixed and the scene-disjoint protocol, and write study.md (Table 1's layout, the paper's numbers "
        "beside), study.json and study_maps.png into --out. A rerun continues where it stopped.",
    )
    p.add_argument("--data", required=True, help="data folder (scene_NNN.h5 files and splits.json)")
    p.add_argument("--budget", type=float, required=True, metavar="MINUTES", help="training minutes in all")
    p.add_argument(
        "--resolution",
        type=int,
        nargs=2,
        metavar=("H", "W"),
        default=None,
        help="image size: generate the default synthetic benchmark at H x W into --data when it holds "
        "none; else --data's images must have this size",
    )
    p.add_argument("--out", default="runs/study", help="the study's folder (default runs/study)")
    p.add_argument("--config", default=None, help="training config of the BEV-Net rows (default: built in)")
    p.add_argument(
        "--preset", default="bevnet-small", help="model preset of the BEV-Net rows (default bevnet-small)"
    )
    p.add_argument(
        "--ablations",
        nargs="*",
        default=None,
        metavar="NAME",
        help="ablation rows to train besides bevnet (default: all of "
        "sdca_models.network.bevnet.ABLATIONS; none: give the flag alone)",
    )
    p.add_argument(
        "--no-scene-ablations",
        action="store_true",
        help="train the ablation rows on the mixed protocol only (as the paper's Table 1); bevnet is "
        "trained on both protocols either way",
    )
    p.add_argument(
        "--recipes",
        action="store_true",
        help="add the recipe rows (mixed protocol, equal epochs): the authors' weight decay, the authors' "
        "BEV-stage schedule, both (sdca_models.app.study.RECIPES)",
    )
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a training setting")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N (training and evaluation)")
    p.add_argument("--pictures", type=int, default=4, metavar="N", help="test images in study_maps.png")
    p.add_argument(
        "--machine-note", default="", help="appended to the machine line (e.g. 'shared with other jobs')"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)
