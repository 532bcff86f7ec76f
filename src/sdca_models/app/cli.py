"""The ``sdca`` command line: ``sdca demo``, and the subcommands that later modules register."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from sdca_models import __version__


class UsageError(Exception):
    """A user's mistake (an argument, a file, a value): :func:`main` prints ``sdca COMMAND: MESSAGE`` as
    one line on stderr and returns 2, with no traceback. Raise it from any command with a message that
    names the argument or file and says what was expected."""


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
        print(f"sdca {args.command}: {exc}", file=sys.stderr)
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
