"""Data: the CityUHK-X-BEV format (real and synthetic), its Dataset, batches and the synthetic generator.

What lives here (each module one job; details in ``docs/data.md``):

* ``h5io``: the scene-file schema, atomic writes and validation (:class:`SceneFormatError`);
  ``roi``: the ``roi_mask`` key.
* ``cityuhk/``: the Dataset (``dataset``), items and batches (``items``: flips, :func:`collate_sdca`,
  :func:`camera_from_batch`), ``splits.json`` (``splits``), the annotation CSVs (``annotations``) and the
  builder from the original files (``build``).
* ``synthetic/``: the synthetic crowd-scene generator (:class:`SynthConfig`, :func:`generate_dataset`).

This room imports only :mod:`sdca_geom` (and numpy, torch, h5py); the rooms above it import it through
this package or :mod:`sdca_models.data.synthetic`. The batch contract (keys, shapes, meanings) is in
``docs/data.md``.
"""

from sdca_models.data.cityuhk import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    PERSON_KEYS,
    AnnotatedImage,
    CityUHKBEV,
    OriginalKeys,
    build_from_original,
    camera_from_batch,
    collate_sdca,
    hflip_item,
    make_splits,
    parse_annotation_csv,
    read_splits,
    roi_mask,
    write_splits,
)
from sdca_models.data.h5io import (
    EXTRA_KEYS,
    REQUIRED_KEYS,
    SceneFormatError,
    SceneInfo,
    open_scene,
    validate_scene,
    write_scene,
)
from sdca_models.data.synthetic import PRESETS, SynthConfig, generate_dataset, generate_scene

__all__ = [
    "EXTRA_KEYS",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "PERSON_KEYS",
    "PRESETS",
    "REQUIRED_KEYS",
    "AnnotatedImage",
    "CityUHKBEV",
    "OriginalKeys",
    "SceneFormatError",
    "SceneInfo",
    "SynthConfig",
    "build_from_original",
    "camera_from_batch",
    "collate_sdca",
    "generate_dataset",
    "generate_scene",
    "hflip_item",
    "make_splits",
    "open_scene",
    "parse_annotation_csv",
    "read_splits",
    "roi_mask",
    "validate_scene",
    "write_scene",
    "write_splits",
]
