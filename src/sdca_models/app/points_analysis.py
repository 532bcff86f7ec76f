"""Analysis of your own detections: people's image points → exact ground positions → the same report.

The geometry-only path of ``sdca analyze --points`` (and of ``--detector``): every person's ground
position is the exact back-projection of their feet pixel under the camera (:func:`sdca_geom.image_to_world`,
supplement eq. (S6) inverted), not the peak of a rendered map, so distances are exact to the calibration.
The camera comes from a calibration file, a known height and pitch, or a self-calibration from the
people themselves (:func:`self_calibrate`, heads and feet of all the images of one camera pooled,
:func:`sdca_geom.calibrate_head_feet`). Decisions (head-height priors, the BEV size, people outside the
BEV map or above the horizon): ``docs/application.md``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

import sdca_geom as g
from sdca_geom import HEAD_CENTRE_HEIGHT_M, HEAD_TOP_HEIGHT_M
from sdca_models.app.cli import UsageError

__all__ = [
    "HEAD_CENTRE_HEIGHT_M",
    "HEAD_HEIGHT_SD_M",
    "HEAD_TOP_HEIGHT_M",
    "STATURE_M",
    "PointsResult",
    "analyze_points",
    "check_points_inside",
    "default_bev_size",
    "head_height_for",
    "match_images",
    "self_calibrate",
]

# The head-height priors are defined once, in sdca_geom.calibration: HEAD_TOP_HEIGHT_M (1.70 m, the top
# centre of a person box: mean adult stature) and HEAD_CENTRE_HEIGHT_M (1.60 m, the CityUHK-X head
# annotation: stature less a head radius; also sdca calibrate head-feet's default), imported above.
#: Alias of :data:`sdca_geom.HEAD_TOP_HEIGHT_M` (the name this module used first).
STATURE_M = HEAD_TOP_HEIGHT_M
#: Prior spread of people's head heights (either prior), metres.
HEAD_HEIGHT_SD_M = 0.07
#: Below this many people the self-calibration warns (pitch scatters by degrees, issue 18's measurement).
FEW_PEOPLE = 10
#: Newton steps of a box self-calibration's fixed point (see :func:`self_calibrate`).
BOX_NEWTON_STEPS = 6
#: The BEV map of the points path is the image scaled down to at most this many pixels on its long side
#: (the data set's 384×512 for a 4:3 image), so that σ = 5 BEV pixels means what it means in the protocol.
BEV_LONG_SIDE = 512


def head_height_for(kind: str) -> float:
    """The default head height for a people file's ``kind``: stature for boxes, head centre otherwise."""
    return STATURE_M if kind == "boxes" else HEAD_CENTRE_HEIGHT_M


def default_bev_size(image_size: tuple[int, int]) -> tuple[int, int]:
    """The BEV map size for an ``(H, W)`` image: the image's, scaled to at most :data:`BEV_LONG_SIDE`."""
    H, W = image_size
    k = min(1.0, BEV_LONG_SIDE / max(H, W))
    return max(8, round(H * k)), max(8, round(W * k))


def match_images(csv_names: Sequence[str], paths: Sequence[str], source: Path) -> list[str]:
    """The people file's image name of each given image path (its name in the CSV, else its file name).

    A CSV name matches a path when it equals the path as given or the path's file name.

    Raises:
        UsageError: a CSV image that is not among the given images, or two given images with one file
            name that the CSV names.
    """
    names = []
    for p in paths:
        hit = [n for n in csv_names if n == p or n == Path(p).name]
        names.append(hit[0] if hit else Path(p).name)
    for n in csv_names:
        users = [p for p, m in zip(paths, names, strict=True) if m == n]
        if not users:
            raise UsageError(
                f"{source}: image {n!r} is named in the people file but not given on the command line "
                f"(give its file, or leave out the images to draw on blank canvases)"
            )
        if len(users) > 1:
            raise UsageError(f"{source}: image {n!r} matches several given images: {', '.join(users)}")
    return names


