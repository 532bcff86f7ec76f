"""Runtime choices of a training run that depend on the machine (CPU instruction set, device)."""

from __future__ import annotations

import torch

__all__ = ["use_channels_last"]


def use_channels_last(requested: bool, device: torch.device) -> bool:
    """Whether the run may put the model and images in ``torch.channels_last`` memory format."""
    return requested
