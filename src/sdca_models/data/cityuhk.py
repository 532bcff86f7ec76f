r"""CityUHK-X-BEV: the Dataset over ``scene_NNN.h5`` files, consistent flips, splits, and the builder.

* :class:`CityUHKBEV` reads synthetic and real scene files alike and returns per image the dict of the
  batch contract (``/work/notes/batch-contract.md``, ``docs/data.md``).
* :func:`hflip_item` mirrors an item about the principal point ``u = W/2`` exactly (see its docstring).
* :func:`make_splits` / :func:`write_splits` / :func:`read_splits`: the mixed and the scene-disjoint
  splits (train : val = 4 : 1, as in the paper, plus a test part).
* :func:`parse_annotation_csv` parses the CityUHK-X-BEV annotation CSVs (``"(row, col)"`` tuples,
  ``Valid`` / ``Estimation``) with the ``csv`` module and a strict number grammar (no ``eval``).
* :func:`build_from_original` turns an original CityUHK-X HDF5 file plus its CSV into a scene file.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

import sdca_geom as g
from sdca_geom.heatmaps import bev_points, render_bev_map
from sdca_models.data.h5io import SceneFormatError, open_scene, validate_scene, write_scene

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "PERSON_KEYS",
    "AnnotatedImage",
    "CityUHKBEV",
    "OriginalKeys",
    "build_from_original",
    "camera_from_batch",
    "collate_sdca",
    "hflip_item",
    "make_splits",
    "parse_annotation_csv",
    "read_splits",
    "roi_mask",
    "write_splits",
]

#: ImageNet statistics used to normalise the RGB image (channel order R, G, B; values in [0, 1]).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: Per-person keys of an item, ``(K, ...)``; :func:`collate_sdca` pads them to the batch's largest K.
PERSON_KEYS = ("head_points", "feet_points", "world_points", "bev_points", "feet_visible")

PROTOCOLS = ("mixed", "scene")
PARTS = ("train", "val", "test")


# --------------------------------------------------------------------------------------------------
# Geometry shared by the synthetic generator and the builder.
# --------------------------------------------------------------------------------------------------


def roi_mask(cam: g.GroundCamera, image_size: tuple[int, int], bev_size: tuple[int, int]) -> np.ndarray:
    """``(B, 1, H_B, W_B)`` uint8: 1 where a BEV pixel's ground point is seen by the image.

    :func:`sdca_geom.bev_roi_mask`: in front of the camera and inside the image's pixel-centre rectangle
    ``[0, W - 1] × [0, H - 1]``.
    """
    mask, _ = g.bev_roi_mask(*cam.as_tuple(), image_size, bev_size)
    return mask.reshape(-1, 1, *bev_size).to(torch.uint8).numpy()


# --------------------------------------------------------------------------------------------------
# Splits.
# --------------------------------------------------------------------------------------------------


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
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps({"format": "sdca-splits-1", "protocols": splits}, indent=1))
    os.replace(tmp, path)
    return path


def read_splits(path: str | os.PathLike) -> dict[str, dict[str, list[tuple[str, int]]]]:
    """Read and check a split file; errors name the file and the protocol/part at fault."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SceneFormatError(f"{path}: not a readable split file: {exc}") from None
    prot = data.get("protocols") if isinstance(data, dict) else None
    if not isinstance(prot, dict):
        raise SceneFormatError(f"{path}: expected an object with key 'protocols'")
    out: dict[str, dict[str, list[tuple[str, int]]]] = {}
    for name, parts in prot.items():
        if not isinstance(parts, dict):
            raise SceneFormatError(f"{path}: protocol {name!r} must map parts to lists")
        out[name] = {}
        for part, entries in parts.items():
            try:
                out[name][part] = [(str(s), int(i)) for s, i in entries]
            except (TypeError, ValueError):
                raise SceneFormatError(
                    f"{path}: protocol {name!r}, part {part!r}: entries must be [scene, index] pairs"
                ) from None
    return out


# --------------------------------------------------------------------------------------------------
# Items, flips, batches.
# --------------------------------------------------------------------------------------------------


