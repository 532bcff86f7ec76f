"""Benchmark of ``sdca_geom.bev_warp`` against grid_sample, Kornia and a naive gather (issue 16).

Usage::

    python benchmarks/bench_warp.py                 # both memory policies; writes this machine kind's
                                                    # section of benchmarks/README.md and results/
    python benchmarks/bench_warp.py --isa avx2      # on an AVX-512 machine: ATen, oneDNN, FBGEMM at AVX2
    python benchmarks/bench_warp.py --profile       # add a perf profile of the forward (ISA of the kernels)
    python benchmarks/bench_warp.py --quick         # a short smoke run; prints only (add --write to record)

The harness is ``warp_harness.py`` next to this file (see its docstring for what is measured and how).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

try:
    from sdca_models.app import allocator
except ImportError:  # a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from sdca_models.app import allocator

HERE = Path(__file__).resolve().parent


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer rounds and methods; prints only")
    ap.add_argument("--workloads", nargs="+", choices=["bevnet", "small"], default=["bevnet", "small"])
    ap.add_argument("--policies", nargs="+", choices=["retain", "system"], default=["retain", "system"])
    ap.add_argument("--isa", choices=["avx2"], default=None, help="hold ATen, oneDNN and FBGEMM to AVX2")
    ap.add_argument("--profile", action="store_true", help="perf profile of the forward (needs perf)")
    ap.add_argument("--out-dir", type=Path, default=HERE, help="folder of README.md and results/")
    ap.add_argument("--write", action="store_true", help="write README/JSON/PNG even with --quick")
    ap.add_argument("--no-write", action="store_true", help="print the tables only")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)  # one policy's JSON
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    allocator.configure_or_exit("bench_warp.py")  # the child's policy comes from SDCA_MALLOC
    import torch

    sys.path.insert(0, str(HERE))
    import warp_harness

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.child is not None:
        res = warp_harness.measure(args.quick, args.workloads)
        args.child.write_text(json.dumps(res) + "\n")
        return 0
    argv = sys.argv[1:] if argv is None else argv
    return warp_harness.main(args, " ".join(["python benchmarks/bench_warp.py", *argv]))


if __name__ == "__main__":
    sys.exit(main())
