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

**DET.** "The bottom center of each bounding box is used as the feet location ... converted to world
coordinates in BEV using :math:`{}_I H_B^{-1}`" (§5.2). :func:`boxes_to_bev_density` is that adapter for the
boxes ``(x1, y1, x2, y2, score)`` of any detector; :class:`PseudoDetector` makes boxes from the annotations
as the pseudo ground truth the paper's Faster R-CNN was fine-tuned on (aspect ratio :math:`1/(3\cos\theta)`),
with a configurable recall, false positives and localisation noise.

* ``det-pseudo`` — pseudo-detector boxes, BEV with the GT pose.
* ``det-pseudo-pred-pose`` — the same boxes, BEV with a trained BEV-Net's predicted pose (the paper's DET
  rows use "the pretrained pose branch used by BEV-Net").

Every function returns BEV densities (people per BEV pixel, not magnified) ``(B, 1, H_B, W_B)``; a pose
that is predicted gives a map on that pose's BEV grid, scored on the ground truth's (as BEV-Net's own).
``docs/training.md`` lists the baselines and the pseudo-detector's defaults.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

import sdca_geom as g

__all__ = [
    "BASELINES",
    "CC_PLANE_HEIGHT",
    "MODEL_BASELINES",
    "PAPER_BASELINES",
    "PseudoDetector",
    "baseline_bev",
    "box_feet",
    "boxes_to_bev_density",
    "homography_area_ratio",
    "iv_roi_mask",
    "points_to_bev_density",
    "pseudo_boxes",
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
    "det-pseudo": "pseudo-detector boxes from the annotations (aspect 1/(3 cos θ), missed people, false "
    "positives, noise), feet at the bottom centre, BEV with the GT pose",
    "det-pseudo-pred-pose": "det-pseudo with the model's predicted pose",
    "ivnet-head": "the model's IV head map warped at 1.75 m with its predicted pose, renormalised inside "
    "the ROI (paper's IV-Net (Head))",
    "ivnet-feet": "the model's IV feet map warped on the ground with its predicted pose, renormalised "
    "inside the ROI (paper's IV-Net (Feet))",
}
#: Baselines that need a trained model.
MODEL_BASELINES = ("det-pseudo-pred-pose", "ivnet-head", "ivnet-feet")
#: The baselines that are the paper's rows (Table 1), as the authors' code computes them.
PAPER_BASELINES = ("cc-oracle", "ivnet-head", "ivnet-feet", "det-pseudo-pred-pose")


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


def box_feet(boxes: Tensor) -> Tensor:
    """The feet of person boxes ``(K, 4+)`` ``(x1, y1, x2, y2, ...)``: their bottom centres ``(K, 2)``."""
    if boxes.dim() != 2 or boxes.shape[-1] < 4:
        raise ValueError(f"boxes must have shape (K, 4) or (K, 5), got {tuple(boxes.shape)}")
    return torch.stack([(boxes[:, 0] + boxes[:, 2]) / 2, boxes[:, 3]], -1)


def boxes_to_bev_density(
    boxes: Sequence[Tensor],
    camera: g.GroundCamera,
    bev_size: tuple[int, int],
    sigma: float = 5.0,
    score_threshold: float = 0.5,
) -> Tensor:
    """The DET pipeline (paper §5.2): person boxes of any detector → feet → BEV → BEV density.

    The feet of a box are its bottom centre (:func:`box_feet`), mapped to the BEV by
    :math:`{}_I H_B^{-1}` of ``camera`` (:func:`sdca_geom.image_to_bev` on the ground) and rendered as
    σ-Gaussians like the ground truth; each kept box counts one person. Boxes whose score is below
    ``score_threshold`` and feet above the horizon are left out.

    Args:
        boxes: one ``(K_b, 5)`` tensor ``(x1, y1, x2, y2, score)`` per image (``(K_b, 4)``: all scores 1),
            image pixels.
        camera: the ``B`` cameras (intrinsics in pixels of the detector's image).
        bev_size: ``(H_B, W_B)``.
        sigma: Gaussian σ in BEV pixels (the data set's).
        score_threshold: the lowest score kept.

    Returns:
        ``(B, 1, H_B, W_B)`` float32.
    """
    B = camera.batch_size
    if len(boxes) != B:
        raise ValueError(f"boxes must hold one (K, 5) tensor per camera ({B}), got {len(boxes)}")
    kept = []
    for b in boxes:
        b = torch.as_tensor(b, dtype=torch.float64).reshape(-1, b.shape[-1] if b.dim() else 5)
        if b.shape[-1] >= 5:
            b = b[b[:, 4] >= score_threshold]
        kept.append(box_feet(b))
    K = max((len(f) for f in kept), default=0)
    feet = torch.zeros(B, max(K, 1), 2, dtype=torch.float64)
    for i, f in enumerate(kept):
        feet[i, : len(f)] = f
    counts = torch.tensor([len(f) for f in kept])
    return points_to_bev_density(feet, counts, camera, 0.0, bev_size, sigma)


@dataclass(frozen=True)
class PseudoDetector:
    r"""Person boxes made from head and feet annotations, as a fine-tuned detector would find them.

    A box spans the head to the feet with the aspect ratio (width / height) :math:`1/(3\cos\theta)` of the
    pseudo ground truth the paper's Faster R-CNN was fine-tuned on (§5.2): top at the head, bottom centre
    at the feet. Each person is found with probability ``recall`` (``occluded_recall`` when the feet are
    hidden), times ``height / (min_height · H)`` for boxes shorter than ``min_height`` of the image; each
    edge of a found box moves by a Gaussian of ``noise`` × its height; ``false_positives`` boxes per image
    (Poisson mean) stand at random points of the ground ROI, sized for a person 1.75 m tall there. Boxes
    are clipped to the image (a detector sees what is in it); people whose box misses the image are not
    found. Scores: uniform in [0.5, 1].

    Draws are deterministic per image: the generator is seeded with ``seed`` and a checksum of the image's
    annotations, so results do not depend on the batch size or order.

    Defaults (``docs/training.md``): recall 0.85 and 0.5 for occluded people, from the miss rates of
    fine-tuned two-stage detectors on pedestrians (≈ 15 % on CityPersons' reasonable subset, ≈ 50 % under
    heavy occlusion); small people fade below 5 % of the image height (≈ 19 px at 384 rows, where
    detectors' miss rates climb); 0.5 false positives per image and edges within 5 % of the box height,
    typical of such a detector at a 0.5 score threshold.
    """

    recall: float = 0.85
    occluded_recall: float = 0.5
    min_height: float = 0.05
    false_positives: float = 0.5
    noise: float = 0.05
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("recall", "occluded_recall"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"PseudoDetector.{name} must lie in [0, 1], got {v!r}")
        for name in ("min_height", "false_positives", "noise"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0.0):
                raise ValueError(f"PseudoDetector.{name} must be a finite number >= 0, got {v!r}")

    def boxes(
        self,
        head_points: Tensor,
        feet_points: Tensor,
        camera: g.GroundCamera,
        image_size: tuple[int, int],
        visible: Tensor | None = None,
        bev_size: tuple[int, int] | None = None,
    ) -> Tensor:
        """The boxes of one image: ``(K', 5)`` float64 ``(x1, y1, x2, y2, score)``.

        Args:
            head_points, feet_points: ``(K, 2)`` annotated image points ``(u, v)``.
            camera: the image's camera (batch of 1; its pitch sets the aspect ratio, its geometry the
                false positives).
            image_size: ``(H, W)``.
            visible: ``(K,)`` bool, the feet are visible (default all).
            bev_size: ``(H_B, W_B)`` of the ground ROI for false positives (default ``image_size``).
        """
        H, W = (int(v) for v in image_size)
        head = torch.as_tensor(head_points, dtype=torch.float64).reshape(-1, 2)
        feet = torch.as_tensor(feet_points, dtype=torch.float64).reshape(-1, 2)
        K = len(feet)
        vis = torch.ones(K, dtype=torch.bool) if visible is None else torch.as_tensor(visible).reshape(-1)
        cam = camera.to(torch.float64)
        gen = torch.Generator().manual_seed(self._image_seed(head, feet))
        boxes = pseudo_boxes(head, feet, float(cam.pitch[0]))
        heights = boxes[:, 3] - boxes[:, 1]
        p = torch.where(vis.bool(), torch.tensor(self.recall), torch.tensor(self.occluded_recall)).double()
        if self.min_height > 0:
            p = p * (heights / (self.min_height * H)).clamp(0.0, 1.0)
        found = torch.rand(K, generator=gen, dtype=torch.float64) < p
        jitter = torch.randn(K, 4, generator=gen, dtype=torch.float64) * (self.noise * heights[:, None])
        boxes = (boxes + jitter)[found]
        fp = self._false_positives(cam, (H, W), bev_size or (H, W), gen)
        boxes = torch.cat([boxes, fp])
        x1, y1 = boxes[:, 0].clamp(0, W), boxes[:, 1].clamp(0, H)
        x2, y2 = boxes[:, 2].clamp(0, W), boxes[:, 3].clamp(0, H)
        keep = (x2 > x1) & (y2 > y1)
        scores = 0.5 + 0.5 * torch.rand(len(boxes), generator=gen, dtype=torch.float64)
        return torch.stack([x1, y1, x2, y2, scores], -1)[keep]

    def _image_seed(self, head: Tensor, feet: Tensor) -> int:
        data = torch.cat([head, feet]).to(torch.float32).numpy().tobytes()
        return (zlib.crc32(data) ^ (int(self.seed) * 0x9E3779B1)) & 0x7FFFFFFF

    def _false_positives(
        self,
        cam: g.GroundCamera,
        image_size: tuple[int, int],
        bev_size: tuple[int, int],
        gen: torch.Generator,
    ) -> Tensor:
        n = int(torch.poisson(torch.tensor([float(self.false_positives)]), generator=gen)[0])
        if n == 0:
            return torch.zeros(0, 4, dtype=torch.float64)
        roi = iv_roi_mask(cam, image_size, bev_size)[0, 0]
        where = torch.nonzero(roi)
        if len(where) == 0:
            return torch.zeros(0, 4, dtype=torch.float64)
        pick = where[torch.randint(len(where), (n,), generator=gen)].double()
        feet = torch.stack([pick[:, 1], pick[:, 0]], -1)
        ground, _ = cam.image_to_world(feet[None])
        # a person 1.75 m tall (below a camera that is lower than that: half the camera height)
        tall = min(CC_PLANE_HEIGHT, 0.5 * float(cam.height[0]))
        head, _ = cam.world_to_image(ground, plane_height=tall)
        return pseudo_boxes(head[0], feet, float(cam.pitch[0]))


def pseudo_boxes(head_points: Tensor, feet_points: Tensor, pitch: float) -> Tensor:
    r"""The authors' pseudo ground-truth boxes ``(K, 4)`` from head and feet image points ``(K, 2)``.

    Top at the head's row, bottom at the feet's, centred on the feet's column, width
    ``(v_feet - v_head) / (3 cos θ)`` (aspect ratio :math:`1/(3\cos\theta)`, paper §5.2); the bottom centre
    is the feet point. A height below one pixel is taken as one pixel.
    """
    head = torch.as_tensor(head_points, dtype=torch.float64).reshape(-1, 2)
    feet = torch.as_tensor(feet_points, dtype=torch.float64).reshape(-1, 2)
    h = (feet[:, 1] - head[:, 1]).clamp_min(1.0)
    w = h / (3.0 * math.cos(pitch))
    return torch.stack([feet[:, 0] - w / 2, feet[:, 1] - h, feet[:, 0] + w / 2, feet[:, 1]], -1)


def _pseudo_detections(batch: Mapping[str, Tensor], detector: PseudoDetector) -> list[Tensor]:
    cam = _camera(batch).to(torch.float64)
    size = tuple(batch["image"].shape[-2:])
    bev_size = tuple(batch["bev_map"].shape[-2:])
    out = []
    for b in range(cam.batch_size):
        n = int(batch["num_people"][b])
        vis = batch["feet_visible"][b, :n] if "feet_visible" in batch else None
        out.append(
            detector.boxes(
                batch["head_points"][b, :n], batch["feet_points"][b, :n], cam[b], size, vis, bev_size
            )
        )
    return out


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
    detector: PseudoDetector | None = None,
) -> Tensor:
    """The BEV density ``(B, 1, H_B, W_B)`` that baseline ``name`` (:data:`BASELINES`) predicts for a batch.

    Args:
        name: a key of :data:`BASELINES`.
        batch: the data layer's batch (``head_map``, ``feet_map``, ``bev_map`` for its size, camera keys,
            ``head_points``, ``feet_points``, ``feet_visible``, ``num_people``).
        model: a :class:`sdca_models.network.bevnet.BEVNet` for :data:`MODEL_BASELINES` (run in eval mode).
        plane_height: the head plane of the CC baselines (m).
        sigma: σ (BEV pixels) of ``cc-oracle-points`` and the DET rows.
        magnification: the model's output magnification ``m``.
        detector: the pseudo-detector of the ``det-pseudo`` rows (default :class:`PseudoDetector()`).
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
    if name == "det-pseudo":
        boxes = _pseudo_detections(batch, detector or PseudoDetector())
        return boxes_to_bev_density(boxes, cam, bev_size, sigma)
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
    if name == "det-pseudo-pred-pose":
        boxes = _pseudo_detections(batch, detector or PseudoDetector())
        return boxes_to_bev_density(boxes, pred_cam, bev_size, sigma)
    which = "head" if name == "ivnet-head" else "feet"
    key = f"{which}_map"
    if key not in out:
        raise ValueError(f"baseline {name!r}: the model has no {which} branch (an ablation?)")
    dens = (out[key].detach().cpu().float() / magnification).clamp_min(0.0)
    bev = warp_density(dens, pred_cam, plane_height if which == "head" else 0.0, bev_size)
    return renormalise_to_roi(bev, dens, pred_cam)
