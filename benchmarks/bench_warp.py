"""Benchmark of ``sdca_geom.bev_warp`` against grid_sample, Kornia and a naive gather (issue 3).

The body lives in :mod:`sdca_models.benchmarks_warp` so that ``sdca bench warp`` runs the same code;
see its docstring for the workloads, the methods and how time and memory are measured.

Usage::

    python benchmarks/bench_warp.py            # full run; writes the table to benchmarks/README.md
    python benchmarks/bench_warp.py --quick    # a short smoke run; prints only (add --write to record)
    THP_MEM_ALLOC_ENABLE=1 python benchmarks/bench_warp.py --no-write   # PyTorch's huge-page allocation
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    from sdca_models.benchmarks_warp import main
except ImportError:  # a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from sdca_models.benchmarks_warp import main

if __name__ == "__main__":
    sys.exit(main())
