"""Benchmark of ``sdca_geom.bev_warp`` against grid_sample, Kornia and a naive gather (issue 3).

The body lives in :mod:`sdca_models.benchmarks_warp` so that ``sdca bench warp`` runs the same code;
see its docstring for the workloads, the methods and how time and memory are measured.

Like the ``sdca`` command, this script asks PyTorch for transparent huge pages
(``THP_MEM_ALLOC_ENABLE=1``, Linux) unless the variable is set; ``THP_MEM_ALLOC_ENABLE=0`` measures
with 4 KiB pages, what a process that imports ``sdca_geom`` gets by default. The table names which.

Usage::

    python benchmarks/bench_warp.py            # full run; writes the table to benchmarks/README.md
    python benchmarks/bench_warp.py --quick    # a short smoke run; prints only (add --write to record)
    THP_MEM_ALLOC_ENABLE=0 python benchmarks/bench_warp.py --no-write   # 4 KiB pages
"""

from __future__ import annotations

import sys
from pathlib import Path

try:
    from sdca_models import cli
except ImportError:  # a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from sdca_models import cli

cli.prefer_huge_pages()  # before torch is imported: PyTorch reads the setting once

from sdca_models.benchmarks_warp import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
