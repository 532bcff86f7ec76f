"""One image: pose, people, picture and its exact annotations (:func:`render_image`).

The bodies are drawn exactly with the camera model, far to near, so occlusion is real: the per-person
``feet_visible`` flag is read from the final owner of the shoe pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from sdca_models.data.synthetic.background import render_background
from sdca_models.data.synthetic.bodies import (
    FACE,
    HAIR,
    HEAD,
    SHOE,
    body_parts,
    ellipsoid_conics,
    pixel_boxes,
    raster_ellipse,
)
from sdca_models.data.synthetic.camera import make_camera, project, projection_matrix
from sdca_models.data.synthetic.config import SynthConfig
from sdca_models.data.synthetic.crowds import People, sample_people
from sdca_models.data.synthetic.poses import sample_pose
from sdca_models.data.synthetic.scene import Scene

__all__ = ["SynthImage", "draw_people", "render_image"]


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


def draw_people(img: np.ndarray, P: np.ndarray, people: People, scene: Scene, cfg: SynthConfig):
    """Draw ``people`` and the scene's objects into ``img`` ``(3, H, W)`` float32, in place: shadows, then
    every body part and object far to near (painter's algorithm by the depth of each person's feet, then of
    the part). Returns the owner buffer ``(H, W)`` (person index, -1 background, -2 scene object) and the
    flat pixel indices of each person's shoes (group 0) and head (group 1), keyed ``(person, group)``."""
    H, W = cfg.image_size
    n = people.n
    owner = np.full((H, W), -1, dtype=np.int32)
    # Level of detail from the projected body height.
    feet, _ = project(P, np.column_stack([people.xy, np.zeros(n)]))
    tops, _ = project(P, np.column_stack([people.xy, people.height]))
    lod = np.abs(feet[:, 1] - tops[:, 1]) < 14.0
    parts = body_parts(people, lod)
    occ = scene.objects
    # Shadows first (multiplicative on the background), then bodies and objects far to near.
    az, el = scene.sun
    L = people.height / math.tan(el)
    sdir = np.array([math.cos(az), math.sin(az)])
    sc = np.column_stack([people.xy + 0.5 * L[:, None] * sdir, np.full(n, 0.002)])
    sax = np.column_stack([0.5 * L + 0.15, 0.24 * people.build, np.full(n, 0.002)])
    Cs, _, qs, bbs, oks = ellipsoid_conics(P, sc, sax, np.full(n, az))
    boxes = pixel_boxes(bbs, H, W)
    shadow = np.ones((H, W), dtype=np.float32)
    dark = 1.0 - scene.shadow
    for k in np.flatnonzero(oks):
        r = raster_ellipse(Cs[k], qs[k], boxes[k])
        if r is None:
            continue
        v0, u0, mask, r2 = r
        sl = shadow[v0 : v0 + mask.shape[0], u0 : u0 + mask.shape[1]]
        f = np.where(mask, dark + (1 - dark) * np.clip(r2, 0, 1) ** 2, 1.0).astype(np.float32)
        np.minimum(sl, f, out=sl)
    img *= shadow[None]

    centre = np.concatenate([parts.centre, occ.centre])
    axes = np.concatenate([parts.axes, occ.axes])
    yaw = np.concatenate([parts.yaw, np.zeros(len(occ.centre))])
    C, _, q_m, bbox, ok = ellipsoid_conics(P, centre, axes, yaw)
    boxes = pixel_boxes(bbox, H, W)
    ok &= (boxes[:, 1] >= boxes[:, 0]) & (boxes[:, 3] >= boxes[:, 2])
    n_parts = len(parts.owner)
    # Sort key: the depth of the person's (or object's) ground point, then of the part itself.
    ground = np.concatenate([people.xy[parts.owner], occ.centre[:, :2]])
    depth_key = ground[:, 0] * P[2, 0] + ground[:, 1] * P[2, 1] + P[2, 3]
    depth_part = centre @ P[2, :3] + P[2, 3]
    order = [int(k) for k in np.lexsort((-depth_part, -depth_key)) if ok[k]]
    colors = (np.concatenate([parts.color, occ.color]) * scene.light).astype(np.float32)
    owners = np.concatenate([parts.owner, np.full(len(occ.centre), _OCCLUDER)]).tolist()
    kinds = np.concatenate([parts.kind, np.full(len(occ.centre), -1)]).tolist()
    tracked: dict[tuple[int, int], list[np.ndarray]] = {}
    for k in order:
        v0, u0, mask, r2 = raster_ellipse(C[k], q_m[k], boxes[k])
        hh, ww = mask.shape
        shade = np.sqrt(np.clip(1.0 - r2[mask], 0.0, 1.0)).astype(np.float32) * np.float32(0.5) + np.float32(
            0.5
        )
        img[:, v0 : v0 + hh, u0 : u0 + ww][:, mask] = colors[k][:, None] * shade[None, :]
        i = owners[k]
        owner[v0 : v0 + hh, u0 : u0 + ww][mask] = i
        kind = kinds[k]
        if k < n_parts and kind in (SHOE, HAIR, FACE, HEAD):
            vs, us = np.nonzero(mask)
            tracked.setdefault((i, 0 if kind == SHOE else 1), []).append((vs + v0) * W + (us + u0))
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
    scene: Scene,
    image_index: int,
    pose: tuple[float, float] | None = None,
    people: People | None = None,
) -> SynthImage:
    """Generate image ``image_index`` of ``scene``: pose, people, picture and exact annotations.

    ``pose`` = ``(height m, pitch rad)`` and ``people`` override the drawn ones (tests, custom layouts).
    """
    rng = np.random.default_rng([cfg.seed, scene.index, image_index])
    H, W = cfg.image_size
    if pose is None:
        h, th = sample_pose(cfg, (scene.height, scene.pitch), rng)
    else:
        h, th = float(pose[0]), float(pose[1])
    cam = make_camera(h, th, cfg.image_size, cfg.fov_deg)
    P = projection_matrix(cam)[0]
    if people is None:
        people = sample_people(cfg, scene, cam, rng)
    bg = render_background(cam, P, scene, cfg)
    # Sensor noise: a window of the scene's noise buffer at a random offset (cheaper than fresh draws).
    oy, ox = rng.integers(0, 17, 2)
    noise = scene.sensor[:, oy : oy + H, ox : ox + W] * np.float32(rng.uniform(0.006, 0.016))

    for _attempt in range(2):
        img = bg["image"].copy()
        owner, tracked = draw_people(img, P, people, scene, cfg)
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
