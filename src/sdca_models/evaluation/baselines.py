r"""Baselines of Table 1: counting (CC) and detection (DET) pipelines that reach the BEV through a camera
pose (paper §5.2), and oracles that bound them.

**CC.** The paper's CC baselines predict an image-view (IV) *head* heatmap and "project it to BEV using the
BEV-Transform", compensating the head height "by subtracting an average pedestrian height ... 1.75 meters
... from the camera height". Here that is :func:`sdca_geom.bev_warp` of the IV map on the plane
``h0 = 1.75`` m: BEV pixel ``(u^B, v^B)`` of the *ground* grid reads the IV map at the image point of the
3-D point 1.75 m above its ground point, :math:`{}_I H_B(h - h_0, \theta)` (eq. 6), so the result lies on
the ground-truth BEV grid. The authors' CC pipelines then rescale the BEV map so that its mass equals the
IV map's mass inside the *ground region of interest* (:func:`iv_roi_mask`: the image pixels whose ground
point lies in the BEV map), :func:`renormalise_to_roi`.

* ``cc-oracle`` — **the paper's CC oracle** (GT head map, GT pose): the warp at 1.75 m, renormalised inside
  the ROI as the authors' code does. The warp alone inflates the mass 1.2–3×; with the renormalisation a
  low camera loses the heads that lie above the ground ROI in the image.
* ``cc-oracle-plain`` — the warp alone: BEV pixels read IV densities (people per image pixel), so a
  person's mass is scaled by the local ratio of BEV-pixel to image-pixel area. Not the paper's; stronger on
  Chamfer D and risk IoU on the synthetic benchmark.
* ``cc-oracle-jacobian`` — the warp times the area ratio :math:`|\det \partial(u, v)/\partial(u^B, v^B)|`
  (for a homography ``det H / w³``), which conserves each person's mass. Not in the paper.
* ``cc-oracle-points`` — the GT head *points* mapped to the BEV at 1.75 m (:func:`sdca_geom.image_to_bev`)
  and rendered as σ-Gaussians like the ground truth (:func:`sdca_geom.render_heatmap`): its only error is
  the spread of head heights around 1.75 m. Not in the paper; an upper bound of head-based methods.
* ``feet-oracle`` — the GT *feet* map warped on the ground plane with the GT pose (an upper bound of IV
  feet methods). ``gt-bev`` — the GT BEV map itself (the protocol's ceiling).
* ``ivnet-head`` / ``ivnet-feet`` — the paper's *IV-Net (head/feet)*: a trained BEV-Net's own IV head
  (feet) map, warped at 1.75 m (ground) with its *predicted* pose, renormalised inside the ROI of the
  predicted pose as the authors' IV2BEV task does.

Every function returns BEV densities (people per BEV pixel, not magnified) ``(B, 1, H_B, W_B)``; a pose
that is predicted gives a map on that pose's BEV grid, scored on the ground truth's (as BEV-Net's own).
``docs/training.md`` lists the baselines.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

import sdca_geom as g

__all__ = [
    "BASELINES",
    "CC_PLANE_HEIGHT",
    "MODEL_BASELINES",
    "PAPER_BASELINES",
    "baseline_bev",
    "homography_area_ratio",
    "iv_roi_mask",
    "points_to_bev_density",
    "renormalise_to_roi",
    "warp_density",
]

#: The average pedestrian height (m) that the CC baselines subtract from the camera height (paper §5.2).
CC_PLANE_HEIGHT = 1.75

#: Baseline name → one-line description (``sdca evaluate --baseline NAME``).
BASELINES: dict[str, str] = {
    "cc-oracle": "GT head map warped to the BEV at 1.75 m with the GT pose, its mass renormalised to the "
    "head map's mass inside the ground ROI (the paper's CC oracle, as the authors' code)",
    "cc-oracle-plain": "GT head map warped to the BEV at 1.75 m with the GT pose (the BEV-Transform alone)",
    "cc-oracle-jacobian": "cc-oracle-plain times the BEV/image pixel-area ratio (mass-preserving warp)",
    "cc-oracle-points": "GT head points mapped to the BEV at 1.75 m with the GT pose, rendered as Gaussians",
    "feet-oracle": "GT feet map warped to the BEV on the ground with the GT pose",
    "gt-bev": "the GT BEV map itself (the protocol's ceiling for BEV maps)",
    "ivnet-head": "the model's IV head map warped at 1.75 m with its predicted pose, renormalised inside "
    "the ROI (paper's IV-Net (Head))",
    "ivnet-feet": "the model's IV feet map warped on the ground with its predicted pose, renormalised "
    "inside the ROI (paper's IV-Net (Feet))",
}
#: Baselines that need a trained model.
MODEL_BASELINES = ("ivnet-head", "ivnet-feet")
#: The baselines that are the paper's rows (Table 1), as the authors' code computes them.
PAPER_BASELINES = ("cc-oracle", "ivnet-head", "ivnet-feet")


def homography_area_ratio(homography: Tensor, bev_size: tuple[int, int]) -> Tensor:
    r"""``|det ∂(u, v)/∂(u^B, v^B)|`` of the map :math:`p \mapsto H p` (dehomogenised) at every BEV pixel.

    For ``(u, v) = (H_1 p, H_2 p) / (H_3 p)`` with ``p = (u^B, v^B, 1)`` the Jacobian determinant is
    :math:`\det H / (H_3 p)^3`: the image area (pixels²) that one BEV pixel covers. Zero where
    ``H_3 p ≤ 0`` (the point is not in front of the camera).

    Args:
        homography: ``(B, 3, 3)`` image-from-BEV homographies.
        bev_size: ``(H_B, W_B)``.

    Returns:
        ``(B, 1, H_B, W_B)`` in the homography's dtype.
    """
    if homography.dim() != 3 or homography.shape[-2:] != (3, 3):
        raise ValueError(f"homography must have shape (B, 3, 3), got {tuple(homography.shape)}")
    H_B, W_B = (int(v) for v in bev_size)
    Hm = homography.to(torch.float64)
    v, u = torch.meshgrid(
        torch.arange(H_B, dtype=torch.float64, device=Hm.device),
        torch.arange(W_B, dtype=torch.float64, device=Hm.device),
        indexing="ij",
    )
    w = Hm[:, 2, 0, None, None] * u + Hm[:, 2, 1, None, None] * v + Hm[:, 2, 2, None, None]
    det = torch.linalg.det(Hm)[:, None, None]
    ratio = torch.where(w > 0, (det / w.clamp_min(1e-300) ** 3).abs(), torch.zeros_like(w))
    return ratio.unsqueeze(1).to(homography.dtype)


def warp_density(
    density: Tensor,
    camera: g.GroundCamera,
    plane_height: float,
    bev_size: tuple[int, int] | None = None,
    preserve_mass: bool = False,
) -> Tensor:
    """IV density maps → BEV maps by the BEV-Transform at one plane (:func:`sdca_geom.bev_warp`).

    Args:
        density: ``(B, 1, H, W)`` people per image pixel.
        camera: the ``B`` cameras, intrinsics in pixels of ``density``.
        plane_height: ``h0`` in metres (1.75 for heads, 0 for feet).
        bev_size: ``(H_B, W_B)``; default ``(H, W)``.
        preserve_mass: multiply by :func:`homography_area_ratio` so that each person keeps its mass.

    Returns:
        ``(B, 1, H_B, W_B)`` on the ground's BEV grid, in the dtype of ``density``.
    """
    if density.dim() != 4 or density.shape[1] != 1:
        raise ValueError(f"density must have shape (B, 1, H, W), got {tuple(density.shape)}")
    size = tuple(bev_size) if bev_size is not None else tuple(density.shape[-2:])
    cam = camera.to(dtype=density.dtype, device=density.device)
    out = g.bev_warp(density, *cam.as_tuple(), plane_heights=(float(plane_height),), bev_size=size)[:, 0]
    out = out.contiguous()
    if preserve_mass:
        Hm = cam.to(torch.float64).image_from_bev(size, plane_height=float(plane_height))
        out = out * homography_area_ratio(Hm, size).to(out.dtype)
    return out


def points_to_bev_density(
    points: Tensor,
    counts: Tensor,
    camera: g.GroundCamera,
    plane_height: float,
    bev_size: tuple[int, int],
    sigma: float = 5.0,
) -> Tensor:
    """Image points on the plane ``z = plane_height`` → their ground points' BEV Gaussians.

    Args:
        points: ``(B, K, 2)`` image pixels ``(u, v)`` (heads: ``plane_height = 1.75``), zero-padded.
        counts: ``(B,)`` number of valid rows.
        camera: the cameras (intrinsics in pixels of the image of ``points``).
        plane_height: metres.
        bev_size: ``(H_B, W_B)``.
        sigma: Gaussian σ in BEV pixels (the data set's σ, 5 in the paper).

    Returns:
        ``(B, 1, H_B, W_B)`` float32.
    """
    cam = camera.to(torch.float64)
    K = points.shape[1]
    valid = torch.arange(K, device=points.device)[None, :] < counts.reshape(-1, 1)
    pts = torch.where(valid[..., None], points.to(torch.float64), torch.zeros((), dtype=torch.float64))
    uvb, front = cam.image_to_bev(pts, tuple(bev_size), plane_height=float(plane_height))
    return g.render_heatmap(uvb, tuple(bev_size), sigma=sigma, valid=valid & front).to(torch.float32)


def iv_roi_mask(camera: g.GroundCamera, image_size: tuple[int, int], bev_size: tuple[int, int]) -> Tensor:
    """The ground region of interest in the image: pixels whose ground point lies in the BEV map.

    A pixel centre ``(u, v)`` is in the ROI when its ray meets the ground in front of the camera and the
    ground point's BEV position ``(u^B, v^B)`` lies in the map's pixel area,
    ``-1/2 <= u^B < W_B - 1/2`` and ``-1/2 <= v^B < H_B - 1/2`` (as :func:`sdca_geom.render_heatmap` counts
    a point inside). The authors' ``get_iv_roi`` warps a BEV map of ones to the image instead; the two
    differ by at most the half-pixel rim.

    Args:
        camera: ``B`` cameras, intrinsics in pixels of the image.
        image_size: ``(H, W)``. bev_size: ``(H_B, W_B)``.

    Returns:
        ``(B, 1, H, W)`` bool.
    """
    H, W = (int(v) for v in image_size)
    H_B, W_B = (int(v) for v in bev_size)
    cam = camera.to(torch.float64)
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64, device=cam.device),
        torch.arange(W, dtype=torch.float64, device=cam.device),
        indexing="ij",
    )
    # _B H_I maps a pixel to its ground point's BEV pixel; the third coordinate is 1 / depth (> 0 in front).
    Hm = cam.bev_from_image((H_B, W_B), plane_height=0.0)  # (B, 3, 3)
    q = torch.einsum("bij,jhw->bihw", Hm, torch.stack([u, v, torch.ones_like(u)]))
    w = q[:, 2]
    front = w > 0
    ub = q[:, 0] / torch.where(front, w, torch.ones_like(w))
    vb = q[:, 1] / torch.where(front, w, torch.ones_like(w))
    inside = front & (ub >= -0.5) & (ub < W_B - 0.5) & (vb >= -0.5) & (vb < H_B - 0.5)
    return inside.unsqueeze(1)


def renormalise_to_roi(bev: Tensor, density: Tensor, camera: g.GroundCamera) -> Tensor:
    """Scale each BEV map so that its mass is the IV map's mass inside the ground ROI (:func:`iv_roi_mask`).

    The authors' CC pipelines (their ``IV2BEVTask``) do this after the BEV-Transform: the warp changes
    the mass by the BEV/image pixel-area ratio, the rescaling restores the count of the people whose IV
    mass lies over the analysed ground. A map whose warped mass is 0 stays 0.

    Args:
        bev: ``(B, 1, H_B, W_B)`` warped maps.
        density: ``(B, 1, H, W)`` the IV maps they were warped from (people per image pixel).
        camera: the cameras of the warp (intrinsics in pixels of ``density``).

    Returns:
        ``(B, 1, H_B, W_B)`` in the dtype of ``bev``.
    """
    roi = iv_roi_mask(camera, tuple(density.shape[-2:]), tuple(bev.shape[-2:])).to(density.device)
    s_iv = (density.double() * roi).flatten(1).sum(1)
    s_bev = bev.double().flatten(1).sum(1)
    factor = torch.where(s_bev > 0, s_iv / s_bev.clamp_min(1e-300), torch.zeros_like(s_bev))
    return (bev.double() * factor.view(-1, 1, 1, 1)).to(bev.dtype)


def _camera(batch: Mapping[str, Tensor]) -> g.GroundCamera:
    from sdca_models.data import camera_from_batch

    return camera_from_batch(batch)


@torch.no_grad()
def baseline_bev(
    name: str,
    batch: Mapping[str, Tensor],
    model: nn.Module | None = None,
    *,
    plane_height: float = CC_PLANE_HEIGHT,
    sigma: float = 5.0,
    magnification: float = 100.0,
) -> Tensor:
    """The BEV density ``(B, 1, H_B, W_B)`` that baseline ``name`` (:data:`BASELINES`) predicts for a batch.

    Args:
        name: a key of :data:`BASELINES`.
        batch: the data layer's batch (``head_map``, ``feet_map``, ``bev_map`` for its size, camera keys,
            ``head_points``, ``feet_points``, ``feet_visible``, ``num_people``).
        model: a :class:`sdca_models.network.bevnet.BEVNet` for :data:`MODEL_BASELINES` (run in eval mode).
        plane_height: the head plane of the CC baselines (m).
        sigma: σ (BEV pixels) of ``cc-oracle-points``.
        magnification: the model's output magnification ``m``.
    """
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; expected one of {sorted(BASELINES)}")
    bev_size = tuple(batch["bev_map"].shape[-2:])
    cam = _camera(batch)
    head = batch.get("head_map")
    if name == "cc-oracle":
        return renormalise_to_roi(warp_density(head, cam, plane_height, bev_size), head, cam)
    if name == "cc-oracle-plain":
        return warp_density(head, cam, plane_height, bev_size)
    if name == "cc-oracle-jacobian":
        return warp_density(head, cam, plane_height, bev_size, preserve_mass=True)
    if name == "cc-oracle-points":
        return points_to_bev_density(
            batch["head_points"], batch["num_people"], cam, plane_height, bev_size, sigma
        )
    if name == "feet-oracle":
        return warp_density(batch["feet_map"], cam, 0.0, bev_size)
    if name == "gt-bev":
        return batch["bev_map"].clone()
    if model is None:
        raise ValueError(f"baseline {name!r} needs a trained model (a checkpoint)")
    was_training = model.training
    model.eval()
    try:
        out = model(batch["image"], cam.to(device=batch["image"].device), teacher_forcing=False)
    finally:
        model.train(was_training)
    pred_cam = cam.with_pose(
        out["height"].detach().cpu().to(cam.dtype), out["pitch"].detach().cpu().to(cam.dtype)
    )
    which = "head" if name == "ivnet-head" else "feet"
    key = f"{which}_map"
    if key not in out:
        raise ValueError(f"baseline {name!r}: the model has no {which} branch (an ablation?)")
    dens = (out[key].detach().cpu().float() / magnification).clamp_min(0.0)
    bev = warp_density(dens, pred_cam, plane_height if which == "head" else 0.0, bev_size)
    return renormalise_to_roi(bev, dens, pred_cam)
