r"""The multi-task loss of BEV-Net (paper §4.4, eqs. 11-13).

For each heatmap ``i ∈ {head, feet, BEV}`` with network output :math:`\hat M_i` (magnified) and ground
truth :math:`M_i` (people per pixel, not magnified):

.. math::
    L_i = \mathrm{MSE}(\hat M_i, m M_i) + \alpha\, \mathrm{MSE}\big(g(\hat M_i / m),\ g(M_i)\big),
    \qquad g(A) = \textstyle\sum_{u,v} A_{u,v},   \qquad (11)

with ``m =`` :data:`MAGNIFICATION` ``= 100`` and ``α = 1.25e-6``; the first MSE is the mean over every
pixel of the batch, the second the mean over the images of the squared count error. The pose loss is

.. math:: L_\text{pose} = \lambda_\text{angle} \overline{(\hat\theta - \theta)^2}
          + \lambda_\text{height} \overline{(\hat h - h)^2}   \qquad (12)

(means over the batch; radians and metres), and the total

.. math:: L = \lambda_\text{BEV} L_\text{BEV} + \lambda_\text{head} L_\text{head}
          + \lambda_\text{feet} L_\text{feet} + \lambda_\text{pose} L_\text{pose}   \qquad (13)

with the paper's ``λ_BEV = 8``, ``λ_head = λ_feet = 1``, ``λ_angle = 2``, ``λ_height = 0.02`` and
``λ_pose = 1`` (the paper has no weight on ``L_pose``; it is here so a stage can switch the term off).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass

import torch
from torch import Tensor, nn

__all__ = [
    "LOSS_TERMS",
    "MAGNIFICATION",
    "BEVNetLoss",
    "LossWeights",
    "bevnet_loss",
    "heatmap_loss",
    "pose_loss",
]

#: The magnification ``m`` of the ground-truth heatmaps in the loss of §4.4: the network predicts
#: ``m`` × people per pixel.
MAGNIFICATION: float = 100.0

#: Keys of the dict returned by :func:`bevnet_loss`, in logging order.
LOSS_TERMS: tuple[str, ...] = (
    "loss",
    "bev",
    "head",
    "feet",
    "pose",
    "bev_mse",
    "bev_count",
    "head_mse",
    "head_count",
    "feet_mse",
    "feet_count",
    "pose_angle",
    "pose_height",
)


@dataclass(frozen=True)
class LossWeights:
    """Every constant of the loss, eqs. (11)-(13) (paper §4.4 defaults)."""

    magnification: float = MAGNIFICATION
    alpha: float = 1.25e-6
    bev: float = 8.0
    head: float = 1.0
    feet: float = 1.0
    pose: float = 1.0
    angle: float = 2.0
    height: float = 0.02

    def __post_init__(self) -> None:
        for k, v in asdict(self).items():
            if not (isinstance(v, int | float) and v >= 0 and v == v and v != float("inf")):
                raise ValueError(f"LossWeights.{k} must be a finite number >= 0, got {v!r}")
        if self.magnification <= 0:
            raise ValueError(f"LossWeights.magnification must be > 0, got {self.magnification!r}")


def _check_pair(pred: Tensor, target: Tensor, name: str) -> None:
    if not isinstance(pred, Tensor) or not isinstance(target, Tensor):
        raise TypeError(f"{name}: prediction and target must be tensors")
    if pred.shape != target.shape or pred.dim() < 2:
        raise ValueError(
            f"{name}: prediction {tuple(pred.shape)} and target {tuple(target.shape)} must have one shape "
            "(B, ...) with a batch axis"
        )
    if not (pred.is_floating_point() and target.is_floating_point()):
        raise TypeError(
            f"{name}: prediction and target must be floating point, got {pred.dtype}, {target.dtype}"
        )


def heatmap_loss(
    pred: Tensor, target: Tensor, magnification: float = MAGNIFICATION, alpha: float = 1.25e-6
) -> tuple[Tensor, Tensor, Tensor]:
    r"""``L_i`` of one heatmap, eq. (11):
    :math:`\mathrm{MSE}(\hat M, mM) + \alpha\,\mathrm{MSE}(g(\hat M/m), g(M))`.

    Args:
        pred: magnified prediction :math:`\hat M` ``(B, 1, H, W)`` (any ``(B, ...)``).
        target: ground truth :math:`M`, people per pixel, same shape.
        magnification: ``m``.
        alpha: weight of the count term.

    Returns:
        ``(L_i, pixel MSE, count MSE)``; the count MSE is in people² (unweighted by ``α``).
    """
    _check_pair(pred, target, "heatmap_loss")
    mse = torch.mean((pred - magnification * target) ** 2)
    count_pred = (pred / magnification).flatten(1).sum(1)
    count = target.flatten(1).sum(1)
    count_mse = torch.mean((count_pred - count) ** 2)
    return mse + alpha * count_mse, mse, count_mse


def pose_loss(
    height_pred: Tensor,
    pitch_pred: Tensor,
    height: Tensor,
    pitch: Tensor,
    lambda_angle: float = 2.0,
    lambda_height: float = 0.02,
) -> tuple[Tensor, Tensor, Tensor]:
    r"""``L_pose = λ_angle mean((θ̂ − θ)²) + λ_height mean((ĥ − h)²)``, eq. (12); inputs ``(B,)``, rad and m.

    Returns:
        ``(L_pose, angle MSE (rad²), height MSE (m²))``.
    """
    for name, p, t in (("height", height_pred, height), ("pitch", pitch_pred, pitch)):
        if p.shape != t.shape or p.dim() != 1:
            raise ValueError(
                f"pose_loss: predicted and true {name} must both be (B,), "
                f"got {tuple(p.shape)}, {tuple(t.shape)}"
            )
    angle = torch.mean((pitch_pred - pitch) ** 2)
    h = torch.mean((height_pred - height) ** 2)
    return lambda_angle * angle + lambda_height * h, angle, h


def bevnet_loss(
    outputs: Mapping[str, Tensor], batch: Mapping[str, Tensor], weights: LossWeights | None = None
) -> dict[str, Tensor]:
    """The total loss of BEV-Net, eq. (13), and every term, each a 0-d tensor (keys :data:`LOSS_TERMS`).

    Args:
        outputs: :meth:`BEVNet.forward`'s dict: magnified ``bev_map``, ``head_map``,
            ``feet_map`` (a map the model does not produce — an ablated branch — is skipped), ``height``,
            ``pitch``.
        batch: the data layer's batch (``docs`` batch contract): ``bev_map``, ``head_map``,
            ``feet_map`` (not magnified), ``camera_height`` (m), ``camera_angle`` (rad).
        weights: the constants; paper defaults.

    Returns:
        ``loss`` (the weighted total), ``bev``/``head``/``feet`` (each ``L_i``), ``pose`` (``L_pose``,
        with ``λ_angle``, ``λ_height`` applied), and the unweighted parts ``{i}_mse``, ``{i}_count``,
        ``pose_angle`` (rad²), ``pose_height`` (m²). Terms of absent branches are 0 (and add nothing).
    """
    w = weights or LossWeights()
    ref = outputs["bev_map"]
    zero = ref.new_zeros(())
    out: dict[str, Tensor] = {k: zero for k in LOSS_TERMS}
    total = zero
    for name, lam in (("bev", w.bev), ("head", w.head), ("feet", w.feet)):
        key = f"{name}_map"
        if key not in outputs:
            continue
        if key not in batch:
            raise KeyError(f"bevnet_loss: the model predicts {key!r} but the batch has no {key!r}")
        li, mse, cnt = heatmap_loss(outputs[key], batch[key].to(outputs[key].dtype), w.magnification, w.alpha)
        out[name], out[f"{name}_mse"], out[f"{name}_count"] = li, mse, cnt
        total = total + lam * li
    h_true = batch["camera_height"].to(outputs["height"].dtype).reshape(-1)
    p_true = batch["camera_angle"].to(outputs["pitch"].dtype).reshape(-1)
    lp, angle, height = pose_loss(outputs["height"], outputs["pitch"], h_true, p_true, w.angle, w.height)
    out["pose"], out["pose_angle"], out["pose_height"] = lp, angle, height
    out["loss"] = total + w.pose * lp
    return out


class BEVNetLoss(nn.Module):
    """Module wrapper of :func:`bevnet_loss`; keyword arguments are :class:`LossWeights` fields."""

    def __init__(self, weights: LossWeights | None = None, **kwargs: float) -> None:
        super().__init__()
        if weights is not None and kwargs:
            raise ValueError("pass either a LossWeights or keyword weights, not both")
        self.weights = weights or LossWeights(**kwargs)

    def forward(self, outputs: Mapping[str, Tensor], batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        return bevnet_loss(outputs, batch, self.weights)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v:g}" for k, v in asdict(self.weights).items())
