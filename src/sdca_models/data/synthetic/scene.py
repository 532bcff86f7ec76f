"""A scene: the place (ground, buildings, objects, light) and the base camera pose its images share.

:func:`sample_scene` draws scene ``index`` from ``numpy.random.default_rng([seed, index])``; everything it
draws is world-anchored, so every image of the scene shows the same place from slightly different poses.
The containers are plain frozen dataclasses (``eq=False``: they hold numpy arrays, which have no single
truth value to compare).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sdca_models.data.synthetic.camera import make_camera
from sdca_models.data.synthetic.config import SynthConfig
from sdca_models.data.synthetic.poses import draw_base_pose

__all__ = ["Ground", "Scene", "SceneObjects", "Wall", "sample_scene"]


@dataclass(frozen=True, eq=False)
class Ground:
    """The ground's look in world coordinates: rotated tiles with grout, paving bands, smooth noise.

    Attributes:
        base: ``(3,)`` RGB of the tiles.
        alt: ``(3,)`` an alternative tile colour; drawn but not used by the renderer (kept so that the random
            stream, and with it every generated file, stays the same).
        tile: tile size along the two axes of the tile grid, metres.
        angle: rotation of the tile grid about the vertical, radians.
        grout: grout line width, metres; ``grout_dark`` the brightness factor on grout lines.
        tile_var: amplitude of the per-tile shade.
        band_period, band_width, band_color, band_angle: paving bands (metres, metres, ``(3,)`` RGB, radians).
        noise: ``(64, 64)`` float32 periodic value-noise grid; ``noise_cell`` metres per cell,
            ``noise_amp`` its amplitude.
    """

    base: np.ndarray
    alt: np.ndarray
    tile: tuple[float, float]
    angle: float
    grout: float
    grout_dark: float
    tile_var: float
    band_period: float
    band_width: float
    band_color: np.ndarray
    band_angle: float
    noise: np.ndarray
    noise_cell: float
    noise_amp: float


@dataclass(frozen=True, eq=False)
class Wall:
    """A row of buildings across the far end of the place, the plane ``x = x``.

    Attributes:
        x: distance of the facade plane from the camera's foot, metres.
        offset, block: the facade is cut into blocks of ``block`` metres along ``y`` (shifted by ``offset``).
        heights: ``(64,)`` building heights per block (cyclic), metres; ``colors`` ``(64, 3)`` RGB.
        floor: storey height, metres; ``win`` window spacing along ``y``, metres.
    """

    x: float
    offset: float
    block: float
    heights: np.ndarray
    colors: np.ndarray
    floor: float
    win: float


@dataclass(frozen=True, eq=False)
class SceneObjects:
    """Bushes, bollards and lamp posts (ellipsoids standing on the ground): they occlude people too.

    Attributes:
        centre, axes: ``(m, 3)`` ellipsoid centres and semi-axes, metres (axis-aligned).
        color: ``(m, 3)`` RGB in [0, 1].
        radius: ``(m,)`` footprint radius, metres (people keep 0.35 m clear of it).
    """

    centre: np.ndarray
    axes: np.ndarray
    color: np.ndarray
    radius: np.ndarray

    def __len__(self) -> int:
        return int(self.radius.shape[0])

    @staticmethod
    def none() -> SceneObjects:
        """No objects."""
        return SceneObjects(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))

    def clear_of(self, xy: np.ndarray) -> np.ndarray:
        """``(n,)`` bool: ground points ``xy (n, 2)`` more than 0.35 m outside every object's footprint."""
        if not len(self.radius):
            return np.ones(len(xy), dtype=bool)
        d = np.linalg.norm(xy[:, None, :] - self.centre[None, :, :2], axis=-1)
        return (d > self.radius[None, :] + 0.35).all(axis=1)


@dataclass(frozen=True, eq=False)
class Scene:
    """One scene of the generator (drawn by :func:`sample_scene`).

    Attributes:
        index: the scene's number (its random stream and file name).
        height, pitch: base camera pose, metres and radians (positive downwards).
        crowd: mean number of people per image (each image draws around it).
        ground, wall, objects: the place; ``wall`` is None for an open place.
        sky: ``(top, bottom)`` RGB of the sky gradient.
        haze: aerial-haze distance, metres.
        sun: ``(azimuth, elevation)`` radians; ``shadow`` the darkening of ground shadows; ``light`` an
            overall brightness factor.
        sensor: ``(3, H + 16, W + 16)`` float32 standard-normal sensor noise; each image takes a window.
    """

    index: int
    height: float
    pitch: float
    crowd: float
    ground: Ground
    wall: Wall | None
    sky: tuple[np.ndarray, np.ndarray]
    haze: float
    sun: tuple[float, float]
    shadow: float
    light: float
    sensor: np.ndarray
    objects: SceneObjects