def check_points_inside(points: np.ndarray, lines: np.ndarray, image_size, source, what: str) -> None:
    """Refuse points far outside the ``H × W`` image (a wrong image size or a wrong file), naming the line.

    A point a little outside is legitimate (feet cut off by the border); "far" is more than a quarter of
    the image's height or width beyond its border.
    """
    H, W = image_size
    u, v = points[:, 0], points[:, 1]
    out = (u < -0.5 - W / 4) | (u > W - 0.5 + W / 4) | (v < -0.5 - H / 4) | (v > H - 0.5 + H / 4)
    if out.any():
        i = int(np.flatnonzero(out)[0])
        raise UsageError(
            f"{source}, line {int(lines[i])}: {what} (u, v) = ({u[i]:g}, {v[i]:g}) lies far outside the "
            f"{H}x{W} image ({int(out.sum())} point(s) do); is the image size right?"
        )


def self_calibrate(
    head: np.ndarray,
    feet: np.ndarray,
    intrinsics: tuple[float, float, float, float],
    image_size: tuple[int, int],
    head_height: float,
    head_height_sd: float = HEAD_HEIGHT_SD_M,
    source: str = "--self-calibrate",
    columns_from_fit: bool = False,
    groups: np.ndarray | None = None,
) -> g.Calibration:
    """Calibrate one camera from the heads and feet of all its people (every image pooled).

    Args:
        head, feet: ``(N, 2)`` pixels of the same people.
        intrinsics: ``(fu, fv, uc, vc)`` pixels of ``image_size``.
        head_height: the height of the ``head`` points above the ground (metres): :data:`STATURE_M` for
            the tops of boxes, :data:`HEAD_CENTRE_HEIGHT_M` for head centres.
        groups: ``(N,)`` the image of each person: the covariance then treats the people of one image as
            one cluster of possibly correlated errors (:func:`sdca_geom.calibrate_head_feet`).
        columns_from_fit: the heads' columns are not known (box tops): only their rows are evidence.
            A box gives the row of the top of the head but not its column: a person off the image's centre
            line leans in the image (verticals converge on the nadir), so the head is not straight above
            the box's bottom centre. The pose is then the fixed point ``p = fit(heads at the columns
            that p predicts above the feet, rows from the boxes)``, solved by Newton's method
            (finite-difference Jacobian, :data:`BOX_NEWTON_STEPS` at most); at it the columns carry no
            residual.

    Returns:
        a :class:`sdca_geom.Calibration` with ``image_size`` set; its ``warnings`` say when there are too
        few people (fewer than :data:`FEW_PEOPLE`) or the estimate is doubtful.

    Raises:
        UsageError: fewer than 2 usable people (naming ``source``).
    """
    fu, fv, uc, vc = intrinsics
    head_t = torch.from_numpy(np.array(head, dtype=np.float64))
    feet_t = torch.from_numpy(np.asarray(feet, dtype=np.float64))
    try:
        kw = {"head_height": head_height, "head_height_sd": head_height_sd}
        if groups is not None and len(np.unique(groups)) > 1:
            kw["groups"] = torch.from_numpy(np.asarray(groups, dtype=np.int64))
        cal = g.calibrate_head_feet(head_t, feet_t, fu, fv, uc, vc, **kw)
        if columns_from_fit:
            cal = _fit_rows_only(cal, head_t, feet_t, intrinsics, kw)
    except ValueError as exc:
        raise UsageError(f"{source}: cannot calibrate from these people: {exc}") from None
    warns = list(cal.warnings)
    if len(head) < FEW_PEOPLE and not any("pairs" in w and "only" in w for w in warns):
        warns.append(f"only {len(head)} people: below ~{FEW_PEOPLE} the pitch scatters by degrees")
    return dataclasses.replace(
        cal, image_size=(int(image_size[0]), int(image_size[1])), warnings=tuple(warns)
    )


