r"""Camera calibration from image evidence: head/feet pairs of people, or points on the ground.

The pose of a :class:`~sdca_geom.GroundCamera` (height ``h`` in metres, pitch ``θ`` in radians below
the horizon) is fitted to image points with the geometry core's own projections
(:func:`~sdca_geom.image_to_world`, :func:`~sdca_geom.world_to_image`, supplement eq. (S6) and its
inverse) and their exact derivatives (automatic differentiation through those functions).
Everything is computed in float64. Method, decisions and real-data figures: ``docs/calibration.md``.

* :func:`calibrate_head_feet` — people as calibration targets. A person whose feet are at pixel ``q``
  stands on the ground point ``_W H_I q``; their head, ``head_height`` metres above it, is predicted at
  ``_I H_W(h - head_height) _W H_I q``. The pose minimises a robust (soft-L1) cost of the pixel
  residuals between predicted and annotated heads, each pair whitened by its own error model
  ``σ² I + τ² g gᵀ`` (``σ``: the robust pixel scale of the fit; ``τ``: the prior spread of head heights,
  ``g = ∂ head / ∂ head_height``). The pairs determine ``θ`` and ``h / head_height`` only (scaling ``h``
  and ``head_height`` together leaves every predicted head unchanged), so the absolute height is as good
  as the assumed head height. The covariance is cluster-robust (images as clusters when ``groups`` are
  given), so errors shared by the people of one image do not make it optimistic.
* :func:`calibrate_ground_points` — four or more ground points with metric coordinates in any planar
  frame (a floor plan: its origin, rotation and handedness are free). A plane homography, decomposed
  with the intrinsics, then refined in pixels; exact without noise.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from ._checks import PITCH_MAX, PITCH_MIN
from .camera import GroundCamera
from .points import image_to_world, world_to_image

__all__ = [
    "CALIBRATION_FORMAT",
    "HEAD_CENTRE_HEIGHT_M",
    "HEAD_TOP_HEIGHT_M",
    "HEIGHT_BOUNDS",
    "STATED_HEIGHT_RANGE",
    "STATED_PITCH_RANGE_DEG",
    "Calibration",
    "calibrate_ground_points",
    "calibrate_head_feet",
    "calibrate_head_feet_batch",
    "predict_heads",
]

#: The ``format`` tag of a calibration dictionary / JSON file.
CALIBRATION_FORMAT = "sdca-calibration/1"
#: Height above the ground of a head-centre annotation (CityUHK-X's heads, the synthetic scenes' head
#: points), metres: mean adult stature (:data:`HEAD_TOP_HEIGHT_M`) less the head's radius (~0.11 m).
#: The default head height of :func:`calibrate_head_feet`. Not the paper's 1.75 m, which is a stature
#: (its CC baseline subtracts it from the camera height); see ``docs/calibration.md``.
HEAD_CENTRE_HEIGHT_M = 1.60
#: Height above the ground of the top of a person box (the top of the head): mean adult stature, metres.
HEAD_TOP_HEIGHT_M = 1.70
#: Bounds of the fitted camera height, metres (wide enough for any real camera).
HEIGHT_BOUNDS = (0.5, 100.0)
#: The CityUHK-X data set's stated camera ranges; an estimate outside them only warns.
STATED_PITCH_RANGE_DEG = (10.0, 65.0)
STATED_HEIGHT_RANGE = (2.2, 16.0)

_F64 = torch.float64
# Pitch bounds of the fit: the checked domain of the core, (0, 90°] in practice.
_TH_LO, _TH_HI = PITCH_MIN, PITCH_MAX
# Soft-L1 threshold in whitened units: pairs with a chi-square (2 dof) value beyond ~c² lose weight.
_SOFT_C2 = 9.0
# 99 % quantile of chi-square with 2 degrees of freedom: whitened pairs beyond it are outliers.
_CHI2_99 = 9.2103
# Median of chi-square with 2 degrees of freedom (2 ln 2): the robust scale matches it.
_CHI2_MED = 2.0 * math.log(2.0)
# The pixel scale is never estimated below this: annotations are not more precise than 0.1 px.
_SIGMA_MIN = 0.1
# Whitened chi-square value charged to a pair with no valid prediction under a trial pose (feet above
# the trial horizon): a strong outlier, so poses that put real feet above the horizon lose.
_Z_BAD = 400.0
#: Pairs below which a warning says the pitch of one image scatters by degrees.
FEW_PAIRS = 10
#: Clusters (images, or pairs without ``groups``) from which the cluster-robust covariance is used;
#: below, the model-based one alone (a jackknife over fewer clusters has too few degrees of freedom).
MIN_CLUSTERS = 5


@dataclass(frozen=True)
class Calibration:
    """A fitted camera pose with its uncertainty and the intrinsics it was fitted with.

    Attributes:
        height: camera height above the ground, metres.
        pitch: angle below the horizon, radians.
        covariance: ``(2, 2)`` float64 covariance of ``(height, pitch)`` in m² / m·rad / rad².
        fu, fv, uc, vc: intrinsics in pixels of the image the points came from.
        image_size: ``(H, W)`` of that image, or None when not known.
        method: ``"head-feet"``, ``"ground-points"`` or ``"model"``.
        head_height: the assumed head height (m) of a head-feet fit, else None.
        head_height_sd: the prior spread of head heights (m) of a head-feet fit, else None.
        n_pairs: pairs (or points, or frames) used.
        inliers: ``(n_pairs,)`` bool, pairs consistent with the fit (all True for other methods).
        rms_px: root mean square pixel residual of the inliers (0 for ``"model"``).
        warnings: human-readable warnings (few pairs, an estimate at a bound or outside the stated
            CityUHK-X ranges, pairs above the horizon, poor conditioning).
        extra: further JSON-serialisable facts (e.g. ``per_image`` fits), kept by ``to_dict``.
    """

    height: float
    pitch: float
    covariance: Tensor
    fu: float
    fv: float
    uc: float
    vc: float
    image_size: tuple[int, int] | None = None
    method: str = "head-feet"
    head_height: float | None = None
    head_height_sd: float | None = None
    n_pairs: int = 0
    inliers: Tensor = field(default_factory=lambda: torch.zeros(0, dtype=torch.bool))
    rms_px: float = 0.0
    warnings: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict)

    # -- derived quantities --------------------------------------------------------------------
    @property
    def height_sd(self) -> float:
        """Standard deviation of the height, metres."""
        return math.sqrt(max(float(self.covariance[0, 0]), 0.0))

    @property
    def pitch_sd(self) -> float:
        """Standard deviation of the pitch, radians."""
        return math.sqrt(max(float(self.covariance[1, 1]), 0.0))

    @property
    def correlation(self) -> float:
        """Correlation of height and pitch (0 when either sd is 0)."""
        d = self.height_sd * self.pitch_sd
        return float(self.covariance[0, 1]) / d if d > 0 else 0.0

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum()) if self.inliers.numel() else self.n_pairs

    def camera(
        self, image_size: tuple[int, int] | None = None, dtype: torch.dtype = torch.float64
    ) -> GroundCamera:
        """The calibrated camera as a one-camera :class:`GroundCamera` (pose fixed).

        Args:
            image_size: ``(H, W)`` of the map the camera is wanted for. When it differs from the
                calibration's own ``image_size``, the intrinsics are rescaled per axis (a resized image:
                ``fu, uc`` by ``W'/W``, ``fv, vc`` by ``H'/H``); None keeps the calibration's intrinsics.
            dtype: of the camera's tensors.

        Raises:
            ValueError: an ``image_size`` that is not two positive integers, or one given for a
                calibration that does not know its own image size.
        """
        fu, fv, uc, vc = self.fu, self.fv, self.uc, self.vc
        if image_size is not None:
            H, W = _size_pair(image_size, "image_size")
            if self.image_size is None:
                raise ValueError(
                    "image_size: this calibration does not record the image size it was made for, so its "
                    "intrinsics cannot be rescaled; call camera() without image_size"
                )
            H0, W0 = self.image_size
            fu, uc = fu * W / W0, uc * W / W0
            fv, vc = fv * H / H0, vc * H / H0
        t = lambda x: torch.tensor([float(x)], dtype=dtype)
        return GroundCamera.create(t(self.height), t(self.pitch), t(fu), t(fv), t(uc), t(vc))

    # -- serialisation -------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The JSON form (``docs/calibration.md``): ``format``, ``method``, ``height_m``, ..."""
        d: dict[str, Any] = {
            "format": CALIBRATION_FORMAT,
            "method": self.method,
            "height_m": float(self.height),
            "pitch_deg": math.degrees(self.pitch),
            "height_sd_m": self.height_sd,
            "pitch_sd_deg": math.degrees(self.pitch_sd),
            "correlation": self.correlation,
            "fu": float(self.fu),
            "fv": float(self.fv),
            "uc": float(self.uc),
            "vc": float(self.vc),
            "image_size": None if self.image_size is None else [int(x) for x in self.image_size],
            "head_height_m": None if self.head_height is None else float(self.head_height),
            "n_pairs": int(self.n_pairs),
            "n_inliers": self.n_inliers,
            "rms_px": float(self.rms_px),
            "warnings": list(self.warnings),
        }
        if self.head_height_sd is not None:
            d["head_height_sd_m"] = float(self.head_height_sd)
        for k, v in self.extra.items():
            d.setdefault(k, v)
        return d

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Calibration:
        """Rebuild from :meth:`to_dict`'s form (e.g. a parsed calibration file).

        The per-pair inlier mask is not part of the file: the rebuilt ``inliers`` only has the right
        count (``n_inliers``). Keys beyond the documented ones are kept in ``extra``.

        Raises:
            ValueError: a wrong ``format``, a missing key, or a value of the wrong type or outside its
                domain; the message names the key.
        """
        if not isinstance(d, Mapping):
            raise ValueError(f"a calibration must be a JSON object, got {type(d).__name__}")
        fmt = d.get("format")
        if fmt != CALIBRATION_FORMAT:
            raise ValueError(f"format: expected {CALIBRATION_FORMAT!r}, got {fmt!r}")

        def num(key: str, lo: float | None = None, hi: float | None = None, optional: bool = False):
            if key not in d or d[key] is None:
                if optional:
                    return None
                raise ValueError(f"{key}: missing")
            v = d[key]
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
                raise ValueError(f"{key}: expected a finite number, got {v!r}")
            v = float(v)
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                raise ValueError(f"{key}: expected a value in [{lo:g}, {hi:g}], got {v:g}")
            return v

        height = num("height_m", 1e-6, math.inf)
        pitch_deg = num("pitch_deg", math.degrees(PITCH_MIN), 90.0)
        hsd = num("height_sd_m", 0.0, math.inf)
        psd = math.radians(num("pitch_sd_deg", 0.0, math.inf))
        corr = num("correlation", -1.0, 1.0)
        fu, fv = num("fu", 1e-9, math.inf), num("fv", 1e-9, math.inf)
        uc, vc = num("uc"), num("vc")
        size = d.get("image_size")
        image_size = None if size is None else _size_pair(size, "image_size")
        method = d.get("method")
        if not isinstance(method, str) or not method:
            raise ValueError(f"method: expected a non-empty string, got {method!r}")
        n_pairs = d.get("n_pairs", 0)
        if isinstance(n_pairs, bool) or not isinstance(n_pairs, int) or n_pairs < 0:
            raise ValueError(f"n_pairs: expected a non-negative integer, got {n_pairs!r}")
        n_in = d.get("n_inliers", n_pairs)
        if isinstance(n_in, bool) or not isinstance(n_in, int) or not 0 <= n_in <= n_pairs:
            raise ValueError(f"n_inliers: expected an integer in [0, n_pairs], got {n_in!r}")
        warns = d.get("warnings", [])
        if not isinstance(warns, list) or not all(isinstance(w, str) for w in warns):
            raise ValueError("warnings: expected a list of strings")
        c = corr * hsd * psd
        cov = torch.tensor([[hsd * hsd, c], [c, psd * psd]], dtype=_F64)
        known = {
            "format", "method", "height_m", "pitch_deg", "height_sd_m", "pitch_sd_deg", "correlation",
            "fu", "fv", "uc", "vc", "image_size", "head_height_m", "head_height_sd_m", "n_pairs",
            "n_inliers", "rms_px", "warnings",
        }  # fmt: skip
        inl = torch.zeros(n_pairs, dtype=torch.bool)
        inl[:n_in] = True
        return Calibration(
            height=height,
            pitch=math.radians(pitch_deg),
            covariance=cov,
            fu=fu,
            fv=fv,
            uc=uc,
            vc=vc,
            image_size=image_size,
            method=method,
            head_height=num("head_height_m", 1e-6, math.inf, optional=True),
            head_height_sd=num("head_height_sd_m", 0.0, math.inf, optional=True),
            n_pairs=n_pairs,
            inliers=inl,
            rms_px=num("rms_px", 0.0, math.inf, optional=True) or 0.0,
            warnings=tuple(warns),
            extra={k: v for k, v in d.items() if k not in known},
        )


