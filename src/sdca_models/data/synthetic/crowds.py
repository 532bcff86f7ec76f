"""People on the visible ground of one image: singles and groups of 2–6, heights, facing, build, colours.

Positions are drawn uniformly in world area (so spacings are metric) and kept where a person of 1.95 m
would be seen: head inside the image, feet inside it or cut off by its bottom edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

import sdca_geom as g
from sdca_models.data.synthetic.camera import project, projection_matrix
from sdca_models.data.synthetic.config import SynthConfig
from sdca_models.data.synthetic.scene import Scene

__all__ = ["People", "sample_people"]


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


@dataclass(frozen=True)
class _Region:
    """World box that holds every placeable position: ``x = (near, far)``, ``|y| <= y`` (metres), and the
    BEV's scale ``s`` (metres per BEV pixel) and centre ``xc``."""

    x: tuple[float, float]
    y: float
    s: float
    xc: float


def _region(cam: g.GroundCamera, cfg: SynthConfig, scene: Scene) -> _Region:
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
    if scene.wall is not None:
        x_far = min(x_far, scene.wall.x - 1.0)
    x_far = max(x_far, x_near + 1.0)
    depth_far = x_far * math.cos(float(cam.pitch[0])) + float(cam.height[0]) * math.sin(float(cam.pitch[0]))
    y_max = depth_far * (W / 2) / float(cam.fu[0]) * 1.05 + 1.0
    # Slightly nearer than the image bottom too: people whose feet are cut off by the image border, head
    # inside (the real CSVs have such "Estimation" feet below the image).
    return _Region(x=(max(0.3, x_near - 0.8), x_far), y=y_max, s=s, xc=xc)


def _visible(P: np.ndarray, xy: np.ndarray, top: float, cfg: SynthConfig) -> np.ndarray:
    """Head top inside the image; feet inside it (1 px margin) or below its bottom edge by at most a fifth of
    the person's image height (cut off by the border)."""
    H, W = cfg.image_size
    n = xy.shape[0]
    feet, df = project(P, np.column_stack([xy, np.zeros(n)]))
    head, dh = project(P, np.column_stack([xy, np.full(n, top)]))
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
    cfg: SynthConfig, scene: Scene, cam: g.GroundCamera, rng: np.random.Generator, n_target: int | None = None
) -> People:
    """Place about ``n_target`` people (singles and groups of 2–6) on the visible ground of one image."""
    P = projection_matrix(cam)[0]
    reg = _region(cam, cfg, scene)
    (x0, x1), ym = reg.x, reg.y
    # Candidate pool: uniform in world area (so spacings are metric), filtered by visibility.
    pool = np.column_stack([rng.uniform(x0, x1, 6000), rng.uniform(-ym, ym, 6000)])
    pool = pool[_visible(P, pool, 1.95, cfg) & scene.objects.clear_of(pool)]
    if len(pool) == 0:  # degenerate pose: fall back to the ground under the image centre
        pool = np.array([[reg.xc, 0.0]])
    inb = _in_bev(cam, pool, cfg)
    pool_in, pool_out = pool[inb], pool[~inb]
    area = (x1 - x0) * 2 * ym * len(pool) / 6000.0
    lo, hi = cfg.people_range
    if n_target is None:
        n_target = round(scene.crowd * math.exp(rng.normal(0.0, 0.3)))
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
        ok = _visible(P, m, 1.95, cfg) & scene.objects.clear_of(m)
        if len(arr):
            dist = np.linalg.norm(m[:, None, :] - arr[None, :, :], axis=-1).min(axis=1)
            ok &= dist >= cfg.min_spacing
        if scene.wall is not None:
            ok &= m[:, 0] < scene.wall.x - 0.5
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
