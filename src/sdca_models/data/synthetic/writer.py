"""Writing a data set: scene files (in a spawn process pool), ``splits.json`` and ``synth_summary.json``.

Deterministic for a seed whatever the number of workers (every scene and image draws from its own
stream); every file is written to a temporary name and renamed.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path

import torch

from sdca_models.data.cityuhk.splits import make_splits, write_splits
from sdca_models.data.h5io import atomic_write_text, write_scene
from sdca_models.data.synthetic.arrays import generate_scene, scene_stats
from sdca_models.data.synthetic.config import SynthConfig

__all__ = ["DATASET_FILES", "existing_dataset", "generate_dataset"]


def _write_one(args) -> dict:
    cfg, index, out_dir = args
    torch.set_num_threads(1)
    t0, c0 = time.perf_counter(), time.process_time()
    arrays = generate_scene(cfg, index)
    t1 = time.perf_counter()
    path = Path(out_dir) / f"scene_{index:03d}.h5"
    write_scene(
        path,
        arrays,
        attrs={
            "format": "CityUHK-X-BEV",
            "generator": "sdca synthetic",
            "seed": cfg.seed,
            "scene": index,
            "config": json.dumps(_cfg_json(cfg)),
        },
        compression=cfg.compression,
    )
    stats = scene_stats(arrays)
    stats.update(
        scene=index, generate_s=t1 - t0, write_s=time.perf_counter() - t1, cpu_s=time.process_time() - c0
    )
    return stats


def _cfg_json(cfg: SynthConfig) -> dict:
    d = asdict(cfg)
    d.pop("extra", None)
    return d


#: Names of a data set in its folder: :func:`generate_dataset` refuses a folder holding any of them.
DATASET_FILES = ("scene_*.h5", "splits.json", "synth_summary.json")
#: What ``overwrite=True`` removes besides them: the preview and the temp files of a killed run.
_LEFTOVERS = (
    "preview.png",
    ".preview.png.*.tmp",
    ".scene_*.h5.*.tmp",
    ".splits.json.*.tmp",
    ".synth_summary.json.*.tmp",
)


def existing_dataset(out_dir: str | os.PathLike) -> list[Path]:
    """The files of a data set (:data:`DATASET_FILES`) in ``out_dir``, sorted; empty if there is none."""
    out = Path(out_dir)
    if not out.is_dir():
        return []
    return sorted({p for pat in DATASET_FILES for p in out.glob(pat)})


def generate_dataset(
    out_dir: str | os.PathLike,
    cfg: SynthConfig,
    workers: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> dict:
    """Write ``scene_NNN.h5`` for every scene, ``splits.json`` and ``synth_summary.json`` to ``out_dir``.

    Every file is written to a hidden temp name and renamed, so a killed run leaves only complete scene
    files (and no ``splits.json`` if it did not finish).

    Args:
        out_dir: destination folder (created). Other files in it are left alone.
        cfg: the generator configuration.
        workers: processes (default: ``min(2, cpu_count, num_scenes)``; never more than ``num_scenes``);
            1 runs in this process.
        progress: show a tqdm bar.
        overwrite: replace a data set already in ``out_dir``: its scene files, ``splits.json``,
            ``synth_summary.json``, ``preview.png`` and a killed run's temp files are removed first, so
            the old and the new data set never mix.

    Returns:
        the summary (counts, visible share, violation share, timings).

    Raises:
        FileExistsError: ``out_dir`` holds a data set (:data:`DATASET_FILES`) and ``overwrite`` is False;
            nothing is written.
        NotADirectoryError: ``out_dir`` is a file.
        ValueError: ``workers`` is not an integer >= 1.
    """
    from tqdm import tqdm

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out}: exists and is not a folder")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    old = existing_dataset(out)
    if old and not overwrite:
        names = ", ".join(p.name for p in old[:3]) + (f" and {len(old) - 3} more" if len(old) > 3 else "")
        raise FileExistsError(
            f"{out} already holds a data set ({names}); overwrite=True (sdca synth --force) replaces it"
        )
    out.mkdir(parents=True, exist_ok=True)
    if overwrite:
        for p in sorted({*old, *(q for pat in _LEFTOVERS for q in out.glob(pat))}):
            p.unlink()
    # Never more processes than scenes (each would import torch for nothing).
    workers = min(2, os.cpu_count() or 1, cfg.num_scenes) if workers is None else min(workers, cfg.num_scenes)
    jobs = [(cfg, i, str(out)) for i in range(cfg.num_scenes)]
    t0 = time.perf_counter()
    if workers <= 1:
        results = [_write_one(j) for j in tqdm(jobs, desc="scenes", disable=not progress)]
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            results = list(
                tqdm(pool.imap(_write_one, jobs), total=len(jobs), desc="scenes", disable=not progress)
            )
    wall = time.perf_counter() - t0
    counts = {f"scene_{r['scene']:03d}": cfg.images_per_scene for r in results}
    write_splits(out / "splits.json", make_splits(counts, seed=cfg.seed))
    people = sum(r["people"] for r in results)
    images = sum(r["images"] for r in results)
    summary = {
        "config": _cfg_json(cfg),
        "scenes": cfg.num_scenes,
        "images": images,
        "people": people,
        "people_per_image": people / max(images, 1),
        "feet_visible_share": sum(r["visible"] for r in results) / max(people, 1),
        "violating_share": sum(r["violating"] for r in results) / max(people, 1),
        "workers": workers,
        "wall_s": wall,
        "generate_s_per_image_in_worker": sum(r["generate_s"] for r in results) / max(images, 1),
        "write_s_per_image_in_worker": sum(r["write_s"] for r in results) / max(images, 1),
        # CPU time is insensitive to other processes on the machine: images x this / cores is the wall
        # time on an otherwise idle machine (plus process start-up).
        "cpu_s_per_image_in_worker": sum(r["cpu_s"] for r in results) / max(images, 1),
    }
    atomic_write_text(out / "synth_summary.json", json.dumps(summary, indent=2))
    return summary
