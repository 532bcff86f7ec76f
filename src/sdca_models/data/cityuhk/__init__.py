r"""CityUHK-X-BEV: the Dataset over ``scene_NNN.h5`` files, consistent flips, splits, and the builder.

* ``dataset``: :class:`CityUHKBEV` reads synthetic and real scene files alike and returns per image the
  dict of the batch contract (``docs/data.md``).
* ``items``: :func:`hflip_item` mirrors an item about the principal point ``u = W/2`` exactly;
  :func:`collate_sdca` pads and stacks items; :func:`camera_from_batch` gives a batch's cameras.
* ``splits``: :func:`make_splits` / :func:`write_splits` / :func:`read_splits`, the mixed and the
  scene-disjoint splits (train : val = 4 : 1, as in the paper, plus a test part).
* ``annotations``: :func:`parse_annotation_csv` parses the CityUHK-X-BEV annotation CSVs.
* ``build``: :func:`build_from_original` turns an original CityUHK-X HDF5 file plus its CSV into a scene
  file.

The modules import :mod:`sdca_models.data.h5io` and :mod:`sdca_models.data.roi` and each other, never this
package.
"""

from sdca_models.data.cityuhk.annotations import AnnotatedImage, parse_annotation_csv
from sdca_models.data.cityuhk.build import OriginalKeys, build_from_original
from sdca_models.data.cityuhk.dataset import IMAGENET_MEAN, IMAGENET_STD, CityUHKBEV
from sdca_models.data.cityuhk.items import PERSON_KEYS, camera_from_batch, collate_sdca, hflip_item
from sdca_models.data.cityuhk.splits import PARTS, PROTOCOLS, make_splits, read_splits, write_splits
from sdca_models.data.roi import roi_mask

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "PARTS",
    "PERSON_KEYS",
    "PROTOCOLS",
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
