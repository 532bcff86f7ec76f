"""A CityUHK-X-BEV scene file from an original CityUHK-X HDF5 file and its annotation CSV.

The original layout is an assumption (``docs/data.md``), configurable through :class:`OriginalKeys`.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

import sdca_geom as g
from sdca_geom.heatmaps import bev_points, render_bev_map
from sdca_models.data.cityuhk.annotations import parse_annotation_csv
from sdca_models.data.h5io import SceneFormatError, open_scene, write_scene
from sdca_models.data.roi import roi_mask

__all__ = ["OriginalKeys", "build_from_original"]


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
