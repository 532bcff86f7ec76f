"""Benchmark of ``sdca_geom.bev_warp`` against grid_sample, Kornia and a naive gather (issue 3).

The body lives in :mod:`sdca_models.benchmarks_warp` so that ``sdca bench warp`` runs the same code;
see its docstring for the workloads, the methods and how time and memory are measured.

Usage::

    python benchmarks/bench_warp.py            # full run; writes the table to benchmarks/README.md
    python benchmarks/bench_warp.py --quick    # a short smoke run; prints only (add --write to record)
    SDCA_MALLOC=system python benchmarks/bench_warp.py --out-dir DIR   # glibc's default malloc

It runs under the ``sdca`` commands' memory policy (:mod:`sdca_models.app.allocator`: freed memory is
kept, not unmapped), as ``sdca bench warp`` does; the machine line says which.
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    from sdca_models.app import allocator
except ImportError:  # a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from sdca_models.app import allocator

if __name__ == "__main__":
    allocator.configure_or_exit("bench_warp.py")  # as the sdca commands run; SDCA_MALLOC=system opts out
    from sdca_models.benchmarks_warp import main

    sys.exit(main())
