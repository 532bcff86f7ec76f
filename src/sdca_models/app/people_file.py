"""The people CSV of ``sdca analyze --points``: your own detections, one row per person.

Three layouts, told apart by the header (extra columns are ignored):

* ``image,u,v`` — feet pixels (``u`` column, ``v`` row), the point on the ground between the feet;
* ``image,x1,y1,x2,y2[,score]`` — person boxes in pixels (``x`` column, ``y`` row, ``x1 <= x2``,
  ``y1 <= y2``): the feet are the bottom centre ``((x1 + x2) / 2, y2)``, the top of the head the top
  centre ``((x1 + x2) / 2, y1)`` (used by ``--self-calibrate`` with a stature prior);
* ``image,head_u,head_v,feet_u,feet_v`` — head and feet points, the head at its centre as the
  CityUHK-X annotations mark it (used by ``--self-calibrate`` with a head-centre prior);
* the CityUHK-X-BEV annotation CSV itself (``url,source,head,feet,type``, ``"(row, col)"`` tuples, read by
  :func:`sdca_models.app.calibration_file.read_pairs_csv`): head/feet points of every person, ``Valid``
  and ``Estimation`` (occluded, estimated feet) alike; a self-calibration uses the ``Valid`` ones.

``image`` names the image the person is in (a file name, matched against the images given on the command
line). Rows of one image keep their order: a person's index within their image (0, 1, ...) is the ``id`` of
``people.csv`` and the ``i``, ``j`` of ``pairs.csv``. Every mistake raises
:class:`~sdca_models.app.cli.UsageError` naming the file and the line. Decisions: ``docs/application.md``.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdca_models.app.cli import UsageError

__all__ = ["BOX_COLUMNS", "FEET_COLUMNS", "HEAD_FEET_COLUMNS", "People", "read_people_csv"]

FEET_COLUMNS = ("image", "u", "v")
BOX_COLUMNS = ("image", "x1", "y1", "x2", "y2")
HEAD_FEET_COLUMNS = ("image", "head_u", "head_v", "feet_u", "feet_v")
CITYUHK_COLUMNS = ("source", "head", "feet", "type")


def _read_cityuhk(path: Path) -> People:
    """The CityUHK-X-BEV annotation CSV as head/feet people (every type; ``calibrate`` marks ``Valid``)."""
    from sdca_models.app.calibration_file import read_pairs_csv

    every = read_pairs_csv(path, all_types=True)
    try:
        valid = read_pairs_csv(path, all_types=False).lines
    except UsageError:  # only estimated feet
        valid = np.zeros(0, dtype=np.int64)
    return People(
        feet=every.feet,
        head=every.head,
        score=None,
        image=every.image,
        images=every.images,
        lines=every.lines,
        kind="head-feet",
        path=path,
        calibrate=np.isin(every.lines, valid),
    )


@dataclass
class People:
    """People read from a people CSV.

    Attributes:
        feet: ``(N, 2)`` float64 pixels ``(u, v)`` of the feet (ground contact point).
        head: ``(N, 2)`` float64 pixels of the head (top of the head for boxes, head centre for head/feet
            rows), or None for feet-only rows.
        score: ``(N,)`` detection scores (boxes with a ``score`` column), else None.
        image: ``(N,)`` int, index into ``images``.
        images: image names in order of first appearance.
        lines: ``(N,)`` the CSV line of each row (the header is line 1).
        kind: ``"feet"``, ``"boxes"`` or ``"head-feet"``.
        path: the file read.
        calibrate: ``(N,)`` bool, the rows a self-calibration may use (all but estimated feet), or None
            for all.
    """

    feet: np.ndarray
    head: np.ndarray | None
    score: np.ndarray | None
    image: np.ndarray
    images: list[str]
    lines: np.ndarray
    kind: str
    path: Path
    calibrate: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(self.feet.shape[0])

    def of_image(self, name: str) -> np.ndarray:
        """Row numbers (into ``feet``, ``head``, ...) of the people of image ``name``, in file order."""
        if name not in self.images:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(self.image == self.images.index(name))


def _number(text: str | None, path: Path, line: int, column: str) -> float:
    try:
        v = float((text or "").strip())
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise UsageError(f"{path}, line {line}: column {column!r}: expected a finite number, got {text!r}")
    return v


def read_people_csv(path: str | os.PathLike) -> People:
    """Read a people CSV (feet, boxes or head/feet; see the module docstring).

    Raises:
        UsageError: a missing or unreadable file, a header without one of the layouts' columns, a row with
            a missing or non-numeric value, an empty image name, a box with ``x2 < x1`` or ``y2 < y1``, a
            head not above the feet, or no rows at all; naming the file and the line.
    """
    path = Path(path)
    try:
        fh = path.open(newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise UsageError(f"--points: {path}: cannot open the CSV: {exc.strerror or exc}") from None
    feet, head, score, image, lines = [], [], [], [], []
    index: dict[str, int] = {}
    with fh:
        reader = csv.DictReader(fh)
        try:
            cols = [c.strip() for c in (reader.fieldnames or [])]
        except (csv.Error, UnicodeDecodeError) as exc:
            raise UsageError(f"{path}, line 1: not a readable CSV header: {exc}") from None
        reader.fieldnames = cols
        if all(c in cols for c in CITYUHK_COLUMNS):
            fh.close()
            return _read_cityuhk(path)
        if all(c in cols for c in BOX_COLUMNS):
            kind, numeric = "boxes", BOX_COLUMNS[1:] + (("score",) if "score" in cols else ())
        elif all(c in cols for c in HEAD_FEET_COLUMNS):
            kind, numeric = "head-feet", HEAD_FEET_COLUMNS[1:]
        elif all(c in cols for c in FEET_COLUMNS):
            kind, numeric = "feet", FEET_COLUMNS[1:]
        else:
            layouts = " or ".join(
                ",".join(c) for c in (FEET_COLUMNS, (*BOX_COLUMNS, "[score]"), HEAD_FEET_COLUMNS)
            )
            raise UsageError(
                f"{path}, line 1: expected the columns {layouts}; header is {','.join(cols) or '(empty)'}"
            )
        try:
            for row in reader:
                line = reader.line_num
                if None in row or any(row.get(c) is None for c in ("image", *numeric)):
                    raise UsageError(f"{path}, line {line}: expected {len(cols)} fields ({','.join(cols)})")
                name = row["image"].strip()
                if not name:
                    raise UsageError(f"{path}, line {line}: column 'image' is empty")
                x = {c: _number(row[c], path, line, c) for c in numeric}
                if kind == "boxes":
                    if x["x2"] < x["x1"] or x["y2"] < x["y1"]:
                        raise UsageError(
                            f"{path}, line {line}: a box needs x1 <= x2 and y1 <= y2, got "
                            f"x1={x['x1']:g} y1={x['y1']:g} x2={x['x2']:g} y2={x['y2']:g}"
                        )
                    uc = 0.5 * (x["x1"] + x["x2"])
                    feet.append((uc, x["y2"]))
                    head.append((uc, x["y1"]))
                    if "score" in x:
                        score.append(x["score"])
                elif kind == "head-feet":
                    if not x["head_v"] < x["feet_v"]:
                        raise UsageError(
                            f"{path}, line {line}: the head must be above the feet (head_v < feet_v), got "
                            f"head_v={x['head_v']:g} feet_v={x['feet_v']:g}"
                        )
                    feet.append((x["feet_u"], x["feet_v"]))
                    head.append((x["head_u"], x["head_v"]))
                else:
                    feet.append((x["u"], x["v"]))
                image.append(index.setdefault(name, len(index)))
                lines.append(line)
        except csv.Error as exc:
            raise UsageError(f"{path}, line {reader.line_num}: malformed CSV: {exc}") from None
        except UnicodeDecodeError as exc:
            raise UsageError(f"{path}: not a UTF-8 text file: {exc.reason}") from None
    if not feet:
        raise UsageError(f"{path}: no people (the file has a header but no rows)")
    return People(
        feet=np.asarray(feet, dtype=np.float64).reshape(-1, 2),
        head=np.asarray(head, dtype=np.float64).reshape(-1, 2) if head else None,
        score=np.asarray(score, dtype=np.float64) if score else None,
        image=np.asarray(image, dtype=np.int64),
        images=list(index),
        lines=np.asarray(lines, dtype=np.int64),
        kind=kind,
        path=path,
    )