def _size_pair(size: object, name: str) -> tuple[int, int]:
    if (
        not isinstance(size, Sequence)
        or len(size) != 2
        or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in size)
    ):
        raise ValueError(f"{name}: expected [H, W], two positive integers, got {size!r}")
    return int(size[0]), int(size[1])


# --------------------------------------------------------------------------------------------------
# Head/feet pairs.
# --------------------------------------------------------------------------------------------------


def _as_points(x: object, name: str, batched: bool) -> Tensor:
    t = torch.as_tensor(x, dtype=_F64) if not isinstance(x, Tensor) else x.detach().to(_F64)
    want = 3 if batched else 2
    if t.dim() != want or t.shape[-1] != 2:
        shape = "(B, N, 2)" if batched else "(N, 2)"
        raise ValueError(f"{name}: expected pixel points of shape {shape}, got {tuple(t.shape)}")
    return t


def _intrinsics(fu, fv, uc, vc, B: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    out = []
    for name, v in (("fu", fu), ("fv", fv), ("uc", uc), ("vc", vc)):
        t = torch.as_tensor(v, dtype=_F64).detach().reshape(-1)
        if t.numel() not in (1, B):
            raise ValueError(f"{name}: expected a number or {B} values, got {t.numel()}")
        if not bool(torch.isfinite(t).all()) or (name in ("fu", "fv") and not bool((t > 0).all())):
            raise ValueError(f"{name}: expected finite {'positive ' if name in ('fu', 'fv') else ''}pixels")
        out.append(t.expand(B).clone())
    return out[0], out[1], out[2], out[3]


def _predict_heads(
    feet: Tensor, h: Tensor, th: Tensor, hh: Tensor | float, K: tuple[Tensor, ...]
) -> tuple[Tensor, Tensor]:
    """Heads predicted from feet: ``_I H_W(h - hh) _W H_I(h) feet``; ``(B, N, 2)`` and validity ``(B, N)``."""
    fu, fv, uc, vc = K
    ground, front_f = image_to_world(feet, h, th, fu, fv, uc, vc)
    head, front_h = world_to_image(ground, h, th, fu, fv, uc, vc, plane_height=hh)
    ok = front_f & front_h & torch.isfinite(head).all(-1)
    return head, ok


def _predict_with_tangents(
    feet: Tensor, logh: Tensor, th: Tensor, hh: float, K: tuple[Tensor, ...]
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Predicted heads ``(B, N, 2)``, validity, and their exact derivatives by ``log h``, ``θ`` and ``h0``.

    Automatic differentiation through the core's projections. Every pair gets its own copy of its
    camera's pose, so one reverse pass per image coordinate yields every pair's derivatives (each
    prediction depends on its own copy only). The head-height derivative follows from the scale
    invariance (a prediction depends on ``h / h0`` only): ``∂p/∂h0 = -(1 / h0) ∂p/∂log h``.
    """
    B, N = feet.shape[:2]
    per_pair = lambda x: x.detach()[:, None].expand(B, N).reshape(-1)
    with torch.enable_grad():
        lp = per_pair(logh).clone().requires_grad_(True)
        tp = per_pair(th).clone().requires_grad_(True)
        p, ok = _predict_heads(feet.reshape(B * N, 1, 2), lp.exp(), tp, hh, tuple(per_pair(k) for k in K))
        du = torch.autograd.grad(p[..., 0].sum(), [lp, tp], retain_graph=True)
        dv = torch.autograd.grad(p[..., 1].sum(), [lp, tp])
    ok = ok.reshape(B, N)
    z = torch.zeros(B, N, 2, dtype=_F64)
    keep = lambda x: torch.where(ok[..., None], x, z)
    t_l = keep(torch.stack([du[0], dv[0]], -1).reshape(B, N, 2))
    t_t = keep(torch.stack([du[1], dv[1]], -1).reshape(B, N, 2))
    return keep(p.detach().reshape(B, N, 2)), ok, t_l, t_t, -t_l / hh


def _split(r: Tensor, g: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Components of ``r`` along and across the head-height direction ``g``, and ``|g|²``."""
    g2 = (g * g).sum(-1)
    gn = g / g2.clamp_min(1e-300).sqrt()[..., None]
    par = (r * gn).sum(-1)
    perp = r[..., 0] * (-gn[..., 1]) + r[..., 1] * gn[..., 0]
    return par, perp, g2


def _whitened_chi2(par: Tensor, perp: Tensor, g2: Tensor, sigma: Tensor, tau: float) -> Tensor:
    s2 = (sigma * sigma)[..., None]
    return par * par / (s2 + tau * tau * g2) + perp * perp / s2


def _robust_sigma(par: Tensor, perp: Tensor, g2: Tensor, use: Tensor, tau: float) -> Tensor:
    """Pixel scale ``σ`` (per camera) at which the median whitened chi-square of the used pairs is 2 ln 2.

    The whitened chi-square of a pair is ``r∥² / (σ² + τ² |g|²) + r⊥² / σ²``, decreasing in ``σ``; the
    fixed point ``σ² ← σ² median(z) / (2 ln 2)`` reaches it in a few steps from the ``τ = 0`` value (exact
    when ``τ = 0``). A small-sample factor ``M / (M - 2)`` (``M`` residuals, 2 parameters) corrects for
    the fitted pose. Never below 0.1 px.
    """
    nan = torch.full_like(par, math.nan)
    r2 = torch.where(use, par * par + perp * perp, nan)
    s2 = (torch.nanmedian(r2, dim=-1).values / _CHI2_MED).clamp_min(_SIGMA_MIN**2)
    for _ in range(8):
        z = torch.where(use, _whitened_chi2(par, perp, g2, s2.sqrt(), tau), nan)
        s2 = (s2 * torch.nanmedian(z, dim=-1).values / _CHI2_MED).clamp_min(_SIGMA_MIN**2)
    m = 2.0 * use.sum(-1).to(_F64)
    return s2.sqrt() * torch.sqrt(m / (m - 2.0).clamp_min(1.0))


def _soft_l1(z: Tensor) -> Tensor:
    return 2.0 * _SOFT_C2 * (torch.sqrt(1.0 + z / _SOFT_C2) - 1.0)


def _relative_cost(head: Tensor, feet: Tensor, use: Tensor, logh: Tensor, th: Tensor, hh: float, K) -> Tensor:
    """Scale-free robust cost of a pose, for choosing among starts: soft-L1 of each pair's head error
    relative to the person's pixel height, with 5 % as the unit."""
    p, ok = _predict_heads(feet, logh.exp(), th, hh, K)
    size = (head - feet).norm(dim=-1).clamp_min(1.0)
    e2 = ((p - head) ** 2).sum(-1) / (0.05 * size) ** 2
    e2 = torch.where(ok, e2, torch.full_like(e2, _Z_BAD))
    return torch.where(use, _soft_l1(e2), torch.zeros_like(e2)).sum(-1)


def _grid_starts(head, feet, use, hh, K, n_starts: int) -> tuple[Tensor, Tensor]:
    """Up to ``n_starts`` distinct starting poses per camera from a coarse grid: ``(B, S)`` each."""
    B, N = use.shape
    # A coarse grid only picks starts: at most 32 pairs per camera take part (evenly spaced ones).
    if N > 32:
        idx = torch.linspace(0, N - 1, 32).round().long()
        head, feet, use = head[:, idx], feet[:, idx], use[:, idx]
    th_g = torch.deg2rad(torch.arange(1.0, 90.0, 4.0, dtype=_F64))
    lh_g = torch.linspace(math.log(HEIGHT_BOUNDS[0] * 1.1), math.log(HEIGHT_BOUNDS[1] * 0.9), 12, dtype=_F64)
    T, L = torch.meshgrid(th_g, lh_g, indexing="ij")
    T, L = T.reshape(-1), L.reshape(-1)
    G = T.numel()
    rep = lambda x: x.repeat_interleave(G, 0)
    Kb = tuple(rep(k) for k in K)
    cost = _relative_cost(rep(head), rep(feet), rep(use), L.repeat(B), T.repeat(B), hh, Kb).reshape(B, G)
    starts_t, starts_l = [], []
    cost = cost.clone()
    for _ in range(n_starts):
        j = cost.argmin(-1)
        starts_t.append(T[j])
        starts_l.append(L[j])
        # Suppress the chosen cell's neighbourhood (±8° of pitch, a factor 2 of height).
        near = ((T[None] - T[j][:, None]).abs() < math.radians(8.5)) & (
            (L[None] - L[j][:, None]).abs() < math.log(2.0)
        )
        cost = torch.where(near, torch.full_like(cost, math.inf), cost)
    return torch.stack(starts_l, -1), torch.stack(starts_t, -1)


def _lm_head_feet(head, feet, use, logh, th, hh, tau, K, iters: int):
    """Batched Levenberg–Marquardt with re-weighting (soft-L1) and a re-estimated pixel scale."""
    lo_l, hi_l = math.log(HEIGHT_BOUNDS[0]), math.log(HEIGHT_BOUNDS[1])
    lam = torch.full_like(logh, 1e-2)
    eye = torch.eye(2, dtype=_F64)
    for _ in range(iters):
        p, ok, t_l, t_t, g = _predict_with_tangents(feet, logh, th, hh, K)
        r = p - head
        good = use & ok
        par, perp, g2 = _split(r, g)
        sigma = _robust_sigma(par, perp, g2, good, tau)
        z = _whitened_chi2(par, perp, g2, sigma, tau)
        z_cost = torch.where(ok, z, torch.full_like(z, _Z_BAD))
        cost = torch.where(use, _soft_l1(z_cost), torch.zeros_like(z)).sum(-1)
        w = torch.where(good, 1.0 / torch.sqrt(1.0 + z / _SOFT_C2), torch.zeros_like(z))
        # Whitened residuals and Jacobian columns (2 components per pair).
        s_par = torch.sqrt(sigma[:, None] ** 2 + tau * tau * g2)
        s_perp = sigma[:, None].expand_as(s_par)
        rw = torch.stack([par / s_par, perp / s_perp], -1)  # (B, N, 2)
        J = []
        for t in (t_l, t_t):
            a, b, _ = _split(t, g)
            J.append(torch.stack([a / s_par, b / s_perp], -1))
        J = torch.stack(J, -1)  # (B, N, 2, 2): pair, component, parameter
        Jw = J * w[..., None, None]
        A = torch.einsum("bnkp,bnkq->bpq", Jw, J)
        grad = torch.einsum("bnkp,bnk->bp", Jw, rw)
        diag = torch.diagonal(A, dim1=-2, dim2=-1)
        M = A + lam[:, None, None] * torch.diag_embed(diag) + 1e-12 * eye
        step = -torch.linalg.solve(M, grad.unsqueeze(-1)).squeeze(-1)
        nl = (logh + step[:, 0]).clamp(lo_l, hi_l)
        nt = (th + step[:, 1]).clamp(_TH_LO, _TH_HI)
        # Trial cost under the same error model (σ and the head-height directions of this iteration).
        pn, okn = _predict_heads(feet, nl.exp(), nt, hh, K)
        parn, perpn, _ = _split(pn - head, g)
        zn = _whitened_chi2(parn, perpn, g2, sigma, tau)
        zn = torch.where(okn, zn, torch.full_like(zn, _Z_BAD))
        cost_n = torch.where(use, _soft_l1(zn), torch.zeros_like(zn)).sum(-1)
        better = cost_n < cost
        logh = torch.where(better, nl, logh)
        th = torch.where(better, nt, th)
        lam = torch.where(better, (lam / 3.0).clamp_min(1e-9), (lam * 4.0).clamp_max(1e9))
        # Converged everywhere: every proposed step is below 1e-8 (relative height, radians), or the
        # cost no longer decreases by more than 1e-12 of itself.
        tiny = step.abs().amax(-1) < 1e-8
        flat = (cost - cost_n).abs() <= 1e-12 * cost.abs().clamp_min(1e-300)
        if bool((tiny | flat).all()):
            break
    return logh, th


def _group_ids(groups: object, B: int, N: int) -> Tensor:
    """``(B, N)`` cluster labels (any integers, or one sequence of hashable labels when ``B = 1``) →
    dense non-negative ids per camera."""
    try:
        t = torch.as_tensor(groups)
    except (TypeError, ValueError, RuntimeError):
        labels = list(groups) if hasattr(groups, "__len__") and not isinstance(groups, str) else None
        if labels is None or len(labels) != N:
            raise ValueError(f"groups: expected {N} image labels, one per pair, got {groups!r:.60}") from None
        index: dict = {}
        t = torch.tensor([index.setdefault(x, len(index)) for x in labels])
    if t.dim() == 1 and B == 1:
        t = t[None]
    if tuple(t.shape) != (B, N) or t.dtype.is_floating_point or t.dtype == torch.bool or t.is_complex():
        raise ValueError(
            f"groups: expected integer image labels of shape {(B, N) if B > 1 else (N,)}, got "
            f"{tuple(t.shape)} {t.dtype}"
        )
    return torch.unique(t.long(), return_inverse=True)[1].reshape(B, N)


def _finish_head_feet(head, feet, use, logh, th, hh, tau, K, groups=None):
    """Covariances, residual scale, inliers and conditioning at the final pose (per camera).

    Returns ``h, θ, cov_model, cov_robust, n_clusters, σ, inliers, ok, rms, cond``: the model-based
    covariance (inverse information of the inliers, independent pairs with the whitened error model)
    and the cluster-robust one (:func:`_cluster_covariance`, clusters = ``groups`` or single pairs), both
    of ``(h, θ)``.
    """
    p, ok, t_l, t_t, g = _predict_with_tangents(feet, logh, th, hh, K)
    r = p - head
    good = use & ok
    par, perp, g2 = _split(r, g)
    sigma = _robust_sigma(par, perp, g2, good, tau)
    z = _whitened_chi2(par, perp, g2, sigma, tau)
    inl = good & (z <= _CHI2_99)
    s_par = torch.sqrt(sigma[:, None] ** 2 + tau * tau * g2)
    s_perp = sigma[:, None].expand_as(s_par)
    J = []
    for t in (t_l, t_t):
        a, b, _ = _split(t, g)
        J.append(torch.stack([a / s_par, b / s_perp], -1))
    J = torch.stack(J, -1)  # (B, N, 2, 2): pair, whitened component, parameter (log h, θ)
    Ji = J * inl[..., None, None].to(_F64)
    A = torch.einsum("bnkp,bnkq->bpq", Ji, Ji)
    h = logh.exp()
    # Gauss–Newton information of the inliers in (log h, θ) → covariance of (h, θ).
    Dt = torch.zeros(h.shape[0], 2, 2, dtype=_F64)
    Dt[:, 0, 0], Dt[:, 1, 1] = h, 1.0
    cond = torch.linalg.cond(A)
    cov_model = Dt @ torch.linalg.pinv(A) @ Dt
    rw = torch.stack([par / s_par, perp / s_perp], -1)  # whitened residuals (B, N, 2)
    cov_rob, n_cl = _cluster_covariance(J, rw, good, groups)
    cov_rob = Dt @ cov_rob @ Dt
    rms = torch.sqrt(
        torch.where(inl, (r * r).sum(-1), torch.zeros_like(z)).sum(-1) / inl.sum(-1).clamp_min(1)
    )
    return h, th, cov_model, cov_rob, n_cl, sigma, inl, ok, rms, cond


def _cluster_covariance(J: Tensor, rw: Tensor, good: Tensor, groups: Tensor | None) -> tuple[Tensor, Tensor]:
    r"""Cluster-robust (sandwich) covariance of the soft-L1 fit in ``(log h, θ)``: ``(B, 2, 2)``, and the
    number of clusters ``(B,)``.

    The fit solves ``Σ_i J_iᵀ ψ_i = 0`` with ``ψ_i = w_i r̃_i`` (soft-L1 influence of the whitened residual
    ``r̃_i``, ``w_i = (1 + z_i / c²)^{-1/2}``); its exact per-pair curvature is
    ``H_i = w_i I − w_i³ r̃_i r̃_iᵀ / c²`` (positive definite). The covariance is the leave-one-cluster-out
    jackknife of the estimate, one Newton step per cluster,
    ``d_c = (B − B_c)⁻¹ S_c`` with ``B = Σ_i J_iᵀ H_i J_i``, ``B_c`` and ``S_c = Σ_{i∈c} J_iᵀ ψ_i`` the
    cluster's share, ``cov = (G − 1)/G Σ_c (d_c − d̄)(d_c − d̄)ᵀ`` — for least squares this is exactly the
    CR3 small-sample variant of the cluster sandwich ``B⁻¹ (Σ_c S_c S_cᵀ) B⁻¹`` (Bell & McCaffrey 2002),
    which is conservative where the plain sandwich is optimistic with few clusters. Residuals correlated
    within a cluster (shared annotation offsets, a camera that moves between images) and heavy tails both
    enter through the observed ``S_c``, not through a model. ``groups`` ``(B, N)`` int: the cluster of each
    pair (None: every pair its own cluster, the heteroskedasticity-robust case).
    """
    B, N = good.shape
    c2 = _SOFT_C2
    z = (rw * rw).sum(-1)
    w = torch.rsqrt(1.0 + z / c2) * good.to(_F64)
    psi = w[..., None] * rw
    eye = torch.eye(2, dtype=_F64)
    Hp = w[..., None, None] * eye - (w**3 / c2)[..., None, None] * rw[..., :, None] * rw[..., None, :]
    score = torch.einsum("bnkp,bnk->bnp", J, psi)  # (B, N, 2)
    bread = torch.einsum("bnkp,bnkl,bnlq->bnpq", J, Hp, J)  # (B, N, 2, 2)
    if groups is None:
        gid = torch.arange(N).expand(B, N)
    else:
        gid = torch.as_tensor(groups, dtype=torch.long).expand(B, N)
    # Cluster sums by index; a camera's clusters are the labels its used pairs carry (``present``).
    G = int(gid.max()) + 1 if gid.numel() else 1
    flat = (torch.arange(B)[:, None] * G + gid).reshape(-1)
    S = torch.zeros(B * G, 2, dtype=_F64).index_add_(0, flat, score.reshape(-1, 2)).reshape(B, G, 2)
    Bc = torch.zeros(B * G, 2, 2, dtype=_F64).index_add_(0, flat, bread.reshape(-1, 2, 2)).reshape(B, G, 2, 2)
    cnt = torch.zeros(B * G, dtype=_F64).index_add_(0, flat, good.reshape(-1).to(_F64)).reshape(B, G)
    present = cnt > 0
    n_cl = present.sum(-1)
    Btot = Bc.sum(1)
    # Leave-one-cluster-out Newton steps; a cluster without whose pairs the pose is not determined
    # (singular remainder) falls back to the full curvature (the plain sandwich's term).
    rest = Btot[:, None] - Bc
    ok = (torch.linalg.det(rest) > 1e-9 * torch.linalg.det(Btot)[:, None].abs()) & present
    rest = torch.where(ok[..., None, None], rest, Btot[:, None].expand_as(rest))
    d = torch.linalg.solve(rest, S.unsqueeze(-1)).squeeze(-1) * present[..., None].to(_F64)
    Gf = n_cl.to(_F64).clamp_min(1.0)
    dbar = d.sum(1) / Gf[:, None]
    dc = (d - dbar[:, None]) * present[..., None].to(_F64)
    cov = torch.einsum("bgp,bgq->bpq", dc, dc) * ((Gf - 1.0) / Gf)[:, None, None]
    return cov, n_cl


def _at_least(cov: Tensor, floor: Tensor) -> Tensor:
    """The smallest ``C ⪰ floor`` along ``cov``'s directions: ``cov``'s eigenvalues in ``floor``'s whitened
    frame clamped below at 1 (``(B, 2, 2)``). No direction of ``(h, θ)``, hence no distance, gets a
    smaller variance than under ``floor``."""
    e, V = torch.linalg.eigh(floor)
    e = e.clamp_min(1e-300)
    R = V * e.sqrt()[:, None, :]  # floor = R Rᵀ
    Ri = (V / e.sqrt()[:, None, :]).transpose(-1, -2)  # R⁻¹
    m = Ri @ cov @ Ri.transpose(-1, -2)
    m = 0.5 * (m + m.transpose(-1, -2))
    em, U = torch.linalg.eigh(m)
    m = U @ torch.diag_embed(em.clamp_min(1.0)) @ U.transpose(-1, -2)
    out = R @ m @ R.transpose(-1, -2)
    return 0.5 * (out + out.transpose(-1, -2))


def _warn_pose(h: float, th: float, sd_h: float, sd_t: float, cond: float) -> list[str]:
    w = []
    lo, hi = HEIGHT_BOUNDS
    if h <= lo * 1.01 or h >= hi * 0.99:
        w.append(f"height {h:.2f} m sits at a bound of the fit ({lo:g}–{hi:g} m): the data do not fix it")
    if th <= _TH_LO * 1.5 or th >= _TH_HI - 1e-3:
        w.append(f"pitch {math.degrees(th):.2f}° sits at a bound of the fit (0°–90°)")
    pd = math.degrees(th)
    plo, phi = STATED_PITCH_RANGE_DEG
    if not plo <= pd <= phi:
        w.append(f"pitch {pd:.1f}° is outside the CityUHK-X stated range {plo:g}°–{phi:g}°")
    hlo, hhi = STATED_HEIGHT_RANGE
    if not hlo <= h <= hhi:
        w.append(f"height {h:.2f} m is outside the CityUHK-X stated range {hlo:g}–{hhi:g} m")
    if not math.isfinite(cond) or cond > 1e10 or sd_t > math.radians(5.0) or sd_h > 0.25 * h:
        w.append(
            f"poorly conditioned: pitch sd {math.degrees(sd_t):.2f}°, height sd {sd_h:.2f} m "
            "(the points do not constrain the pose well)"
        )
    return w


def calibrate_head_feet_batch(
    head: Tensor,
    feet: Tensor,
    fu: float | Tensor,
    fv: float | Tensor,
    uc: float | Tensor,
    vc: float | Tensor,
    *,
    head_height: float = HEAD_CENTRE_HEIGHT_M,
    head_height_sd: float = 0.07,
    valid: Tensor | None = None,
    groups: Tensor | None = None,
    n_starts: int = 3,
    iters: int = 25,
) -> list[Calibration]:
    """:func:`calibrate_head_feet` for ``B`` cameras at once (one fit per camera, fitted together).

    Args:
        head, feet: ``(B, N, 2)`` pixels ``(u, v)``; pad cameras with fewer people and mark the padding
            in ``valid``.
        fu, fv, uc, vc: numbers or ``(B,)`` intrinsics, pixels.
        valid: ``(B, N)`` bool, the pairs to use (default all).
        groups: ``(B, N)`` integer image labels of the pairs (see :func:`calibrate_head_feet`).
        Others: as :func:`calibrate_head_feet`.

    Returns:
        one :class:`Calibration` per camera.
    """
    head = _as_points(head, "head", True)
    feet = _as_points(feet, "feet", True)
    if head.shape != feet.shape:
        raise ValueError(f"head, feet: expected one shape, got {tuple(head.shape)} and {tuple(feet.shape)}")
    B, N, _ = head.shape
    if not (isinstance(head_height, int | float) and math.isfinite(head_height) and head_height > 0):
        raise ValueError(f"head_height: expected a positive number of metres, got {head_height!r}")
    tau = head_height_sd
    if not (isinstance(tau, int | float) and math.isfinite(tau) and tau >= 0):
        raise ValueError(f"head_height_sd: expected a non-negative number of metres, got {head_height_sd!r}")
    if valid is None:
        valid = torch.ones(B, N, dtype=torch.bool)
    valid = torch.as_tensor(valid, dtype=torch.bool)
    if tuple(valid.shape) != (B, N):
        raise ValueError(f"valid: expected shape {(B, N)}, got {tuple(valid.shape)}")
    finite = torch.isfinite(head).all(-1) & torch.isfinite(feet).all(-1)
    upright = head[..., 1] < feet[..., 1]  # the head is above the feet in the image
    use = valid & finite & upright
    n_use = use.sum(-1)
    if bool((n_use < 2).any()):
        b = int((n_use < 2).nonzero()[0, 0])
        raise ValueError(
            f"head/feet: camera {b} has {int(n_use[b])} usable pairs (finite, head above the feet); "
            "at least 2 are needed, 10 or more for a stable pitch"
        )
    # Padded / unusable entries get harmless coordinates (the image centre) so every projection is finite.
    K = _intrinsics(fu, fv, uc, vc, B)
    centre = torch.stack([K[2], K[3]], -1)[:, None, :].expand_as(head)
    below = centre + torch.tensor([0.0, 1.0], dtype=_F64)
    head_c = torch.where(use[..., None], head, centre)
    feet_c = torch.where(use[..., None], feet, below)
    hh, tau = float(head_height), float(tau)
    gid = None if groups is None else _group_ids(groups, B, N)

    S = max(1, int(n_starts))
    l0, t0 = _grid_starts(head_c, feet_c, use, hh, K, S)  # (B, S)
    rep = lambda x: x.repeat_interleave(S, 0)
    KS = tuple(rep(k) for k in K)
    hS, fS, uS = rep(head_c), rep(feet_c), rep(use)
    lS, tS = _lm_head_feet(hS, fS, uS, l0.reshape(-1), t0.reshape(-1), hh, tau, KS, iters)
    score = _relative_cost(hS, fS, uS, lS, tS, hh, KS).reshape(B, S)
    best = score.argmin(-1)
    pick = torch.arange(B) * S + best
    logh, th = lS[pick], tS[pick]
    h, th, cov_m, cov_r, n_cl, sigma, inl, ok, rms, cond = _finish_head_feet(
        head_c, feet_c, use, logh, th, hh, tau, K, gid
    )
    robust = n_cl >= MIN_CLUSTERS
    cov = torch.where(robust[:, None, None], _at_least(cov_r, cov_m), cov_m)
    cov = torch.where(torch.isfinite(cov).all(-1).all(-1)[:, None, None], cov, cov_m)

    out = []
    for b in range(B):
        hb, tb = float(h[b]), float(th[b])
        cb = cov[b]
        nc = int(n_cl[b])
        unit = "images" if groups is not None else "pairs"
        if bool(robust[b]):
            kind = f"cluster-robust ({nc} {unit}), at least the model-based"
        else:
            kind = "model-based"
        sd_h, sd_t = math.sqrt(max(float(cb[0, 0]), 0.0)), math.sqrt(max(float(cb[1, 1]), 0.0))
        warns = []
        nb, nv = int(n_use[b]), int(valid[b].sum())
        if nv - nb:
            warns.append(f"{nv - nb} pairs skipped: not finite or head not above the feet")
        if nb < FEW_PAIRS:
            warns.append(f"only {nb} pairs: below ~{FEW_PAIRS} pairs the pitch scatters by degrees")
        above = int((use[b] & ~ok[b]).sum())
        if above:
            warns.append(f"{above} pairs have their feet above the fitted horizon (no ground point)")
        if groups is not None and not bool(robust[b]):
            warns.append(
                f"only {nc} images: the covariance is model-based (independent pairs); errors shared "
                f"within an image are not measured below {MIN_CLUSTERS} images"
            )
        warns += _warn_pose(hb, tb, sd_h, sd_t, float(cond[b]))
        out.append(
            Calibration(
                height=hb,
                pitch=tb,
                covariance=cb.clone(),
                fu=float(K[0][b]),
                fv=float(K[1][b]),
                uc=float(K[2][b]),
                vc=float(K[3][b]),
                method="head-feet",
                head_height=hh,
                head_height_sd=tau,
                n_pairs=nb,
                inliers=inl[b][valid[b]].clone(),
                rms_px=float(rms[b]),
                warnings=tuple(warns),
                extra={
                    "sigma_px": float(sigma[b]),
                    "covariance": kind,
                    "model_height_sd_m": math.sqrt(max(float(cov_m[b, 0, 0]), 0.0)),
                    "model_pitch_sd_deg": math.degrees(math.sqrt(max(float(cov_m[b, 1, 1]), 0.0))),
                },
            )
        )
    return out


def calibrate_head_feet(
    head: Tensor,
    feet: Tensor,
    fu: float,
    fv: float,
    uc: float,
    vc: float,
    *,
    head_height: float = HEAD_CENTRE_HEIGHT_M,
    head_height_sd: float = 0.07,
    valid: Tensor | None = None,
    groups: Sequence | Tensor | None = None,
    n_starts: int = 3,
    iters: int = 25,
) -> Calibration:
    r"""Fit one camera's height and pitch to the heads and feet of the people it sees.

    Each pair predicts its head as the image of the point ``head_height`` above its feet's ground point,
    :math:`{}_I H_W(h - h_0)\, {}_W H_I(h)\, q` (supplement eq. (S6) and its inverse). The fit minimises
    the soft-L1 cost of the whitened pixel residuals (per-pair error model ``σ² I + τ² g gᵀ``, ``τ =
    head_height_sd``, ``σ`` the robust pixel scale re-estimated at every step) by Levenberg–Marquardt in
    ``(log h, θ)`` from the best few cells of a coarse grid over the bounds (height 0.5–100 m, pitch
    (0°, 90°]). The model-based covariance is the inverse Gauss–Newton information of the inlier pairs
    under that error model (pixel noise and the spread of head heights, pairs independent). Real
    annotations are not independent: the people of one image share its annotator's habits and, for a
    "fixed" camera that moves slightly, its pose. The reported covariance is therefore cluster-robust:
    the leave-one-cluster-out jackknife of the fit (CR3 sandwich), clusters = ``groups`` (the images) or,
    without ``groups``, single pairs (robust to heavy-tailed and uneven pixel noise), never smaller than
    the model-based one in any direction; with fewer than :data:`MIN_CLUSTERS` clusters the model-based
    one alone (warned about when ``groups`` are given). ``extra`` says which (``"covariance"``) and keeps
    the model-based sds (``"model_height_sd_m"``, ``"model_pitch_sd_deg"``).

    Only ``θ`` and ``h / head_height`` are determined by the pairs: the absolute height is as good as the
    assumed ``head_height`` (its covariance does not include an error of the population's mean head
    height; a mean off by 5 % scales the height by 5 %).

    Args:
        head, feet: ``(N, 2)`` pixels ``(u, v)`` (u = column, v = row) of the same people.
        fu, fv, uc, vc: intrinsics, pixels of the same image.
        head_height: assumed height of the ``head`` points above the ground, metres: by default
            :data:`HEAD_CENTRE_HEIGHT_M` (1.60, head centres); :data:`HEAD_TOP_HEIGHT_M` (1.70) for the
            tops of heads (person boxes); 1.75 for the paper's pedestrian-height convention. The fitted
            height scales exactly with it; the pitch does not depend on it.
        head_height_sd: prior spread of people's head heights, metres (0.07 by default).
        valid: ``(N,)`` bool, pairs to use (default all). Pairs with the head not above the feet or
            non-finite coordinates are skipped with a warning.
        groups: ``(N,)`` the image of each pair (integers or any hashable labels) when the pairs pool
            several images of one camera: the covariance then treats each image as one cluster of
            possibly correlated errors. None: the pairs are independent (one image, or unknown).
        n_starts: local fits started from distinct grid cells.
        iters: Levenberg–Marquardt iterations per start.

    Returns:
        a :class:`Calibration` (``image_size`` None: set it with ``dataclasses.replace``).

    Raises:
        ValueError: wrong shapes, fewer than 2 usable pairs, non-positive focal lengths or head height.
    """
    head = _as_points(head, "head", False)
    feet = _as_points(feet, "feet", False)
    v = None if valid is None else torch.as_tensor(valid, dtype=torch.bool)[None]
    (c,) = calibrate_head_feet_batch(
        head[None],
        feet[None],
        fu,
        fv,
        uc,
        vc,
        head_height=head_height,
        head_height_sd=head_height_sd,
        valid=v,
        groups=groups,
        n_starts=n_starts,
        iters=iters,
    )
    return c


def predict_heads(calibration: Calibration, feet: Tensor, head_height: float | None = None) -> Tensor:
    """Image positions of the heads of people standing at ``feet`` ``(N, 2)`` under ``calibration``.

    Returns ``(N, 2)`` pixels; NaN rows where the feet are above the horizon (no ground point).
    """
    feet = _as_points(feet, "feet", False)[None]
    hh = calibration.head_height if head_height is None else head_height
    if hh is None:
        hh = HEAD_CENTRE_HEIGHT_M
    K = _intrinsics(calibration.fu, calibration.fv, calibration.uc, calibration.vc, 1)
    h = torch.tensor([calibration.height], dtype=_F64)
    th = torch.tensor([calibration.pitch], dtype=_F64)
    p, ok = _predict_heads(feet, h, th, float(hh), K)
    return torch.where(ok[..., None], p, torch.full_like(p, math.nan))[0]


# --------------------------------------------------------------------------------------------------
# Ground points.
# --------------------------------------------------------------------------------------------------


def _normalise(x: Tensor) -> tuple[Tensor, Tensor]:
    """Hartley normalisation: points ``(N, 2)`` → centred, mean distance √2; returns ``(xn, T)``."""
    c = x.mean(0)
    d = (x - c).norm(dim=-1).mean().clamp_min(1e-12)
    s = math.sqrt(2.0) / d
    T = torch.tensor([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]], dtype=_F64)
    return (x - c) * s, T


def _dlt(src: Tensor, dst: Tensor) -> Tensor:
    """Homography ``dst ~ H src`` from ``N ≥ 4`` correspondences (normalised DLT)."""
    sn, Ts = _normalise(src)
    dn, Td = _normalise(dst)
    x, y = sn[:, 0], sn[:, 1]
    u, v = dn[:, 0], dn[:, 1]
    o, z = torch.ones_like(x), torch.zeros_like(x)
    r1 = torch.stack([x, y, o, z, z, z, -u * x, -u * y, -u], -1)
    r2 = torch.stack([z, z, z, x, y, o, -v * x, -v * y, -v], -1)
    A = torch.cat([r1, r2], 0)
    Vh = torch.linalg.svd(A).Vh
    Hn = Vh[-1].reshape(3, 3)
    return torch.linalg.solve(Td, Hn @ Ts)


def _decompose(G: Tensor, K: Tensor, plan: Tensor):
    """Pose from an image-from-plan homography with known intrinsics (zero-roll model).

    Returns ``(R, C, axis, mirrored)``: the plan-to-optical rotation, the camera centre and the optical
    axis in plan coordinates (``z = x × y``), and whether the camera lies below the plan's ``z = 0``
    plane (a left-handed floor plan: flip its ``y`` and decompose again).
    """
    M = torch.linalg.solve(K, G)
    lam = 2.0 / (M[:, 0].norm() + M[:, 1].norm())
    hom = torch.cat([plan, torch.ones(plan.shape[0], 1, dtype=_F64)], -1)
    depth = (M @ hom.T)[2]
    if float(torch.sign(depth).sum()) < 0:
        lam = -lam
    M = M * lam
    R = torch.stack([M[:, 0], M[:, 1], torch.linalg.cross(M[:, 0], M[:, 1])], -1)
    U, _, Vh = torch.linalg.svd(R)
    R = U @ Vh
    if float(torch.linalg.det(R)) < 0:
        R = U @ torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=_F64)) @ Vh
    t = M[:, 2]
    C = -R.T @ t  # camera centre in plan coordinates (z = x × y)
    axis = R[2]  # optical axis in plan coordinates
    mirrored = float(C[2]) < 0
    return R, C, axis, mirrored


