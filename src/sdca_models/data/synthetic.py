r"""Synthetic crowd scenes in the CityUHK-X-BEV format: the project's embedded default data.

Each *scene* is a place (ground texture, buildings, sun) seen by a camera whose base pose is drawn over the
CityUHK-X range (pitch 10°–65° below the horizon, height 2.2–16 m, field of view 57.7° × 44.6°); its
images vary the pose slightly (the paper's supplement notes that poses vary within a scene) and show
different people. People stand on the ground, singles and groups of 2–6 with spacings below and above the
1.5 m safe distance, and are 3-D bodies (legs, shoes, torso, arms, head) made of ellipsoids. An
ellipsoid's image under a pinhole camera is exactly an ellipse (its dual quadric projects to the dual
conic :math:`C^* = P Q^* P^\top`), so the bodies are drawn exactly with the camera model, far to near
(painter's algorithm), and occlusion is real: the per-person ``feet_visible`` flag is read from the final
owner of the shoe pixels.

Every geometric quantity comes from :mod:`sdca_geom`: the intrinsics (``GroundCamera.from_fov``), the
3×4 projection (assembled from ``image_from_world`` at two plane heights), the ground coordinates of every
pixel (``image_to_world``), the annotations (``world_to_image``, heads with per-person plane heights), the
BEV coordinates (``world_to_bev``), the maps (``render_heatmap``, σ = 5 px) and the ROI (BEV pixels seen by
the image, ``bev_to_image``). File schema: :mod:`sdca_models.data.h5io`; decisions: ``docs/data.md``.

Deterministic for a seed: scene ``i`` draws from ``numpy.random.default_rng([seed, i])`` and image ``j`` of
it from ``default_rng([seed, i, j])``, so the result does not depend on the number of worker processes.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

import sdca_geom as g
from sdca_geom.heatmaps import render_bev_map
from sdca_models.data.cityuhk import make_splits, roi_mask, write_splits
from sdca_models.data.h5io import write_scene

__all__ = [
    "PRESETS",
    "SynthConfig",
    "SynthImage",
    "generate_dataset",
    "generate_scene",
    "projection_matrix",
    "render_image",
    "sample_people",
    "sample_scene",
]

#: Named configurations: ``default`` is CityUHK-X-BEV's 384×512; ``small`` is for fast CPU runs.
PRESETS: dict[str, dict[str, object]] = {
    "default": {"image_size": (384, 512), "num_scenes": 20, "images_per_scene": 50},
    "small": {"image_size": (96, 128), "num_scenes": 8, "images_per_scene": 12},
}

# Body part kinds (for draw bookkeeping and colours).
_LEG, _SHOE, _TORSO, _ARM, _HAIR, _FACE, _HEAD = range(7)


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of the generator. Use :meth:`preset` for the named sizes.

    Attributes:
        image_size: ``(H, W)`` of the images; intrinsics follow from ``fov_deg`` at that size.
        bev_size: ``(H_B, W_B)``; ``None`` = the image size (the data set's choice).
        num_scenes, images_per_scene: data set size.
        people_range: ``(min, max)`` people per image (CityUHK-X: 1 to 121).
        pitch_range_deg, height_range: base camera poses (CityUHK-X: 10°–65°, 2.2–16 m).
        pose_jitter_deg, height_jitter: per-image variation of a scene's pose (± uniform; height relative).
        min_bev_width_m: poses whose BEV map spans fewer metres across are redrawn (a 2.2 m camera pitched
            65° sees one paving slab: no crowd scene).
        sigma: Gaussian σ of the maps in pixels (paper: 5).
        in_bev_fraction: share of group centres drawn inside the BEV region (the rest anywhere visible).
        child_fraction: share of children (1.1–1.45 m; adults N(1.70, 0.075) m clipped to 1.5–1.95 m).
        group_size_probs: probabilities of group sizes 1..6.
        close_share: share of in-group spacings drawn below 1.5 m (0.55–1.5 m; the others 1.5–2.6 m).
        min_spacing: smallest centre distance of two people, metres (bodies do not interpenetrate).
        visible_threshold: feet are visible when at least this share of the drawn shoe pixels stays
            unoccluded.
        seed: master seed.
        compression: HDF5 compression of the scene files (``"gzip"``, ``"lzf"`` or None).
    """

    image_size: tuple[int, int] = (384, 512)
    bev_size: tuple[int, int] | None = None
    num_scenes: int = 20
    images_per_scene: int = 50
    people_range: tuple[int, int] = (1, 120)
    pitch_range_deg: tuple[float, float] = (10.0, 65.0)
    height_range: tuple[float, float] = (2.2, 16.0)
    fov_deg: tuple[float, float] = g.CITYUHK_FOV_DEG
    pose_jitter_deg: float = 1.5
    height_jitter: float = 0.04
    min_bev_width_m: float = 6.0
    sigma: float = 5.0
    in_bev_fraction: float = 0.85
    child_fraction: float = 0.12
    group_size_probs: tuple[float, ...] = (0.6, 0.2, 0.1, 0.05, 0.03, 0.02)
    close_share: float = 0.5
    min_spacing: float = 0.5
    visible_threshold: float = 0.75
    seed: int = 0
    compression: str | None = "gzip"
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        H, W = self.image_size
        if not (isinstance(H, int) and isinstance(W, int) and H >= 16 and W >= 16):
            raise ValueError(f"image_size must be two integers >= 16, got {self.image_size!r}")
        lo, hi = self.people_range
        if not (1 <= lo <= hi):
            raise ValueError(f"people_range must satisfy 1 <= min <= max, got {self.people_range!r}")
        p0, p1 = self.pitch_range_deg
        if not (0.1 <= p0 <= p1 <= 89.0):
            raise ValueError(f"pitch_range_deg must lie in [0.1, 89] degrees, got {self.pitch_range_deg!r}")
        h0, h1 = self.height_range
        if not (2.0 < h0 <= h1):
            raise ValueError(
                f"height_range must be above the tallest person (2 m), got {self.height_range!r}"
            )
        if self.num_scenes < 1 or self.images_per_scene < 1:
            raise ValueError("num_scenes and images_per_scene must be >= 1")
        if len(self.group_size_probs) != 6 or abs(sum(self.group_size_probs) - 1) > 1e-6:
            raise ValueError("group_size_probs must be 6 probabilities (sizes 1..6) summing to 1")

    @property
    def bev(self) -> tuple[int, int]:
        return tuple(self.bev_size or self.image_size)

    @staticmethod
    def preset(name: str = "default", **overrides) -> SynthConfig:
        """A named preset (``"default"`` 384×512 or ``"small"`` 96×128) with overrides."""
        if name not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}")
        return SynthConfig(**{**PRESETS[name], **overrides})


# --------------------------------------------------------------------------------------------------
# Camera helpers (everything from sdca_geom).
# --------------------------------------------------------------------------------------------------


def make_camera(
    height: float, pitch: float, image_size: tuple[int, int], fov_deg: tuple[float, float] = g.CITYUHK_FOV_DEG
) -> g.GroundCamera:
    """One float64 camera with intrinsics from the field of view at ``image_size``."""
    return g.GroundCamera.from_fov(
        torch.tensor([height], dtype=torch.float64),
        torch.tensor([pitch], dtype=torch.float64),
        image_size,
        fov_deg,
    )


def projection_matrix(cam: g.GroundCamera) -> np.ndarray:
    """The ``(B, 3, 4)`` pinhole matrix acting on ``(x, y, z, 1)`` world points.

    Assembled from :func:`sdca_geom.image_from_world` at the planes ``z = 0`` and ``z = 1``: its entries are
    affine in the plane height, so the ``z`` column is the difference of the two third columns.
    """
    H0 = cam.image_from_world(0.0).double()
    H1 = cam.image_from_world(1.0).double()
    P = torch.stack([H0[..., 0], H0[..., 1], H1[..., 2] - H0[..., 2], H0[..., 2]], dim=-1)
    return P.numpy()


