r"""Evaluation of a model or a baseline over a split: the Table 1 columns (``sdca evaluate``).

:func:`evaluate` runs a *predictor* (a function ``batch -> BEV density (B, 1, H_B, W_B)``, people per BEV
pixel) over a dataset and scores every image with :func:`sdca_geom.evaluate_sdca` against the
ground-truth BEV map and geometry (the ground-truth camera of the image; a model predicts its own pose
for the warp, but the BEV grid on which it is scored is the ground truth's). :func:`model_predictor` and
:func:`baseline_predictor` build predictors; :func:`write_report` writes

* ``metrics.json`` — the means, the Table 1 numbers in their units, and the run's facts;
* ``table.md`` — a markdown row in Table 1's layout (:func:`markdown_table` joins several);
* ``per_image.csv`` — every image's values, with its ``scene/index`` id;
* ``pictures/*.png`` — optional pictures of predicted versus ground-truth BEV and risk maps.

Ground truth for the Chamfer distance (``eval.gt_from``): ``"points"`` (default) uses the annotated
feet world positions (exact; people closer than a few pixels stay distinct), ``"peaks"`` the peaks of
the ground-truth map (the paper's protocol text is silent on it; ``docs/training.md``).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

import sdca_geom as g
from sdca_models.evaluation.protocol import EvalConfig

__all__ = [
    "EvalResult",
    "baseline_predictor",
    "evaluate",
    "markdown_table",
    "model_predictor",
    "score_batch",
    "write_report",
]

Predictor = Callable[[Mapping[str, Tensor]], Tensor]

#: Table 1 columns: (header, key in the means, factor).
_COLUMNS = (
    ("BEV MSE ×1e-7 ↓", "bev_mse", 1e7),
    ("Chamfer D (m) ↓", "chamfer", 1.0),
    ("D_n % ↓", "chamfer_n", 100.0),
    ("Risk IoU % ↑", "risk_iou", 100.0),
    ("Global risk MSE ×1e-4 ↓", "global_risk_mse", 1e4),
)


def score_batch(
    density: Tensor, batch: Mapping[str, Tensor], cfg: EvalConfig | None = None
) -> dict[str, Tensor]:
    """:func:`sdca_geom.evaluate_sdca` of predicted BEV densities against a batch's ground truth.

    Args:
        density: ``(B, 1, H_B, W_B)`` predicted people per BEV pixel (non-negative; a model's magnified
            output divided by ``m`` and clamped at 0, :func:`sdca_models.network.bevnet.density`).
        batch: the data layer's batch (``bev_map``, camera keys, ``world_points``, ``num_people``).
        cfg: protocol settings (:class:`sdca_models.evaluation.protocol.EvalConfig`).

    Returns:
        :func:`sdca_geom.evaluate_sdca`'s per-image dict.
    """
    from sdca_models.data import camera_from_batch

    cfg = cfg or EvalConfig()
    target = batch["bev_map"]
    cam = camera_from_batch(batch)
    kwargs: dict[str, Any] = {}
    if cfg.gt_from == "points":
        kwargs = {"gt_points": batch["world_points"], "gt_valid": batch["num_people"]}
    return g.evaluate_sdca(
        density.detach().to(device=target.device, dtype=target.dtype),
        target,
        cam.to(device=target.device),
        safe_distance=cfg.safe_distance,
        risk_threshold=cfg.risk_threshold,
        nms_size=cfg.nms_size,
        peak_threshold=cfg.peak_threshold,
        **kwargs,
    )


def model_predictor(
    model: nn.Module, teacher_forcing: bool = False, magnification: float = 100.0
) -> Predictor:
    """A predictor running a BEV-Net (eval mode, no gradients); ``teacher_forcing`` warps with the GT pose."""
    from sdca_models.data import camera_from_batch
    from sdca_models.network.bevnet import density

    device = next(model.parameters()).device

    @torch.no_grad()
    def predict(batch: Mapping[str, Tensor]) -> Tensor:
        model.eval()
        cam = camera_from_batch(batch).to(device=device)
        out = model(batch["image"].to(device), cam, teacher_forcing=teacher_forcing)
        predict.last = out  # type: ignore[attr-defined]  (pose errors, pictures)
        return density(out["bev_map"].float(), magnification)

    return predict


def baseline_predictor(name: str, model: nn.Module | None = None, **options: Any) -> Predictor:
    """A predictor for :data:`sdca_models.evaluation.baselines.BASELINES` ``name``."""
    from sdca_models.evaluation.baselines import BASELINES, MODEL_BASELINES, baseline_bev

    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; expected one of {sorted(BASELINES)}")
    if name in MODEL_BASELINES and model is None:
        raise ValueError(f"baseline {name!r} needs a model checkpoint")

    def predict(batch: Mapping[str, Tensor]) -> Tensor:
        return baseline_bev(name, batch, model, **options)

    return predict


@dataclass
class EvalResult:
    """What :func:`evaluate` found: the means, Table 1 numbers, per-image rows and pose errors."""

    name: str
    metrics: dict[str, float]
    table1: dict[str, float]
    rows: list[dict[str, Any]]
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"name": self.name, "metrics": self.metrics, "table1": self.table1, **self.extra}


def _ids(dataset: Any, indices: Sequence[int]) -> list[str]:
    entries = getattr(dataset, "entries", None)
    if entries is None:
        return [str(i) for i in indices]
    return [f"{entries[i][0]}/{entries[i][1]}" for i in indices]


@torch.no_grad()
def evaluate(
    predictor: Predictor,
    dataset: Any,
    *,
    name: str = "model",
    cfg: EvalConfig | None = None,
    batch_size: int = 8,
    max_images: int = 0,
    pictures: int = 0,
    picture_dir: str | os.PathLike | None = None,
    progress: bool = False,
) -> EvalResult:
    """Score ``predictor`` on every image of ``dataset`` (a :class:`sdca_models.data.CityUHKBEV`).

    Args:
        predictor: ``batch -> (B, 1, H_B, W_B)`` BEV densities.
        dataset: items of the batch contract.
        name: the method's label in tables.
        cfg: protocol settings.
        batch_size: images per forward pass.
        max_images: only the first ``n`` images (0 = all).
        pictures: draw the first ``n`` images' BEV and risk maps into ``picture_dir``.
        picture_dir: folder of the pictures.
        progress: a tqdm bar.

    Returns:
        :class:`EvalResult`; for model predictors ``extra`` holds the mean absolute pose errors.
    """
    from tqdm import tqdm

    from sdca_models.data import camera_from_batch, collate_sdca

    cfg = cfg or EvalConfig()
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if max_images < 0:
        raise ValueError(f"max_images must be >= 0 (0 = all), got {max_images}")
    if pictures < 0:
        raise ValueError(f"pictures must be >= 0, got {pictures}")
    n = len(dataset) if not max_images else min(max_images, len(dataset))
    if n == 0:
        raise ValueError("the dataset holds no image to evaluate")
    acc = g.SDCAAccumulator()
    pose = {"height_abs_m": 0.0, "pitch_abs_deg": 0.0}
    has_pose = False
    drawn = 0
    for start in tqdm(range(0, n, batch_size), desc=f"evaluate {name}", disable=not progress, leave=False):
        idx = list(range(start, min(start + batch_size, n)))
        batch = collate_sdca([dataset[i] for i in idx])
        pred = predictor(batch)
        expect = tuple(batch["bev_map"].shape)
        if tuple(pred.shape) != expect:
            raise ValueError(f"predictor {name!r} returned shape {tuple(pred.shape)}, expected {expect}")
        res = score_batch(pred, batch, cfg)
        acc.update(res, ids=_ids(dataset, idx))
        last = getattr(predictor, "last", None)
        if last is not None and "height" in last:
            has_pose = True
            cam = camera_from_batch(batch)
            pose["height_abs_m"] += float((last["height"].cpu() - cam.height).abs().sum())
            pose["pitch_abs_deg"] += float((last["pitch"].cpu() - cam.pitch).abs().sum()) * 180 / math.pi
        if pictures and drawn < pictures and picture_dir is not None:
            from sdca_models.evaluation.pictures import save_sdca_picture

            Path(picture_dir).mkdir(parents=True, exist_ok=True)
            for j, i in enumerate(idx):
                if drawn >= pictures:
                    break
                ident = _ids(dataset, [i])[0].replace("/", "_")
                save_sdca_picture(
                    Path(picture_dir) / f"{drawn:03d}_{ident}.png", batch, j, pred, cfg, title=name
                )
                drawn += 1
    metrics = acc.compute()
    extra: dict[str, Any] = {"num_images": n}
    if has_pose:
        extra["pose_height_mae_m"] = pose["height_abs_m"] / n
        extra["pose_pitch_mae_deg"] = pose["pitch_abs_deg"] / n
    return EvalResult(name, metrics, acc.table1(), acc.rows(), extra)


def markdown_table(results: Iterable[EvalResult | Mapping[str, Any]]) -> str:
    """Table 1's layout, one row per result (an :class:`EvalResult` or its ``metrics.json`` dict)."""
    head = "| Method | " + " | ".join(c[0] for c in _COLUMNS) + " | images |"
    sep = "|---|" + "---:|" * (len(_COLUMNS) + 1)
    lines = [head, sep]
    for r in results:
        d = r.to_json() if isinstance(r, EvalResult) else dict(r)
        m = d["metrics"]
        cells = []
        for _, key, f in _COLUMNS:
            v = m.get(key, float("nan")) * f
            cells.append(f"{v:.3f}" if key in ("chamfer",) else f"{v:.2f}")
        lines.append(f"| {d['name']} | " + " | ".join(cells) + f" | {int(m.get('num_images', 0))} |")
    return "\n".join(lines) + "\n"


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_report(
    result: EvalResult, out_dir: str | os.PathLike, info: Mapping[str, Any] | None = None
) -> Path:
    """Write ``metrics.json``, ``table.md`` and ``per_image.csv`` of ``result`` to ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = {**result.to_json(), **(dict(info) if info else {})}
    _atomic_text(out / "metrics.json", json.dumps(data, indent=2))
    _atomic_text(out / "table.md", markdown_table([result]))
    if result.rows:
        cols = list(result.rows[0])
        tmp = out / ".per_image.csv.tmp"
        with tmp.open("w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols)
            w.writeheader()
            w.writerows(result.rows)
        os.replace(tmp, out / "per_image.csv")
    return out
