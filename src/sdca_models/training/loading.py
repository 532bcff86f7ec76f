"""A trained BEV-Net from its checkpoint, for inference (``sdca evaluate``, ``demo``, ``analyze``)."""

from __future__ import annotations

import os
from typing import Any

import torch

from sdca_models.network.bevnet import BEVNet, BEVNetConfig
from sdca_models.training.checkpoint import CheckpointError, load_checkpoint

__all__ = ["load_model"]


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[BEVNet, dict[str, Any]]:
    """The BEV-Net stored in a checkpoint (full or weights-only), in eval mode, and the checkpoint."""
    ckpt = load_checkpoint(path, map_location="cpu")
    try:
        mcfg = BEVNetConfig.from_dict(dict(ckpt["model_config"]))
        model = BEVNet(mcfg)
        model.load_state_dict(ckpt["model"])
    except (TypeError, ValueError, RuntimeError, KeyError) as exc:
        raise CheckpointError(f"{path}: the stored model does not build or load: {exc}") from None
    return model.to(device).eval(), ckpt
