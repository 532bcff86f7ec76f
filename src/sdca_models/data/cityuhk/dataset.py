"""The CityUHK-X-BEV Dataset: ``scene_NNN.h5`` files (synthetic or real) as per-image dicts."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from sdca_models.data.cityuhk.items import hflip_item
from sdca_models.data.cityuhk.splits import PROTOCOLS, read_splits
from sdca_models.data.h5io import SceneFormatError, check_map, open_scene, validate_scene

__all__ = ["IMAGENET_MEAN", "IMAGENET_STD", "CityUHKBEV"]

#: ImageNet statistics used to normalise the RGB image (channel order R, G, B; values in [0, 1]).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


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

    Raises:
        SceneFormatError: on opening, a scene or split file that breaks the schema (``validate_scene``,
            ``read_splits``); on reading an item, a map with a NaN, infinite or negative value or a damaged
            chunk, naming the file, the key and the image.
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
            item = self._read(f, i, path)
        except SceneFormatError:
            raise
        except (OSError, KeyError, ValueError, RuntimeError) as exc:  # a damaged chunk or object header
            msg = " ".join(str(exc).split())
            raise SceneFormatError(f"{path}: cannot read image {i} (a damaged file?): {msg}") from exc
        item["index"] = torch.tensor(index, dtype=torch.int64)
        if self.hflip > 0 and float(torch.rand(())) < self.hflip:
            item = hflip_item(item)
        if self.normalize:
            item["image"] = item["image"] * self._scale - self._shift
        else:
            item["image"] = item["image"] / 255.0
        return item

    @staticmethod
    def _read(f, i: int, path: Path) -> dict[str, Tensor]:
        n = int(f["num_annotations"][i])

        def pts(key: str, count: int) -> Tensor:
            a = np.asarray(f[key][i, :2, :count], dtype=np.float32).T
            return torch.from_numpy(np.ascontiguousarray(a))

        def scalar(key: str) -> Tensor:
            return torch.tensor(float(f[key][i]), dtype=torch.float32)

        def fmap(key: str) -> Tensor:  # finite and >= 0, or an error naming file, key and image
            return torch.from_numpy(check_map(path, key, i, np.asarray(f[key][i], dtype=np.float32)))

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
