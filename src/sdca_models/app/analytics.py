"""Risk analytics for public-health readers (paper §5.3): per image and over a collection of images.

From a BEV map (predicted by a model, or rendered from known feet positions) and the camera, an
:class:`ImageReport` lists each person's ground position in metres, their local risk (the number of people
within the safe distance, read off the risk map at their BEV pixel, paper §3.4), the pairs of people closer
than the safe distance with their distances in metres, the global risk (people in violation per square
metre of ground) and the share of people complying with "no gathering of k or more" rules. A
:class:`Summary` aggregates reports: compliance shares, the distribution of individual and scene risk,
and the images of highest risk (risk-based retrieval). Numbers are plain floats in metres, ready for
JSON/CSV; :func:`save_analysis_picture` draws one report.

Two ways of counting people close to someone, reported side by side:

* ``risk`` — the paper's local risk at the person's BEV pixel: the heatmap mass within ``d0``. It is
  fractional (the Gaussian spreads over ``σ`` BEV pixels, and a person at the map's edge loses part of
  the disc), and includes the person themself (≈ 1 alone).
* ``neighbours`` — the exact number of other people closer than ``d0``, from the world positions.

Pairs closer than the safe distance grow with the square of the crowd (a low camera over a dense crowd
gives hundreds of thousands), so what is written and drawn is bounded while the totals stay exact:

* :meth:`ImageReport.to_dict` (``images.json``) lists at most :data:`MAX_JSON_PAIRS` pairs per image —
  the closest, in ``(i, j)`` order — with ``num_violating_pairs`` (the total) and
  ``violating_pairs_truncated``; :func:`pairs_csv` (``pairs.csv``) lists every pair, one line each, for
  programs that need them all.
* :func:`save_analysis_picture` draws at most :data:`MAX_DRAWN_PAIRS` pairs (the closest), as one line
  collection per view, and says "showing K of P pairs" in the picture when it leaves some out.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

import sdca_geom as g
from sdca_models.plotting import plt as _plt
from sdca_models.plotting import save_figure as _save

__all__ = [
    "ImageReport",
    "Person",
    "Summary",
    "analyze_bev_maps",
    "analyze_world_points",
    "closest_pairs",
    "exact_local_risk",
    "pairs_csv",
    "people_csv",
    "save_analysis_picture",
    "save_risk_histogram",
    "summarize",
]

#: Rules "no gathering of k or more people" whose compliance share is reported (the paper uses 2 and 5).
COMPLIANCE_RULES = (2, 5)

#: At most this many violating pairs per image in :meth:`ImageReport.to_dict` (the closest ones).
MAX_JSON_PAIRS = 1000

#: At most this many violating pairs drawn per picture (the closest ones).
MAX_DRAWN_PAIRS = 2000


def closest_pairs(pairs: Sequence[tuple[int, int, float]], limit: int) -> list[tuple[int, int, float]]:
    """The ``limit`` closest of ``pairs`` ``(i, j, distance_m)`` (ties by ``(i, j)``), in ``(i, j)`` order.

    All of them, in ``(i, j)`` order, when there are at most ``limit``.
    """
    if limit < 0:
        raise ValueError(f"limit must be >= 0, got {limit}")
    if len(pairs) <= limit:
        return sorted(pairs)
    arr = np.asarray([(p[2], p[0], p[1]) for p in pairs], dtype=np.float64).reshape(-1, 3)
    order = np.lexsort((arr[:, 2], arr[:, 1], arr[:, 0]))[:limit]
    return sorted(pairs[k] for k in order.tolist())


@dataclass
class Person:
    id: int
    x_m: float
    y_m: float
    u_bev: float
    v_bev: float
    u_img: float
    v_img: float
    risk: float
    neighbours: int


@dataclass
class ImageReport:
    image: str
    camera_height_m: float
    camera_pitch_deg: float
    metres_per_bev_px: float
    bev_area_m2: float
    num_people: int
    people: list[Person]
    violating_pairs: list[tuple[int, int, float]]
    num_in_violation: int
    global_risk_per_m2: float
    risk_area_m2: float
    compliance: dict[str, float]
    safe_distance_m: float
    risk_threshold: float

    @property
    def num_violating_pairs(self) -> int:
        return len(self.violating_pairs)

    def to_dict(self, max_pairs: int = MAX_JSON_PAIRS) -> dict:
        """JSON-ready: every field, with at most ``max_pairs`` violating pairs (the closest, in ``(i, j)``
        order), ``num_violating_pairs`` (all of them) and ``violating_pairs_truncated``."""
        d: dict = {}
        for f in fields(self):
            if f.name == "people":
                d["people"] = [asdict(p) for p in self.people]
            elif f.name == "violating_pairs":
                shown = closest_pairs(self.violating_pairs, max_pairs)
                d["num_violating_pairs"] = self.num_violating_pairs
                d["violating_pairs"] = [{"i": i, "j": j, "distance_m": dist} for i, j, dist in shown]
                d["violating_pairs_truncated"] = len(shown) < self.num_violating_pairs
            elif f.name == "compliance":
                d["compliance"] = dict(self.compliance)
            else:
                d[f.name] = getattr(self, f.name)
        return d


@dataclass
class Summary:
    num_images: int
    num_people: int
    people_per_image: float
    share_in_violation: float
    compliance: dict[str, float]
    global_risk_mean_per_m2: float
    global_risk_max_per_m2: float
    individual_risk_histogram: dict[str, list[float]]
    riskiest_images: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)

    def markdown(self) -> str:
        rows = [
            ("images", f"{self.num_images}"),
            ("people", f"{self.num_people} ({self.people_per_image:.1f} per image)"),
            ("people closer than the safe distance to someone", f"{100 * self.share_in_violation:.1f} %"),
        ]
        rows += [
            (f"comply with 'no gathering of {k}+' (risk < {k})", f"{100 * v:.1f} %")
            for k, v in ((int(k.split("<")[1]), v) for k, v in self.compliance.items())
        ]
        rows += [
            ("global risk, mean (people in violation per m²)", f"{self.global_risk_mean_per_m2:.4f}"),
            ("global risk, max", f"{self.global_risk_max_per_m2:.4f}"),
        ]
        lines = ["| measure | value |", "|---|---|", *[f"| {a} | {b} |" for a, b in rows]]
        if self.riskiest_images:
            lines += [
                "",
                "| riskiest images | global risk (1/m²) | people | in violation |",
                "|---|---|---|---|",
            ]
            lines += [
                f"| {r['image']} | {r['global_risk_per_m2']:.4f} | {r['num_people']} "
                f"| {r['num_in_violation']} |"
                for r in self.riskiest_images
            ]
        return "\n".join(lines)


def _check_maps(bev_map: Tensor, camera: g.GroundCamera) -> None:
    if not isinstance(bev_map, Tensor) or bev_map.dim() != 4 or bev_map.shape[1] != 1:
        raise ValueError(
            f"bev_map must be a (B, 1, H_B, W_B) tensor, got {getattr(bev_map, 'shape', bev_map)}"
        )
    if camera.batch_size != bev_map.shape[0]:
        raise ValueError(f"camera has batch size {camera.batch_size} but bev_map has {bev_map.shape[0]}")


def _report(
    name: str,
    cam: g.GroundCamera,
    bev_size: tuple[int, int],
    bev_pts: Tensor,
    world: Tensor,
    bev_map: Tensor,
    safe_distance: float,
    risk_threshold: float,
) -> ImageReport:
    """One image: ``cam`` a batch of 1, ``bev_pts``/``world`` (K, 2), ``bev_map`` (1, 1, H_B, W_B)."""
    H_B, W_B = bev_size
    s = float(cam.bev_scale(H_B)[0])
    risk = g.risk_map(bev_map, s, safe_distance)
    mask = g.risk_mask(risk, risk_threshold)
    inside = (
        (bev_pts[:, 0] > -0.5)
        & (bev_pts[:, 0] < W_B - 0.5)
        & (bev_pts[:, 1] > -0.5)
        & (bev_pts[:, 1] < H_B - 0.5)
    )
    ind = torch.zeros(len(bev_pts), dtype=risk.dtype)
    if bool(inside.any()):
        ind[inside] = g.individual_risk(risk, [bev_pts[inside]])[0].cpu()
    pairs, dists = g.violating_pairs(world, safe_distance)
    neighbours = torch.zeros(len(world), dtype=torch.long)
    if len(pairs):
        neighbours.index_add_(0, pairs[:, 0], torch.ones(len(pairs), dtype=torch.long))
        neighbours.index_add_(0, pairs[:, 1], torch.ones(len(pairs), dtype=torch.long))
    uv, _ = cam.world_to_image(world[None].to(cam.dtype)) if len(world) else (torch.zeros(1, 0, 2), None)
    people = [
        Person(
            id=i,
            x_m=float(world[i, 0]),
            y_m=float(world[i, 1]),
            u_bev=float(bev_pts[i, 0]),
            v_bev=float(bev_pts[i, 1]),
            u_img=float(uv[0, i, 0]),
            v_img=float(uv[0, i, 1]),
            risk=float(ind[i]),
            neighbours=int(neighbours[i]),
        )
        for i in range(len(world))
    ]
    n = len(people)
    compliance = {f"risk<{k}": (float((ind < k).double().mean()) if n else 1.0) for k in COMPLIANCE_RULES}
    return ImageReport(
        image=name,
        camera_height_m=float(cam.height[0]),
        camera_pitch_deg=math.degrees(float(cam.pitch[0])),
        metres_per_bev_px=s,
        bev_area_m2=H_B * W_B * s * s,
        num_people=n,
        people=people,
        violating_pairs=[
            (int(i), int(j), float(d)) for (i, j), d in zip(pairs.tolist(), dists.tolist(), strict=True)
        ],
        num_in_violation=int((neighbours > 0).sum()),
        global_risk_per_m2=float(g.global_risk(bev_map, mask, s)[0]),
        risk_area_m2=float(mask.sum()) * s * s,
        compliance=compliance,
        safe_distance_m=safe_distance,
        risk_threshold=risk_threshold,
    )


def analyze_bev_maps(
    bev_map: Tensor,
    camera: g.GroundCamera,
    names: Sequence[str] | None = None,
    *,
    safe_distance: float = 1.5,
    risk_threshold: float = 1.8,
    nms_size: int = 5,
    peak_threshold: float = 1e-3,
) -> list[ImageReport]:
    """Reports from BEV density maps (people per BEV pixel, e.g. a model's ``density(bev_map)``).

    People are the maps' peaks (the evaluation protocol's NMS and threshold, paper §3.4), placed in metres
    with ``_W T_B``.

    Args:
        bev_map: ``(B, 1, H_B, W_B)`` non-negative density, not magnified.
        camera: the ``B`` cameras (intrinsics in pixels of the image the BEV map belongs to).
        names: image identifiers for the reports.
    """
    _check_maps(bev_map, camera)
    B, _, H_B, W_B = bev_map.shape
    names = list(names) if names is not None else [str(i) for i in range(B)]
    peaks = g.heatmap_peaks(bev_map.detach(), nms_size=nms_size, threshold=peak_threshold)
    out = []
    for b in range(B):
        cam = camera[b].to(torch.float64)
        pts = peaks[b].to(torch.float64)
        world = cam.bev_to_world(pts[None], (H_B, W_B))[0] if len(pts) else pts
        out.append(
            _report(
                names[b],
                cam,
                (H_B, W_B),
                pts,
                world,
                bev_map[b : b + 1].detach().double(),
                safe_distance,
                risk_threshold,
            )
        )
    return out


def analyze_world_points(
    world_points: Sequence[Tensor],
    camera: g.GroundCamera,
    bev_size: tuple[int, int],
    names: Sequence[str] | None = None,
    *,
    sigma: float = 5.0,
    safe_distance: float = 1.5,
    risk_threshold: float = 1.8,
    keep_outside: bool = False,
) -> tuple[list[ImageReport], Tensor]:
    """Reports from known feet positions on the ground (annotations or a detector's output), in metres.

    The BEV map is rendered as the data set's ground truth is (σ-pixel Gaussians at the BEV positions,
    :func:`sdca_geom.render_heatmap`), so risk maps match the evaluation protocol's. People whose BEV
    position falls outside the map are left out (the map is the analysed region, as in the protocol),
    unless ``keep_outside``: then every person is reported (in the given order, so ``id`` is the index
    into ``world_points[b]``), with their exact pairs and neighbours; the map, its global risk and risk
    mask hold the people inside it, and the local risk of a person outside the map is the same quantity
    computed without the map (:func:`exact_local_risk`).

    Returns:
        ``(reports, bev_maps)`` with ``bev_maps`` ``(B, 1, H_B, W_B)`` float64.
    """
    B = camera.batch_size
    if len(world_points) != B:
        raise ValueError(
            f"world_points must hold one (K, 2) tensor per camera ({B}), got {len(world_points)}"
        )
    names = list(names) if names is not None else [str(i) for i in range(B)]
    reports, maps = [], []
    for b in range(B):
        cam = camera[b].to(torch.float64)
        world = torch.as_tensor(world_points[b], dtype=torch.float64).reshape(-1, 2)
        bev = cam.world_to_bev(world[None], bev_size)[0] if len(world) else world
        # The BEV map is the analysed region: people outside it are left out, as in the protocol.
        keep = (
            (bev[:, 0] >= -0.5)
            & (bev[:, 0] < bev_size[1] - 0.5)
            & (bev[:, 1] >= -0.5)
            & (bev[:, 1] < bev_size[0] - 0.5)
        )
        inside = bev[keep]
        if not keep_outside:
            world, bev = world[keep], inside
        bev_map = g.render_heatmap(inside[None], bev_size, sigma=sigma)
        maps.append(bev_map)
        rep = _report(names[b], cam, bev_size, bev, world, bev_map, safe_distance, risk_threshold)
        if keep_outside and not bool(keep.all()):
            s = rep.metres_per_bev_px
            out = torch.nonzero(~keep)[:, 0]
            exact = exact_local_risk(world, out, sigma * s, safe_distance)
            for k, r in zip(out.tolist(), exact.tolist(), strict=True):
                rep.people[k].risk = float(r)
            risks = torch.tensor([p.risk for p in rep.people], dtype=torch.float64)
            rep.compliance = {f"risk<{k}": float((risks < k).double().mean()) for k in COMPLIANCE_RULES}
        reports.append(rep)
    return reports, torch.cat(maps)


def exact_local_risk(world: Tensor, index: Tensor, sigma_m: float, safe_distance: float = 1.5) -> Tensor:
    r"""The local risk of people ``index`` without a map: each person's Gaussian mass within ``d0``.

    The map's local risk (paper §3.4) is the BEV heatmap's mass within ``d0`` of a person: every person
    ``q`` contributes the mass of an isotropic Gaussian of sd ``σ`` (metres) centred on ``x_q`` that lies
    in the disc of radius ``d0`` around ``x_p``, :math:`P(\|x_q + \sigma Z - x_p\| < d_0)` with ``Z``
    standard normal in 2-D, i.e. the noncentral χ² (2 degrees of freedom) distribution function at
    ``(d0/σ)²`` with non-centrality ``(‖x_q − x_p‖/σ)²``. The person themself contributes
    ``1 − exp(−d0²/2σ²)`` (≈ 1). It equals the map's reading up to the map's pixel grid and the kernel's
    truncation at ``3σ`` (docs/application.md).

    Args:
        world: ``(N, 2)`` ground positions of everyone, metres.
        index: ``(K,)`` the people whose risk is wanted.
        sigma_m: the Gaussian's sd in metres (σ BEV pixels × metres per BEV pixel).
        safe_distance: ``d0`` in metres.

    Returns:
        ``(K,)`` float64.
    """
    from scipy.stats import ncx2

    w = torch.as_tensor(world, dtype=torch.float64).reshape(-1, 2).numpy()
    idx = torch.as_tensor(index, dtype=torch.long).reshape(-1).numpy()
    if len(idx) == 0:
        return torch.zeros(0, dtype=torch.float64)
    d2 = ((w[idx][:, None, :] - w[None, :, :]) ** 2).sum(-1) / sigma_m**2
    mass = ncx2.cdf((safe_distance / sigma_m) ** 2, 2, d2)
    return torch.from_numpy(np.asarray(mass, dtype=np.float64).sum(1))


def summarize(reports: Iterable[ImageReport], top_k: int = 5, bins: Sequence[float] | None = None) -> Summary:
    """Aggregate image reports: compliance shares, risk distributions, the riskiest images."""
    reports = list(reports)
    risks = np.array([p.risk for r in reports for p in r.people], dtype=np.float64)
    n = len(risks)
    edges = np.asarray(bins if bins is not None else np.arange(0.0, 11.0, 0.5), dtype=np.float64)
    hist, _ = np.histogram(np.clip(risks, edges[0], edges[-1] - 1e-9), bins=edges)
    in_violation = sum(r.num_in_violation for r in reports)
    gr = np.array([r.global_risk_per_m2 for r in reports], dtype=np.float64)
    ranked = sorted(reports, key=lambda r: r.global_risk_per_m2, reverse=True)[:top_k]
    return Summary(
        num_images=len(reports),
        num_people=n,
        people_per_image=n / len(reports) if reports else 0.0,
        share_in_violation=in_violation / n if n else 0.0,
        compliance={f"risk<{k}": float((risks < k).mean()) if n else 1.0 for k in COMPLIANCE_RULES},
        global_risk_mean_per_m2=float(gr.mean()) if len(gr) else 0.0,
        global_risk_max_per_m2=float(gr.max()) if len(gr) else 0.0,
        individual_risk_histogram={"edges": edges.tolist(), "counts": hist.astype(float).tolist()},
        riskiest_images=[
            {
                "image": r.image,
                "global_risk_per_m2": r.global_risk_per_m2,
                "num_people": r.num_people,
                "num_in_violation": r.num_in_violation,
            }
            for r in ranked
        ],
    )


def people_csv(reports: Iterable[ImageReport], source_lines: Sequence[Sequence[int]] | None = None) -> str:
    """One row per person: image, id, metres, BEV and image pixels, risk, neighbours closer than d0.

    Args:
        source_lines: per report, the line of each person (in ``people`` order) in the file they were read
            from (``sdca analyze --points``): adds a last column ``source_line``.
    """
    reports = list(reports)
    if source_lines is not None and len(source_lines) != len(reports):
        raise ValueError(
            f"source_lines: expected one list per report ({len(reports)}), got {len(source_lines)}"
        )
    buf = io.StringIO()
    fields = ["image", *Person.__dataclass_fields__.keys()]
    if source_lines is not None:
        fields.append("source_line")
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    for k, r in enumerate(reports):
        if source_lines is not None and len(source_lines[k]) != len(r.people):
            raise ValueError(f"source_lines[{k}]: expected {len(r.people)} lines, got {len(source_lines[k])}")
        for n, p in enumerate(r.people):
            row = {
                "image": r.image,
                **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(p).items()},
            }
            if source_lines is not None:
                row["source_line"] = int(source_lines[k][n])
            w.writerow(row)
    return buf.getvalue()


def pairs_csv(reports: Iterable[ImageReport], uncertainty: Sequence | None = None) -> str:
    """Every violating pair of every image, one row each: ``image,i,j,distance_m,distance_sd_m,p_closer``.

    ``i``, ``j`` are the people's ids (their rows within the image in ``people.csv``), ``distance_m`` their
    ground distance, ``distance_sd_m`` its sd under the camera pose's uncertainty and ``p_closer`` the
    probability that the true distance is below the safe distance (:mod:`sdca_models.app.pairs`).

    Args:
        reports: the image reports.
        uncertainty: one :class:`sdca_models.app.pairs.PairUncertainty` per report; None for a pose known
            exactly (every sd 0, ``p_closer`` 1 below the safe distance). A report's ``PairUncertainty``
            with ``sd`` None (a pose predicted by a model) leaves both columns empty.
    """
    from sdca_models.app.pairs import KNOWN_POSE, pair_uncertainty

    reports = list(reports)
    if uncertainty is None:
        uncertainty = [pair_uncertainty(r, None, KNOWN_POSE) for r in reports]
    if len(uncertainty) != len(reports):
        raise ValueError(f"uncertainty: expected one per report ({len(reports)}), got {len(uncertainty)}")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["image", "i", "j", "distance_m", "distance_sd_m", "p_closer"])
    for r, u in zip(reports, uncertainty, strict=True):
        if u.sd is None:
            w.writerows((r.image, i, j, round(d, 4), "", "") for i, j, d in r.violating_pairs)
        else:
            w.writerows(
                (r.image, i, j, round(d, 4), round(float(sd), 4), round(float(p), 4))
                for (i, j, d), sd, p in zip(r.violating_pairs, u.sd, u.p_closer, strict=True)
            )
    return buf.getvalue()


def write_json(path: str | os.PathLike, obj: object) -> Path:
    """Write JSON atomically (temp file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    os.replace(tmp, path)
    return path


def write_text(path: str | os.PathLike, text: str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


# --------------------------------------------------------------------------------------------------
# Pictures
# --------------------------------------------------------------------------------------------------


def save_analysis_picture(
    image: np.ndarray,
    camera: g.GroundCamera,
    bev_map: Tensor,
    report: ImageReport,
    path: str | os.PathLike,
    title: str | None = None,
    max_pairs: int = MAX_DRAWN_PAIRS,
) -> Path:
    """Draw one report: the photo with the risk map back-projected onto the ground, people coloured by their
    risk and red lines between people closer than the safe distance (paper Fig. 1, 7); beside it the BEV
    map with the risk mask, the same pairs and their distances in metres, and a 5 m scale bar.

    The pairs are one line collection per view, at most ``max_pairs`` of them (the closest); when some are
    left out the picture says "showing K of P pairs".

    Args:
        image: ``(H, W, 3)`` uint8 RGB.
        camera: one camera (batch of 1), intrinsics in pixels of ``image``.
        bev_map: ``(1, 1, H_B, W_B)`` density the report was made from.
        max_pairs: the most violating pairs drawn.
    """
    plt = _plt()
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LinearSegmentedColormap

    H, W = image.shape[:2]
    _, _, H_B, W_B = bev_map.shape
    cam = camera.to(torch.float64)
    s = report.metres_per_bev_px
    risk = g.risk_map(bev_map.double(), s, report.safe_distance_m)
    risk_img = g.image_warp(risk, *cam.as_tuple(), image_size=(H, W))[0, 0].contiguous().numpy()
    roi, outlines = g.bev_roi_mask(*cam.as_tuple(), image_size=(H, W), bev_size=(H_B, W_B))

    fig, axes = plt.subplots(1, 2, figsize=(13, 5.2), gridspec_kw={"width_ratios": [W / H, W_B / H_B]})
    ax = axes[0]
    ax.imshow(image)
    cmap = LinearSegmentedColormap.from_list("risk", [(1, 1, 0, 0), (1, 0.8, 0, 0.35), (1, 0, 0, 0.6)])
    ax.imshow(np.clip(risk_img, 0, 4), cmap=cmap, vmin=0, vmax=4, extent=(-0.5, W - 0.5, H - 0.5, -0.5))
    if len(outlines[0]):
        o = outlines[0].numpy()
        ax.plot(*np.vstack([o, o[:1]]).T, color="red", lw=1)
    pts = {p.id: p for p in report.people}
    drawn = closest_pairs(report.violating_pairs, max_pairs)
    if drawn:
        segments = [[(pts[i].u_img, pts[i].v_img), (pts[j].u_img, pts[j].v_img)] for i, j, _ in drawn]
        ax.add_collection(LineCollection(segments, colors="red", linewidths=1.2))
    if report.people:
        sc = ax.scatter(
            [p.u_img for p in report.people],
            [p.v_img for p in report.people],
            c=[p.risk for p in report.people],
            cmap="RdYlGn_r",
            vmin=0,
            vmax=4,
            s=14,
            edgecolors="k",
            linewidths=0.4,
            zorder=3,
        )
        fig.colorbar(sc, ax=ax, fraction=0.03, pad=0.01, label="local risk (people within d0)")
    ax.set_xlim(-0.5, W - 0.5)
    ax.set_ylim(H - 0.5, -0.5)
    ax.set_axis_off()
    caption = (
        title
        or f"{report.image}: {report.num_people} people, {report.num_in_violation} closer than "
        f"{report.safe_distance_m:g} m to someone, global risk {report.global_risk_per_m2:.3f}/m²"
    )
    if len(drawn) < report.num_violating_pairs:
        caption += f"\nshowing {len(drawn):,} of {report.num_violating_pairs:,} pairs (the closest)"
    ax.set_title(caption, fontsize=9)

    ax = axes[1]
    ax.imshow(
        bev_map[0, 0].detach().double().numpy(), cmap="gray_r", extent=(-0.5, W_B - 0.5, H_B - 0.5, -0.5)
    )
    mask = (risk[0, 0] >= report.risk_threshold).numpy()
    if mask.any():
        ax.contour(mask.astype(float), levels=[0.5], colors="red", linewidths=1)
    ax.contour(roi[0].numpy().astype(float), levels=[0.5], colors="tab:blue", linewidths=0.8, linestyles="--")
    if drawn:
        segments = [[(pts[i].u_bev, pts[i].v_bev), (pts[j].u_bev, pts[j].v_bev)] for i, j, _ in drawn]
        ax.add_collection(LineCollection(segments, colors="red", linewidths=1))
    if len(drawn) <= 25:
        for i, j, d in drawn:
            a, b = pts[i], pts[j]
            um, vm = (a.u_bev + b.u_bev) / 2, (a.v_bev + b.v_bev) / 2
            # Only labels inside the map: one outside it (people beyond the BEV region are kept by
            # analyze_world_points(keep_outside=True)) would stretch the saved figure around it.
            if -0.5 <= um <= W_B - 0.5 and -0.5 <= vm <= H_B - 0.5:
                ax.text(um, vm, f"{d:.1f}", color="red", fontsize=6)
    if report.people:
        ax.scatter(
            [p.u_bev for p in report.people], [p.v_bev for p in report.people], s=10, c="tab:green", zorder=3
        )
    bar = 5.0 / s
    if bar < 0.8 * W_B:
        ax.plot([0.05 * W_B, 0.05 * W_B + bar], [0.95 * H_B] * 2, color="k", lw=3)
        ax.text(0.05 * W_B, 0.93 * H_B, "5 m", fontsize=8)
    ax.set_xlim(-0.5, W_B - 0.5)
    ax.set_ylim(H_B - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(
        f"BEV ({H_B}x{W_B}, {s * 100:.1f} cm/px, {report.bev_area_m2:.0f} m²): "
        f"risk ≥ {report.risk_threshold:g} in red, camera's view dashed",
        fontsize=9,
    )
    return _save(fig, path)


def save_risk_histogram(summary: Summary, path: str | os.PathLike) -> Path:
    """Histogram of individual risk with the compliance thresholds (paper Fig. 8, bottom)."""
    plt = _plt()
    edges = np.asarray(summary.individual_risk_histogram["edges"])
    counts = np.asarray(summary.individual_risk_histogram["counts"])
    fig, ax = plt.subplots(figsize=(6, 3.4))
    total = max(counts.sum(), 1.0)
    ax.bar(
        edges[:-1],
        100 * counts / total,
        width=np.diff(edges),
        align="edge",
        color="tab:orange",
        edgecolor="k",
        lw=0.4,
    )
    for k in COMPLIANCE_RULES:
        share = summary.compliance.get(f"risk<{k}", float("nan"))
        ax.axvline(k, color="k", ls="--", lw=0.8)
        ax.text(k + 0.05, ax.get_ylim()[1] * 0.9, f"{100 * share:.0f}% below {k}", fontsize=8)
    ax.set_xlabel("individual risk (people within the safe distance, incl. oneself)")
    ax.set_ylabel("% of people")
    ax.set_title(f"{summary.num_people} people in {summary.num_images} images", fontsize=9)
    return _save(fig, path)
