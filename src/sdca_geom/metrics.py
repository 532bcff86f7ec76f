r"""The SDCA evaluation protocol of BEV-Net (paper §3.4, Table 1).

* :func:`chamfer_distance` (paper eq. 6): localisation error ``D`` in metres between predicted and
  ground-truth people; ``D_n = D / (2 d_0)``.
* :func:`mask_iou`: IoU of the local-risk masks, per image.
* :func:`evaluate_sdca`: the four Table 1 columns per image — BEV heatmap MSE, Chamfer ``D`` (and
  ``D_n``), local-risk IoU and the global-risk squared error — from predicted and ground-truth BEV maps and
  the BEV geometry.
* :class:`SDCAAccumulator`: per-image rows over a data set and their means (the Table 1 numbers).

Every choice the paper leaves open (empty point sets, which ground-truth set, peak ties, the disc) is
listed in ``docs/protocol.md``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import torch
from torch import Tensor

from ._checks import check_nonnegative, check_number, check_same, check_tensor, check_value
from .camera import GroundCamera
from .heatmaps import MAP_SHAPE, _validity, heatmap_peaks
from .risk import _check_distance, _disc_sum, _scale_tensor

__all__ = ["TABLE1_COLUMNS", "SDCAAccumulator", "chamfer_distance", "evaluate_sdca", "mask_iou"]

#: Default cost (metres) of a point set compared with an empty one (see :func:`chamfer_distance`).
EMPTY_DISTANCE = 10.0

# Keep memory of one block of pairwise distances bounded (noisy predictions can have 10^4 peaks).
_BLOCK = 1 << 22


def _check_set(p: Tensor, name: str) -> None:
    check_tensor(p, name, ["K", "2"], dtype="floating")
    check_value(torch.isfinite(p), f"{name} must be finite")


def _nearest(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Distance from each point of ``a`` to its nearest in ``b`` and vice versa (both non-empty)."""
    rows = max(1, _BLOCK // b.shape[0])
    a_min, b_min = [], None
    for start in range(0, a.shape[0], rows):
        d = torch.linalg.vector_norm(a[start : start + rows].unsqueeze(1) - b.unsqueeze(0), dim=-1)
        a_min.append(d.amin(dim=1))
        col = d.amin(dim=0)
        b_min = col if b_min is None else torch.minimum(b_min, col)
    return torch.cat(a_min), b_min


def chamfer_distance(pred: Tensor, gt: Tensor, empty_distance: float = EMPTY_DISTANCE) -> Tensor:
    r"""Chamfer distance between two sets of ground-plane points, in metres (paper eq. 6).

    .. math::
        D(\hat X, X) = \frac{1}{M}\sum_i \min_j \lVert \hat x_i - x_j\rVert
                     + \frac{1}{N}\sum_j \min_i \lVert \hat x_i - x_j\rVert

    The normalised distance of the paper is ``D_n = D / (2 d_0)``.

    Empty sets (the paper leaves them undefined): two empty sets give 0; one empty set against a
    non-empty one gives ``empty_distance`` (10 m by default), as if each point of the non-empty set had
    its nearest neighbour that far away while the empty side's mean over nothing adds 0. It is a fixed
    number of metres, so predicting nobody scores the same wherever the camera stands, and it is worse
    than the errors of every method in Table 1 except CSP's. ``float('inf')`` gives the strict limit.

    Symmetric, zero for identical sets, invariant to a common translation or rotation; differentiable with
    respect to both sets where the nearest neighbours are unique and distinct.

    Args:
        pred: ``(M, 2)`` predicted world points ``(x, y)`` in metres.
        gt: ``(N, 2)`` ground-truth world points, same dtype and device.
        empty_distance: metres charged when exactly one set is empty, ``>= 0``.

    Returns:
        0-d tensor in the dtype of the points.

    Example:
        >>> a = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
        >>> b = torch.tensor([[0.0, 1.0]])
        >>> round(float(chamfer_distance(a, b)), 6)  # (1 + √2) / 2 + 1
        2.207107
    """
    _check_set(pred, "pred")
    _check_set(gt, "gt")
    check_same(pred=pred, gt=gt)
    empty_distance = check_number(
        empty_distance, "empty_distance", ge=0, finite=False, what="a non-negative number of metres"
    )
    M, N = pred.shape[0], gt.shape[0]
    if M == 0 and N == 0:
        return pred.new_zeros(())
    if M == 0 or N == 0:
        return pred.new_full((), float(empty_distance))
    p_min, g_min = _nearest(pred, gt)
    return p_min.mean() + g_min.mean()


def mask_iou(pred_mask: Tensor, gt_mask: Tensor) -> Tensor:
    """Intersection over union of two batches of bool masks, per image; 1 where both are empty.

    Args:
        pred_mask, gt_mask: ``(B, 1, H, W)`` (or any ``(B, ...)``) bool tensors of one shape.

    Returns:
        ``(B,)`` float64 in ``[0, 1]``; empty for an empty batch.

    Example:
        >>> a = torch.tensor([[True, True, False, False], [False, False, False, False]])
        >>> b = torch.tensor([[False, True, True, False], [False, False, False, False]])
        >>> mask_iou(a, b).tolist()  # one pixel of three; both empty
        [0.3333333333333333, 1.0]
    """
    check_tensor(pred_mask, "pred_mask", ["B", "..."], dtype="bool")
    check_tensor(gt_mask, "gt_mask", ["B", "..."], dtype="bool")
    if pred_mask.shape != gt_mask.shape:
        raise ValueError(
            f"pred_mask and gt_mask must have one shape, got {tuple(pred_mask.shape)} "
            f"and {tuple(gt_mask.shape)}"
        )
    # Per image: one row each (a reshape to (B, -1) is ambiguous for B = 0, flatten is not).
    rows = (lambda m: m.flatten(1)) if pred_mask.dim() > 1 else (lambda m: m.unsqueeze(1))
    inter = rows(pred_mask & gt_mask).sum(1).to(torch.float64)
    union = rows(pred_mask | gt_mask).sum(1).to(torch.float64)
    return torch.where(union > 0, inter / union.clamp_min(1.0), torch.ones_like(union))


def _check_bev_pair(pred: Tensor, target: Tensor) -> None:
    dims = check_tensor(pred, "pred", MAP_SHAPE, dtype="floating")
    check_tensor(target, "target", MAP_SHAPE, dtype="floating", sizes=dims)
    if pred.device != target.device:
        raise ValueError(f"pred is on {pred.device} but target is on {target.device}")
    for name, x in (("pred", pred), ("target", target)):
        check_value(torch.isfinite(x), f"{name} must be finite (no NaN or inf)")
        check_nonnegative(
            " (a density of people per BEV pixel; clamp a model's output at 0 first)", **{name: x}
        )


def _geometry(
    camera: GroundCamera | None,
    scale: float | Tensor | None,
    world_from_bev: Tensor | None,
    batch: int,
    bev_size: tuple[int, int],
    device: torch.device,
) -> tuple[Tensor, Tensor | None]:
    """Resolve ``(scale (B,), world_from_bev (B, 3, 3) or None)`` in float64."""
    H, W = bev_size
    if camera is not None:
        if scale is not None or world_from_bev is not None:
            raise ValueError("pass either camera or scale/world_from_bev, not both")
        if not isinstance(camera, GroundCamera):
            raise TypeError(f"camera must be a GroundCamera, got {type(camera).__name__}")
        if camera.batch_size not in (1, batch):
            raise ValueError(f"camera has batch size {camera.batch_size} but the maps have {batch}")
        cam = camera.to(device=device, dtype=torch.float64)
        s = cam.bev_scale(H).expand(batch)
        return _scale_tensor(s, batch, device), cam.world_from_bev((H, W)).expand(batch, 3, 3)
    if world_from_bev is not None:
        check_tensor(world_from_bev, "world_from_bev", dtype="floating")
        T = world_from_bev.detach().to(device=device, dtype=torch.float64)
        if T.dim() == 2:
            T = T.unsqueeze(0)
        if T.shape[-2:] != (3, 3) or T.shape[0] not in (1, batch):
            raise ValueError(f"world_from_bev must have shape (B, 3, 3), B = {batch}, got {tuple(T.shape)}")
        check_value(torch.isfinite(T), "world_from_bev must be finite")
        T = T.expand(batch, 3, 3)
        # _W T_B = [[0, -s, .], [-s, 0, .], [0, 0, 1]] (supplement eq. S7): the scale is -T[0, 1].
        s_T = _scale_tensor(-T[:, 0, 1], batch, device)
        if scale is not None:
            s = _scale_tensor(scale, batch, device)
            check_value(
                torch.isclose(s, s_T, rtol=1e-6, atol=0),
                "scale disagrees with world_from_bev's (-world_from_bev[:, 0, 1])",
                lambda: f"got {s.tolist()} and {s_T.tolist()}",
            )
        return s_T, T
    if scale is None:
        raise ValueError("evaluate_sdca needs the BEV geometry: pass camera, scale or world_from_bev")
    return _scale_tensor(scale, batch, device), None


def _to_world(uv: Tensor, scale: Tensor, T: Tensor | None, bev_size: tuple[int, int]) -> Tensor:
    """BEV pixels ``(K, 2)`` → world metres through ``T`` (or ``x = s(H/2 - v), y = s(W/2 - u)``)."""
    uv = uv.to(torch.float64)
    if T is None:
        H, W = bev_size
        return torch.stack([scale * (H / 2 - uv[:, 1]), scale * (W / 2 - uv[:, 0])], dim=-1)
    return uv @ T[:2, :2].T + T[:2, 2]


#: The per-image values returned by :func:`evaluate_sdca` that the accumulator averages, with the name of
#: the Table 1 column (and its unit) each mean reports.
TABLE1_COLUMNS = {
    "bev_mse": ("BEV heatmap MSE ×1e-7", 1e7),
    "chamfer": ("Chamfer D (m)", 1.0),
    "chamfer_n": ("D_n %", 100.0),
    "risk_iou": ("Local risk IoU %", 100.0),
    "global_risk_se": ("Global risk MSE ×1e-4", 1e4),
}


def evaluate_sdca(
    pred: Tensor,
    target: Tensor,
    camera: GroundCamera | None = None,
    *,
    scale: float | Tensor | None = None,
    world_from_bev: Tensor | None = None,
    gt_points: Tensor | None = None,
    gt_valid: Tensor | None = None,
    safe_distance: float = 1.5,
    risk_threshold: float = 1.8,
    nms_size: int = 5,
    peak_threshold: float = 1e-3,
    empty_distance: float = EMPTY_DISTANCE,
    roi_mask: Tensor | None = None,
    details: bool = False,
) -> dict[str, Tensor | list[Tensor]]:
    r"""Score a batch of predicted BEV maps against ground truth: the four Table 1 columns, per image.

    * ``bev_mse``: pixel-wise mean of ``(pred - target)²`` over the map, on unmagnified maps (people per
      BEV pixel; divide a model's output by its training magnification first).
    * ``chamfer`` (m) and ``chamfer_n = chamfer / (2 d_0)``: predicted people are the peaks of ``pred``
      (:func:`heatmap_peaks`, ``nms_size``, ``peak_threshold``) mapped to the ground by the BEV geometry;
      ground-truth people are the peaks of ``target`` by default, or ``gt_points`` when given (those whose
      BEV position falls inside the map, the rule of :func:`sdca_geom.render_heatmap`).
      Empty sets: :func:`chamfer_distance`.
    * ``risk_iou``: IoU of the masks ``risk_map(·) >= risk_threshold`` of both maps (1 when both empty).
    * ``global_risk_pred``, ``global_risk_gt`` (people in violation per m², :func:`sdca_geom.global_risk`)
      and their squared error ``global_risk_se``, whose mean over a data set is the "global risk MSE".

    Both maps live on one BEV grid, the ground truth's: give its geometry as a ``camera`` (the
    ground-truth pose and intrinsics of the image the BEV map was built for), or as ``scale`` with
    optionally ``world_from_bev``. With ``scale`` alone the world frame's origin is arbitrary, which the
    Chamfer distance does not see, so ``gt_points`` then needs ``world_from_bev`` or ``camera``.

    All values are computed in float64 without gradients.

    Args:
        pred: ``(B, 1, H_B, W_B)`` predicted BEV maps, finite and non-negative.
        target: ``(B, 1, H_B, W_B)`` ground-truth BEV maps, finite and non-negative.
        camera: ``B`` (or one) :class:`GroundCamera` of the ground truth.
        scale: metres per BEV pixel, number or ``(B,)``, instead of ``camera``.
        world_from_bev: ``(B, 3, 3)`` :math:`{}_W T_B`, instead of ``camera``.
        gt_points: optional ``(B, N, 2)`` ground-truth world points ``(x, y)`` in metres.
        gt_valid: ``(B, N)`` bool mask or ``(B,)`` counts for ``gt_points`` (default: all valid).
        safe_distance: ``d_0``, metres. risk_threshold: ``r_0``. nms_size, peak_threshold: peak extraction.
        empty_distance: Chamfer value when exactly one set is empty, metres.
        roi_mask: optional ``(B, 1, H_B, W_B)`` bool visible-ground mask: global risk per m² of visible
            ground instead of the whole canvas (not the paper's default).
        details: also return the point sets (``pred_points``, ``gt_points``: lists of ``(K, 2)`` metres)
            and the risk masks (``pred_risk_mask``, ``gt_risk_mask``).

    Returns:
        dict of ``(B,)`` float64 tensors: ``bev_mse``, ``chamfer``, ``chamfer_n``, ``risk_iou``,
        ``global_risk_pred``, ``global_risk_gt``, ``global_risk_se``, ``num_pred``, ``num_gt``, ``scale``
        (plus the ``details``).

    Raises:
        TypeError / ValueError: shapes or batch sizes that differ, NaN/inf or negative maps, a zero,
        negative or non-finite scale, a missing or doubly given geometry.
    """
    _check_bev_pair(pred, target)
    B, _, H, W = pred.shape
    d0 = _check_distance(safe_distance)
    risk_threshold = check_number(risk_threshold, "risk_threshold")
    dev = pred.device
    s, T = _geometry(camera, scale, world_from_bev, B, (H, W), dev)

    with torch.no_grad():
        both = torch.cat([pred.detach(), target.detach()], dim=1).to(torch.float64)
        p64, t64 = both[:, 0:1], both[:, 1:2]
        mse = (p64 - t64).pow(2).mean(dim=(1, 2, 3))

        # Both maps share each image's disc: one kernel FFT for the pair.
        risk = _disc_sum(both, (d0 / s) ** 2).clamp_min(0.0)
        masks = risk >= risk_threshold
        pm, gm = masks[:, 0:1], masks[:, 1:2]
        iou = mask_iou(pm, gm)
        area = s * s * (H * W)
        if roi_mask is not None:
            check_tensor(roi_mask, "roi_mask", MAP_SHAPE, dtype="bool", sizes={"B": B, "H": H, "W": W})
            area = s * s * roi_mask.to(dev).sum(dim=(1, 2, 3)).to(torch.float64)
        g_pred = _safe_div((p64 * pm).sum(dim=(1, 2, 3)), area)
        g_gt = _safe_div((t64 * gm).sum(dim=(1, 2, 3)), area)

        # Peaks in the maps' own dtype: widening to float64 changes no comparison, only the cost.
        pred_pk = heatmap_peaks(pred.detach(), nms_size, peak_threshold)
        if gt_points is None:
            gt_sets = [
                _to_world(q, s[b], None if T is None else T[b], (H, W))
                for b, q in enumerate(heatmap_peaks(target.detach(), nms_size, peak_threshold))
            ]
        else:
            gt_sets = _gt_sets(gt_points, gt_valid, T, B, (H, W), dev)
        pred_sets = [_to_world(q, s[b], None if T is None else T[b], (H, W)) for b, q in enumerate(pred_pk)]
        chamfer = (
            torch.stack(
                [chamfer_distance(p, g, empty_distance) for p, g in zip(pred_sets, gt_sets, strict=True)]
            )
            if B > 0
            else torch.zeros(0, dtype=torch.float64, device=dev)
        )

    out: dict[str, Tensor | list[Tensor]] = {
        "bev_mse": mse,
        "chamfer": chamfer,
        "chamfer_n": chamfer / (2.0 * d0),
        "risk_iou": iou,
        "global_risk_pred": g_pred,
        "global_risk_gt": g_gt,
        "global_risk_se": (g_pred - g_gt) ** 2,
        "num_pred": torch.tensor([len(p) for p in pred_sets], dtype=torch.float64, device=dev),
        "num_gt": torch.tensor([len(g) for g in gt_sets], dtype=torch.float64, device=dev),
        "scale": s,
    }
    if details:
        out.update(pred_points=pred_sets, gt_points=gt_sets, pred_risk_mask=pm, gt_risk_mask=gm)
    return out


def _safe_div(num: Tensor, den: Tensor) -> Tensor:
    # An empty visible region (roi_mask) holds no violations: 0, not NaN.
    return torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(num))


