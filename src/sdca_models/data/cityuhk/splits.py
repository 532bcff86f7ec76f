"""``splits.json``: the mixed and the scene-disjoint train / val / test splits of a data set.

``mixed`` (the paper's main setting) spreads a scene's images over the parts; ``scene`` holds out whole
scenes (the supplement's unseen-scene setting). Format: ``docs/data.md``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from sdca_models.data.h5io import SceneFormatError, atomic_write_text

__all__ = ["PARTS", "PROTOCOLS", "make_splits", "read_splits", "write_splits"]

PROTOCOLS = ("mixed", "scene")
PARTS = ("train", "val", "test")


def _cut(n: int, fraction: float, keep_one_each: bool) -> int:
    k = round(n * fraction)
    if keep_one_each and n >= 3:
        k = min(max(k, 1), n - 2)
    return max(0, min(k, n))


def make_splits(
    counts: Mapping[str, int], seed: int = 0, test_fraction: float = 0.2, val_fraction: float = 0.2
) -> dict[str, dict[str, list[list]]]:
    """The mixed and the scene-disjoint splits of a data set.

    Args:
        counts: ``scene stem -> number of images`` (e.g. ``{"scene_000": 50}``).
        seed: shuffling seed.
        test_fraction: share of images (mixed) or scenes (scene) held out for test.
        val_fraction: share of the rest used for validation (0.2: train : val = 4 : 1, the paper's).

    Returns:
        ``{"mixed": {"train": [[stem, index], ...], "val": ..., "test": ...}, "scene": {...}}``; in
        ``scene`` every scene lies in exactly one part (whole scenes held out), in ``mixed`` images of a
        scene are spread over the parts. Entries are sorted.
    """
    rng = np.random.default_rng(seed)
    stems = sorted(counts)
    images = [[s, i] for s in stems for i in range(int(counts[s]))]
    order = rng.permutation(len(images))
    n_test = _cut(len(images), test_fraction, True)
    n_val = _cut(len(images) - n_test, val_fraction, True)
    mixed = {
        "test": [images[k] for k in order[:n_test]],
        "val": [images[k] for k in order[n_test : n_test + n_val]],
        "train": [images[k] for k in order[n_test + n_val :]],
    }
    sorder = [stems[k] for k in rng.permutation(len(stems))]
    s_test = _cut(len(stems), test_fraction, True)
    s_val = _cut(len(stems) - s_test, val_fraction, True)
    groups = {
        "test": sorder[:s_test],
        "val": sorder[s_test : s_test + s_val],
        "train": sorder[s_test + s_val :],
    }
    scene = {part: [[s, i] for s in sorted(groups[part]) for i in range(int(counts[s]))] for part in PARTS}
    return {"mixed": {p: sorted(mixed[p]) for p in PARTS}, "scene": scene}


def write_splits(path: str | os.PathLike, splits: Mapping) -> Path:
    """Write a split file (JSON) atomically."""
    return atomic_write_text(path, json.dumps({"format": "sdca-splits-1", "protocols": splits}, indent=1))


def _stem_ok(stem: object) -> bool:
    """A scene file's stem names a file in the data folder: no folder part, not hidden, no ``..``."""
    return (
        isinstance(stem, str)
        and stem not in ("", ".", "..")
        and not stem.startswith(".")
        and "/" not in stem
        and "\\" not in stem
        and "\0" not in stem
    )


def read_splits(path: str | os.PathLike) -> dict[str, dict[str, list[tuple[str, int]]]]:
    """Read and check a split file; errors name the file and the protocol/part/entry at fault.

    Every entry is a ``[stem, index]`` pair: ``stem`` a scene file's name without ``.h5`` in the data
    folder (no folder part, not hidden: a split file cannot point outside the data folder), ``index`` an
    integer >= 0 (not ``1.5``, not ``true``). An image appears at most once in a protocol: a duplicate in
    a part, or an image in two parts (train and test), is an error.

    Raises:
        SceneFormatError: an unreadable file, another format, or a bad entry, in one line.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        msg = " ".join(str(exc).split())
        raise SceneFormatError(f"{path}: not a readable split file: {msg}") from None
    prot = data.get("protocols") if isinstance(data, dict) else None
    if not isinstance(prot, dict):
        raise SceneFormatError(f"{path}: expected an object with key 'protocols'")
    fmt = data.get("format", "sdca-splits-1")
    if fmt != "sdca-splits-1":
        raise SceneFormatError(f"{path}: key 'format' must be 'sdca-splits-1', got {fmt!r}")
    out: dict[str, dict[str, list[tuple[str, int]]]] = {}
    for name, parts in prot.items():
        if not isinstance(parts, dict):
            raise SceneFormatError(f"{path}: protocol {name!r} must map parts to lists")
        out[name] = {}
        seen: dict[tuple[str, int], str] = {}
        for part, entries in parts.items():
            where = f"{path}: protocol {name!r}, part {part!r}"
            if not isinstance(entries, list):
                raise SceneFormatError(f"{where}: expected a list of [scene, index] pairs")
            rows = []
            for e in entries:
                if not (isinstance(e, list | tuple) and len(e) == 2):
                    raise SceneFormatError(f"{where}: entries must be [scene, index] pairs, got {e!r}")
                stem, i = e
                if not _stem_ok(stem):
                    raise SceneFormatError(
                        f"{where}: entry {e!r}: the scene must be a file name in the data folder "
                        "(no folder, not hidden)"
                    )
                if isinstance(i, bool) or not isinstance(i, int) or i < 0:
                    raise SceneFormatError(f"{where}: entry {e!r}: the index must be an integer >= 0")
                key = (stem, i)
                if key in seen:
                    other = "twice in this part" if seen[key] == part else f"also in part {seen[key]!r}"
                    raise SceneFormatError(f"{where}: entry {e!r} is {other}")
                seen[key] = part
                rows.append(key)
            out[name][part] = rows
    return out
