"""Two evaluations of the same images compared: the mean per-image difference of a metric and its 95 %
paired-bootstrap interval (is one method better than another on this test split, or is it noise?).

Both evaluations score the same images (``per_image.csv`` of :func:`sdca_models.evaluation.evaluate.
write_report`, or :attr:`EvalResult.per_image`); images are resampled with replacement, jointly for the
two methods, so that what the images share (a hard crowd is hard for both) cancels.
"""

from __future__ import annotations

import csv
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["COMPARED", "paired_bootstrap", "read_per_image"]

#: The compared metrics: (per-image key, name in the result, factor, True when lower is better).
COMPARED: tuple[tuple[str, str, float, bool], ...] = (
    ("chamfer", "chamfer_m", 1.0, True),
    ("risk_iou", "risk_iou_pct", 100.0, False),
)


def read_per_image(path: str | os.PathLike) -> list[dict[str, Any]]:
    """The rows of a report's ``per_image.csv`` (``id`` a string, every other column a float)."""
    with Path(path).open(newline="") as fh:
        return [{k: (v if k == "id" else float(v)) for k, v in r.items()} for r in csv.DictReader(fh)]


def paired_bootstrap(
    a: Sequence[Mapping[str, Any]],
    b: Sequence[Mapping[str, Any]],
    *,
    draws: int = 10000,
    seed: int = 0,
    level: float = 0.95,
) -> dict[str, dict[str, Any]]:
    """Method ``a`` minus method ``b``, image by image, for Chamfer D (m) and risk IoU (%).

    Args:
        a, b: per-image rows (``id``, ``chamfer``, ``risk_iou``) of the same images in the same order.
        draws: bootstrap resamples of the images.
        seed: numpy's generator seed (the interval is reproducible).
        level: the interval's coverage.

    Returns:
        per metric of :data:`COMPARED`: ``mean_difference`` (a − b), ``ci95`` (the percentile interval at
        ``level``), ``significant`` (the interval excludes 0), ``a_better_images`` (images where ``a``
        is strictly better), ``images``.

    Raises:
        ValueError: the two score different images, or none.
    """
    ids = [str(r["id"]) for r in a]
    if ids != [str(r["id"]) for r in b]:
        raise ValueError("the two evaluations scored different images (or in another order)")
    if not ids:
        raise ValueError("no image to compare")
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(ids), size=(int(draws), len(ids)))
    tail = 100.0 * (1.0 - level) / 2.0
    out: dict[str, dict[str, Any]] = {}
    for key, label, factor, lower in COMPARED:
        d = factor * (np.array([float(r[key]) for r in a]) - np.array([float(r[key]) for r in b]))
        boot = d[pick].mean(axis=1)
        lo, hi = float(np.percentile(boot, tail)), float(np.percentile(boot, 100.0 - tail))
        out[label] = {
            "mean_difference": float(d.mean()),
            "ci95": [lo, hi],
            "significant": bool(lo > 0.0 or hi < 0.0),
            "a_better_images": int((d < 0).sum() if lower else (d > 0).sum()),
            "images": len(d),
        }
    return out
