r"""Bodies as ellipsoids and their exact images under the pinhole camera.

An ellipsoid's image is exactly an ellipse: its dual quadric :math:`Q^*` projects to the dual conic
:math:`C^* = P Q^* P^\top` (Hartley & Zisserman, §8.3). :func:`ellipsoid_conics` computes the conics,
:func:`pixel_boxes` and :func:`raster_ellipse` fill the pixel centres inside them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sdca_models.data.synthetic.crowds import People

__all__ = ["BodyParts", "body_parts", "ellipsoid_conics", "pixel_boxes", "raster_ellipse"]

# Body part kinds (for draw bookkeeping and colours).
LEG, SHOE, TORSO, ARM, HAIR, FACE, HEAD = range(7)


@dataclass(frozen=True, eq=False)
class BodyParts:
    """``M`` ellipsoids: ``centre`` and semi-axes ``axes`` ``(M, 3)`` along (facing, left, up), ``yaw``
    ``(M,)``, the person owning each part ``owner`` ``(M,)``, its ``kind`` ``(M,)`` (:data:`LEG` ...
    :data:`HEAD`) and ``color`` ``(M, 3)``."""

    centre: np.ndarray
    axes: np.ndarray
    yaw: np.ndarray
    owner: np.ndarray
    kind: np.ndarray
    color: np.ndarray


def body_parts(people: People, lod: np.ndarray) -> BodyParts:
    """Ellipsoids of every person. ``lod[i]`` True draws person ``i`` coarsely (2 legs, torso, head)."""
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
            add(i, foot + np.array([0, 0, hip / 2]), (0.075 * w, 0.075 * w, hip / 2), LEG, legs_c)
            if not lod[i]:
                add(i, foot + 0.04 * f + np.array([0, 0, 0.035]), (0.12 * w, 0.05 * w, 0.035), SHOE, shoe_c)
        add(i, p + np.array([0, 0, 0.64 * Hp]), (0.12 * w, 0.2 * w, 0.2 * Hp), TORSO, torso_c)
        head = p + np.array([0, 0, Hp - r])
        if lod[i]:
            add(i, head, (r, r, r), HEAD, hair_c)
            continue
        sleeve = torso_c if (i * 7919) % 3 else skin_c
        for sgn in (1.0, -1.0):
            add(
                i,
                p + sgn * 0.25 * w * lft + np.array([0, 0, 0.62 * Hp]),
                (0.05 * w, 0.05 * w, 0.19 * Hp),
                ARM,
                sleeve,
            )
        add(i, head - 0.012 * f + np.array([0, 0, 0.015]), (1.02 * r, r, 0.92 * r), HAIR, hair_c)
        add(i, head + 0.035 * f - np.array([0, 0, 0.015]), (0.8 * r, 0.85 * r, 0.85 * r), FACE, skin_c)
    return BodyParts(
        centre=np.asarray(cen, dtype=np.float64).reshape(-1, 3),
        axes=np.asarray(ax, dtype=np.float64).reshape(-1, 3),
        yaw=np.asarray(yaw, dtype=np.float64),
        owner=np.asarray(own, dtype=np.int64),
        kind=np.asarray(kind, dtype=np.int64),
        color=np.asarray(col, dtype=np.float64).reshape(-1, 3),
    )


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


def pixel_boxes(bbox: np.ndarray, H: int, W: int) -> np.ndarray:
    """``(M, 4)`` int: the pixel-centre ranges ``u0, u1, v0, v1`` (inclusive) of bounding boxes, clipped."""
    b = np.empty((bbox.shape[0], 4), dtype=np.int64)
    with np.errstate(invalid="ignore"):
        b[:, 0] = np.clip(np.ceil(bbox[:, 0]), 0, W)
        b[:, 1] = np.clip(np.floor(bbox[:, 1]), -1, W - 1)
        b[:, 2] = np.clip(np.ceil(bbox[:, 2]), 0, H)
        b[:, 3] = np.clip(np.floor(bbox[:, 3]), -1, H - 1)
    return b


def raster_ellipse(C: np.ndarray, q_m: float, box):
    """Pixel centres inside one projected ellipse: ``(v0, u0, mask, r2)`` over its clipped box (or None).

    ``box`` is a row of :func:`pixel_boxes`; ``r2 = 1 - q/q_m`` is 0 at the centre and 1 on the outline.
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
