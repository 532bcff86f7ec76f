"""The CityUHK-X-BEV annotation CSVs (``url,source,head,feet,type``), parsed with the ``csv`` module and a
strict number grammar (no ``eval``, no cap on people per image)."""

from __future__ import annotations

import csv
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdca_models.data.h5io import SceneFormatError

__all__ = ["AnnotatedImage", "parse_annotation_csv"]

_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_TUPLE = re.compile(rf"^\(\s*({_NUM})\s*,\s*({_NUM})\s*\)$")
_TYPES = {"valid": True, "estimation": False}


@dataclass
class AnnotatedImage:
    """The people of one original image in a CSV.

    Attributes:
        source: the original image's file name (CSV column ``source``).
        head, feet: ``(K, 2)`` float64 ``(row, col)`` pixels of the original image.
        visible: ``(K,)`` bool, True for ``Valid`` (feet visible), False for ``Estimation``.
        lines: ``(K,)`` the CSV line of each person (for error messages).
    """

    source: str
    head: np.ndarray
    feet: np.ndarray
    visible: np.ndarray
    lines: np.ndarray

    @property
    def n(self) -> int:
        return int(self.head.shape[0])


def _parse_tuple(text: str, path: Path, line: int, column: str) -> tuple[float, float]:
    m = _TUPLE.match(text.strip())
    if m is None:
        raise SceneFormatError(
            f"{path}, line {line}: column {column!r}: expected a '(row, col)' tuple of two numbers, "
            f"got {text!r}"
        )
    return float(m.group(1)), float(m.group(2))


def parse_annotation_csv(path: str | os.PathLike) -> list[AnnotatedImage]:
    """Parse a CityUHK-X-BEV annotation CSV (columns ``source, head, feet, type``; others ignored).

    Rows are grouped by ``source`` in order of first appearance (the files keep an image's rows together;
    the grouping does not rely on it). There is no cap on people per image.

    Raises:
        SceneFormatError: a missing column, a malformed ``(row, col)`` tuple, an unknown ``type`` or an
            empty ``source``, naming the file, the line and the column.
    """
    path = Path(path)
    groups: dict[str, list[tuple[float, float, float, float, bool, int]]] = {}
    try:
        fh = path.open(newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise SceneFormatError(f"{path}: cannot open the CSV: {exc}") from None
    with fh:
        reader = csv.DictReader(fh)
        need = ("source", "head", "feet", "type")
        missing = [c for c in need if c not in (reader.fieldnames or [])]
        if missing:
            raise SceneFormatError(
                f"{path}, line 1: missing column(s) {missing}; header is {reader.fieldnames}"
            )
        try:
            for row in reader:
                line = reader.line_num
                if None in row or any(row[c] is None for c in need):
                    raise SceneFormatError(f"{path}, line {line}: expected {len(reader.fieldnames)} fields")
                src = row["source"].strip()
                if not src:
                    raise SceneFormatError(f"{path}, line {line}: column 'source' is empty")
                hr, hc = _parse_tuple(row["head"], path, line, "head")
                fr, fc = _parse_tuple(row["feet"], path, line, "feet")
                t = row["type"].strip().lower()
                if t not in _TYPES:
                    raise SceneFormatError(
                        f"{path}, line {line}: column 'type' must be 'Valid' or 'Estimation', "
                        f"got {row['type']!r}"
                    )
                groups.setdefault(src, []).append((hr, hc, fr, fc, _TYPES[t], line))
        except csv.Error as exc:
            raise SceneFormatError(f"{path}, line {reader.line_num}: malformed CSV: {exc}") from None
    out = []
    for src, rows in groups.items():
        a = np.array([r[:4] for r in rows], dtype=np.float64)
        out.append(
            AnnotatedImage(
                source=src,
                head=a[:, 0:2],
                feet=a[:, 2:4],
                visible=np.array([r[4] for r in rows], dtype=bool),
                lines=np.array([r[5] for r in rows], dtype=np.int64),
            )
        )
    return out