def _gt_sets(
    gt_points: Tensor,
    gt_valid: Tensor | None,
    T: Tensor | None,
    B: int,
    bev_size: tuple[int, int],
    device: torch.device,
) -> list[Tensor]:
    if T is None:
        raise ValueError("gt_points are world metres: pass camera or world_from_bev to place them on the map")
    check_tensor(gt_points, "gt_points", ["B", "N", "2"], dtype="floating", sizes={"B": B})
    mask = _validity(gt_valid, B, gt_points.shape[1], device)
    pts = gt_points.detach().to(device=device, dtype=torch.float64)
    check_value(torch.isfinite(pts).all(dim=-1) | ~mask, "gt_points must be finite where valid")
    H, W = bev_size
    # BEV pixel of each point: invert the 2x2 part of the affine _W T_B.
    uv = torch.linalg.solve(T[:, :2, :2], (pts.nan_to_num() - T[:, None, :2, 2]).transpose(1, 2)).transpose(
        1, 2
    )
    inside = (
        mask & (uv[..., 0] >= -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < H - 0.5)
    )
    return [pts[b][inside[b]] for b in range(B)]


class SDCAAccumulator:
    """Collects per-image results of :func:`evaluate_sdca` over a data set and gives the means.

    The means of ``bev_mse``, ``chamfer``, ``chamfer_n`` and ``risk_iou`` are Table 1's first columns;
    the mean of ``global_risk_se`` is its global risk MSE. Every image counts once (all BEV maps have one
    size, so the mean of per-image MSEs is the pixel-wise MSE over the set).

    Example:
        >>> from sdca_geom import render_heatmap
        >>> target = render_heatmap(torch.tensor([[[10.0, 12.0]], [[20.0, 5.0]]]), (32, 32))
        >>> pred = target.roll(1, dims=-1)  # every person one BEV pixel to the right
        >>> acc = SDCAAccumulator()
        >>> acc.update(evaluate_sdca(pred, target, scale=0.1), ids=["s001/0", "s001/1"])
        >>> means = acc.compute()
        >>> means["num_images"], round(means["chamfer"], 6)  # 0.1 m each way
        (2, 0.2)
    """

    KEYS = (
        "bev_mse",
        "chamfer",
        "chamfer_n",
        "risk_iou",
        "global_risk_pred",
        "global_risk_gt",
        "global_risk_se",
        "num_pred",
        "num_gt",
    )

    def __init__(self) -> None:
        self._rows: list[dict[str, object]] = []

    def __len__(self) -> int:
        return len(self._rows)

    def reset(self) -> None:
        self._rows = []

    def update(self, result: Mapping[str, Tensor], ids: Iterable[object] | None = None) -> None:
        """Add the images of one :func:`evaluate_sdca` result; ``ids`` name them in :meth:`rows`."""
        missing = [k for k in self.KEYS if k not in result]
        if missing:
            raise KeyError(f"result lacks {missing}: pass the dict returned by evaluate_sdca")
        cols = {k: result[k].detach().cpu().to(torch.float64).tolist() for k in self.KEYS}
        n = len(cols["bev_mse"])
        if any(len(v) != n for v in cols.values()):
            raise ValueError("every per-image value of the result must have the same batch size")
        ids = list(ids) if ids is not None else list(range(len(self._rows), len(self._rows) + n))
        if len(ids) != n:
            raise ValueError(f"ids names {len(ids)} images but the result holds {n}")
        for i in range(n):
            self._rows.append({"id": ids[i], **{k: cols[k][i] for k in self.KEYS}})

    def merge(self, other: SDCAAccumulator) -> None:
        """Add another accumulator's images (e.g. from another worker)."""
        self._rows.extend(dict(r) for r in other._rows)

    def rows(self) -> list[dict[str, object]]:
        """One dict per image (``id`` and the per-image values), e.g. for a CSV."""
        return [dict(r) for r in self._rows]

    def compute(self) -> dict[str, float]:
        """Means over the images: the per-image keys, plus ``global_risk_mse`` and ``num_images``."""
        if not self._rows:
            raise ValueError("no images accumulated: call update() first")
        n = len(self._rows)
        means = {k: math.fsum(float(r[k]) for r in self._rows) / n for k in self.KEYS}
        means["global_risk_mse"] = means["global_risk_se"]
        means["num_images"] = n
        return means

    def table1(self) -> dict[str, float]:
        """The means in Table 1's units: MSE ×1e-7, D in m, D_n in %, IoU in %, global risk MSE ×1e-4."""
        m = self.compute()
        return {label: m[key] * factor for key, (label, factor) in TABLE1_COLUMNS.items()}