def _project(P: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(3, 4)`` matrix, ``(n, 3)`` points -> ``(uv (n, 2), depth (n,))``."""
    p = X @ P[:, :3].T + P[:, 3]
    return p[:, :2] / p[:, 2:3], p[:, 2]


# --------------------------------------------------------------------------------------------------
# Scenes: base pose, place, lighting.
# --------------------------------------------------------------------------------------------------


def _bev_width_m(h: float, pitch: float, cfg: SynthConfig) -> float:
    cam = make_camera(h, pitch, cfg.image_size, cfg.fov_deg)
    return float(cam.bev_scale(cfg.bev[0])[0]) * cfg.bev[1]


def sample_scene(cfg: SynthConfig, index: int) -> dict:
    """Draw scene ``index``: base pose, crowd density and the look of the place (world-anchored)."""
    rng = np.random.default_rng([cfg.seed, index])
    p0, p1 = (math.radians(a) for a in cfg.pitch_range_deg)
    for _ in range(200):
        h = float(rng.uniform(*cfg.height_range))
        th = float(rng.uniform(p0, p1))
        if _bev_width_m(h, th, cfg) >= cfg.min_bev_width_m:
            break
    lo, hi = cfg.people_range
    palettes = np.array(
        [[0.55, 0.54, 0.52], [0.62, 0.57, 0.49], [0.52, 0.36, 0.30], [0.45, 0.47, 0.50], [0.66, 0.64, 0.58]]
    )
    base = palettes[rng.integers(len(palettes))] * rng.uniform(0.8, 1.15) + rng.normal(0, 0.03, 3)
    tile = float(rng.uniform(0.3, 1.2))
    scene = {
        "index": index,
        "height": h,
        "pitch": th,
        # Mean crowd size of the scene (log-uniform), per image around it.
        "crowd": float(math.exp(rng.uniform(math.log(max(lo, 8)), math.log(max(hi * 0.85, max(lo, 8) + 1))))),
        "ground": {
            "base": np.clip(base, 0.05, 0.95),
            "alt": np.clip(base * rng.uniform(0.75, 1.2, 3), 0.05, 0.95),
            "tile": (tile, tile * float(rng.choice([1.0, 1.0, 2.0]))),
            "angle": float(rng.uniform(0, math.pi / 2)),
            "grout": float(rng.uniform(0.015, 0.04)),
            "grout_dark": float(rng.uniform(0.55, 0.85)),
            "tile_var": float(rng.uniform(0.03, 0.12)),
            "band_period": float(rng.uniform(4.0, 14.0)),
            "band_width": float(rng.uniform(0.25, 1.0)),
            "band_color": np.clip(base * rng.uniform(0.65, 1.35) + rng.normal(0, 0.05, 3), 0.05, 0.98),
            "band_angle": float(rng.uniform(0, math.pi)),
            "noise": rng.standard_normal((64, 64)).astype(np.float32),
            "noise_cell": (0.0, float(rng.uniform(3.0, 8.0))),
            "noise_amp": (0.0, float(rng.uniform(0.04, 0.12))),
        },
        "wall": None,
        "sky": (np.array([0.55, 0.68, 0.85]) * rng.uniform(0.8, 1.1), np.array([0.85, 0.88, 0.92])),
        "haze": float(rng.uniform(150.0, 600.0)),
        "sun": (float(rng.uniform(0, 2 * math.pi)), math.radians(float(rng.uniform(35.0, 70.0)))),
        "shadow": float(rng.uniform(0.35, 0.6)),
        "light": float(rng.uniform(0.8, 1.15)),
        "sensor": rng.standard_normal((3, cfg.image_size[0] + 16, cfg.image_size[1] + 16), dtype=np.float32),
    }
    # A row of buildings across the far end of the place (when it would be in view).
    cam = make_camera(h, th, cfg.image_size, cfg.fov_deg)
    H_B = cfg.bev[0]
    x_far = float(cam.bev_center()[0, 0]) + float(cam.bev_scale(H_B)[0]) * H_B / 2
    if rng.uniform() < 0.75:
        scene["wall"] = {
            "x": x_far + float(rng.uniform(3.0, 40.0)),
            "offset": float(rng.uniform(0, 30)),
            "block": float(rng.uniform(8.0, 25.0)),
            "heights": rng.uniform(6.0, 45.0, 64),
            "colors": np.clip(rng.uniform(0.25, 0.85, (64, 3)) * rng.uniform(0.7, 1.0, (64, 1)), 0, 1),
            "floor": float(rng.uniform(2.8, 3.6)),
            "win": float(rng.uniform(1.8, 3.0)),
        }
    scene["objects"] = _scene_objects(
        rng,
        x_far,
        float(cam.bev_scale(H_B)[0]) * cfg.bev[1] / 2,
        float(cam.bev_center()[0, 0]) - float(cam.bev_scale(H_B)[0]) * H_B / 2,
    )
    return scene


def _scene_objects(rng: np.random.Generator, x_far: float, y_half: float, x_near: float) -> dict:
    """Bushes, bollards and lamp posts standing in the BEV region: they occlude people's feet too."""
    m = int(rng.integers(0, 9))
    kind = rng.choice(3, size=m, p=[0.5, 0.3, 0.2])
    axes = np.zeros((m, 3))
    color = np.zeros((m, 3))
    for j, k in enumerate(kind):
        if k == 0:  # bush / planter
            axes[j] = rng.uniform(0.4, 0.9), rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.55)
            color[j] = np.array([0.20, 0.38, 0.16]) * rng.uniform(0.6, 1.3, 3)
        elif k == 1:  # bollard
            axes[j] = 0.08, 0.08, rng.uniform(0.4, 0.6)
            color[j] = np.full(3, 0.25) * rng.uniform(0.6, 1.6)
        else:  # lamp post
            axes[j] = 0.06, 0.06, rng.uniform(2.0, 3.0)
            color[j] = np.full(3, 0.18) * rng.uniform(0.7, 1.4)
    xy = np.column_stack([rng.uniform(x_near, x_far, m), rng.uniform(-y_half, y_half, m)])
    z = np.where(kind == 0, 0.85, 1.0) * axes[:, 2]
    return {
        "centre": np.column_stack([xy, z]),
        "axes": axes,
        "color": np.clip(color, 0, 1),
        "radius": np.maximum(axes[:, 0], axes[:, 1]),
    }


def _clear_of_objects(xy: np.ndarray, objects: dict) -> np.ndarray:
    if not len(objects["radius"]):
        return np.ones(len(xy), dtype=bool)
    d = np.linalg.norm(xy[:, None, :] - objects["centre"][None, :, :2], axis=-1)
    return (d > objects["radius"][None, :] + 0.35).all(axis=1)


def sample_pose(cfg: SynthConfig, scene: dict, rng: np.random.Generator) -> tuple[float, float]:
    """A scene's base pose with the per-image jitter, kept in the configured range."""
    p0, p1 = (math.radians(a) for a in cfg.pitch_range_deg)
    j = math.radians(cfg.pose_jitter_deg)
    for _ in range(50):
        th = float(np.clip(scene["pitch"] + rng.uniform(-j, j), p0, p1))
        h = float(
            np.clip(
                scene["height"] * (1 + rng.uniform(-cfg.height_jitter, cfg.height_jitter)), *cfg.height_range
            )
        )
        if _bev_width_m(h, th, cfg) >= cfg.min_bev_width_m * 0.9:
            return h, th
    return scene["height"], scene["pitch"]


# --------------------------------------------------------------------------------------------------
# People: placement on the visible ground, singles and groups.
# --------------------------------------------------------------------------------------------------


