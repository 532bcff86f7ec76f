"""The training run's data: the train/val datasets of ``cfg.data``, and the synthetic data ``sdca train``
generates from the config's ``[synth]`` table when ``data.root`` holds no scene file.

A missing data set is a user's mistake, not a crash: :func:`require_data` raises a one-line
:class:`~sdca_models.training.config.ConfigError` that names ``data.root`` and gives the exact
``sdca synth`` command that makes the config's data (:func:`synth_command`).
"""

from __future__ import annotations

import shlex
from pathlib import Path

import torch
from torch import Tensor
from torch.utils.data import Dataset

from sdca_models.training import distributed as D
from sdca_models.training.config import ConfigError, TrainConfig, synth_settings

__all__ = [
    "FlipDataset",
    "InMemoryDataset",
    "build_datasets",
    "ensure_data",
    "has_scenes",
    "require_data",
    "synth_command",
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


def has_scenes(root: str | Path) -> bool:
    """Whether ``root`` is a folder holding at least one ``scene_*.h5`` file."""
    root = Path(root)
    return root.is_dir() and any(root.glob("scene_*.h5"))


#: ``SynthConfig`` fields that ``sdca synth`` sets with an option (the others only a ``[synth]`` table can).
_SYNTH_OPTIONS = {
    "num_scenes": "--num-scenes",
    "images_per_scene": "--images-per-scene",
    "image_size": "--image-size",
    "sigma": "--sigma",
    "seed": "--seed",
}


def synth_command(cfg: TrainConfig) -> str:
    """The ``sdca synth`` command line that writes the config's data to ``data.root``.

    From the ``[synth]`` table when the config has one (its preset and the settings ``sdca synth`` has
    options for); otherwise the synthetic preset that matches the model preset: ``default`` (384×512)
    for the paper's ``bevnet``, ``small`` (96×128) for the CPU-sized models.
    """
    parts = ["sdca", "synth", cfg.data.root]
    if cfg.synth:
        preset = str(cfg.synth.get("preset", "default"))
        parts += ["--preset", preset]
        for key, option in _SYNTH_OPTIONS.items():
            if key in cfg.synth:
                value = cfg.synth[key]
                parts += [option, *(str(v) for v in (value if isinstance(value, list | tuple) else [value]))]
        if "compression" in cfg.synth and cfg.synth["compression"] is None:
            parts.append("--no-compression")
        if cfg.synth.get("workers") is not None:
            parts += ["--workers", str(cfg.synth["workers"])]
    else:
        parts += ["--preset", "default" if cfg.model.preset == "bevnet" else "small"]
    return shlex.join(parts)


def require_data(cfg: TrainConfig) -> None:
    """Raise a one-line :class:`ConfigError` when ``data.root`` holds no scene file.

    The message names ``data.root`` and gives :func:`synth_command`'s command (a ``[synth]`` table in
    the config instead lets ``sdca train`` generate the data itself).
    """
    root = Path(cfg.data.root)
    if has_scenes(root):
        return
    if not root.exists():
        what = "does not exist"
    elif not root.is_dir():
        what = "is not a folder"
    else:
        what = "holds no scene_NNN.h5 files"
    raise ConfigError(
        f"data.root: {cfg.data.root} {what}; make the data with `{synth_command(cfg)}`, "
        "or point data.root (--data) at a CityUHK-X-BEV folder"
    )


def build_datasets(cfg: TrainConfig) -> tuple[FlipDataset, Dataset]:
    """``(train, val)`` datasets of ``cfg.data`` (un-flipped CityUHK-X-BEV items; the sampler flips).

    Raises:
        ConfigError: ``data.root`` holds no scene file (see :func:`require_data`).
        sdca_models.data.SceneFormatError: a split or scene file that cannot be used (named).
    """
    from sdca_models.data import CityUHKBEV

    require_data(cfg)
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
    """Make sure ``data.root`` holds scene files: generate them from the ``[synth]`` table
    (:func:`~sdca_models.training.config.synth_settings`) when it has none.

    Returns True when data was generated. Under DDP rank 0 generates and the others wait.

    Raises:
        ConfigError: no scene file and no ``[synth]`` table (:func:`require_data`'s message).
    """
    env = env or D.DistEnv()
    if has_scenes(cfg.data.root):
        return False
    if not cfg.synth:
        require_data(cfg)
    made = False
    if env.is_main:
        from sdca_models.data.synthetic import generate_dataset

        scfg, workers = synth_settings(cfg.synth)
        generate_dataset(Path(cfg.data.root), scfg, workers=workers, progress=progress)
        made = True
    D.barrier(env)
    return made
