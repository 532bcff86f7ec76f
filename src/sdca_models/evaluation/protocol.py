"""The settings of the SDCA evaluation protocol (paper §5.2) as this package scores it."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["EvalConfig"]


@dataclass
class EvalConfig:
    """How validation (and ``sdca evaluate``) scores the BEV maps with :func:`sdca_geom.evaluate_sdca`.

    Attributes:
        teacher_forcing: warp with the ground-truth pose (a diagnostic; the default predicts the pose).
        gt_from: ``"points"`` (ground truth = the annotated feet world points) or ``"peaks"`` (the peaks
            of the ground-truth BEV map).
        safe_distance, risk_threshold, nms_size, peak_threshold: the protocol's constants.
    """

    teacher_forcing: bool = False
    gt_from: str = "points"
    safe_distance: float = 1.5
    risk_threshold: float = 1.8
    nms_size: int = 5
    peak_threshold: float = 1e-3