def _mirror_columns(x: Tensor, fill: str) -> Tensor:
    """Mirror the last axis about ``u = W/2``: ``out[..., u] = x[..., W - u]`` for ``u >= 1``.

    Column 0 would read column ``W``, outside the map: ``fill="edge"`` repeats column 1, ``"zero"`` is 0.
    """
    out = torch.empty_like(x)
    out[..., 1:] = x[..., 1:].flip(-1)
    out[..., 0] = out[..., 1] if fill == "edge" else 0
    return out


def hflip_item(item: Mapping[str, Tensor]) -> dict[str, Tensor]:
    r"""Mirror an item left-right about the principal point, consistently for every key.

    With the principal point at ``u_c = W/2`` the mirror world ``y -> -y`` moves a pixel from ``u`` to
    ``2 u_c - u = W - u`` (not ``W - 1 - u``, the plain array flip, which would correspond to
    ``u_c = W/2 - 1``). So the camera stays exactly the same (``u_c = W/2``, same pose and focal lengths)
    and: images, maps and the ROI are mirrored about ``u = W/2`` by an array flip plus a one-column shift
    (no interpolation; column 0, which would come from column ``W`` outside the map, repeats column 1 for
    the image and the ROI and is 0 for the heatmaps); points get ``u -> W - u`` (head, feet),
    ``y -> -y`` (world) and ``u^B -> W_B - u^B`` (BEV, since ``u^B = W_B/2 - y/s``). Padded rows
    (beyond ``num_people``) stay zero. Applying it twice gives back the item except column 0.
    """
    out = dict(item)
    n = int(item["num_people"])
    W = item["image"].shape[-1]
    W_B = item["bev_map"].shape[-1]
    out["image"] = _mirror_columns(item["image"], "edge")
    for k in ("head_map", "feet_map", "bev_map"):
        out[k] = _mirror_columns(item[k], "zero")
    out["roi_mask"] = _mirror_columns(item["roi_mask"], "edge")
    for key, width, sign in (
        ("head_points", W, 1),
        ("feet_points", W, 1),
        ("bev_points", W_B, 1),
        ("world_points", 0, -1),
    ):
        p = item[key].clone()
        if sign > 0:
            p[:n, 0] = width - p[:n, 0]
        else:
            p[:n, 1] = -p[:n, 1]
        out[key] = p
    return out


