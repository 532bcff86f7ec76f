"""``sdca bench warp [--quick]``: the benchmarks, from the command line."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_warp_arguments(ap: argparse.ArgumentParser) -> None:
    """Options of the warp benchmark (shared with ``benchmarks/bench_warp.py``)."""
    ap.add_argument("--quick", action="store_true", help="fewer rounds, a smoke run; prints only")
    ap.add_argument("--workloads", nargs="+", choices=["bevnet", "small"], default=None)
    ap.add_argument("--out-dir", type=Path, default=None, help="folder of README.md and results/")
    ap.add_argument("--write", action="store_true", help="write README/JSON/PNG even with --quick")
    ap.add_argument("--no-write", action="store_true", help="print the table only")
    ap.add_argument(
        "--threads", type=int, default=None, help="torch threads (default: torch's default, one per core)"
    )


def _run_warp(args: argparse.Namespace) -> int:
    from sdca_models import benchmarks_warp  # torch and the geometry load only when run

    return benchmarks_warp.main_from_args(args, " ".join(["sdca", *sys.argv[1:]]))


def register(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="run a benchmark (warp: bev_warp against the generic warps)")
    which = bench.add_subparsers(dest="benchmark", metavar="BENCHMARK", required=True)
    warp = which.add_parser("warp", help="sdca_geom.bev_warp vs grid_sample, Kornia, gathers (issue 3)")
    add_warp_arguments(warp)
    warp.set_defaults(func=_run_warp)
