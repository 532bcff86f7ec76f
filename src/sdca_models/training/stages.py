"""The staged recipe of paper §5.1 as a pure function: what global epoch ``e`` of a run does
(:func:`plan_epoch`: stage, trainable branches, loss weights, learning-rate epoch, best tracking)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from sdca_models.network.bevnet import BRANCHES
from sdca_models.network.losses import LossWeights
from sdca_models.training.config import ConfigError, StageConfig, TrainConfig

__all__ = ["EpochPlan", "plan_epoch"]


@dataclass(frozen=True)
class EpochPlan:
    """What epoch ``epoch`` (global, 0-based) does."""

    epoch: int
    stage_index: int
    stage: StageConfig
    epoch_in_stage: int
    trainable: tuple[str, ...]  #: in :data:`~sdca_models.network.bevnet.BRANCHES` order
    lr_epoch: int  #: epochs since the learning-rate schedule (re)started
    weights: LossWeights
    track_best: bool
    last_of_stage: bool


def plan_epoch(cfg: TrainConfig, epoch: int) -> EpochPlan:
    """The stage, trainable branches, loss weights and learning-rate epoch of global ``epoch``."""
    if not 0 <= epoch < cfg.total_epochs:
        raise ValueError(f"epoch {epoch} outside the run's {cfg.total_epochs} epochs")
    start, lr_start = 0, 0
    for i, s in enumerate(cfg.stages):
        if s.restart_lr and s.epochs > 0 and start <= epoch:
            lr_start = start
        if epoch < start + s.epochs:
            e = epoch - start
            trainable = list(s.train)
            for g, group in enumerate(s.unfreeze):
                if e >= (g + 1) * s.unfreeze_every:
                    trainable += [n for n in group if n not in trainable]
            weights = dataclasses.replace(cfg.loss, **s.loss)
            if "bev" in trainable and weights.bev == 0:
                raise ConfigError(
                    f"stages.{i} ({s.name!r}) trains the BEV branch but its BEV loss weight is 0"
                )
            track = s.track_best if s.track_best is not None else weights.bev > 0
            return EpochPlan(
                epoch,
                i,
                s,
                e,
                tuple(n for n in BRANCHES if n in trainable),
                epoch - lr_start,
                weights,
                bool(track),
                e == s.epochs - 1,
            )
        start += s.epochs
    raise AssertionError("unreachable")  # pragma: no cover