def collate_sdca(items: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
    """Stack items into a batch; per-person keys are zero-padded to ``K = max(1, max num_people)``.

    Raises:
        ValueError: items with different keys or different image/map sizes (naming the key).
    """
    if not items:
        raise ValueError("collate_sdca needs at least one item")
    keys = list(items[0].keys())
    for j, it in enumerate(items):
        if set(it.keys()) != set(keys):
            raise ValueError(f"item {j} has keys {sorted(it.keys())}, item 0 has {sorted(keys)}")
    K = max(1, max(int(it["num_people"]) for it in items))
    out: dict[str, Tensor] = {}
    for key in keys:
        vals = [it[key] for it in items]
        if key in PERSON_KEYS:
            padded = []
            for v in vals:
                pad = torch.zeros((K, *v.shape[1:]), dtype=v.dtype)
                pad[: v.shape[0]] = v[:K]
                padded.append(pad)
            vals = padded
        shapes = {tuple(v.shape) for v in vals}
        if len(shapes) != 1:
            raise ValueError(
                f"key {key!r}: items have different shapes {sorted(shapes)}; "
                "batch images of one size (resize first)"
            )
        out[key] = torch.stack(vals)
    return out


def camera_from_batch(batch: Mapping[str, Tensor], dtype: torch.dtype | None = None) -> g.GroundCamera:
    """The batch's cameras: stored pose and focal lengths, principal point ``(W/2, H/2)`` of the image.

    Works for a batch (``(B,)`` fields) and for a single item (0-d fields, giving ``B = 1``). ``dtype``
    defaults to the dtype of ``camera_height`` (float32 from the Dataset); on its device.
    """
    H, W = batch["image"].shape[-2:]
    dt = dtype or batch["camera_height"].dtype

    def f(k: str) -> Tensor:
        return batch[k].reshape(-1).to(dt)

    return g.GroundCamera.create(
        f("camera_height"), f("camera_angle"), f("camera_fu"), f("camera_fv"), W / 2.0, H / 2.0
    )


class CityUHKBEV(Dataset):
    """CityUHK-X-BEV scene files as a map-style Dataset of per-image dicts (the batch contract).

    Args:
        root: folder holding ``scene_NNN.h5`` files (synthetic or real).
        split: ``None`` (every image of every scene file) or a part of the split file:
            ``"train"``, ``"val"``, ``"test"``.
        protocol: ``"mixed"`` (images of all scenes in every part, the paper's main setting) or
            ``"scene"`` (scene-disjoint: whole scenes held out).
        split_file: defaults to ``root / "splits.json"``.
        hflip: probability of a horizontal flip per item (:func:`hflip_item`; uses torch's global RNG, which
            the DataLoader seeds per worker).
        normalize: normalise the image with :data:`IMAGENET_MEAN` / :data:`IMAGENET_STD`; otherwise it is
            float32 in [0, 1].

    Each item: ``image (3, H, W)``, ``head_map``, ``feet_map (1, H, W)``, ``bev_map``, ``roi_mask
    (1, H_B, W_B)`` float32, camera fields and ``bev_scale`` 0-d float32, ``head_points``,
    ``feet_points``, ``world_points``, ``bev_points (K, 2)`` float32 with ``K = num_people``,
    ``feet_visible (K,)`` bool (all True when the file has no ``feet_visible`` key), ``num_people`` and
    ``index`` 0-d int64.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str | None = None,
        protocol: str = "mixed",
        split_file: str | os.PathLike | None = None,
        hflip: float = 0.0,
        normalize: bool = True,
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"root {self.root} is not a folder of scene_NNN.h5 files")
        if not (0.0 <= float(hflip) <= 1.0):
            raise ValueError(f"hflip must be a probability in [0, 1], got {hflip!r}")
        self.hflip = float(hflip)
        self.normalize = bool(normalize)
        self.info = {}
        if split is None:
            stems = sorted(p.stem for p in self.root.glob("scene_*.h5"))
            if not stems:
                raise FileNotFoundError(f"{self.root}: no scene_*.h5 files")
            for s in stems:
                self.info[s] = self._check(s)
            self.entries = [(s, i) for s in stems for i in range(self.info[s].n_images)]
        else:
            if protocol not in PROTOCOLS:
                raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
            sf = Path(split_file) if split_file is not None else self.root / "splits.json"
            splits = read_splits(sf)
            if protocol not in splits or split not in splits[protocol]:
                have = {k: sorted(v) for k, v in splits.items()}
                raise SceneFormatError(f"{sf}: no part {split!r} in protocol {protocol!r}; has {have}")
            self.entries = list(splits[protocol][split])
            for s, i in self.entries:
                if s not in self.info:
                    self.info[s] = self._check(s)
                if not 0 <= i < self.info[s].n_images:
                    raise SceneFormatError(
                        f"{sf}: entry [{s!r}, {i}] of {protocol}/{split}: {s}.h5 has "
                        f"{self.info[s].n_images} images"
                    )
        self._files: dict[str, object] = {}
        self._pid = os.getpid()
        mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD, dtype=torch.float32).view(3, 1, 1)
        self._scale, self._shift = 1.0 / (255.0 * std), mean / std

    def _check(self, stem: str):
        path = self.root / f"{stem}.h5"
        with open_scene(path) as f:
            return validate_scene(f, path)

    def __len__(self) -> int:
        return len(self.entries)

    def _file(self, stem: str):
        if os.getpid() != self._pid:  # a DataLoader worker: never share HDF5 handles across a fork
            self._files, self._pid = {}, os.getpid()
        f = self._files.get(stem)
        if f is None:
            f = self._files[stem] = open_scene(self.root / f"{stem}.h5")
        return f

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_files"] = {}
        return state

    def __getitem__(self, index: int) -> dict[str, Tensor]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} items")
        index = index % len(self)
        stem, i = self.entries[index]
        f = self._file(stem)
        path = self.root / f"{stem}.h5"
        try:
            item = self._read(f, i)
        except (OSError, KeyError, ValueError) as exc:
            raise SceneFormatError(f"{path}: cannot read image {i}: {exc}") from exc
        item["index"] = torch.tensor(index, dtype=torch.int64)
        if self.hflip > 0 and float(torch.rand(())) < self.hflip:
            item = hflip_item(item)
        if self.normalize:
            item["image"] = item["image"] * self._scale - self._shift
        else:
            item["image"] = item["image"] / 255.0
        return item

    @staticmethod
    def _read(f, i: int) -> dict[str, Tensor]:
        n = int(f["num_annotations"][i])

        def pts(key: str, count: int) -> Tensor:
            a = np.asarray(f[key][i, :2, :count], dtype=np.float32).T
            return torch.from_numpy(np.ascontiguousarray(a))

        def scalar(key: str) -> Tensor:
            return torch.tensor(float(f[key][i]), dtype=torch.float32)

        def fmap(key: str) -> Tensor:
            return torch.from_numpy(np.asarray(f[key][i], dtype=np.float32))

        roi = np.asarray(f["roi_mask"][i])
        roi = roi.reshape(1, *roi.shape[-2:]).astype(np.float32) if roi.ndim <= 3 else roi
        if "feet_visible" in f:
            vis = torch.from_numpy(np.asarray(f["feet_visible"][i, :n]).astype(bool))
        else:
            vis = torch.ones(n, dtype=torch.bool)
        return {
            "image": torch.from_numpy(np.asarray(f["image"][i])).to(torch.float32),
            "head_map": fmap("head_map"),
            "feet_map": fmap("feet_map"),
            "bev_map": fmap("bev_map"),
            "roi_mask": torch.from_numpy((roi > 0).astype(np.float32)),
            "camera_height": scalar("camera_height"),
            "camera_angle": scalar("camera_angle"),
            "camera_fu": scalar("camera_fu"),
            "camera_fv": scalar("camera_fv"),
            "bev_scale": scalar("bev_scale"),
            "head_points": pts("head_annotation", n),
            "feet_points": pts("feet_annotation", n),
            "world_points": pts("world_coord", n),
            "bev_points": pts("bev_coord", n),
            "feet_visible": vis,
            "num_people": torch.tensor(n, dtype=torch.int64),
        }

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files = {}


# --------------------------------------------------------------------------------------------------
# The annotation CSVs.
# --------------------------------------------------------------------------------------------------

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


# --------------------------------------------------------------------------------------------------
# Builder from the original CityUHK-X files.
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OriginalKeys:
    """Key names of an original CityUHK-X scene file (change them if your copy names them otherwise).

    Attributes:
        image: ``(N, H0, W0, 3)`` or ``(N, 3, H0, W0)`` uint8 RGB.
        camera_height: ``(N,)`` metres.
        camera_angle: ``(N,)`` the tilt in degrees, negative downwards (pitch = -tilt · π/180).
        source: optional ``(N,)`` strings, the image file names matching the CSV column ``source``; without
            it, images are matched to the CSV's images in order of first appearance.
    """

    image: str = "image"
    camera_height: str = "camera_height"
    camera_angle: str = "camera_angle"
    source: str = "source"


def _resample_matrix(n_out: int, n_in: int) -> np.ndarray:
    """``(n_out, n_in)`` box-filter resampling that keeps pixel centres scaled: output pixel ``i`` averages
    the input over ``[f i - f/2, f i + f/2]`` with ``f = n_in / n_out`` (exact overlaps, renormalised at
    the border), so the output pixel ``i`` is centred on the input position ``f i`` — the scaling that
    keeps the principal point at ``W/2`` at every size (``GroundCamera.scaled``)."""
    f = n_in / n_out
    half = max(f, 1.0) / 2.0
    c = f * np.arange(n_out)[:, None]
    j = np.arange(n_in)[None, :]
    w = np.clip(np.minimum(c + half, j + 0.5) - np.maximum(c - half, j - 0.5), 0.0, None)
    return (w / w.sum(1, keepdims=True)).astype(np.float32)


def _decode(x) -> str:
    return x.decode("utf-8") if isinstance(x, bytes) else str(x)


def build_from_original(
    original: str | os.PathLike,
    csv_path: str | os.PathLike,
    out: str | os.PathLike,
    image_size: tuple[int, int] = (384, 512),
    keys: OriginalKeys = OriginalKeys(),
    sigma: float = 5.0,
    fov_deg: tuple[float, float] = g.CITYUHK_FOV_DEG,
    compression: str | None = "gzip",
) -> Path:
    """Build a CityUHK-X-BEV scene file from an original CityUHK-X HDF5 file and its annotation CSV.

    Steps: the image is resampled to ``image_size`` (:func:`_resample_matrix`); annotations ``(row, col)``
    of the original image become ``(u, v) = (col, row) · (W / W0)`` (``H / H0`` for rows); the pitch is
    ``-tilt · π / 180``; intrinsics follow from the field of view at ``image_size``; feet are
    back-projected to the ground (:func:`sdca_geom.image_to_world`) and mapped to the BEV
    (:func:`sdca_geom.world_to_bev`, BEV size = image size); the maps are rendered with
    :func:`sdca_geom.render_heatmap` (σ = ``sigma`` px) and the ROI with :func:`roi_mask`. ``Valid`` /
    ``Estimation`` go to the extra key ``feet_visible``. Feet whose ray misses the ground (above the
    horizon) keep their image annotation but get world/BEV coordinates with homogeneous 0 and no BEV
    mass (a warning names their CSV lines).

    Raises:
        SceneFormatError: missing keys, wrong shapes, a tilt that is not negative degrees, CSV errors,
            CSV images not in the original file — naming the file, the key or the line.
    """
    original, csv_path, out = Path(original), Path(csv_path), Path(out)
    people = parse_annotation_csv(csv_path)
    H, W = image_size
    with open_scene(original) as f:
        for k in (keys.image, keys.camera_height, keys.camera_angle):
            if k not in f:
                raise SceneFormatError(f"{original}: missing key {k!r}; present: {sorted(f.keys())}")
        img_ds = f[keys.image]
        if img_ds.ndim != 4 or 3 not in (img_ds.shape[1], img_ds.shape[3]):
            raise SceneFormatError(
                f"{original}: key {keys.image!r} must be (N, H0, W0, 3) or (N, 3, H0, W0), got {img_ds.shape}"
            )
        chw = img_ds.shape[1] == 3 and img_ds.shape[3] != 3
        N = img_ds.shape[0]
        H0, W0 = (img_ds.shape[2], img_ds.shape[3]) if chw else (img_ds.shape[1], img_ds.shape[2])
        heights = np.asarray(f[keys.camera_height][()], dtype=np.float64).reshape(-1)
        tilts = np.asarray(f[keys.camera_angle][()], dtype=np.float64).reshape(-1)
        for k, v in ((keys.camera_height, heights), (keys.camera_angle, tilts)):
            if v.shape != (N,):
                raise SceneFormatError(f"{original}: key {k!r} must have shape ({N},), got {v.shape}")
        bad = np.flatnonzero(~np.isfinite(heights) | (heights <= 0))
        if bad.size:
            raise SceneFormatError(
                f"{original}: key {keys.camera_height!r}[{bad[0]}] = {heights[bad[0]]}: "
                "expected a height in metres > 0"
            )
        pitch = -tilts * math.pi / 180.0
        bad = np.flatnonzero(~np.isfinite(pitch) | (pitch < g.PITCH_MIN) | (pitch > math.pi / 2))
        if bad.size:
            raise SceneFormatError(
                f"{original}: key {keys.camera_angle!r}[{bad[0]}] = {tilts[bad[0]]}: expected the tilt in "
                "degrees, negative downwards, in [-90, 0)"
            )
        if keys.source in f:
            names = [_decode(x) for x in np.asarray(f[keys.source][()]).reshape(-1)]
            if len(names) != N:
                raise SceneFormatError(
                    f"{original}: key {keys.source!r} has {len(names)} names for {N} images"
                )
            index = {s: i for i, s in enumerate(names)}
            per_image: list = [None] * N
            for a in people:
                if a.source not in index:
                    raise SceneFormatError(
                        f"{csv_path}, line {a.lines[0]}: source {a.source!r} is not an image of {original} "
                        f"(key {keys.source!r})"
                    )
                per_image[index[a.source]] = a
        else:
            if len(people) != N:
                raise SceneFormatError(
                    f"{csv_path}: lists {len(people)} images but {original} holds {N} (and has no key "
                    f"{keys.source!r} to match them by name)"
                )
            per_image = list(people)
        Rv, Ru = _resample_matrix(H, H0), _resample_matrix(W, W0)
        images = np.empty((N, 3, H, W), dtype=np.uint8)
        for i in range(N):
            im = np.asarray(img_ds[i], dtype=np.float32)
            im = im if chw else im.transpose(2, 0, 1)
            images[i] = np.clip(np.rint(Rv @ im @ Ru.T), 0, 255).astype(np.uint8)

    counts = np.array([0 if a is None else a.n for a in per_image], dtype=np.int64)
    K = max(1, int(counts.max()) if N else 1)
    sv, su = H / H0, W / W0

    def uv(rowcol: np.ndarray) -> np.ndarray:
        return np.stack([rowcol[:, 1] * su, rowcol[:, 0] * sv], -1)

    head = np.zeros((N, K, 2))
    feet = np.zeros((N, K, 2))
    vis = np.zeros((N, K), dtype=np.uint8)
    for i, a in enumerate(per_image):
        if a is not None and a.n:
            head[i, : a.n] = uv(a.head)
            feet[i, : a.n] = uv(a.feet)
            vis[i, : a.n] = a.visible
    cam = g.GroundCamera.from_fov(torch.from_numpy(heights), torch.from_numpy(pitch), image_size, fov_deg)
    counts_t = torch.from_numpy(counts)
    valid = torch.arange(K)[None, :] < counts_t[:, None]
    feet_t, head_t = torch.from_numpy(feet), torch.from_numpy(head)
    bp = bev_points(feet_t, cam, image_size, valid=valid)
    ground = bp.valid
    world = torch.where(ground[..., None], bp.world, torch.zeros_like(bp.world))
    bev = torch.where(ground[..., None], bp.bev, torch.zeros_like(bp.bev))
    missed = valid & ~ground
    if bool(missed.any()):
        lines = [int(per_image[i].lines[j]) for i, j in missed.nonzero().tolist()]
        warnings.warn(
            f"{csv_path}: feet above the horizon (no ground point) on line(s) {lines[:20]}", stacklevel=2
        )

    def hom(p: Tensor | np.ndarray, mask: Tensor) -> np.ndarray:
        p = torch.as_tensor(p)
        return (
            torch.cat([p, mask[..., None].to(p.dtype)], -1).permute(0, 2, 1).float().numpy()
            * mask[:, None, :].numpy()
        )

    def render(points: Tensor, size, mask: Tensor) -> np.ndarray:
        return g.render_heatmap(points.double(), size, sigma=sigma, valid=mask).float().numpy()

    centre = np.concatenate([cam.bev_center().numpy(), np.ones((N, 1))], 1)
    arrays = {
        "image": images,
        "head_map": render(head_t, image_size, valid),
        "feet_map": render(feet_t, image_size, valid),
        "bev_map": render_bev_map(feet_t, cam, image_size, sigma=sigma, valid=valid).float().numpy(),
        "head_annotation": hom(head_t, valid),
        "feet_annotation": hom(feet_t, valid),
        "num_annotations": counts,
        "world_coord": hom(world, ground),
        "bev_coord": hom(bev, ground),
        "bev_center": centre,
        "bev_scale": cam.bev_scale(H).numpy(),
        "camera_height": heights,
        "camera_angle": pitch,
        "camera_fu": cam.fu.numpy(),
        "camera_fv": cam.fv.numpy(),
        "roi_mask": roi_mask(cam, image_size, image_size),
        "feet_visible": vis,
    }
    attrs = {
        "format": "CityUHK-X-BEV",
        "generator": "sdca build_from_original",
        "original": original.name,
        "csv": csv_path.name,
    }
    return write_scene(out, arrays, attrs=attrs, compression=compression)
