"""The staged recipe of paper §5.1 as a pure function: what global epoch ``e`` of a run does
(:func:`plan_epoch`: stage, trainable branches, loss weights, learning-rate epoch, teacher forcing, best
tracking).

An unfreeze group or the teacher-forcing phase placed at a fraction ``f`` of a stage of ``E`` epochs
starts at the first epoch ``e`` of the stage with ``e >= f · E`` (:func:`fraction_epoch`), so the authors'
recipe, written as fractions of its 200-epoch run, scales to any stage length.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from dataclasses import dataclass

from sdca_models.network.losses import LossWeights
from sdca_models.training.config import POSE_PARTS, TRAIN_UNITS, ConfigError, StageConfig, TrainConfig

__all__ = ["EpochPlan", "fraction_epoch", "plan_epoch", "trainable_parts"]


def fraction_epoch(fraction: float, epochs: int) -> int:
    """The first epoch ``e`` (0-based, of a stage of ``epochs``) with ``e >= fraction · epochs``.

    A relative tolerance of 1e-9 absorbs the rounding of ``fraction · epochs`` (``0.025 · 200`` is 5).
    """
    return max(0, math.ceil(fraction * epochs * (1.0 - 1e-9) - 1e-9))


def trainable_parts(names: Iterable[str]) -> frozenset[str]:
    """The finest parts (``head``, ``feet``, ``pose_encoder``, ``pose_decoder``, ``bev``) that ``names``
    (:data:`~sdca_models.training.config.TRAIN_UNITS`) cover: ``pose`` is both pose parts."""
    out: set[str] = set()
    for n in names:
        out.update(POSE_PARTS if n == "pose" else (n,))
    return frozenset(out)


def _canonical(parts: frozenset[str]) -> tuple[str, ...]:
    """Parts as plan names in :data:`TRAIN_UNITS` order, both pose parts written as ``pose``."""
    whole_pose = all(p in parts for p in POSE_PARTS)
    keep = {"pose"} if whole_pose else set()
    keep |= {p for p in parts if not (whole_pose and p in POSE_PARTS)}
    return tuple(n for n in TRAIN_UNITS if n in keep)


@dataclass(frozen=True)
class EpochPlan:
    """What epoch ``epoch`` (global, 0-based) does."""

    epoch: int
    stage_index: int
    stage: StageConfig
    epoch_in_stage: int
    #: in :data:`~sdca_models.training.config.TRAIN_UNITS` order; ``pose`` when both pose parts train
    trainable: tuple[str, ...]
    lr_epoch: int  #: epochs since the learning-rate schedule (re)started
    weights: LossWeights
    track_best: bool
    last_of_stage: bool
    teacher_forcing: bool = False  #: warp with the ground-truth pose this epoch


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
                if s.unfreeze_at:
                    joins = fraction_epoch(s.unfreeze_at[g], s.epochs)
                else:
                    joins = (g + 1) * s.unfreeze_every
                if e >= joins:
                    trainable += [n for n in group if n not in trainable]
            teacher = s.teacher_forcing or e < fraction_epoch(s.teacher_forcing_until, s.epochs)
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
                _canonical(trainable_parts(trainable)),
                epoch - lr_start,
                weights,
                bool(track),
                e == s.epochs - 1,
                bool(teacher),
            )
        start += s.epochs
    raise AssertionError("unreachable")  # pragma: no cover
