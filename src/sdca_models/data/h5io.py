"""The CityUHK-X-BEV scene-file schema: atomic writes and validation with errors that name file and key.

One HDF5 file per scene, ``scene_NNN.h5``; every key is an array over the scene's ``N`` images (the keys,
shapes and dtypes of CityUHK-X-BEV, ``docs/data.md``). ``H, W`` is the image size, ``H_B, W_B`` the BEV
size and ``K`` the largest number of people of an image of the scene (arrays over people are zero-padded).

Decisions where the public description is silent (written by this project, accepted on reading when the
real files differ only in a dtype): every 3-vector is homogeneous, last component 1 for a real point and
0 for padding; ``roi_mask`` is ``(N, 1, H_B, W_B)`` uint8 in {0, 1} (reading also accepts ``(N, H_B,
W_B)``, bool or float); ``num_annotations`` is int64.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator, Mapping
from pathlib import Path

import numpy as np

__all__ = [
    "EXTRA_KEYS",
    "MAP_KEYS",
    "REQUIRED_KEYS",
    "SceneFormatError",
    "SceneInfo",
    "atomic_path",
    "atomic_write_text",
    "check_map",
    "open_scene",
    "validate_scene",
    "write_scene",
]


class SceneFormatError(ValueError):
    """A scene file (or an input of the builder) does not follow the expected format.

    The message starts with the file (and, where it applies, the key or the line) at fault.
    """


#: Keys every CityUHK-X-BEV scene file has, with the dtype this project writes. ``shape`` uses the
#: symbols N (images), H, W (image), HB, WB (BEV) and K (people); reading checks the symbols agree.
REQUIRED_KEYS: dict[str, tuple[tuple[str, ...], str]] = {
    "image": (("N", "3", "H", "W"), "uint8"),
    "head_map": (("N", "1", "H", "W"), "float32"),
    "feet_map": (("N", "1", "H", "W"), "float32"),
    "bev_map": (("N", "1", "HB", "WB"), "float32"),
    "head_annotation": (("N", "3", "K"), "float32"),
    "feet_annotation": (("N", "3", "K"), "float32"),
    "num_annotations": (("N",), "int64"),
    "world_coord": (("N", "3", "K"), "float32"),
    "bev_coord": (("N", "3", "K"), "float32"),
    "bev_center": (("N", "3"), "float32"),
    "bev_scale": (("N",), "float32"),
    "camera_height": (("N",), "float32"),
    "camera_angle": (("N",), "float32"),
    "camera_fu": (("N",), "float32"),
    "camera_fv": (("N",), "float32"),
    "roi_mask": (("N", "1", "HB", "WB"), "uint8"),
}

#: Optional keys this project adds; readers must work without them (the real files lack them).
EXTRA_KEYS: dict[str, tuple[tuple[str, ...], str]] = {
    "feet_visible": (("N", "K"), "uint8"),  # 1 = feet visible ("Valid"), 0 = occluded ("Estimation")
    "head_height": (("N", "K"), "float32"),  # metres, height of the head centre (synthetic scenes)
}

# Keys whose on-disk dtype may differ from what we write (real files): allowed numpy kinds.
_KINDS = {"uint8": "u", "float32": "f", "int64": "iu"}


def _err(path: object, msg: str) -> SceneFormatError:
    return SceneFormatError(f"{path}: {msg}")


class SceneInfo:
    """Sizes of a validated scene file: ``n_images``, ``image_size``, ``bev_size``, ``max_people``."""

    def __init__(self, n_images: int, image_size: tuple[int, int], bev_size: tuple[int, int], K: int):
        self.n_images = n_images
        self.image_size = image_size
        self.bev_size = bev_size
        self.max_people = K

    def __repr__(self) -> str:
        return (
            f"SceneInfo(n_images={self.n_images}, image_size={self.image_size}, "
            f"bev_size={self.bev_size}, max_people={self.max_people})"
        )


def open_scene(path: str | os.PathLike):
    """Open a scene file read-only; a missing, truncated or non-HDF5 file raises :class:`SceneFormatError`."""
    import h5py

    p = Path(path)
    if not p.is_file():
        raise _err(p, "no such file")
    try:
        return h5py.File(p, "r")
    except OSError as exc:  # h5py reports truncated / foreign files as OSError
        raise _err(p, f"not a readable HDF5 file (truncated or another format?): {_one_line(exc)}") from None


def _bind(path, key, shape, symbols, env) -> None:
    if len(shape) != len(symbols):
        raise _err(path, f"key {key!r} must have shape ({', '.join(symbols)}), got {tuple(shape)}")
    for dim, sym in zip(shape, symbols, strict=True):
        if sym.isdigit():
            if dim != int(sym):
                raise _err(path, f"key {key!r} must have shape ({', '.join(symbols)}), got {tuple(shape)}")
        elif sym in env and env[sym] != dim:
            raise _err(
                path,
                f"key {key!r} has {sym} = {dim} but other keys have {sym} = {env[sym]} "
                f"(shape ({', '.join(symbols)}) expected, got {tuple(shape)})",
            )
        else:
            env.setdefault(sym, dim)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _dataset(f, key: str, path: object):
    """``f[key]``; a damaged object header (h5py raises ``KeyError``/``OSError``) names file and key."""
    try:
        return f[key]
    except (KeyError, OSError, RuntimeError, ValueError) as exc:
        raise _err(path, f"key {key!r} cannot be opened (a damaged file?): {_one_line(exc)}") from None


def _values(f, key: str, path: object) -> np.ndarray:
    """All of ``f[key]`` as an array; a damaged chunk names file and key."""
    ds = _dataset(f, key, path)
    try:
        return np.asarray(ds[()])
    except (OSError, RuntimeError, ValueError) as exc:
        raise _err(path, f"key {key!r} cannot be read (a damaged file?): {_one_line(exc)}") from None


def _first_bad(v: np.ndarray, bad: np.ndarray) -> str:
    where = tuple(int(i) for i in np.argwhere(bad)[0])
    return f"{v[where]} at index {list(where)} (image {where[0]})"


#: Maps read per item (too large to check on open): finite and >= 0, checked by :func:`check_map`.
MAP_KEYS = ("head_map", "feet_map", "bev_map")
#: Per-person and per-image float keys checked for finite values on open.
_FINITE_KEYS = ("head_annotation", "feet_annotation", "world_coord", "bev_coord", "bev_center")


def check_map(path: object, key: str, index: int, values: np.ndarray) -> np.ndarray:
    """``values`` (the map ``key`` of image ``index``) if finite and >= 0, else :class:`SceneFormatError`.

    The density maps are sums of Gaussians: a NaN, an infinity or a negative value is a damaged or a
    foreign file, reported here with the file, the key and the image instead of later as a bad loss.
    """
    ok = np.isfinite(values)
    if not ok.all():
        raise _err(path, f"key {key!r}, image {index}: values must be finite, got {values[~ok].flat[0]}")
    if values.size and values.min() < 0:
        raise _err(path, f"key {key!r}, image {index}: values must be >= 0, got min {values.min():.4g}")
    return values


def validate_scene(f, path: object = None, check_maps: bool = False) -> SceneInfo:
    """Check an open scene file (``h5py.File`` or a mapping of arrays) against the schema.

    Checks the presence of every required key, the shapes (consistent ``N``, ``H``, ``W``, ``H_B``,
    ``W_B``, ``K``), the dtype kinds, ``num_annotations <= K``, the pitch range (radians), positive heights,
    focal lengths and scales, and finite annotations, world and BEV coordinates, BEV centres and head
    heights (all small). ``roi_mask`` may also be ``(N, H_B, W_B)`` and bool or float. The maps are large:
    :class:`~sdca_models.data.CityUHKBEV` checks each image's maps as it reads them (:func:`check_map`);
    ``check_maps=True`` checks all of them here (:func:`write_scene` does).

    Returns:
        the scene's :class:`SceneInfo`.

    Raises:
        SceneFormatError: naming ``path`` and the offending key (also for a damaged object or chunk).
    """
    path = path if path is not None else getattr(f, "filename", "<scene>")
    try:
        present = set(f.keys())
    except (KeyError, OSError, RuntimeError) as exc:
        raise _err(path, f"the file's key list cannot be read (a damaged file?): {_one_line(exc)}") from None
    missing = [k for k in REQUIRED_KEYS if k not in present]
    if missing:
        raise _err(path, f"missing required key(s) {missing}; present: {sorted(present)}")
    env: dict[str, int] = {}
    for key, (symbols, dtype) in REQUIRED_KEYS.items():
        ds = _dataset(f, key, path)
        shape = tuple(ds.shape)
        if key == "roi_mask" and len(shape) == 3:
            symbols = ("N", "HB", "WB")
        _bind(path, key, shape, symbols, env)
        kind = np.dtype(ds.dtype).kind
        allowed = _KINDS[dtype] + ("bf" if key == "roi_mask" else "")
        if kind not in allowed:
            raise _err(path, f"key {key!r} must have dtype {dtype}, got {ds.dtype}")
    for key, (symbols, dtype) in EXTRA_KEYS.items():
        if key in present:
            ds = _dataset(f, key, path)
            _bind(path, key, tuple(ds.shape), symbols, env)
            if np.dtype(ds.dtype).kind not in ("iub" if key == "feet_visible" else _KINDS[dtype]):
                raise _err(path, f"key {key!r} must have dtype {dtype}, got {ds.dtype}")
    counts = _values(f, "num_annotations", path)
    if counts.size and (counts.min() < 0 or counts.max() > env["K"]):
        raise _err(
            path,
            f"key 'num_annotations' must lie in [0, K = {env['K']}], got [{counts.min()}, {counts.max()}]",
        )
    angle = _values(f, "camera_angle", path).astype(np.float64)
    if angle.size and not (np.isfinite(angle).all() and angle.min() > 0 and angle.max() <= np.pi / 2 + 1e-6):
        raise _err(
            path,
            "key 'camera_angle' must be the pitch in radians in (0, pi/2], positive downwards, got "
            f"[{angle.min():.4g}, {angle.max():.4g}] (degrees, or the original negative tilt?)",
        )
    for key in ("camera_height", "camera_fu", "camera_fv", "bev_scale"):
        v = _values(f, key, path).astype(np.float64)
        if v.size and not (np.isfinite(v).all() and v.min() > 0):
            raise _err(path, f"key {key!r} must be finite and > 0, got min {v.min():.4g}")
    for key in _FINITE_KEYS + tuple(k for k in ("head_height",) if k in present):
        v = _values(f, key, path)
        bad = ~np.isfinite(v)
        if bad.any():
            raise _err(path, f"key {key!r} must be finite, got {_first_bad(v, bad)}")
    if check_maps:
        for key in MAP_KEYS:
            v = _values(f, key, path)
            for i in range(v.shape[0]):
                check_map(path, key, i, v[i])
    return SceneInfo(env["N"], (env["H"], env["W"]), (env["HB"], env["WB"]), env["K"])


def temp_path(path: Path) -> Path:
    """A unique hidden name next to ``path`` (same file system, so ``os.replace`` onto ``path`` is atomic).

    Its pattern ``.NAME.*.tmp`` lets a later run recognise what a killed one left behind.
    """
    return path.parent / f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp"


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp path (:func:`temp_path`) to write ``path`` through: renamed onto ``path`` when the block
    ends, removed when it raises (an interrupt included), so ``path`` is the old file or the whole new one."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_scene(
    path: str | os.PathLike,
    arrays: Mapping[str, np.ndarray],
    attrs: Mapping[str, object] | None = None,
    compression: str | None = "gzip",
    compress_image: bool = False,
) -> Path:
    """Validate ``arrays`` and write them to ``path`` atomically (temp file in the same folder, then rename).

    Every key gets the schema dtype and per-image chunks (so a Dataset reads one image at a time).

    Args:
        path: destination ``scene_NNN.h5``.
        arrays: the required keys (and optionally :data:`EXTRA_KEYS`) as numpy arrays.
        attrs: file attributes (strings, numbers).
        compression: filter of the maps, masks and annotations: ``"gzip"`` (level 1 with shuffle: the
            standard HDF5 filter, readable everywhere), ``"lzf"`` (faster, h5py only) or None.
        compress_image: also compress ``image``. Off by default: a noisy uint8 image shrinks by only ~25 %
            with gzip at ~15x the write time of the raw bytes.

    Raises:
        SceneFormatError: on a missing key, a shape mismatch or a non-finite or negative value (nothing is
            written).
    """
    import h5py

    path = Path(path)
    unknown = [k for k in arrays if k not in REQUIRED_KEYS and k not in EXTRA_KEYS]
    if unknown:
        raise _err(path, f"unknown key(s) {unknown}")
    validate_scene(arrays, path, check_maps=True)
    schema = {**REQUIRED_KEYS, **EXTRA_KEYS}
    path.parent.mkdir(parents=True, exist_ok=True)
    opts: dict[str, object] = {}
    if compression == "gzip":
        opts = {"compression": "gzip", "compression_opts": 1, "shuffle": True}
    elif compression == "lzf":
        opts = {"compression": "lzf", "shuffle": True}
    elif compression is not None:
        raise ValueError(f"compression must be 'gzip', 'lzf' or None, got {compression!r}")
    # A unique hidden name in the destination folder (same file system, so the rename is atomic); h5py
    # creates it with the usual umask permissions and has closed it before the rename.
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        for key, value in arrays.items():
            arr = np.ascontiguousarray(value, dtype=schema[key][1])
            kw = dict(opts) if (key != "image" or compress_image) else {}
            if arr.ndim >= 1 and arr.size > 0:
                kw["chunks"] = (1, *arr.shape[1:]) if arr.ndim > 1 else (arr.shape[0],)
            else:
                kw = {}
            f.create_dataset(key, data=arr, **kw)
        for k, v in (attrs or {}).items():
            f.attrs[k] = v
    return path