def sample_scene(cfg: SynthConfig, index: int) -> Scene:
    """Draw scene ``index``: base pose, crowd density and the look of the place (world-anchored)."""
    rng = np.random.default_rng([cfg.seed, index])
    # The order of the draws below is the random stream: changing it changes every generated file.
    h, th = draw_base_pose(cfg, rng)
    lo, hi = cfg.people_range
    palettes = np.array(
        [[0.55, 0.54, 0.52], [0.62, 0.57, 0.49], [0.52, 0.36, 0.30], [0.45, 0.47, 0.50], [0.66, 0.64, 0.58]]
    )
    base = palettes[rng.integers(len(palettes))] * rng.uniform(0.8, 1.15) + rng.normal(0, 0.03, 3)
    tile = float(rng.uniform(0.3, 1.2))
    # Mean crowd size of the scene (log-uniform), per image around it.
    crowd = float(math.exp(rng.uniform(math.log(max(lo, 8)), math.log(max(hi * 0.85, max(lo, 8) + 1)))))
    ground = Ground(
        base=np.clip(base, 0.05, 0.95),
        alt=np.clip(base * rng.uniform(0.75, 1.2, 3), 0.05, 0.95),
        tile=(tile, tile * float(rng.choice([1.0, 1.0, 2.0]))),
        angle=float(rng.uniform(0, math.pi / 2)),
        grout=float(rng.uniform(0.015, 0.04)),
        grout_dark=float(rng.uniform(0.55, 0.85)),
        tile_var=float(rng.uniform(0.03, 0.12)),
        band_period=float(rng.uniform(4.0, 14.0)),
        band_width=float(rng.uniform(0.25, 1.0)),
        band_color=np.clip(base * rng.uniform(0.65, 1.35) + rng.normal(0, 0.05, 3), 0.05, 0.98),
        band_angle=float(rng.uniform(0, math.pi)),
        noise=rng.standard_normal((64, 64)).astype(np.float32),
        noise_cell=float(rng.uniform(3.0, 8.0)),
        noise_amp=float(rng.uniform(0.04, 0.12)),
    )
    sky = (np.array([0.55, 0.68, 0.85]) * rng.uniform(0.8, 1.1), np.array([0.85, 0.88, 0.92]))
    haze = float(rng.uniform(150.0, 600.0))
    sun = (float(rng.uniform(0, 2 * math.pi)), math.radians(float(rng.uniform(35.0, 70.0))))
    shadow = float(rng.uniform(0.35, 0.6))
    light = float(rng.uniform(0.8, 1.15))
    sensor = rng.standard_normal((3, cfg.image_size[0] + 16, cfg.image_size[1] + 16), dtype=np.float32)
    # A row of buildings across the far end of the place (when it would be in view).
    cam = make_camera(h, th, cfg.image_size, cfg.fov_deg)
    H_B = cfg.bev[0]
    x_far = float(cam.bev_center()[0, 0]) + float(cam.bev_scale(H_B)[0]) * H_B / 2
    wall = None
    if rng.uniform() < 0.75:
        wall = Wall(
            x=x_far + float(rng.uniform(3.0, 40.0)),
            offset=float(rng.uniform(0, 30)),
            block=float(rng.uniform(8.0, 25.0)),
            heights=rng.uniform(6.0, 45.0, 64),
            colors=np.clip(rng.uniform(0.25, 0.85, (64, 3)) * rng.uniform(0.7, 1.0, (64, 1)), 0, 1),
            floor=float(rng.uniform(2.8, 3.6)),
            win=float(rng.uniform(1.8, 3.0)),
        )
    objects = _scene_objects(
        rng,
        x_far,
        float(cam.bev_scale(H_B)[0]) * cfg.bev[1] / 2,
        float(cam.bev_center()[0, 0]) - float(cam.bev_scale(H_B)[0]) * H_B / 2,
    )
    return Scene(
        index=index,
        height=h,
        pitch=th,
        crowd=crowd,
        ground=ground,
        wall=wall,
        sky=sky,
        haze=haze,
        sun=sun,
        shadow=shadow,
        light=light,
        sensor=sensor,
        objects=objects,
    )


def _scene_objects(rng: np.random.Generator, x_far: float, y_half: float, x_near: float) -> SceneObjects:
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
    return SceneObjects(
        centre=np.column_stack([xy, z]),
        axes=axes,
        color=np.clip(color, 0, 1),
        radius=np.maximum(axes[:, 0], axes[:, 1]),
    )