@dataclass
class People:
    """People of one image (``n`` rows): ground position, height, yaw, stride, build and colours."""

    xy: np.ndarray  # (n, 2) metres, mid-point between the feet
    height: np.ndarray  # (n,) metres, top of the head
    yaw: np.ndarray  # (n,) radians, facing direction
    stride: np.ndarray  # (n,) metres between the feet along the facing direction
    build: np.ndarray  # (n,) width scale
    group: np.ndarray  # (n,) group id
    colors: np.ndarray  # (n, 5, 3): torso, legs, skin, hair, shoes

    @property
    def n(self) -> int:
        return int(self.xy.shape[0])

    @property
    def head_radius(self) -> np.ndarray:
        return 0.11 * (self.height / 1.72) ** 0.4

    @property
    def head_height(self) -> np.ndarray:
        """Height of the head centre, metres: the plane of the head annotation."""
        return self.height - self.head_radius

    def subset(self, keep: np.ndarray) -> People:
        return People(
            *(getattr(self, k)[keep] for k in ("xy", "height", "yaw", "stride", "build", "group", "colors"))
        )


def _region(cam: g.GroundCamera, P: np.ndarray, cfg: SynthConfig, scene: dict) -> dict:
    """World box that holds every placeable position, and the BEV box's far edge."""
    H, W = cfg.image_size
    H_B = cfg.bev[0]
    xc = float(cam.bev_center()[0, 0])
    s = float(cam.bev_scale(H_B)[0])
    bottom, _ = cam.image_to_world(torch.tensor([[[W / 2, H - 1.0]]], dtype=torch.float64))
    x_near = float(bottom[0, 0, 0])
    x_bev_far = xc + s * H_B / 2
    fv = float(cam.fv[0])
    # Beyond the BEV region people still appear (15 %), up to half its depth again, never smaller than
    # ~4 px, and never behind the buildings.
    x_far = x_bev_far + 0.5 * (x_bev_far - x_near)
    x_far = min(x_far, fv * 1.7 / 4.0)
    if scene["wall"] is not None:
        x_far = min(x_far, scene["wall"]["x"] - 1.0)
    x_far = max(x_far, x_near + 1.0)
    depth_far = x_far * math.cos(float(cam.pitch[0])) + float(cam.height[0]) * math.sin(float(cam.pitch[0]))
    y_max = depth_far * (W / 2) / float(cam.fu[0]) * 1.05 + 1.0
    # Slightly nearer than the image bottom too: people whose feet are cut off by the image border, head
    # inside (the real CSVs have such "Estimation" feet below the image).
    return {"x": (max(0.3, x_near - 0.8), x_far), "y": y_max, "s": s, "xc": xc}


def _visible(P: np.ndarray, xy: np.ndarray, top: float, cfg: SynthConfig) -> np.ndarray:
    """Head top inside the image; feet inside it (1 px margin) or below its bottom edge by at most a fifth of
    the person's image height (cut off by the border)."""
    H, W = cfg.image_size
    n = xy.shape[0]
    feet, df = _project(P, np.column_stack([xy, np.zeros(n)]))
    head, dh = _project(P, np.column_stack([xy, np.full(n, top)]))
    return (
        (df > 0.1)
        & (dh > 0.1)
        & (feet[:, 0] >= 1)
        & (feet[:, 0] <= W - 2)
        & (feet[:, 1] >= 1)
        & (feet[:, 1] <= H - 2 + 0.2 * (feet[:, 1] - head[:, 1]))
        & (head[:, 0] >= 0)
        & (head[:, 0] <= W - 1)
        & (head[:, 1] >= 0.5)
    )


def _in_bev(cam: g.GroundCamera, xy: np.ndarray, cfg: SynthConfig) -> np.ndarray:
    H_B, W_B = cfg.bev
    b = cam.world_to_bev(torch.from_numpy(xy[None]).double(), cfg.bev)[0].numpy()
    return (b[:, 0] >= 0) & (b[:, 0] <= W_B - 1) & (b[:, 1] >= 0) & (b[:, 1] <= H_B - 1)


def sample_people(
    cfg: SynthConfig, scene: dict, cam: g.GroundCamera, rng: np.random.Generator, n_target: int | None = None
) -> People:
    """Place about ``n_target`` people (singles and groups of 2–6) on the visible ground of one image."""
    P = projection_matrix(cam)[0]
    reg = _region(cam, P, cfg, scene)
    (x0, x1), ym = reg["x"], reg["y"]
    # Candidate pool: uniform in world area (so spacings are metric), filtered by visibility.
    pool = np.column_stack([rng.uniform(x0, x1, 6000), rng.uniform(-ym, ym, 6000)])
    pool = pool[_visible(P, pool, 1.95, cfg) & _clear_of_objects(pool, scene["objects"])]
    if len(pool) == 0:  # degenerate pose: fall back to the ground under the image centre
        pool = np.array([[reg["xc"], 0.0]])
    inb = _in_bev(cam, pool, cfg)
    pool_in, pool_out = pool[inb], pool[~inb]
    area = (x1 - x0) * 2 * ym * len(pool) / 6000.0
    lo, hi = cfg.people_range
    if n_target is None:
        n_target = round(scene["crowd"] * math.exp(rng.normal(0.0, 0.3)))
    # Never denser than ~1.2 people per square metre of visible ground.
    n_target = int(np.clip(n_target, lo, max(lo, min(hi, int(area * 1.2)))))

    xy: list[np.ndarray] = []
    group: list[int] = []
    arr = np.zeros((0, 2))
    sizes = np.arange(1, 7)
    gid = 0
    attempts = 0
    while len(xy) < n_target and attempts < 40 * n_target + 50:
        attempts += 1
        size = int(min(rng.choice(sizes, p=cfg.group_size_probs), n_target - len(xy)))
        src = (
            pool_in
            if (len(pool_in) and (rng.uniform() < cfg.in_bev_fraction or not len(pool_out)))
            else pool_out
        )
        centre = src[rng.integers(len(src))] + rng.uniform(-0.2, 0.2, 2)
        members = [centre]
        for _ in range(size - 1):
            for _try in range(8):
                anchor = members[rng.integers(len(members))]
                # Spacing inside groups: below and above the 1.5 m safe distance.
                d = rng.uniform(0.55, 1.5) if rng.uniform() < cfg.close_share else rng.uniform(1.5, 2.6)
                a = rng.uniform(0, 2 * math.pi)
                cand = anchor + d * np.array([math.cos(a), math.sin(a)])
                if min(np.linalg.norm(np.array(members) - cand, axis=1)) >= cfg.min_spacing:
                    members.append(cand)
                    break
        m = np.array(members)
        ok = _visible(P, m, 1.95, cfg) & _clear_of_objects(m, scene["objects"])
        if len(arr):
            dist = np.linalg.norm(m[:, None, :] - arr[None, :, :], axis=-1).min(axis=1)
            ok &= dist >= cfg.min_spacing
        if scene["wall"] is not None:
            ok &= m[:, 0] < scene["wall"]["x"] - 0.5
        m = m[ok]
        if not len(m):
            continue
        m = m[: n_target - len(xy)]
        xy.extend(m)
        group.extend([gid] * len(m))
        arr = np.array(xy)
        gid += 1
    if not xy:  # always at least one person: the first visible candidate
        xy, group = [pool[0]], [0]
    n = len(xy)
    child = rng.uniform(size=n) < cfg.child_fraction
    height = np.where(child, rng.uniform(1.1, 1.45, n), np.clip(rng.normal(1.70, 0.075, n), 1.5, 1.95))
    torso = _hsv(rng.uniform(0, 1, n), rng.uniform(0.15, 0.85, n), rng.uniform(0.2, 0.95, n))
    legs_choices = np.array(
        [
            [0.12, 0.16, 0.32],
            [0.08, 0.08, 0.09],
            [0.35, 0.35, 0.37],
            [0.55, 0.48, 0.35],
            [0.20, 0.22, 0.40],
            [0.45, 0.20, 0.18],
        ]
    )
    legs = legs_choices[rng.integers(len(legs_choices), size=n)] * rng.uniform(0.8, 1.2, (n, 1))
    skin = np.array([0.93, 0.75, 0.62]) * rng.uniform(0.45, 1.0, (n, 1))
    hair = np.array([0.16, 0.11, 0.07]) * rng.uniform(0.4, 2.2, (n, 1))
    shoes = np.array([0.12, 0.11, 0.10]) * rng.uniform(0.5, 3.0, (n, 1))
    colors = np.clip(np.stack([torso, legs, skin, hair, shoes], axis=1), 0, 1)
    walking = rng.uniform(size=n) < 0.6
    return People(
        xy=np.asarray(xy, dtype=np.float64),
        height=height,
        yaw=rng.uniform(0, 2 * math.pi, n),
        stride=np.where(walking, rng.uniform(0.1, 0.38, n), rng.uniform(0.0, 0.08, n)) * height / 1.72,
        build=(height / 1.72) * np.where(child, 0.85, 1.0) * rng.uniform(0.9, 1.12, n),
        group=np.asarray(group),
        colors=colors,
    )