def calibrate_ground_points(
    image_points: Tensor,
    ground_points: Tensor,
    fu: float,
    fv: float,
    uc: float,
    vc: float,
    *,
    iters: int = 30,
    pixel_sd_min: float = 0.5,
) -> Calibration:
    r"""Fit height and pitch to ``N ≥ 4`` ground points with known metric coordinates in a planar frame.

    The frame (a floor plan) may have any origin, rotation and handedness. The plane homography
    (normalised DLT) is decomposed with the intrinsics into the camera's rotation and centre
    (``K⁻¹ G = λ [r₁ r₂ t]``); the pose and the frame's rotation and offset are then refined in pixels
    by Gauss–Newton/Levenberg–Marquardt on the core's :func:`~sdca_geom.world_to_image` (zero roll, as
    everywhere in ``sdca_geom``). Exact without noise.

    Args:
        image_points: ``(N, 2)`` pixels ``(u, v)``.
        ground_points: ``(N, 2)`` metres in the planar frame.
        fu, fv, uc, vc: intrinsics, pixels.
        pixel_sd_min: floor of the pixel noise used for the covariance (a clicked point is not known
            better than this), pixels.

    Returns:
        a :class:`Calibration` with ``method="ground-points"``; ``extra`` holds ``roll_deg`` (of the
        unconstrained decomposition) and ``mirrored``.

    Example:
        >>> cam = GroundCamera.from_fov(torch.tensor([6.0], dtype=torch.float64), 0.5, (384, 512))
        >>> world = torch.tensor([[[8.0, 2.0], [12.0, -3.0], [20.0, 4.0], [15.0, 0.0]]], dtype=torch.float64)
        >>> uv, _ = cam.world_to_image(world)
        >>> plan = world[0] + torch.tensor([100.0, 50.0], dtype=torch.float64)  # a shifted floor plan
        >>> c = calibrate_ground_points(uv[0], plan, cam.fu[0], cam.fv[0], cam.uc[0], cam.vc[0])
        >>> round(c.height, 6), round(c.pitch, 6)
        (6.0, 0.5)

    Raises:
        ValueError: fewer than 4 points, shapes that differ, non-finite values, or (nearly) collinear
            points.
    """
    img = _as_points(image_points, "image_points", False)
    gp = _as_points(ground_points, "ground_points", False)
    if img.shape != gp.shape:
        raise ValueError(
            f"image_points and ground_points must pair up, got {tuple(img.shape)} and {tuple(gp.shape)}"
        )
    N = img.shape[0]
    if N < 4:
        raise ValueError(f"ground_points: at least 4 points are needed, got {N}")
    if not (bool(torch.isfinite(img).all()) and bool(torch.isfinite(gp).all())):
        raise ValueError("ground_points/image_points: expected finite coordinates")
    for name, pts in (("ground_points", gp), ("image_points", img)):
        sv = torch.linalg.svdvals(pts - pts.mean(0))
        if float(sv[-1]) <= 1e-6 * max(float(sv[0]), 1e-300):
            raise ValueError(f"{name}: the points are (nearly) collinear; spread them over the ground")
    Kt = _intrinsics(fu, fv, uc, vc, 1)
    Km = torch.tensor(
        [[float(Kt[0]), 0.0, float(Kt[2])], [0.0, float(Kt[1]), float(Kt[3])], [0.0, 0.0, 1.0]], dtype=_F64
    )
    plan = gp.clone()
    R, C, axis, mirrored = _decompose(_dlt(plan, img), Km, plan)
    if mirrored:
        plan = plan * torch.tensor([1.0, -1.0], dtype=_F64)
        R, C, axis, _ = _decompose(_dlt(plan, img), Km, plan)
    roll = math.degrees(math.asin(max(-1.0, min(1.0, float(R[0, 2])))))
    height0 = float(C[2])
    pitch0 = math.asin(max(-1.0, min(1.0, -float(axis[2]))))
    fwd = axis[:2] / axis[:2].norm().clamp_min(1e-12)
    phi0 = math.atan2(-float(fwd[1]), float(fwd[0]))
    c, s = math.cos(phi0), math.sin(phi0)
    Rot = torch.tensor([[c, -s], [s, c]], dtype=_F64)
    t0 = -(Rot @ C[:2])
    params = torch.tensor(
        [
            math.log(min(max(height0, HEIGHT_BOUNDS[0]), HEIGHT_BOUNDS[1])),
            min(max(pitch0, _TH_LO), _TH_HI),
            phi0,
            float(t0[0]),
            float(t0[1]),
        ],
        dtype=_F64,
    )

    def project(p: Tensor) -> tuple[Tensor, Tensor]:
        # p: (5,) or per point (N, 5) = (log h, θ, φ, tx, ty); world = Rot(φ) plan + t.
        q = p.expand(N, 5)
        cph, sph = torch.cos(q[:, 2]), torch.sin(q[:, 2])
        wx = cph * plan[:, 0] - sph * plan[:, 1] + q[:, 3]
        wy = sph * plan[:, 0] + cph * plan[:, 1] + q[:, 4]
        K = tuple(k.expand(N) for k in Kt)
        uv, front = world_to_image(torch.stack([wx, wy], -1)[:, None], q[:, 0].exp(), q[:, 1], *K)
        return uv[:, 0], front[:, 0]

    def residuals_and_jacobian(p: Tensor) -> tuple[Tensor, Tensor]:
        # Each point gets its own copy of the parameters: one reverse pass per image coordinate.
        with torch.enable_grad():
            q = p.detach()[None].expand(N, 5).clone().requires_grad_(True)
            uv, _ = project(q)
            du = torch.autograd.grad(uv[:, 0].sum(), q, retain_graph=True)[0]
            dv = torch.autograd.grad(uv[:, 1].sum(), q)[0]
        r = uv.detach() - img
        return r.reshape(-1), torch.stack([du, dv], 1).reshape(2 * N, 5)

    def cost(p: Tensor) -> float:
        uv, front = project(p)
        if not bool(front.all()):
            return math.inf
        return float(((uv - img) ** 2).sum())

    lam = 1e-3
    lo = torch.tensor([math.log(HEIGHT_BOUNDS[0]), _TH_LO, -math.inf, -math.inf, -math.inf], dtype=_F64)
    hi = torch.tensor([math.log(HEIGHT_BOUNDS[1]), _TH_HI, math.inf, math.inf, math.inf], dtype=_F64)
    cur = cost(params)
    for _ in range(iters):
        r, J = residuals_and_jacobian(params)
        A, gvec = J.T @ J, J.T @ r
        damped = A + lam * torch.diag(torch.diagonal(A)) + 1e-12 * torch.eye(5, dtype=_F64)
        step = -torch.linalg.solve(damped, gvec)
        new = torch.maximum(torch.minimum(params + step, hi), lo)
        cn = cost(new)
        if cn < cur:
            params, cur, lam = new, cn, max(lam / 3.0, 1e-12)
            if float(step.abs().max()) < 1e-13:
                break
        else:
            lam = min(lam * 4.0, 1e12)
    r, J = residuals_and_jacobian(params)
    M = 2 * N
    dof = M - 5
    s2 = float((r * r).sum()) / dof if dof > 0 else 0.0
    s2 = max(s2, pixel_sd_min**2)
    cov5 = s2 * torch.linalg.pinv(J.T @ J)
    h = float(params[0].exp())
    D = torch.diag(torch.tensor([h, 1.0], dtype=_F64))
    cov = D @ cov5[:2, :2] @ D
    rms = math.sqrt(float((r * r).sum()) / N)
    sd_h, sd_t = math.sqrt(max(float(cov[0, 0]), 0.0)), math.sqrt(max(float(cov[1, 1]), 0.0))
    warns = []
    if N == 4:
        warns.append("only 4 points: the fit is exact and the uncertainty rests on the 0.5 px floor")
    if abs(roll) > 2.0:
        warns.append(f"the points imply a camera roll of {roll:.1f}°; the zero-roll fit shows it in rms_px")
    warns += _warn_pose(h, float(params[1]), sd_h, sd_t, float(torch.linalg.cond(J.T @ J)))
    return Calibration(
        height=h,
        pitch=float(params[1]),
        covariance=cov,
        fu=float(Kt[0]),
        fv=float(Kt[1]),
        uc=float(Kt[2]),
        vc=float(Kt[3]),
        method="ground-points",
        n_pairs=N,
        inliers=torch.ones(N, dtype=torch.bool),
        rms_px=rms,
        warnings=tuple(warns),
        extra={"roll_deg": roll, "mirrored": bool(mirrored)},
    )
