"""Matplotlib for every room that draws: the non-interactive ``Agg`` backend, and PNGs written atomically.

Imports only matplotlib (lazily), so the network, data, evaluation, training and application rooms may all
use it.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["plt", "save_figure"]


def plt():
    """``matplotlib.pyplot`` on the ``Agg`` backend (imported on first use: matplotlib is slow to import)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as pyplot

    return pyplot


def save_figure(fig, path: str | os.PathLike) -> Path:
    """Write ``fig`` to ``path`` (PNG) through a temporary file and a rename, then close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp.png")
    fig.savefig(tmp, dpi=110, bbox_inches="tight")
    os.replace(tmp, path)
    plt().close(fig)
    return path
