"""The ``roi_mask`` key of a scene file: the BEV pixels seen by the image (shared by the generator and the
builder)."""

from __future__ import annotations

import numpy as np
import torch

import sdca_geom as g

__all__ = ["roi_mask"]


def roi_mask(cam: g.GroundCamera, image_size: tuple[int, int], bev_size: tuple[int, int]) -> np.ndarray:
    """``(B, 1, H_B, W_B)`` uint8: 1 where a BEV pixel's ground point is seen by the image.

    :func:`sdca_geom.bev_roi_mask`: in front of the camera and inside the image's pixel-centre rectangle
    ``[0, W - 1] × [0, H - 1]``.
    """
    mask, _ = g.bev_roi_mask(*cam.as_tuple(), image_size, bev_size)
    return mask.reshape(-1, 1, *bev_size).to(torch.uint8).numpy()
