"""How far to trust each violating pair: its distance's sd and the probability it is really too close.

Every analysis writes ``pairs.csv`` (:func:`sdca_models.app.analytics.pairs_csv`) with, for each pair of
people closer than the safe distance, ``distance_sd_m`` and ``p_closer``. They come from the camera pose's
uncertainty (a calibration's ``(height, pitch)`` covariance) carried to the ground distance between the
two people's image feet points by :func:`sdca_geom.ground_distance_sd` (delta method, exact derivatives)
and :func:`sdca_geom.probability_closer` (``Φ((d0 − d) / sd)``). Three cases, :class:`PoseUncertainty`:

* a calibration (``--calibration``, ``--self-calibrate``): its covariance;
* a known pose (``--height``/``--pitch``, the synthetic scenes' true pose): sd 0, ``p_closer`` 1 for a
  pair closer than ``d0`` (0 above, 0.5 exactly at it);
* a pose predicted by the model: no uncertainty is known, the two columns are left empty.

Only the pose is uncertain here: the image points are taken as exact.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

import sdca_geom as g

__all__ = [
    "KNOWN_POSE",
    "UNKNOWN",
    "PairUncertainty",
    "PoseUncertainty",
    "pair_uncertainty",
    "uncertainties",
]


@dataclass(frozen=True)
class PoseUncertainty:
    """The pose uncertainty of one analysis.

    Attributes:
        covariance: ``(2, 2)`` covariance of ``(height m, pitch rad)``; None with ``known`` False means
            not known (a predicted pose).
        known: True for a pose known exactly (sd 0).
    """

    covariance: torch.Tensor | None = None
    known: bool = False

    @staticmethod
    def from_calibration(calibration: g.Calibration) -> PoseUncertainty:
        return PoseUncertainty(covariance=torch.as_tensor(calibration.covariance, dtype=torch.float64))


#: A pose known exactly: sd 0, p_closer 0 or 1.
KNOWN_POSE = PoseUncertainty(known=True)
#: A pose whose uncertainty is unknown (predicted by the model): empty columns.
UNKNOWN = PoseUncertainty()


@dataclass(frozen=True)
class PairUncertainty:
    """Per violating pair of one report (in the report's ``violating_pairs`` order): ``sd`` (metres) and
    ``p_closer``, ``(P,)`` float64 each, or None each when the pose's uncertainty is unknown."""

    sd: np.ndarray | None
    p_closer: np.ndarray | None


def pair_uncertainty(
    report, camera: g.GroundCamera, pose: PoseUncertainty, safe_distance: float | None = None
) -> PairUncertainty:
    """The sd and ``p_closer`` of each of ``report``'s violating pairs.

    Args:
        report: an :class:`~sdca_models.app.analytics.ImageReport`; its people's image points
            (``u_img, v_img``, pixels of ``camera``'s image) are the pairs' end points.
        camera: the report's camera (one), whose pose the covariance is about.
        pose: the pose's uncertainty.
        safe_distance: ``d0`` in metres (default the report's).

    Returns:
        a :class:`PairUncertainty`. With a covariance, the distance whose sd is taken is recomputed from
        the image points under ``camera``; it equals the report's distance for people placed by
        back-projection (the ``--points`` path) and for BEV peaks up to rounding.
    """
    d0 = report.safe_distance_m if safe_distance is None else float(safe_distance)
    pairs = report.violating_pairs
    P = len(pairs)
    dist = np.asarray([d for _, _, d in pairs], dtype=np.float64)
    if not pose.known and pose.covariance is None:
        return PairUncertainty(None, None)
    if pose.known or P == 0:
        sd = np.zeros(P)
        p = g.probability_closer(torch.from_numpy(dist), torch.from_numpy(sd), d0).numpy()
        return PairUncertainty(sd, p)
    people = {q.id: q for q in report.people}
    a = torch.tensor([[people[i].u_img, people[i].v_img] for i, _, _ in pairs], dtype=torch.float64)
    b = torch.tensor([[people[j].u_img, people[j].v_img] for _, j, _ in pairs], dtype=torch.float64)
    d, sd, _ = g.ground_distance_sd(a, b, camera.to(torch.float64), pose.covariance)
    p = g.probability_closer(d, sd, d0)
    return PairUncertainty(sd.numpy(), p.numpy())


def uncertainties(
    reports: Sequence, cameras: Sequence[g.GroundCamera], pose: PoseUncertainty | Sequence[PoseUncertainty]
) -> list[PairUncertainty]:
    """:func:`pair_uncertainty` of every report (one pose uncertainty for all, or one per report)."""
    poses = [pose] * len(reports) if isinstance(pose, PoseUncertainty) else list(pose)
    return [pair_uncertainty(r, c, q) for r, c, q in zip(reports, cameras, poses, strict=True)]
