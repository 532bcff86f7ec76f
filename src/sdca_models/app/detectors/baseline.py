r"""The ``det-hog`` row of Table 1: HOG boxes of the batch images → feet → BEV, through the evaluation room's
adapter.

The evaluation room may not import the application room (``docs/architecture.md``), so the detector is
plugged in from here: :func:`hog_boxes` is a *box source* (a batch of the data layer in, one ``(K_b, 5)``
tensor of boxes per image out), and :func:`det_hog_predictor` feeds it to
:func:`sdca_models.evaluation.baselines.boxes_to_bev_density` — the DET pipeline of the paper (§5.2): the
bottom centre of each box is the feet, mapped to the BEV by :math:`{}_I H_B^{-1}` of the ground-truth pose
and rendered as σ-Gaussians like the ground truth. The result is a predictor for
:func:`sdca_models.evaluation.evaluate.evaluate`, as ``baseline_predictor`` makes for the other rows.

The detector sees what a user's camera would give it: the batch image de-normalised (ImageNet mean and
std undone) to uint8 RGB.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = ["APP_BASELINES", "DET_HOG_DEFAULTS", "batch_images_uint8", "det_hog_predictor", "hog_boxes"]

#: Baselines that the application room supplies (name → one-line description), beside
#: :data:`sdca_models.evaluation.baselines.BASELINES`.
APP_BASELINES: dict[str, str] = {
    "det-hog": "OpenCV's HOG people detector on the image (upscaled 3x, the [detect] extra), feet at the "
    "bottom centre of its boxes, BEV with the GT pose (docs/application.md: its recall)",
}

#: The detector settings of the ``det-hog`` row (``docs/application.md`` gives the measurements behind them).
DET_HOG_DEFAULTS: dict[str, Any] = {"upscale": 3.0, "win_stride": 8, "scale": 1.05, "min_score": 0.0}


def batch_images_uint8(batch: Mapping[str, Tensor]) -> np.ndarray:
    """The batch's ImageNet-normalised images ``(B, 3, H, W)`` as ``(B, H, W, 3)`` uint8 RGB (rounded)."""
    from sdca_models.data import IMAGENET_MEAN, IMAGENET_STD

    img = batch["image"].detach().cpu().float()
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    rgb = ((img * std + mean).clamp(0, 1) * 255).round().to(torch.uint8)
    return np.ascontiguousarray(rgb.permute(0, 2, 3, 1).numpy())


def hog_boxes(batch: Mapping[str, Tensor], **options: Any) -> list[Tensor]:
    """The box source of ``det-hog``: HOG boxes ``(K_b, 5)`` float64 per image of a batch, image pixels.

    Args:
        batch: the data layer's batch (``image`` ImageNet-normalised ``(B, 3, H, W)``).
        options: :func:`sdca_models.app.detectors.hog.detect_people` keywords (default
            :data:`DET_HOG_DEFAULTS`).
    """
    from sdca_models.app.detectors.hog import detect_people

    opts = {**DET_HOG_DEFAULTS, **options}
    return [torch.from_numpy(detect_people(im, **opts)).double() for im in batch_images_uint8(batch)]


def det_hog_predictor(
    *, sigma: float = 5.0, score_threshold: float | None = None, **options: Any
) -> Callable[[Mapping[str, Tensor]], Tensor]:
    """A predictor (batch → BEV density ``(B, 1, H_B, W_B)``) for the ``det-hog`` row.

    Args:
        sigma: σ of the BEV Gaussians (BEV pixels), as the other DET rows.
        score_threshold: the lowest box score kept (default: the detector's ``min_score``; the adapter's
            own default of 0.5 is meant for probabilities, HOG's scores are SVM margins).
        options: detector keywords (:data:`DET_HOG_DEFAULTS`).

    Raises:
        ImportError: OpenCV missing (one line naming ``pip install 'sdca[detect]'``), at the call.
    """
    from sdca_models.app.detectors.hog import _cv2
    from sdca_models.data import camera_from_batch
    from sdca_models.evaluation.baselines import boxes_to_bev_density

    _cv2()  # fail before the evaluation starts, not on its first batch
    opts = {**DET_HOG_DEFAULTS, **options}
    thr = float(opts["min_score"] if score_threshold is None else score_threshold)

    @torch.no_grad()
    def predict(batch: Mapping[str, Tensor]) -> Tensor:
        boxes = hog_boxes(batch, **opts)
        bev_size = tuple(batch["bev_map"].shape[-2:])
        return boxes_to_bev_density(boxes, camera_from_batch(batch), bev_size, sigma, score_threshold=thr)

    return predict
