"""The training run's data: the train/val datasets of ``cfg.data``, and the synthetic data ``sdca train``
generates from the config's ``[synth]`` table when ``data.root`` holds no scene file."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor
from torch.utils.data import Dataset

from sdca_models.training import distributed as D
from sdca_models.training.config import TrainConfig, synth_settings

__all__ = [
    "FlipDataset",
    "InMemoryDataset",
    "build_datasets",
    "ensure_data",
]


class FlipDataset(Dataset):
    """Wraps a dataset of batch-contract items; an index ``(i, flip)`` mirrors item ``i`` when ``flip``.

    The flip is :func:`sdca_models.data.hflip_item` (exact, about ``u = W/2``). Deciding it in the sampler
    (:class:`sdca_models.training.distributed.EpochSampler`) instead of with a global RNG inside the dataset
    makes the augmentation a function of (seed, epoch, index) only: the same in every worker process,
    under DDP, and after a resume.
    """

    def __init__(self, base: Dataset) -> None:
        self.base = base

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, key: int | tuple[int, bool]) -> dict[str, Tensor]:
        from sdca_models.data import hflip_item

        i, flip = key if isinstance(key, tuple) else (key, False)
        item = self.base[i]
        return hflip_item(item) if flip else item


class InMemoryDataset(Dataset):
    """Keeps every item of ``base`` after its first read (small data sets; ``data.cache_in_memory``)."""

    def __init__(self, base: Dataset) -> None:
        self.base = base
        self._items: dict[int, dict[str, Tensor]] = {}

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, i: int) -> dict[str, Tensor]:
        item = self._items.get(i)
        if item is None:
            item = self._items[i] = self.base[i]
        return {k: v.clone() for k, v in item.items()}


def build_datasets(cfg: TrainConfig) -> tuple[FlipDataset, Dataset]:
    """``(train, val)`` datasets of ``cfg.data`` (un-flipped CityUHK-X-BEV items; the sampler flips)."""
    from sdca_models.data import CityUHKBEV

    d = cfg.data
    split_file = d.split_file or None
    train = CityUHKBEV(d.root, split=d.train_split, protocol=d.protocol, split_file=split_file, hflip=0.0)
    val: Dataset = CityUHKBEV(
        d.root, split=d.val_split, protocol=d.protocol, split_file=split_file, hflip=0.0
    )
    if d.val_max_images and d.val_max_images < len(val):
        # Evenly spaced over the (scene-sorted) part, not its first images: those are the first scenes.
        n, k = len(val), d.val_max_images
        val = torch.utils.data.Subset(val, [i * n // k for i in range(k)])
    if cfg.data.cache_in_memory:
        train, val = InMemoryDataset(train), InMemoryDataset(val)
    return FlipDataset(train), val


def ensure_data(cfg: TrainConfig, env: D.DistEnv | None = None, progress: bool = True) -> bool:
    """Generate ``data.root`` from the config's ``[synth]`` table
    (:func:`~sdca_models.training.config.synth_settings`) when it holds no scene file.

    Returns True when data was generated. Under DDP rank 0 generates and the others wait.
    """
    env = env or D.DistEnv()
    root = Path(cfg.data.root)
    if any(root.glob("scene_*.h5")) or not cfg.synth:
        return False
    made = False
    if env.is_main:
        from sdca_models.data.synthetic import generate_dataset

        scfg, workers = synth_settings(cfg.synth)
        generate_dataset(root, scfg, workers=workers, progress=progress)
        made = True
    D.barrier(env)
    return made
