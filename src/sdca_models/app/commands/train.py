"""``sdca train CONFIG [--resume | --force] [--set KEY=VALUE ...]``: the staged BEV-Net recipe (paper §5.1).

Under ``torchrun --nproc-per-node N`` the same command trains with DistributedDataParallel (gloo on the
CPU, nccl on CUDA); rank 0 logs and writes the checkpoints.

A user's mistake — a config that does not load, a missing data set (the message gives the ``sdca synth``
command that makes it), a split or scene file that cannot be used, a weight file that does not fit, a
checkpoint that cannot be resumed, an ``out_dir`` that already holds a run — is one line on stderr and
exit status 2 (:class:`sdca_models.app.cli.UsageError`).
"""

from __future__ import annotations

import argparse
import json
import os

from sdca_models.app.cli import UsageError


def _run(args: argparse.Namespace) -> int:
    from sdca_models.data import SceneFormatError
    from sdca_models.training.checkpoint import CheckpointError
    from sdca_models.training.config import ConfigError, config_to_dict, load_config

    if args.resume and args.force:
        raise UsageError("--resume continues the run in OUT_DIR, --force starts it over: give one of them")
    overrides = list(args.set or [])
    if args.out is not None:
        overrides.append(f"out_dir={json.dumps(args.out)}")
    if args.data is not None:
        overrides.append(f"data.root={json.dumps(args.data)}")
    if args.device is not None:
        overrides.append(f"runtime.device={json.dumps(args.device)}")
    if args.max_minutes is not None:
        overrides.append(f"runtime.max_minutes={args.max_minutes}")
    if args.max_steps is not None:
        overrides.append(f"runtime.max_steps={args.max_steps}")
    try:
        cfg = load_config(args.config, overrides)
    except ConfigError as exc:
        raise UsageError(str(exc)) from None
    if args.print_config:
        print(json.dumps(config_to_dict(cfg), indent=2))
        return 0
    from sdca_models.training.trainer import train

    try:
        summary = train(cfg, resume=args.resume, force=args.force, progress=False if args.quiet else None)
    except (ConfigError, CheckpointError, SceneFormatError) as exc:
        raise UsageError(str(exc)) from None
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps(summary, indent=2))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train BEV-Net with the staged recipe of the paper (single process or torchrun DDP)",
        description="Train BEV-Net from a TOML/YAML config (docs/training.md). Checkpoints, log.jsonl, "
        "steps.csv, epochs.csv and loss_curves.png go to the config's out_dir; an out_dir that already "
        "holds a run needs --resume or --force.",
    )
    p.add_argument("config", metavar="CONFIG", help="a .toml or .yaml config file (configs/*.toml)")
    p.add_argument("--resume", action="store_true", help="continue bit-for-bit from OUT_DIR/last.pt")
    p.add_argument(
        "--force",
        action="store_true",
        help="start afresh in an OUT_DIR that holds a run: deletes its checkpoints, snapshots and logs",
    )
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a setting, e.g. --set optim.lr=4e-4 --set stages.0.epochs=2 (repeatable)",
    )
    p.add_argument("--out", default=None, help="shortcut for --set out_dir=...")
    p.add_argument("--data", default=None, help="shortcut for --set data.root=...")
    p.add_argument("--device", default=None, help="shortcut for --set runtime.device=... (auto, cpu, cuda)")
    p.add_argument(
        "--max-minutes", type=float, default=None, help="stop with a checkpoint after this wall time"
    )
    p.add_argument("--max-steps", type=int, default=None, help="stop with a checkpoint after this many steps")
    p.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)