def _hsv(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    i = np.floor(h * 6).astype(int) % 6
    f = h * 6 - np.floor(h * 6)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack(
        [np.stack(c, -1) for c in [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]], 0
    )
    return table[i, np.arange(len(h))]


# --------------------------------------------------------------------------------------------------
# Bodies as ellipsoids and their exact images.
# --------------------------------------------------------------------------------------------------


def body_parts(people: People, lod: np.ndarray) -> dict[str, np.ndarray]:
    """Ellipsoids of every person: centre ``(M, 3)``, semi-axes ``(M, 3)`` along (facing, left, up), yaw,
    owner, kind and colour. ``lod[i]`` True draws person ``i`` coarsely (2 legs, torso, head)."""
    cen, ax, yaw, own, kind, col = [], [], [], [], [], []

    def add(i, c, a, k, colour, y=None):
        cen.append(c)
        ax.append(a)
        yaw.append(people.yaw[i] if y is None else y)
        own.append(i)
        kind.append(k)
        col.append(colour)

    for i in range(people.n):
        x, y = people.xy[i]
        Hp, w, st, r = people.height[i], people.build[i], people.stride[i], people.head_radius[i]
        f = np.array([math.cos(people.yaw[i]), math.sin(people.yaw[i]), 0.0])
        lft = np.array([-f[1], f[0], 0.0])
        p = np.array([x, y, 0.0])
        hip = 0.48 * Hp
        torso_c, legs_c, skin_c, hair_c, shoe_c = people.colors[i]
        for sgn in (1.0, -1.0):
            foot = p + sgn * (0.5 * st * f + 0.09 * w * lft)
            add(i, foot + np.array([0, 0, hip / 2]), (0.075 * w, 0.075 * w, hip / 2), _LEG, legs_c)
            if not lod[i]:
                add(i, foot + 0.04 * f + np.array([0, 0, 0.035]), (0.12 * w, 0.05 * w, 0.035), _SHOE, shoe_c)
        add(i, p + np.array([0, 0, 0.64 * Hp]), (0.12 * w, 0.2 * w, 0.2 * Hp), _TORSO, torso_c)
        head = p + np.array([0, 0, Hp - r])
        if lod[i]:
            add(i, head, (r, r, r), _HEAD, hair_c)
            continue
        sleeve = torso_c if (i * 7919) % 3 else skin_c
        for sgn in (1.0, -1.0):
            add(
                i,
                p + sgn * 0.25 * w * lft + np.array([0, 0, 0.62 * Hp]),
                (0.05 * w, 0.05 * w, 0.19 * Hp),
                _ARM,
                sleeve,
            )
        add(i, head - 0.012 * f + np.array([0, 0, 0.015]), (1.02 * r, r, 0.92 * r), _HAIR, hair_c)
        add(i, head + 0.035 * f - np.array([0, 0, 0.015]), (0.8 * r, 0.85 * r, 0.85 * r), _FACE, skin_c)
    return {
        "centre": np.asarray(cen, dtype=np.float64).reshape(-1, 3),
        "axes": np.asarray(ax, dtype=np.float64).reshape(-1, 3),
        "yaw": np.asarray(yaw, dtype=np.float64),
        "owner": np.asarray(own, dtype=np.int64),
        "kind": np.asarray(kind, dtype=np.int64),
        "color": np.asarray(col, dtype=np.float64).reshape(-1, 3),
    }


def ellipsoid_conics(P: np.ndarray, centre: np.ndarray, axes: np.ndarray, yaw: np.ndarray):
    r"""Exact images of ellipsoids: ``(C, m, q_m, bbox, ok)``.

    The ellipsoid ``(X - c)^T A^{-1} (X - c) <= 1``, ``A = R diag(axes²) R^T`` (``R`` a rotation by ``yaw``
    about z), has the dual quadric :math:`Q^* = \begin{bmatrix} A - cc^\top & -c \\ -c^\top & -1
    \end{bmatrix}`; its image is the conic with dual :math:`C^* = P Q^* P^\top` (Hartley & Zisserman,
    §8.3). Returns the conic ``C = (C^*)^{-1}`` ``(M, 3, 3)``, the ellipse centre ``m`` ``(M, 2)``, the
    value ``q_m = [m 1] C [m 1]^T`` (so ``r² = 1 - q/q_m`` is 0 at the centre and 1 on the outline), the
    tangent bounding box ``(M, 4)`` = (u_min, u_max, v_min, v_max) and ``ok`` (M,) where the image is a
    proper ellipse (ellipsoid in front of the camera).
    """
    M = centre.shape[0]
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros((M, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    A = (R * axes[:, None, :] ** 2) @ R.transpose(0, 2, 1)
    Qs = np.empty((M, 4, 4))
    Qs[:, :3, :3] = A - centre[:, :, None] * centre[:, None, :]
    Qs[:, :3, 3] = -centre
    Qs[:, 3, :3] = -centre
    Qs[:, 3, 3] = -1.0
    Cs = P @ Qs @ P.T
    ok = np.ones(M, dtype=bool)
    du = Cs[:, 0, 2] ** 2 - Cs[:, 0, 0] * Cs[:, 2, 2]
    dv = Cs[:, 1, 2] ** 2 - Cs[:, 1, 1] * Cs[:, 2, 2]
    ok &= (du >= 0) & (dv >= 0) & (np.abs(Cs[:, 2, 2]) > 1e-12)
    den = np.where(ok, Cs[:, 2, 2], 1.0)
    su, sv = np.sqrt(np.maximum(du, 0)), np.sqrt(np.maximum(dv, 0))
    u_a, u_b = (Cs[:, 0, 2] - su) / den, (Cs[:, 0, 2] + su) / den
    v_a, v_b = (Cs[:, 1, 2] - sv) / den, (Cs[:, 1, 2] + sv) / den
    bbox = np.stack(
        [np.minimum(u_a, u_b), np.maximum(u_a, u_b), np.minimum(v_a, v_b), np.maximum(v_a, v_b)], 1
    )
    # Depth of every point of the ellipsoid must be positive: depth = p3 . X, min over the ellipsoid is
    # p3.c - sqrt(p3_xyz^T A p3_xyz).
    p3 = P[2, :3]
    ok &= (centre @ p3 + P[2, 3]) - np.sqrt(np.einsum("i,mij,j->m", p3, A, p3)) > 1e-6
    C = np.linalg.inv(np.where(ok[:, None, None], Cs, np.eye(3)))
    A2 = C[:, :2, :2]
    ok &= np.linalg.det(A2) > 0  # a proper ellipse (definite quadratic part)
    m = -np.linalg.solve(np.where(ok[:, None, None], A2, np.eye(2)), C[:, :2, 2][..., None])[..., 0]
    q_m = C[:, 2, 2] + np.einsum("mi,mi->m", C[:, :2, 2], m)
    ok &= np.abs(q_m) > 0
    return C, m, np.where(ok, q_m, 1.0), bbox, ok


def _pixel_boxes(bbox: np.ndarray, H: int, W: int) -> np.ndarray:
    """``(M, 4)`` int: the pixel-centre ranges ``u0, u1, v0, v1`` (inclusive) of bounding boxes, clipped."""
    b = np.empty((bbox.shape[0], 4), dtype=np.int64)
    with np.errstate(invalid="ignore"):
        b[:, 0] = np.clip(np.ceil(bbox[:, 0]), 0, W)
        b[:, 1] = np.clip(np.floor(bbox[:, 1]), -1, W - 1)
        b[:, 2] = np.clip(np.ceil(bbox[:, 2]), 0, H)
        b[:, 3] = np.clip(np.floor(bbox[:, 3]), -1, H - 1)
    return b


def _raster_ellipse(C: np.ndarray, q_m: float, box):
    """Pixel centres inside one projected ellipse: ``(v0, u0, mask, r2)`` over its clipped box (or None).

    ``box`` is a row of :func:`_pixel_boxes`; ``r2 = 1 - q/q_m`` is 0 at the centre and 1 on the outline.
    """
    u0, u1, v0, v1 = box
    if u1 < u0 or v1 < v0:
        return None
    u = np.arange(u0, u1 + 1, dtype=np.float64)[None, :]
    v = np.arange(v0, v1 + 1, dtype=np.float64)[:, None]
    q = (C[0, 0] * u + 2 * C[0, 1] * v + 2 * C[0, 2]) * u + (C[1, 1] * v + 2 * C[1, 2]) * v + C[2, 2]
    r2 = 1.0 - q / q_m
    mask = r2 < 1.0
    return v0, u0, mask, r2


# --------------------------------------------------------------------------------------------------
# Background: ground texture (per-pixel world coordinates), buildings, sky.
# --------------------------------------------------------------------------------------------------


def _value_noise(grid: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Bilinear value noise of a periodic grid at continuous coordinates ``a, b`` (cells)."""
    n0, n1 = grid.shape
    ia, ib = np.floor(a), np.floor(b)
    fa, fb = (a - ia).astype(np.float32), (b - ib).astype(np.float32)
    ia = ia.astype(np.int64) % n0
    ib = ib.astype(np.int64) % n1
    ja, jb = (ia + 1) % n0, (ib + 1) % n1
    fa, fb = fa * fa * (3 - 2 * fa), fb * fb * (3 - 2 * fb)
    top = grid[ia, ib] * (1 - fb) + grid[ia, jb] * fb
    bot = grid[ja, ib] * (1 - fb) + grid[ja, jb] * fb
    return top * (1 - fa) + bot * fa


def _hash2(i: np.ndarray, j: np.ndarray) -> np.ndarray:
    return np.modf(np.abs(np.sin(i * 12.9898 + j * 78.233) * 43758.5453))[0].astype(np.float32)


def _line_coverage(coord: np.ndarray, period: float, width: float, fp: np.ndarray) -> np.ndarray:
    """Anti-aliased periodic lines: coverage in [0, 1] of lines of ``width`` every ``period`` (metres),
    faded out where the pixel footprint ``fp`` approaches the period (no moiré)."""
    d = np.abs(coord / period - np.round(coord / period)) * period
    cov = np.clip((0.5 * width + 0.5 * fp - d) / np.maximum(fp, 1e-6), 0.0, 1.0)
    mean = min(1.0, width / period)
    fade = np.clip(1.0 - fp / (0.5 * period), 0.0, 1.0)
    return cov * fade + mean * (1 - fade)


def render_background(cam: g.GroundCamera, P: np.ndarray, scene: dict, cfg: SynthConfig) -> dict:
    """Ground, buildings and sky for one camera: ``image (3, H, W)`` float32 in [0, 1] and the ground rows.

    A zero-roll camera sees the lines ``x = const`` of the ground as image rows, and along a row ``y`` is
    affine in ``u``; so :func:`sdca_geom.image_to_world` of the two ends of every row gives the exact world
    coordinates of every ground pixel (an affine interpolation along the row), at the cost of ``2 H``
    points instead of ``H W``.
    """
    H, W = cfg.image_size
    f32 = np.float32
    v_idx = torch.arange(H, dtype=torch.float64)
    ends = torch.stack(
        [
            torch.stack([torch.zeros(H, dtype=torch.float64), v_idx], -1),
            torch.stack([torch.full((H,), W - 1.0, dtype=torch.float64), v_idx], -1),
        ],
        1,
    ).reshape(1, 2 * H, 2)
    xy_ends, front_ends = cam.image_to_world(ends)
    xy_ends = xy_ends[0].numpy().reshape(H, 2, 2)
    front = front_ends[0].numpy().reshape(H, 2).all(axis=1)
    x_row = xy_ends[:, 0, 0]
    wall = scene["wall"]
    g_row = front & (x_row > 0)
    if wall is not None:
        g_row &= x_row <= wall["x"]
    # Pixel rays with unit depth (d = M^-1 (u, v, 1)): affine in u and v.
    Minv = np.linalg.inv(P[:, :3])
    u_col = np.arange(W, dtype=np.float64)
    h = float(cam.height[0])
    fv = float(cam.fv[0])
    # Planar (3, H, W): every colour operation is a contiguous 2-D one (an (H, W, 3) layout with
    # broadcast colours is ~4x slower).
    img = np.empty((3, H, W), dtype=f32)
    sky_top, sky_bot = (c.astype(f32) for c in scene["sky"])
    haze = scene["haze"]

    rows = np.flatnonzero(g_row)
    if rows.size:
        gp = scene["ground"]
        x = np.broadcast_to(x_row[rows, None], (rows.size, W)).astype(f32)
        y0, y1 = xy_ends[rows, 0, 1], xy_ends[rows, 1, 1]
        y = (y0[:, None] + (y1 - y0)[:, None] * (u_col / (W - 1))[None, :]).astype(f32)
        # Footprint (metres per pixel along the ground) at the row's centre column, depth per row.
        vr = rows.astype(np.float64)
        d_c = Minv @ np.stack([np.full(rows.size, W / 2.0), vr, np.ones(rows.size)])
        depth = h / np.maximum(-d_c[2], 1e-9)
        dn2 = (d_c**2).sum(0)
        fp = (depth * dn2 / (fv * np.maximum(-d_c[2], 1e-9))).astype(f32)[:, None]
        ca, sa = math.cos(gp["angle"]), math.sin(gp["angle"])
        a = x * f32(ca) + y * f32(sa)
        b = y * f32(ca) - x * f32(sa)
        ta, tb = gp["tile"]
        tile_shade = (_hash2(np.floor(a / f32(ta)), np.floor(b / f32(tb))) - f32(0.5)) * f32(
            2 * gp["tile_var"]
        )
        tile_shade *= np.clip(1.0 - fp / f32(0.5 * min(ta, tb)), 0.0, 1.0)
        grout = np.maximum(_line_coverage(a, ta, gp["grout"], fp), _line_coverage(b, tb, gp["grout"], fp))
        cb, sb = math.cos(gp["band_angle"]), math.sin(gp["band_angle"])
        band = _line_coverage(x * f32(cb) + y * f32(sb), gp["band_period"], gp["band_width"], fp)
        c2 = gp["noise_cell"][1]
        # Smooth (metres-wide cells): evaluated on every other pixel and repeated.
        coarse = _value_noise(gp["noise"], x[::2, ::2] / f32(c2), y[::2, ::2] / f32(c2))
        noise = f32(gp["noise_amp"][1]) * np.repeat(np.repeat(coarse, 2, 0), 2, 1)[: rows.size, :W]
        shade = (1.0 + tile_shade + noise) * (1.0 - f32(1.0 - gp["grout_dark"]) * grout)
        base, alt = gp["base"].astype(f32), gp["band_color"].astype(f32)
        fog = (1.0 - np.exp(-depth / haze)).astype(f32)[:, None]
        shade *= 1 - fog
        band_shade = band * shade
        for c in range(3):
            img[c, rows] = base[c] * shade + (alt[c] - base[c]) * band_shade + sky_bot[c] * fog

    rows = np.flatnonzero(~g_row)
    if rows.size:
        vv = rows.astype(np.float64)[:, None]
        d = [Minv[k, 0] * u_col[None, :] + Minv[k, 1] * vv + Minv[k, 2] for k in range(3)]
        dn = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        tsky = np.clip(d[2] / dn * 3.0, 0.0, 1.0).astype(f32)
        out = np.stack([sky_bot[c] + tsky * (sky_top[c] - sky_bot[c]) for c in range(3)])
        if wall is not None:
            dx = d[0]
            t_w = np.where(dx > 1e-9, wall["x"] / np.maximum(dx, 1e-9), np.inf)
            zw = h + t_w * d[2]
            yw = t_w * d[1]
            blk = (
                np.floor((np.where(np.isfinite(yw), yw, 0) + wall["offset"]) / wall["block"]).astype(np.int64)
                % 64
            )
            on_wall = (dx > 1e-9) & (zw >= 0) & (zw <= wall["heights"][blk])
            fpw = np.where(on_wall, t_w * dn / fv, 1.0).astype(f32)
            win_y = _line_coverage(yw.astype(f32), wall["win"], 0.55 * wall["win"], fpw)
            win_z = _line_coverage(
                (zw - wall["floor"] / 2).astype(f32), wall["floor"], 0.45 * wall["floor"], fpw
            )
            windows = (win_y * win_z * (zw > 3.5)).astype(f32)
            fog = (1.0 - np.exp(-np.where(on_wall, t_w, 0.0) / haze)).astype(f32)
            gain = (1 - 0.55 * windows) * (1 - 0.25 * (zw < 3.2)).astype(f32) * (1 - fog)
            wc = wall["colors"].astype(f32)
            for c in range(3):
                wall_c = wc[blk, c] * gain + f32(0.15) * windows * (1 - fog) + sky_bot[c] * fog
                out[c] = np.where(on_wall, wall_c, out[c])
        img[:, rows] = out
    img *= f32(scene["light"])
    return {"image": img, "ground_rows": g_row}


# --------------------------------------------------------------------------------------------------
# One image.
# --------------------------------------------------------------------------------------------------


@dataclass
class SynthImage:
    """One generated image with its exact ground truth (before the maps are rendered)."""

    image: np.ndarray  # (3, H, W) uint8
    height: float
    pitch: float
    fu: float
    fv: float
    people: People
    head_uv: np.ndarray  # (n, 2)
    feet_uv: np.ndarray  # (n, 2)
    bev_uv: np.ndarray  # (n, 2)
    feet_visible: np.ndarray  # (n,) bool
    feet_visible_fraction: np.ndarray  # (n,) float


_OCCLUDER = -2  # owner value of scene objects (bushes, posts) in the owner buffer


def _draw_people(img, P, people: People, scene: dict, cfg: SynthConfig):
    """Painter's algorithm over all body parts and scene objects; returns the owner buffer (person index,
    -1 background, -2 scene object) and the pixel sets of shoes (group 0) and heads (group 1)."""
    H, W = cfg.image_size
    n = people.n
    owner = np.full((H, W), -1, dtype=np.int32)
    # Level of detail from the projected body height.
    feet, _ = _project(P, np.column_stack([people.xy, np.zeros(n)]))
    tops, _ = _project(P, np.column_stack([people.xy, people.height]))
    lod = np.abs(feet[:, 1] - tops[:, 1]) < 14.0
    parts = body_parts(people, lod)
    occ = scene["objects"]
    # Shadows first (multiplicative on the background), then bodies and objects far to near.
    az, el = scene["sun"]
    L = people.height / math.tan(el)
    sdir = np.array([math.cos(az), math.sin(az)])
    sc = np.column_stack([people.xy + 0.5 * L[:, None] * sdir, np.full(n, 0.002)])
    sax = np.column_stack([0.5 * L + 0.15, 0.24 * people.build, np.full(n, 0.002)])
    Cs, _, qs, bbs, oks = ellipsoid_conics(P, sc, sax, np.full(n, az))
    boxes = _pixel_boxes(bbs, H, W)
    shadow = np.ones((H, W), dtype=np.float32)
    dark = 1.0 - scene["shadow"]
    for k in np.flatnonzero(oks):
        r = _raster_ellipse(Cs[k], qs[k], boxes[k])
        if r is None:
            continue
        v0, u0, mask, r2 = r
        sl = shadow[v0 : v0 + mask.shape[0], u0 : u0 + mask.shape[1]]
        f = np.where(mask, dark + (1 - dark) * np.clip(r2, 0, 1) ** 2, 1.0).astype(np.float32)
        np.minimum(sl, f, out=sl)
    img *= shadow[None]

    centre = np.concatenate([parts["centre"], occ["centre"]])
    axes = np.concatenate([parts["axes"], occ["axes"]])
    yaw = np.concatenate([parts["yaw"], np.zeros(len(occ["centre"]))])
    C, _, q_m, bbox, ok = ellipsoid_conics(P, centre, axes, yaw)
    boxes = _pixel_boxes(bbox, H, W)
    ok &= (boxes[:, 1] >= boxes[:, 0]) & (boxes[:, 3] >= boxes[:, 2])
    n_parts = len(parts["owner"])
    # Sort key: the depth of the person's (or object's) ground point, then of the part itself.
    ground = np.concatenate([people.xy[parts["owner"]], occ["centre"][:, :2]])
    depth_key = ground[:, 0] * P[2, 0] + ground[:, 1] * P[2, 1] + P[2, 3]
    depth_part = centre @ P[2, :3] + P[2, 3]
    order = [int(k) for k in np.lexsort((-depth_part, -depth_key)) if ok[k]]
    colors = (np.concatenate([parts["color"], occ["color"]]) * scene["light"]).astype(np.float32)
    owners = np.concatenate([parts["owner"], np.full(len(occ["centre"]), _OCCLUDER)]).tolist()
    kinds = np.concatenate([parts["kind"], np.full(len(occ["centre"]), -1)]).tolist()
    tracked: dict[tuple[int, int], list[np.ndarray]] = {}
    for k in order:
        v0, u0, mask, r2 = _raster_ellipse(C[k], q_m[k], boxes[k])
        hh, ww = mask.shape
        shade = np.sqrt(np.clip(1.0 - r2[mask], 0.0, 1.0)).astype(np.float32) * np.float32(0.5) + np.float32(
            0.5
        )
        img[:, v0 : v0 + hh, u0 : u0 + ww][:, mask] = colors[k][:, None] * shade[None, :]
        i = owners[k]
        owner[v0 : v0 + hh, u0 : u0 + ww][mask] = i
        kind = kinds[k]
        if k < n_parts and kind in (_SHOE, _HAIR, _FACE, _HEAD):
            vs, us = np.nonzero(mask)
            tracked.setdefault((i, 0 if kind == _SHOE else 1), []).append((vs + v0) * W + (us + u0))
    return owner, tracked


def _visible_fraction(owner, tracked, n: int, grp: int, points: np.ndarray, W: int, H: int) -> np.ndarray:
    """Share of each person's tracked pixels (shoes: grp 0, head: grp 1) still owned by them.

    Where a part covered no pixel centre (tiny far people) the pixel under the annotation point decides:
    it counts as occluded only if another (nearer, drawn later) person or a scene object owns it.
    """
    flat = owner.ravel()
    out = np.empty(n)
    for i in range(n):
        idx = tracked.get((i, grp))
        allidx = np.unique(np.concatenate(idx)) if idx else np.zeros(0, dtype=np.int64)
        if allidx.size:
            out[i] = float(np.mean(flat[allidx] == i))
        else:
            u = int(np.clip(np.floor(points[i, 0] + 0.5), 0, W - 1))
            v = int(np.clip(np.floor(points[i, 1] + 0.5), 0, H - 1))
            o = flat[v * W + u]
            out[i] = 0.0 if (o != -1 and o != i) else 1.0
    return out


def render_image(
    cfg: SynthConfig,
    scene: dict,
    image_index: int,
    pose: tuple[float, float] | None = None,
    people: People | None = None,
) -> SynthImage:
    """Generate image ``image_index`` of ``scene``: pose, people, picture and exact annotations.

    ``pose`` = ``(height m, pitch rad)`` and ``people`` override the drawn ones (tests, custom layouts).
    """
    rng = np.random.default_rng([cfg.seed, scene["index"], image_index])
    H, W = cfg.image_size
    h, th = sample_pose(cfg, scene, rng) if pose is None else (float(pose[0]), float(pose[1]))
    cam = make_camera(h, th, cfg.image_size, cfg.fov_deg)
    P = projection_matrix(cam)[0]
    if people is None:
        people = sample_people(cfg, scene, cam, rng)
    bg = render_background(cam, P, scene, cfg)
    # Sensor noise: a window of the scene's noise buffer at a random offset (cheaper than fresh draws).
    oy, ox = rng.integers(0, 17, 2)
    noise = scene["sensor"][:, oy : oy + H, ox : ox + W] * np.float32(rng.uniform(0.006, 0.016))

    for _attempt in range(2):
        img = bg["image"].copy()
        owner, tracked = _draw_people(img, P, people, scene, cfg)
        n = people.n
        xy = torch.from_numpy(people.xy[None])
        feet, _ = cam.world_to_image(xy)
        head, _ = cam.world_to_image(xy, plane_height=torch.from_numpy(people.head_height[None]))
        feet_uv, head_uv = feet[0].numpy(), head[0].numpy()
        head_vis = _visible_fraction(owner, tracked, n, 1, head_uv, W, H)
        # A person whose head is (almost) hidden would not be annotated on a real image: drop and redraw.
        keep = head_vis >= 0.25
        if keep.all() or keep.sum() == 0 or _attempt == 1:
            break
        people = people.subset(keep)
    feet_frac = _visible_fraction(owner, tracked, people.n, 0, feet_uv, W, H)
    feet_frac[feet_uv[:, 1] >= H - 0.5] = 0.0  # feet outside the image cannot be seen
    bev = cam.world_to_bev(torch.from_numpy(people.xy[None]), cfg.bev)[0].numpy()
    img = np.clip(img + noise, 0.0, 1.0)
    image = (img * 255.0 + 0.5).astype(np.uint8)
    return SynthImage(
        image=np.ascontiguousarray(image),
        height=h,
        pitch=th,
        fu=float(cam.fu[0]),
        fv=float(cam.fv[0]),
        people=people,
        head_uv=head_uv,
        feet_uv=feet_uv,
        bev_uv=bev,
        feet_visible=feet_frac >= cfg.visible_threshold,
        feet_visible_fraction=feet_frac,
    )


# --------------------------------------------------------------------------------------------------
# A scene file.
# --------------------------------------------------------------------------------------------------


def _pad(rows: list[np.ndarray], K: int, width: int, homogeneous: bool) -> np.ndarray:
    """``(N, width+hom, K)`` from per-image ``(n_i, width)`` arrays, zero-padded; homogeneous rows get 1."""
    out = np.zeros((len(rows), width + int(homogeneous), K), dtype=np.float32)
    for i, r in enumerate(rows):
        n = len(r)
        out[i, :width, :n] = np.asarray(r, dtype=np.float32).reshape(n, width).T
        if homogeneous:
            out[i, width, :n] = 1.0
    return out


def scene_arrays(images: list[SynthImage], cfg: SynthConfig) -> dict[str, np.ndarray]:
    """Assemble one scene's images into the CityUHK-X-BEV arrays (maps rendered with sdca_geom)."""
    N = len(images)
    K = max(1, max(im.people.n for im in images))
    H, W = cfg.image_size
    counts = np.array([im.people.n for im in images], dtype=np.int64)
    head = _pad([im.head_uv for im in images], K, 2, True)
    feet = _pad([im.feet_uv for im in images], K, 2, True)
    world = _pad([im.people.xy for im in images], K, 2, True)
    bev = _pad([im.bev_uv for im in images], K, 2, True)
    cam = g.GroundCamera.from_fov(
        torch.tensor([im.height for im in images], dtype=torch.float64),
        torch.tensor([im.pitch for im in images], dtype=torch.float64),
        cfg.image_size,
        cfg.fov_deg,
    )
    valid = torch.from_numpy(counts)

    def render(pts: np.ndarray, size) -> np.ndarray:
        t = torch.from_numpy(np.ascontiguousarray(pts[:, :2].transpose(0, 2, 1))).double()
        return g.render_heatmap(t, size, sigma=cfg.sigma, valid=valid).float().numpy()

    vis = np.zeros((N, K), dtype=np.uint8)
    hh = np.zeros((N, K), dtype=np.float32)
    for i, im in enumerate(images):
        vis[i, : im.people.n] = im.feet_visible
        hh[i, : im.people.n] = im.people.head_height
    centre = np.zeros((N, 3), dtype=np.float32)
    centre[:, :2] = cam.bev_center().numpy()
    centre[:, 2] = 1.0
    return {
        "image": np.stack([im.image for im in images]),
        "head_map": render(head, (H, W)),
        "feet_map": render(feet, (H, W)),
        "bev_map": render_bev_map(
            torch.from_numpy(np.ascontiguousarray(feet[:, :2].transpose(0, 2, 1))).double(),
            cam,
            cfg.bev,
            sigma=cfg.sigma,
            valid=valid,
        )
        .float()
        .numpy(),
        "head_annotation": head,
        "feet_annotation": feet,
        "num_annotations": counts,
        "world_coord": world,
        "bev_coord": bev,
        "bev_center": centre,
        "bev_scale": cam.bev_scale(cfg.bev[0]).float().numpy(),
        "camera_height": cam.height.float().numpy(),
        "camera_angle": cam.pitch.float().numpy(),
        "camera_fu": cam.fu.float().numpy(),
        "camera_fv": cam.fv.float().numpy(),
        "roi_mask": roi_mask(cam, cfg.image_size, cfg.bev),
        "feet_visible": vis,
        "head_height": hh,
    }


def generate_scene(cfg: SynthConfig, index: int) -> dict[str, np.ndarray]:
    """All arrays of scene ``index`` (``images_per_scene`` images)."""
    scene = sample_scene(cfg, index)
    images = [render_image(cfg, scene, j) for j in range(cfg.images_per_scene)]
    return scene_arrays(images, cfg)


def scene_stats(arrays: dict[str, np.ndarray], d0: float = 1.5) -> dict[str, float]:
    """People, visible-feet share and the share of people closer than ``d0`` to someone."""
    counts = arrays["num_annotations"]
    people = int(counts.sum())
    vis = int(sum(arrays["feet_visible"][i, :n].sum() for i, n in enumerate(counts)))
    viol = 0
    for i, n in enumerate(counts):
        w = arrays["world_coord"][i, :2, :n].T.astype(np.float64)
        if n > 1:
            d = np.linalg.norm(w[:, None] - w[None], axis=-1)
            np.fill_diagonal(d, np.inf)
            viol += int((d.min(1) < d0).sum())
    return {"images": len(counts), "people": people, "visible": vis, "violating": viol}


def _write_one(args) -> dict:
    cfg, index, out_dir = args
    torch.set_num_threads(1)
    t0, c0 = time.perf_counter(), time.process_time()
    arrays = generate_scene(cfg, index)
    t1 = time.perf_counter()
    path = Path(out_dir) / f"scene_{index:03d}.h5"
    write_scene(
        path,
        arrays,
        attrs={
            "format": "CityUHK-X-BEV",
            "generator": "sdca synthetic",
            "seed": cfg.seed,
            "scene": index,
            "config": json.dumps(_cfg_json(cfg)),
        },
        compression=cfg.compression,
    )
    stats = scene_stats(arrays)
    stats.update(
        scene=index, generate_s=t1 - t0, write_s=time.perf_counter() - t1, cpu_s=time.process_time() - c0
    )
    return stats


def _cfg_json(cfg: SynthConfig) -> dict:
    d = asdict(cfg)
    d.pop("extra", None)
    return d


def generate_dataset(
    out_dir: str | os.PathLike, cfg: SynthConfig, workers: int | None = None, progress: bool = True
) -> dict:
    """Write ``scene_NNN.h5`` for every scene, ``splits.json`` and ``synth_summary.json`` to ``out_dir``.

    Args:
        out_dir: destination folder (created).
        cfg: the generator configuration.
        workers: processes (default: ``min(2, cpu_count, num_scenes)``); 1 runs in this process.
        progress: show a tqdm bar.

    Returns:
        the summary (counts, visible share, violation share, timings).
    """
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if workers is None:
        workers = min(2, os.cpu_count() or 1, cfg.num_scenes)
    jobs = [(cfg, i, str(out)) for i in range(cfg.num_scenes)]
    t0 = time.perf_counter()
    if workers <= 1:
        results = [_write_one(j) for j in tqdm(jobs, desc="scenes", disable=not progress)]
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(workers) as pool:
            results = list(
                tqdm(pool.imap(_write_one, jobs), total=len(jobs), desc="scenes", disable=not progress)
            )
    wall = time.perf_counter() - t0
    counts = {f"scene_{r['scene']:03d}": cfg.images_per_scene for r in results}
    write_splits(out / "splits.json", make_splits(counts, seed=cfg.seed))
    people = sum(r["people"] for r in results)
    images = sum(r["images"] for r in results)
    summary = {
        "config": _cfg_json(cfg),
        "scenes": cfg.num_scenes,
        "images": images,
        "people": people,
        "people_per_image": people / max(images, 1),
        "feet_visible_share": sum(r["visible"] for r in results) / max(people, 1),
        "violating_share": sum(r["violating"] for r in results) / max(people, 1),
        "workers": workers,
        "wall_s": wall,
        "generate_s_per_image_in_worker": sum(r["generate_s"] for r in results) / max(images, 1),
        "write_s_per_image_in_worker": sum(r["write_s"] for r in results) / max(images, 1),
        # CPU time is insensitive to other processes on the machine: images x this / cores is the wall
        # time on an otherwise idle machine (plus process start-up).
        "cpu_s_per_image_in_worker": sum(r["cpu_s"] for r in results) / max(images, 1),
    }
    tmp = out / ".synth_summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2))
    os.replace(tmp, out / "synth_summary.json")
    return summary


def with_overrides(cfg: SynthConfig, **kw) -> SynthConfig:
    """``dataclasses.replace`` that ignores ``None`` values (CLI options left out)."""
    return replace(cfg, **{k: v for k, v in kw.items() if v is not None})


# --------------------------------------------------------------------------------------------------
# Preview picture.
# --------------------------------------------------------------------------------------------------


def preview(out_png: str | os.PathLike, root: str | os.PathLike, max_scenes: int = 4) -> Path:
    """A PNG grid of the first image of up to ``max_scenes`` scene files in ``root``.

    Per row: the image with head (green) and feet (red; hollow when occluded) marks and the image-view
    outline of the BEV region (yellow, :func:`sdca_geom.bev_roi_mask`); the BEV map with the ROI outline
    (cyan); the feet map. Works for synthetic and real files.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sdca_models.data.h5io import open_scene, validate_scene

    files = sorted(Path(root).glob("scene_*.h5"))[:max_scenes]
    if not files:
        raise FileNotFoundError(f"{root}: no scene_*.h5 files to preview")
    fig, axes = plt.subplots(len(files), 3, figsize=(13.5, 3.4 * len(files)), squeeze=False)
    for r, path in enumerate(files):
        with open_scene(path) as f:
            info = validate_scene(f, path)
            n = int(f["num_annotations"][0])
            img = f["image"][0].transpose(1, 2, 0)
            head, feet = f["head_annotation"][0, :2, :n], f["feet_annotation"][0, :2, :n]
            vis = f["feet_visible"][0, :n].astype(bool) if "feet_visible" in f else np.ones(n, bool)
            bev_map, feet_map = f["bev_map"][0, 0], f["feet_map"][0, 0]
            roi = np.asarray(f["roi_mask"][0]).reshape(info.bev_size)
            h, th = float(f["camera_height"][0]), float(f["camera_angle"][0])
            fu, fv = float(f["camera_fu"][0]), float(f["camera_fv"][0])
            world = f["world_coord"][0, :2, :n].T
        H, W = info.image_size
        _, outline = g.bev_roi_mask(h, th, fu, fv, W / 2.0, H / 2.0, info.image_size, info.bev_size)
        ax = axes[r, 0]
        ax.imshow(img)
        ol = outline[0].numpy()
        if len(ol):
            ol = np.vstack([ol, ol[:1]])
            ax.plot(ol[:, 0], ol[:, 1], "-", color="yellow", lw=1.2)
        ax.scatter(head[0], head[1], s=9, c="lime", marker="o", lw=0)
        ax.scatter(feet[0, vis], feet[1, vis], s=9, c="red", marker="o", lw=0)
        ax.scatter(feet[0, ~vis], feet[1, ~vis], s=14, facecolors="none", edgecolors="red", lw=0.8)
        ax.set_xlim(-0.5, W - 0.5)
        ax.set_ylim(H - 0.5, -0.5)
        viol = 0
        if n > 1:
            d = np.linalg.norm(world[:, None] - world[None], axis=-1)
            np.fill_diagonal(d, np.inf)
            viol = int((d.min(1) < 1.5).sum())
        ax.set_title(
            f"{path.stem}: h={h:.1f} m, pitch={math.degrees(th):.1f}°, {n} people, "
            f"{int((~vis).sum())} occluded feet",
            fontsize=8,
        )
        ax = axes[r, 1]
        ax.imshow(bev_map, cmap="magma")
        ax.contour(roi, levels=[0.5], colors="cyan", linewidths=0.8)
        ax.set_title(f"BEV map (sum {bev_map.sum():.1f}), ROI; {viol} people < 1.5 m", fontsize=8)
        ax = axes[r, 2]
        ax.imshow(feet_map, cmap="magma")
        ax.set_title(f"feet map (sum {feet_map.sum():.1f})", fontsize=8)
        for a in axes[r]:
            a.set_xticks([])
            a.set_yticks([])
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, out)
    return out
