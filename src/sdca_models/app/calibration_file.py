"""The calibration file (JSON, ``sdca-calibration/1``) and the CSV files ``sdca calibrate`` reads.

* :func:`load_calibration` / :func:`save_calibration`: the JSON file of ``docs/calibration.md``, read
  into / written from a :class:`sdca_geom.Calibration`. ``sdca analyze --calibration`` uses
  :func:`load_calibration`.
* :func:`read_pairs_csv`: head/feet pairs, either the CityUHK-X-BEV annotation CSV
  (``url,source,head,feet,type`` with ``"(row, col)"`` tuples) or a plain
  ``image,head_u,head_v,feet_u,feet_v``.
* :func:`read_ground_points_csv`: ``u,v,x_m,y_m`` ground points.

Every mistake in a file raises :class:`~sdca_models.app.cli.UsageError` naming the file and the line.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sdca_models.app.cli import UsageError

__all__ = [
    "GroundPoints",
    "Pairs",
    "load_calibration",
    "read_ground_points_csv",
    "read_pairs_csv",
    "save_calibration",
]

_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
_TUPLE = re.compile(rf"^\(\s*({_NUM})\s*,\s*({_NUM})\s*\)$")
_TYPES = {"valid": True, "estimation": False}
CITYUHK_COLUMNS = ("source", "head", "feet", "type")
PLAIN_COLUMNS = ("image", "head_u", "head_v", "feet_u", "feet_v")
POINT_COLUMNS = ("u", "v", "x_m", "y_m")


@dataclass
class Pairs:
    """Head/feet pairs of one camera read from a CSV.

    Attributes:
        head, feet: ``(N, 2)`` float64 pixels ``(u, v)`` (u = column, v = row).
        image: ``(N,)`` int, index into ``images`` of each pair's image.
        images: image names in order of first appearance.
        lines: ``(N,)`` the CSV line of each pair.
        kind: ``"cityuhk"`` or ``"plain"``.
        skipped: pairs left out (``Estimation`` feet without ``all_types``).
    """

    head: np.ndarray
    feet: np.ndarray
    image: np.ndarray
    images: list[str]
    lines: np.ndarray
    kind: str
    skipped: int = 0

    @property
    def n(self) -> int:
        return int(self.head.shape[0])


@dataclass
class GroundPoints:
    """Ground points read from a CSV: ``uv`` pixels and ``xy`` metres, ``(N, 2)`` each; ``lines``."""

    uv: np.ndarray
    xy: np.ndarray
    lines: np.ndarray


def _open_csv(path: Path):
    try:
        return path.open(newline="", encoding="utf-8-sig")
    except OSError as exc:
        raise UsageError(f"{path}: cannot open the CSV: {exc.strerror or exc}") from None


def _csv_reader(fh) -> tuple[csv.DictReader, list[str]]:
    """A ``DictReader`` whose header names are stripped, and those names."""
    reader = csv.DictReader(fh)
    cols = [c.strip() for c in (reader.fieldnames or [])]
    reader.fieldnames = cols
    return reader, cols


def _csv_rows(reader: csv.DictReader, cols: list[str], path: Path):
    """``(line, row)`` of each data row; a short or long row and malformed CSV are one-line errors."""
    try:
        for row in reader:
            line = reader.line_num
            if None in row or any(v is None for v in row.values()):
                raise UsageError(f"{path}, line {line}: expected {len(cols)} fields")
            yield line, row
    except csv.Error as exc:
        raise UsageError(f"{path}, line {reader.line_num}: malformed CSV: {exc}") from None


def _number(text: str | None, path: Path, line: int, column: str) -> float:
    try:
        v = float((text or "").strip())
    except ValueError:
        v = math.nan
        bad = True
    else:
        bad = not math.isfinite(v)
    if bad:
        raise UsageError(f"{path}, line {line}: column {column!r}: expected a finite number, got {text!r}")
    return v


def _tuple(text: str | None, path: Path, line: int, column: str) -> tuple[float, float]:
    m = _TUPLE.match((text or "").strip())
    if m is None:
        raise UsageError(
            f"{path}, line {line}: column {column!r}: expected a '(row, col)' tuple of two numbers, "
            f"got {text!r}"
        )
    return float(m.group(1)), float(m.group(2))


def read_pairs_csv(path: str | os.PathLike, all_types: bool = False) -> Pairs:
    """Read head/feet pairs of one camera (all images of the file) from either CSV format.

    The CityUHK-X-BEV CSV (columns ``source, head, feet, type``, others ignored) has ``"(row, col)"``
    tuples; rows of type ``Estimation`` (occluded feet, estimated) are skipped unless ``all_types``. The
    plain CSV has ``image, head_u, head_v, feet_u, feet_v`` in pixels (an optional ``type`` column is
    honoured the same way).

    Raises:
        UsageError: a missing file, an unknown header, a malformed value, naming the file and line.
    """
    path = Path(path)
    heads, feet, images, lines = [], [], [], []
    index: dict[str, int] = {}
    skipped = 0
    with _open_csv(path) as fh:
        reader, cols = _csv_reader(fh)
        if all(c in cols for c in CITYUHK_COLUMNS):
            kind = "cityuhk"
        elif all(c in cols for c in PLAIN_COLUMNS):
            kind = "plain"
        else:
            raise UsageError(
                f"{path}, line 1: expected the CityUHK-X-BEV columns {','.join(CITYUHK_COLUMNS)} or the "
                f"plain columns {','.join(PLAIN_COLUMNS)}; header is {','.join(cols) or '(empty)'}"
            )
        for line, row in _csv_rows(reader, cols, path):
            if kind == "cityuhk":
                name = row["source"].strip()
                hr, hc = _tuple(row["head"], path, line, "head")
                fr, fc = _tuple(row["feet"], path, line, "feet")
                h, f = (hc, hr), (fc, fr)
            else:
                name = row["image"].strip()
                h = (
                    _number(row["head_u"], path, line, "head_u"),
                    _number(row["head_v"], path, line, "head_v"),
                )
                f = (
                    _number(row["feet_u"], path, line, "feet_u"),
                    _number(row["feet_v"], path, line, "feet_v"),
                )
            if not name:
                col = "source" if kind == "cityuhk" else "image"
                raise UsageError(f"{path}, line {line}: column {col!r} is empty")
            if "type" in row:
                t = (row["type"] or "").strip().lower()
                if t not in _TYPES:
                    raise UsageError(
                        f"{path}, line {line}: column 'type' must be 'Valid' or 'Estimation', "
                        f"got {row['type']!r}"
                    )
                if not _TYPES[t] and not all_types:
                    skipped += 1
                    continue
            heads.append(h)
            feet.append(f)
            images.append(index.setdefault(name, len(index)))
            lines.append(line)
    if not heads:
        more = f" ({skipped} Estimation rows skipped; --all-types includes them)" if skipped else ""
        raise UsageError(f"{path}: no head/feet pairs{more}")
    return Pairs(
        head=np.asarray(heads, dtype=np.float64).reshape(-1, 2),
        feet=np.asarray(feet, dtype=np.float64).reshape(-1, 2),
        image=np.asarray(images, dtype=np.int64),
        images=list(index),
        lines=np.asarray(lines, dtype=np.int64),
        kind=kind,
        skipped=skipped,
    )


def read_ground_points_csv(path: str | os.PathLike) -> GroundPoints:
    """Read ``u,v,x_m,y_m`` ground points (pixels, metres in any planar frame).

    Raises:
        UsageError: a missing file or column, a value that is not a finite number (file and line).
    """
    path = Path(path)
    uv, xy, lines = [], [], []
    with _open_csv(path) as fh:
        reader, cols = _csv_reader(fh)
        missing = [c for c in POINT_COLUMNS if c not in cols]
        if missing:
            raise UsageError(
                f"{path}, line 1: missing column(s) {','.join(missing)}; expected {','.join(POINT_COLUMNS)}, "
                f"header is {','.join(cols) or '(empty)'}"
            )
        for line, row in _csv_rows(reader, cols, path):
            u, v, x, y = (_number(row[c], path, line, c) for c in POINT_COLUMNS)
            uv.append((u, v))
            xy.append((x, y))
            lines.append(line)
    return GroundPoints(
        uv=np.asarray(uv, dtype=np.float64).reshape(-1, 2),
        xy=np.asarray(xy, dtype=np.float64).reshape(-1, 2),
        lines=np.asarray(lines, dtype=np.int64),
    )


def check_inside(points: np.ndarray, lines: np.ndarray, image_size: tuple[int, int], path, what: str) -> None:
    """Refuse points far outside the ``H × W`` image (a wrong ``--image-size``), naming the line.

    Points a little outside are legitimate (feet cut off by the image border and estimated); "far" is
    more than a quarter of the image's height or width beyond its border.
    """
    H, W = image_size
    mu, mv = 0.25 * W, 0.25 * H
    u, v = points[:, 0], points[:, 1]
    out = (u < -0.5 - mu) | (u > W - 0.5 + mu) | (v < -0.5 - mv) | (v > H - 0.5 + mv)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise UsageError(
            f"{path}, line {int(lines[i])}: {what} (u, v) = ({u[i]:g}, {v[i]:g}) lies far outside the "
            f"{H}x{W} image of --image-size H W ({int(out.sum())} point(s) do); is the image size right?"
        )


def save_calibration(path: str | os.PathLike, calibration) -> Path:
    """Write a :class:`sdca_geom.Calibration` as JSON (``to_dict``), atomically (temp file, rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(calibration.to_dict(), indent=2) + "\n")
    os.replace(tmp, path)
    return path


def load_calibration(path: str | os.PathLike):
    """Read a calibration file written by ``sdca calibrate`` → :class:`sdca_geom.Calibration`.

    Use: ``cal = load_calibration(args.calibration); cam = cal.camera((H, W))`` gives the fixed pose with
    the intrinsics rescaled to an ``H × W`` map.

    Raises:
        UsageError: a missing or unreadable file, invalid JSON, a wrong ``format`` or a bad key (named).
    """
    from sdca_geom import Calibration

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the calibration file: {exc.strerror or exc}") from None
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UsageError(f"{path}, line {exc.lineno}: not valid JSON: {exc.msg}") from None
    try:
        return Calibration.from_dict(d)
    except ValueError as exc:
        raise UsageError(f"{path}: {exc}") from None
