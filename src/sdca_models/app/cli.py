"""The ``sdca`` command line: ``sdca demo``, and the subcommands that later modules register."""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from sdca_models import __version__


class UsageError(Exception):
    """A user's mistake (an argument, a file, a value): :func:`main` prints ``sdca COMMAND: MESSAGE`` as
    one line on stderr and returns 2, with no traceback. Raise it from any command with a message that
    names the argument or file and says what was expected."""


def check_number(
    flag: str,
    value: float,
    what: str,
    *,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """``value`` if it is finite and inside the interval, else a :class:`UsageError` naming ``flag``.

    ``what`` says what the number is (``"the camera height in metres"``); the bounds are inclusive unless
    ``low_open``/``high_open``.
    """
    inside = math.isfinite(value)
    if inside and low is not None:
        inside = value > low if low_open else value >= low
    if inside and high is not None:
        inside = value < high if high_open else value <= high
    if not inside:
        lo = "-inf" if low is None else f"{low:g}"
        hi = "inf" if high is None else f"{high:g}"
        interval = (
            f"{'(' if low is None or low_open else '['}{lo}, {hi}{')' if high is None or high_open else ']'}"
        )
        raise UsageError(f"{flag}: expected {what}, a finite number in {interval}, got {value:g}")
    return value


def check_count(flag: str, value: int, minimum: int, what: str) -> int:
    """``value`` if it is at least ``minimum``, else a :class:`UsageError` naming ``flag``."""
    if value < minimum:
        raise UsageError(f"{flag}: expected {what} (an integer >= {minimum}), got {value}")
    return value


def check_out_dir(flag: str, path: str | os.PathLike) -> Path:
    """An output folder, absent (it is made) or a folder; a :class:`UsageError` when a file is in the way."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise UsageError(f"{flag}: {out} exists and is not a folder; give a folder for the outputs")
    for parent in out.parents:
        if parent.exists() and not parent.is_dir():
            raise UsageError(f"{flag}: {parent} is not a folder, so {out} cannot be made")
    return out


def check_device(flag: str, device: str) -> str:
    """A torch device this machine has (``cpu``, ``cuda``, ``cuda:N``, ``mps``), or a :class:`UsageError`."""
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError, TypeError):
        raise UsageError(f"{flag}: expected a device such as cpu, cuda or cuda:0, got {device!r}") from None
    if dev.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            raise UsageError(f"{flag}: {device!r} asked for, but this machine has no CUDA device; use cpu")
        if dev.index is not None and dev.index >= n:
            raise UsageError(f"{flag}: {device!r} asked for, but this machine has {n} CUDA device(s)")
    elif dev.type == "mps":
        if not (hasattr(torch.backends, "mps") and torch.backends.mps.is_available()):
            raise UsageError(f"{flag}: 'mps' asked for, but this machine has no MPS device; use cpu")
    elif dev.type != "cpu":
        raise UsageError(f"{flag}: expected cpu, cuda, cuda:N or mps, got {device!r}")
    return device


def load_model(flag: str, path: str | os.PathLike, device: str = "cpu"):
    """:func:`sdca_models.training.loading.load_model`, with a :class:`UsageError` naming ``flag`` for a
    file that is no readable checkpoint and for weights that are not finite (a damaged file, or a run
    that diverged): ``(model, checkpoint)``."""
    import torch

    from sdca_models.training.checkpoint import CheckpointError
    from sdca_models.training.loading import load_model as _load

    try:
        model, ckpt = _load(path, device=device)
    except CheckpointError as exc:
        raise UsageError(f"{flag}: {exc}") from None
    bad = [
        name
        for name, t in model.state_dict().items()
        if t.is_floating_point() and not bool(torch.isfinite(t).all())
    ]
    if bad:
        raise UsageError(
            f"{flag}: {path}: {len(bad)} weight tensor(s) hold NaN or inf (first: {bad[0]}); "
            "the checkpoint is damaged or its run diverged"
        )
    return model, ckpt


def load_shipped(flag: str = "--checkpoint"):
    """The shipped BEV-Net (:func:`sdca_models.app.shipped.load_shipped_model`, SHA-256 checked), with a
    :class:`UsageError` naming the file when it is missing or damaged: ``(model, checkpoint)``."""
    from sdca_models.app.shipped import load_shipped_model
    from sdca_models.training.checkpoint import CheckpointError

    try:
        return load_shipped_model()
    except CheckpointError as exc:
        raise UsageError(f"{flag} not given, so the shipped model: {exc}") from None


def checkpoint_magnification(ckpt: dict) -> float:
    """The heatmap magnification ``m`` (paper §4.4) a checkpoint's model was trained with: its config's
    ``loss.magnification``, or :data:`sdca_models.network.losses.MAGNIFICATION` when it stores none."""
    from sdca_models.network.losses import MAGNIFICATION

    return float(ckpt.get("config", {}).get("loss", {}).get("magnification", MAGNIFICATION))


#: The image size a model runs at when its checkpoint records none.
DEFAULT_MODEL_SIZE = (384, 512)


def model_image_size(ckpt: dict) -> tuple[int, int] | None:
    """The image size ``(H, W)`` a checkpoint's model was trained at, from its run's ``[synth]`` table, or
    None when the checkpoint does not record one."""
    size = (ckpt.get("config") or {}).get("synth", {}).get("image_size")
    if isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(v, int) for v in size):
        return int(size[0]), int(size[1])
    return None


#: Subcommand modules under ``sdca_models.app.commands``; each defines ``register(subparsers)`` that adds
#: its parser and sets ``func``. Add one line per command; the import stays cheap (heavy imports
#: belong inside the command's function).
COMMANDS = [
    "demo",
    "analyze",
    "synth",
    "train",
    "evaluate",
    "model_info",
    "bench",
    "calibrate",
    "study",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sdca",
        description="Social distancing compliance assessment from a single camera image (BEV-Net).",
    )
    parser.add_argument("--version", action="version", version=f"sdca {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"sdca_models.app.commands.{name}").register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except UsageError as exc:
        # One line, whatever the message holds (a wrapped library error may span several).
        message = " ".join(line.strip() for line in str(exc).splitlines() if line.strip())
        print(f"sdca {args.command}: {message}", file=sys.stderr)
        return 2


def entry() -> None:
    """The ``sdca`` console command: apply the process's memory policy, then :func:`main`.

    The policy (:mod:`sdca_models.app.allocator`, ``SDCA_MALLOC``) belongs to the program, not to
    :func:`main`, which tests and other programs call in their own process.
    """
    from sdca_models.app import allocator

    allocator.configure_or_exit("sdca")
    sys.exit(main())


if __name__ == "__main__":
    entry()