def _fit_rows_only(cal0, head, feet, intrinsics, kw) -> g.Calibration:
    """The fixed point of :func:`self_calibrate`'s ``columns_from_fit`` (see there), from ``cal0``."""
    fu, fv, uc, vc = intrinsics
    rows = head[:, 1].clone()

    def refit(p: np.ndarray) -> tuple[np.ndarray, g.Calibration]:
        trial = dataclasses.replace(cal0, height=float(p[0]), pitch=float(p[1]))
        pred = g.predict_heads(trial, feet)
        cols = torch.where(torch.isfinite(pred[:, 0]), pred[:, 0], feet[:, 0])
        c = g.calibrate_head_feet(torch.stack([cols, rows], -1), feet, fu, fv, uc, vc, **kw)
        return np.array([c.height, c.pitch]), c

    p = np.array([cal0.height, cal0.pitch])
    best = cal0
    for _ in range(BOX_NEWTON_STEPS):
        fp, best = refit(p)
        r = fp - p
        if abs(r[0]) < 1e-7 * p[0] and abs(r[1]) < 1e-8:
            return best
        J = np.zeros((2, 2))
        for k, e in enumerate((1e-4 * p[0], 1e-5)):
            q = p.copy()
            q[k] += e
            J[:, k] = ((refit(q)[0] - q) - r) / e
        try:
            step = np.linalg.solve(J, r)
        except np.linalg.LinAlgError:
            return best
        p = p - step
        p[0] = min(max(p[0], g.calibration.HEIGHT_BOUNDS[0]), g.calibration.HEIGHT_BOUNDS[1])
        p[1] = min(max(p[1], g.PITCH_MIN), g.PITCH_MAX)
    return refit(p)[1]


@dataclass
class PointsResult:
    """The analysis of one image's people: the report, its BEV map, the rows used and those dropped."""

    report: object
    bev_map: torch.Tensor
    rows: np.ndarray  # indices (into the image's rows) of the people reported, in order
    dropped: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # above the horizon


def analyze_points(
    feet: np.ndarray,
    camera: g.GroundCamera,
    bev_size: tuple[int, int],
    name: str,
    *,
    safe_distance: float = 1.5,
    risk_threshold: float = 1.8,
) -> PointsResult:
    """The report of one image from its people's feet pixels.

    Each person's ground position is the exact back-projection of their feet pixel under ``camera``;
    a pixel above the horizon has no ground point and is dropped (``PointsResult.dropped``). Everyone
    else is reported, inside the BEV map or not
    (:func:`sdca_models.app.analytics.analyze_world_points` with ``keep_outside``), in the given order.

    Args:
        feet: ``(N, 2)`` pixels ``(u, v)`` of ``camera``'s image.
        camera: one camera, float64.
        bev_size: ``(H_B, W_B)`` of the BEV map rendered for the local and global risk.
    """
    from sdca_models.app import analytics as A

    cam = camera.to(torch.float64)
    pts = torch.from_numpy(np.asarray(feet, dtype=np.float64).reshape(-1, 2))
    if len(pts):
        world, ok = cam.image_to_world(pts[None])
        world, ok = world[0], ok[0] & torch.isfinite(world[0]).all(-1)
    else:
        world, ok = pts, torch.zeros(0, dtype=torch.bool)
    rows = torch.nonzero(ok)[:, 0].numpy()
    dropped = torch.nonzero(~ok)[:, 0].numpy()
    (rep,), maps = A.analyze_world_points(
        [world[ok]],
        cam,
        bev_size,
        names=[name],
        safe_distance=safe_distance,
        risk_threshold=risk_threshold,
        keep_outside=True,
    )
    return PointsResult(report=rep, bev_map=maps, rows=rows, dropped=dropped)


def pose_text(calibration: g.Calibration | None, camera: g.GroundCamera) -> str:
    """``height 5.20 ± 0.11 m, pitch 31.4 ± 0.6°`` (without ± for a known pose)."""
    h, th = float(camera.height[0]), math.degrees(float(camera.pitch[0]))
    if calibration is None:
        return f"height {h:.2f} m, pitch {th:.1f}°"
    return (
        f"height {h:.2f} ± {calibration.height_sd:.2f} m, pitch {th:.1f} ± "
        f"{math.degrees(calibration.pitch_sd):.1f}°"
    )
