r"""Table 1 on one data set in one command (``sdca study``): train what needs training within a budget,
evaluate every row on the test split of both protocols, write the table, the JSON and a figure.

The rows (issue 15):

* ``bevnet`` and ``bevnet-<ablation>`` for every :data:`sdca_models.network.bevnet.ABLATIONS` name — one
  training run per row *and protocol*: a row of the scene-disjoint protocol is trained on that protocol's
  train part, so its test scenes are unseen (a model trained on the mixed split has seen them);
* every baseline of :data:`sdca_models.evaluation.baselines.BASELINES` by its ``sdca evaluate --baseline``
  name; the baselines that need a model (:data:`~sdca_models.evaluation.baselines.MODEL_BASELINES`: the
  predicted pose, IV-Net head and feet) use that protocol's ``bevnet`` run.

**Shared pretraining.** The recipe's leading stages that never train the BEV branch (pretraining the
head, feet and pose branches, paper §5.1) are trained once per protocol (``runs/<protocol>/pretrain``);
every BEV-Net row of that protocol starts from its weights (``model.init_from``) and runs the remaining
stages, its learning rate continued where the pretraining left it (:func:`split_pretraining`). The rows
differ only in their BEV branch, so this is what one run per row would do in its first stages, once.

**Recipe rows** (``recipes=True``): the 2 × 2 of issue 15, AdamW's weight decay (0.01 ours, 1e-5 the
authors') × the BEV-stage schedule (ours, the authors'), on the mixed protocol at equal epochs
(:data:`RECIPES`; ``bevnet`` is the fourth cell).

**Budget.** ``budget`` minutes of training wall time, split equally over the runs (the pretraining runs
included): each run gets ``runtime.max_minutes = budget / runs`` and stops with a checkpoint at the end
of the first step past it (so the total may exceed the budget by up to a step per run), or earlier when
its stages end. Evaluation is not counted. The recipe is a training config (``--config``);
the default, :func:`study_recipe`, is the acceptance run's (``configs/acceptance-small.toml``): 5 epochs of
pretraining, 1 epoch of the BEV branch with the GT pose, then joint training that the budget ends. A
recipe in fixed epochs (``configs/study-144.toml``) makes the budget a cap only, so that every row gets
the same steps whatever else the machine runs.

**Resumable.** Everything lives under ``out``: ``runs/<protocol>/<row>/`` (a training run,
:mod:`sdca_models.training.trainer`), ``eval/<protocol>/<row>/`` (an ``sdca evaluate`` report,
:func:`sdca_models.evaluation.evaluate.write_report`). A rerun resumes a run whose checkpoint is below its
share of the budget (bit for bit, ``Trainer(resume=True)``), leaves a finished one alone, and reuses an
evaluation whose checkpoint has not changed; a larger ``budget`` continues every run.

**Outputs** in ``out``: ``study.md`` (Table 1's layout per protocol, the paired comparisons of
``bevnet`` with the other rows, the paper's numbers beside as a reference block), ``study.json``
(:func:`study_json`), ``study_maps.png`` (BEV and risk maps of a few test images, paper Fig. 7,
:func:`draw_study_figure`) and ``study_curves.png`` (validation scores per epoch of every BEV-Net row,
:func:`draw_study_curves`).
"""

from __future__ import annotations

import copy
import json
import math
import os
import platform
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "COMPARED_WITH",
    "PAPER_TABLE1",
    "PROTOCOLS",
    "RECIPES",
    "StudyDataError",
    "StudyResult",
    "authors_bev_stage",
    "bevnet_rows",
    "check_test_parts",
    "draw_study_curves",
    "draw_study_figure",
    "machine_description",
    "recipe_config",
    "row_type",
    "run_config",
    "run_study",
    "split_pretraining",
    "study_comparisons",
    "study_json",
    "study_markdown",
    "study_plan",
    "study_recipe",
    "study_tables",
    "write_outputs",
]

#: The two protocols every row is scored on (the split file's names).
PROTOCOLS: tuple[str, ...] = ("mixed", "scene")
_PROTOCOL_TITLES = {
    "mixed": "Mixed protocol (the paper's Table 1 setting)",
    "scene": "Scene-disjoint protocol",
}

#: Table 1 of the paper (CityUHK-X-BEV test set, mixed protocol): (type, method, BEV MSE ×1e-7, Chamfer D
#: m, D_n %, risk IoU %, global risk MSE ×1e-4), from ``shared/reference/paper-table1.md``.
PAPER_TABLE1: tuple[tuple[str, str, float, float, float, float, float], ...] = (
    ("DET", "Mask R-CNN (COCO)", 3.89, 2.26, 75.3, 46.63, 43.35),
    ("DET", "Faster R-CNN (finetuned)", 2.71, 1.53, 51.0, 67.01, 9.91),
    ("DET", "CSP (CityPersons)", 4.44, 9.71, 323.7, 15.28, 117.9),
    ("CC", "CSRNet (NWPU-Crowd)", 337, 4.13, 137.7, 17.11, 3.10e4),
    ("CC", "DSSINet (ShanghaiTech B)", 4.94, 3.95, 131.7, 29.71, 51.01),
    ("CC", "IV-Net (Head)", 5.36, 3.90, 130.0, 30.01, 40.19),
    ("CC", "IV-Net (Feet)", 8.25, 3.65, 121.7, 22.41, 9.03),
    ("CC", "CC oracle (GT head map + GT pose)", 5.61, 3.51, 117.0, 30.17, 48.13),
    ("SDCA", "BEV-Net", 1.34, 1.25, 41.7, 71.25, 6.24),
    ("SDCA", "− Feet only", 1.38, 1.26, 42.0, 68.12, 7.62),
    ("SDCA", "− Head only", 2.03, 1.32, 44.0, 67.43, 8.95),
    ("SDCA", "− No group transform", 1.36, 1.24, 41.3, 69.65, 7.08),
)
_PAPER_UNSEEN = (
    "Unseen-scene split (supplement): Chamfer D 2.41 m / 80.33 %, risk IoU 54.86 %, global risk MSE 50.14e-4."
)

#: Keys of a row of ``study.json`` (besides ``name`` and ``protocol``) and the evaluation means they hold.
_ROW_KEYS: tuple[tuple[str, str, float], ...] = (
    ("chamfer_m", "chamfer", 1.0),
    ("dn_pct", "chamfer_n", 100.0),
    ("risk_iou_pct", "risk_iou", 100.0),
    ("bev_mse", "bev_mse", 1.0),
    ("global_risk_mse", "global_risk_mse", 1.0),
)


def study_recipe(preset: str = "bevnet-small") -> dict[str, Any]:
    """The default training config of every BEV-Net row (a dict of :class:`TrainConfig` tables).

    The acceptance run's recipe (``configs/acceptance-small.toml``, ``docs/training.md``): the paper's
    optimiser, loss weights and batch size; 5 epochs of pretraining the head, feet and pose branches,
    1 epoch of the BEV branch with the GT pose, then joint training (pose, feet, head unfrozen one epoch
    apart) for up to 150 epochs, which the study's budget ends. ``best.pt`` by validation Chamfer D.
    """
    return {
        "seed": 0,
        "data": {
            "hflip": 0.5,
            "batch_size": 8,
            "val_batch_size": 16,
            "cache_in_memory": True,
            "val_max_images": 96,
        },
        "model": {"preset": preset},
        "stages": [
            {"name": "pretrain", "epochs": 5, "train": ["head", "feet", "pose"], "loss": {"bev": 0.0}},
            {"name": "bev", "epochs": 1, "train": ["bev"], "teacher_forcing": True},
            {
                "name": "joint",
                "epochs": 150,
                "train": ["bev"],
                "unfreeze": [["pose"], ["feet"], ["head"]],
                "unfreeze_every": 1,
            },
        ],
        "checkpoint": {"best_metric": "chamfer", "best_mode": "min"},
    }


def bevnet_rows(ablations: Sequence[str] | None = None) -> list[str]:
    """``bevnet`` and ``bevnet-<ablation>`` for each of ``ablations`` (default: every
    :data:`~sdca_models.network.bevnet.ABLATIONS` name, in its order).

    Raises:
        ValueError: a name that is no ablation.
    """
    from sdca_models.network.bevnet import ABLATIONS

    chosen = list(ABLATIONS) if ablations is None else list(ablations)
    bad = [a for a in chosen if a not in ABLATIONS]
    if bad:
        raise ValueError(f"unknown ablation(s) {bad}; expected names from {list(ABLATIONS)}")
    return ["bevnet", *(f"bevnet-{a}" for a in chosen)]


#: The recipe rows (``recipes=True``, mixed protocol only): issue 15's 2 × 2 of the two departures from
#: the authors' code most likely to matter, at equal epochs; ``bevnet`` itself is the fourth cell (this
#: project's AdamW weight decay 0.01 and unfreeze schedule). ``wd``: the authors' weight decay 1e-5;
#: ``schedule``: the authors' BEV-stage schedule (:func:`authors_bev_stage`).
RECIPES: dict[str, dict[str, bool]] = {
    "recipe-wd1e-5": {"wd": True, "schedule": False},
    "recipe-authors-schedule": {"wd": False, "schedule": True},
    "recipe-authors": {"wd": True, "schedule": True},
}


def _uses_bev(stage: Mapping[str, Any]) -> bool:
    groups = [stage.get("train", ["bev"]), *stage.get("unfreeze", [])]
    return any("bev" in g for g in groups)


def split_pretraining(base: Mapping[str, Any]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """The recipe's leading stages that never train the BEV branch (the pretraining of the head, feet
    and pose branches, paper §5.1), and the recipe of the rest.

    Every BEV-Net row of a protocol starts from one shared pretraining run of these stages (the rows
    differ only in the BEV branch, which they do not touch); the rest's learning rate is scaled by
    ``gamma^epochs`` of the pretraining unless its first stage restarts the schedule, so a row's
    learning rate continues where the pretraining left it, as in one run. AdamW's moments start afresh.
    ``([], base)`` when the first stage trains the BEV branch.
    """
    from sdca_models.training.config import OptimConfig

    stages = [dict(st) for st in base.get("stages", [])]
    k = 0
    while k < len(stages) and not _uses_bev(stages[k]):
        k += 1
    if k == 0 or k == len(stages):
        return [], copy.deepcopy(dict(base))
    rest = copy.deepcopy(dict(base))
    rest["stages"] = stages[k:]
    if not stages[k].get("restart_lr", False):
        optim = rest.setdefault("optim", {})
        epochs = sum(int(st.get("epochs", 1)) for st in stages[:k])
        lr = float(optim.get("lr", OptimConfig.lr))
        optim["lr"] = lr * float(optim.get("gamma", OptimConfig.gamma)) ** epochs
        rest["_base_lr"] = lr
    return stages[:k], rest


def authors_bev_stage(epochs: int) -> dict[str, Any]:
    """The authors' BEV stage on ``epochs`` epochs (``configs/bevnet-small-authors.toml``): the BEV branch
    alone with the GT pose for the first 2.5 % (5 of their 200 epochs; at least one epoch), then the
    predicted pose; head + feet join at 1/4, the pose decoder at 1/2, the pose encoder at 3/4 of the
    stage; the learning rate restarts at the stage's first epoch."""
    return {
        "name": "bev",
        "epochs": int(epochs),
        "train": ["bev"],
        "teacher_forcing_until": 0.025,
        "unfreeze": [["head", "feet"], ["pose_decoder"], ["pose_encoder"]],
        "unfreeze_at": [0.25, 0.5, 0.75],
        "restart_lr": True,
    }


def recipe_config(row_base: Mapping[str, Any], name: str) -> dict[str, Any]:
    """The recipe of :data:`RECIPES` row ``name`` from the rows' recipe ``row_base`` (the stages after the
    pretraining, :func:`split_pretraining`): the authors' weight decay and/or the authors' BEV-stage
    schedule on the same number of epochs (equal budget)."""
    spec = RECIPES[name]
    d = copy.deepcopy(dict(row_base))
    optim = d.setdefault("optim", {})
    if spec["wd"]:
        optim["weight_decay"] = 1e-5
    if spec["schedule"]:
        epochs = sum(int(st.get("epochs", 1)) for st in d.get("stages", []))
        d["stages"] = [authors_bev_stage(epochs)]
        if "_base_lr" in d:  # the authors restart at the initial rate
            optim["lr"] = d["_base_lr"]
    return d


def study_plan(
    base: Mapping[str, Any],
    ablations: Sequence[str] | None = None,
    *,
    scene_ablations: bool = True,
    recipes: bool = False,
) -> dict[str, list[str]]:
    """The BEV-Net rows trained per protocol: ``bevnet`` and the ablations (:func:`bevnet_rows`; on the
    scene-disjoint protocol only with ``scene_ablations``), then the :data:`RECIPES` rows on the mixed
    protocol with ``recipes``."""
    names = bevnet_rows(ablations)
    plan = {p: list(names) if (p == "mixed" or scene_ablations) else ["bevnet"] for p in PROTOCOLS}
    if recipes:
        plan["mixed"] += list(RECIPES)
    return plan


def row_type(name: str) -> str:
    """Table 1's "Type" of a row: DET, CC, SDCA (BEV-Net), or "bound" for the oracles that are no method."""
    if name.startswith(("bevnet", "recipe-")):
        return "SDCA"
    if name.startswith("det-"):
        return "DET"
    if name in ("gt-bev", "feet-oracle", "cc-oracle-points"):
        return "bound"
    return "CC"


def run_config(
    base: Mapping[str, Any],
    name: str,
    protocol: str,
    data: str | os.PathLike,
    out: str | os.PathLike,
    minutes: float,
    *,
    device: str = "auto",
    progress: bool = False,
    synth: Mapping[str, Any] | None = None,
) -> Any:
    """The checked :class:`~sdca_models.training.config.TrainConfig` of BEV-Net row ``name`` on ``protocol``.

    ``base`` (a config dict, :func:`study_recipe` or a file's) with ``out_dir = out/runs/<protocol>/<name>``,
    ``data.root``, ``data.protocol``, ``runtime.max_minutes = minutes``, ``runtime.device``, and for
    ``bevnet-<ablation>`` the ablation's fields (:data:`~sdca_models.network.bevnet.ABLATIONS`) over the
    base's ``model.arch``.

    Raises:
        ConfigError: the base does not make a valid config (the message names the key).
    """
    from sdca_models.network.bevnet import ABLATIONS
    from sdca_models.training.config import config_from_dict

    d = copy.deepcopy(dict(base))
    d.pop("_base_lr", None)
    d["out_dir"] = str(Path(out) / "runs" / protocol / name)
    d.setdefault("data", {}).update(root=str(data), protocol=protocol)
    model = d.setdefault("model", {})
    arch = dict(model.get("arch", {}))
    if name.startswith("bevnet-"):
        arch.update(ABLATIONS[name.removeprefix("bevnet-")])
    model["arch"] = arch
    d.setdefault("runtime", {}).update(max_minutes=float(minutes), device=device)
    d.setdefault("log", {}).update(progress=bool(progress))
    if synth:
        d["synth"] = dict(synth)
    return config_from_dict(d)


# --------------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------------


def _run_progress(cfg: Any) -> dict[str, Any] | None:
    """The progress record of the run's ``last.pt`` (None: no run yet)."""
    from sdca_models.training.checkpoint import load_checkpoint

    last = Path(cfg.out_dir) / "last.pt"
    if not last.is_file():
        return None
    return dict(load_checkpoint(last)["progress"])


def _needs_training(cfg: Any, progress: Mapping[str, Any] | None) -> bool:
    if progress is None:
        return True
    if progress.get("finished"):
        return False
    if cfg.runtime.max_steps and int(progress["step"]) >= cfg.runtime.max_steps:
        return False
    return float(progress["wall_time_s"]) < cfg.runtime.max_minutes * 60.0


def _train_run(cfg: Any, progress: bool) -> dict[str, Any]:
    """Train (or resume, or leave alone) one run; its ``last.pt`` progress afterwards."""
    from sdca_models.training.trainer import train

    state = _run_progress(cfg)
    if _needs_training(cfg, state):
        # No last.pt: start afresh, deleting only a killed attempt's run files (never other files).
        train(cfg, resume=state is not None, force=state is None, progress=progress)
        state = _run_progress(cfg)
    assert state is not None
    return state


def _checkpoint_for_eval(cfg: Any) -> Path:
    """``best.pt`` (best validation Chamfer D in the BEV stages) if the run wrote one, else ``last.pt``."""
    best = Path(cfg.out_dir) / "best.pt"
    return best if best.is_file() else Path(cfg.out_dir) / "last.pt"


# --------------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------------


def _row_model(
    cache: dict[str, tuple[Any, dict[str, Any], str]], cfg: Any, row: str, device: str
) -> tuple[Any, dict[str, Any], str]:
    """The model of BEV-Net row ``row`` (its :func:`_checkpoint_for_eval`), loaded once into ``cache``,
    its checkpoint, and the key of its evaluations (the file and its step)."""
    from sdca_models.training.loading import load_model

    if row not in cache:
        path = _checkpoint_for_eval(cfg)
        model, ckpt = load_model(path, device=device)
        cache[row] = (model, ckpt, f"{path.name}@step{ckpt['progress']['step']}")
    return cache[row]


def _cached_metrics(folder: Path, key: str) -> dict[str, Any] | None:
    path = folder / "metrics.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if data.get("study_key") != key or "metrics" not in data:
        return None
    return data


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(float(v)) else None


class StudyDataError(ValueError):
    """The data set cannot make the study's table (a protocol without test images)."""


def check_test_parts(data: str | os.PathLike) -> None:
    """Refuse a data set that cannot make the study's table: every protocol needs test images.

    Raises:
        StudyDataError: the first protocol whose test part is empty.
    """
    from sdca_models.data import CityUHKBEV

    for p in PROTOCOLS:
        if len(CityUHKBEV(data, split="test", protocol=p)) == 0:
            raise StudyDataError(
                f"{data}: the {p!r} protocol's test part holds no image (too few scenes for a "
                "scene-disjoint split? the study needs at least 4)"
            )


@dataclass
class StudyResult:
    """What :func:`run_study` found: one row per (name, protocol), the runs' states, the times."""

    rows: list[dict[str, Any]]
    runs: dict[str, dict[str, Any]] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    train_minutes: float = 0.0
    eval_minutes: float = 0.0
    comparisons: list[dict[str, Any]] = field(default_factory=list)
    image_size: tuple[int, int] | None = None


def run_study(
    data: str | os.PathLike,
    out: str | os.PathLike,
    budget_minutes: float,
    *,
    base: Mapping[str, Any] | None = None,
    ablations: Sequence[str] | None = None,
    scene_ablations: bool = True,
    recipes: bool = False,
    device: str = "auto",
    pictures: int = 4,
    synth: Mapping[str, Any] | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> StudyResult:
    """Train, evaluate and score every row (module docstring); writes the runs and reports under ``out``.

    Args:
        data: a CityUHK-X-BEV-format data set (``scene_NNN.h5`` and ``splits.json``).
        out: the study's folder (made if absent).
        budget_minutes: training wall time of all runs together, split equally over them.
        base: the training config of the BEV-Net rows (default :func:`study_recipe`).
        ablations: the ablation rows to train besides ``bevnet`` (default: all, :func:`bevnet_rows`).
        scene_ablations: train the ablation rows on the scene-disjoint protocol too (False: the mixed
            protocol only, as the paper's Table 1; ``bevnet`` is trained on both either way).
        recipes: add the :data:`RECIPES` rows (mixed protocol): issue 15's recipe comparison.
        device: ``auto``, ``cpu`` or ``cuda[:N]`` for training and evaluation.
        pictures: test images in ``study_maps.png`` (0 = no figure).
        synth: a ``[synth]`` table: generate ``data`` with it when it holds no scene file.
        progress: tqdm bars.
        log: where one-line notes go (a row that could not run).

    Returns:
        :class:`StudyResult`; ``rows`` per protocol: the baselines as registered, then the BEV-Net rows.
    """
    from tqdm import tqdm

    from sdca_models.app.detectors.baseline import APP_BASELINES, det_hog_predictor
    from sdca_models.data import CityUHKBEV
    from sdca_models.evaluation.baselines import BASELINES, MODEL_BASELINES
    from sdca_models.evaluation.evaluate import baseline_predictor, evaluate, model_predictor, write_report
    from sdca_models.evaluation.protocol import EvalConfig
    from sdca_models.training.datasets import ensure_data
    from sdca_models.training.distributed import resolve_device

    out = Path(out)
    base = study_recipe() if base is None else base
    plans = study_plan(base, ablations, scene_ablations=scene_ablations, recipes=recipes)
    pre_stages, row_base = split_pretraining(base)
    n_runs = sum(len(v) for v in plans.values()) + (len(PROTOCOLS) if pre_stages else 0)
    share = budget_minutes / n_runs
    pre_cfgs = {}
    if pre_stages:
        for p in PROTOCOLS:
            d = copy.deepcopy(dict(base))
            d["stages"] = pre_stages
            pre_cfgs[p] = run_config(
                d, "pretrain", p, data, out, share, device=device, progress=progress, synth=synth
            )
    cfgs = {}
    for p in PROTOCOLS:
        for n in plans[p]:
            d = row_base if n not in RECIPES else recipe_config(row_base, n)
            if pre_stages:
                d = copy.deepcopy(dict(d))
                d.setdefault("model", {})["init_from"] = str(Path(pre_cfgs[p].out_dir) / "last.pt")
            cfgs[(n, p)] = run_config(
                d, n, p, data, out, share, device=device, progress=progress, synth=synth
            )
    first = next(iter(pre_cfgs.values())) if pre_cfgs else next(iter(cfgs.values()))
    ensure_data(first, progress=progress)
    check_test_parts(data)  # before any training: a protocol without test images makes no table
    result = StudyResult(rows=[])
    result.image_size = tuple(int(v) for v in CityUHKBEV(data)[0]["image"].shape[-2:])

    jobs = [((("pretrain", p), c)) for p, c in pre_cfgs.items()] + list(cfgs.items())
    for (n, p), cfg in tqdm(jobs, desc="study: train", disable=not progress):
        state = _train_run(cfg, progress)
        result.runs[f"{p}/{n}"] = {k: state.get(k) for k in ("epoch", "step", "wall_time_s", "finished")}
        if n == "pretrain" and not state.get("finished"):
            log(f"sdca study: {p}/pretrain stopped at its budget share before its epochs ended")
    result.train_minutes = sum(float(r["wall_time_s"]) for r in result.runs.values()) / 60.0
    draw_study_curves(out / "study_curves.png", out, plans)

    t1 = time.perf_counter()
    ecfg = EvalConfig()
    eval_device = str(resolve_device(device))
    # The application room's baselines (det-hog: a real detector) join the evaluation room's.
    baselines = [*BASELINES, *APP_BASELINES]
    jobs = [(p, n) for p in PROTOCOLS for n in [*baselines, *plans[p]]]
    bar = tqdm(total=len(jobs), desc="study: evaluate", disable=not progress)
    for p in PROTOCOLS:
        ds = CityUHKBEV(data, split="test", protocol=p)
        models: dict[str, tuple[Any, dict[str, Any], str]] = {}
        for n in [*baselines, *plans[p]]:
            bar.set_postfix_str(f"{p}/{n}")
            folder = out / "eval" / p / n
            model = ckpt = None
            if n.startswith(("bevnet", "recipe-")):
                model, ckpt, key = _row_model(models, cfgs[(n, p)], n, eval_device)
            elif n in MODEL_BASELINES:
                model, ckpt, key = _row_model(models, cfgs[("bevnet", p)], "bevnet", eval_device)
                key = f"{n}:bevnet:{key}"
            else:
                key = f"{n}:model-free"
            key = f"{key}|{Path(data).resolve()}|test:{len(ds)}"  # a regenerated data set is new
            data_json = _cached_metrics(folder, key)
            if data_json is None:
                from sdca_models.app.cli import checkpoint_magnification

                mag = checkpoint_magnification(ckpt) if ckpt is not None else 100.0
                try:
                    if n.startswith(("bevnet", "recipe-")):
                        predictor = model_predictor(model, magnification=mag)
                    elif n == "det-hog":
                        predictor = det_hog_predictor()
                    else:
                        opts = {"magnification": mag} if n in MODEL_BASELINES else {}
                        predictor = baseline_predictor(n, model, **opts)
                    res = evaluate(predictor, ds, name=n, cfg=ecfg, progress=progress)
                except ImportError as exc:  # an optional extra (OpenCV for det-hog) is missing
                    result.skipped.append(f"{p}/{n}: not run: {exc}")
                    log(f"sdca study: {p}/{n} not run: {exc}")
                    bar.update(1)
                    continue
                info = {"study_key": key, "protocol": p, "split": "test", "data": str(data), "baseline": n}
                write_report(res, folder, info)
                data_json = {**res.to_json(), **info}
            m = data_json["metrics"]
            row: dict[str, Any] = {"name": n, "protocol": p}
            for k, src, f in _ROW_KEYS:
                row[k] = _finite(m[src] * f)
            row["images"] = int(m["num_images"])
            result.rows.append(row)
            bar.update(1)
        if pictures and p == "mixed":
            model, ckpt, _ = _row_model(models, cfgs[("bevnet", p)], "bevnet", eval_device)
            from sdca_models.app.cli import checkpoint_magnification

            draw_study_figure(
                out / "study_maps.png", ds, model, checkpoint_magnification(ckpt), pictures, ecfg
            )
    bar.close()
    result.comparisons = study_comparisons(out, result.rows)
    result.eval_minutes = (time.perf_counter() - t1) / 60.0
    return result


#: The rows ``bevnet`` is compared with per image (:func:`study_comparisons`), besides every other
#: BEV-Net row: the paper's competitors and the CC variants.
COMPARED_WITH: tuple[str, ...] = (
    "cc-oracle",
    "cc-oracle-plain",
    "det-pseudo-pred-pose",
    "det-pseudo",
    "det-hog",
    "ivnet-head",
    "ivnet-feet",
)


def study_comparisons(out: str | os.PathLike, rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """``bevnet`` minus each of :data:`COMPARED_WITH` and every other BEV-Net row, per protocol, on the
    same test images: the mean difference of Chamfer D (m) and risk IoU (points) with its 95 %
    paired-bootstrap interval (:func:`sdca_models.evaluation.compare.paired_bootstrap`), from the
    evaluations' ``per_image.csv`` under ``out/eval``. Rows without a report are left out."""
    from sdca_models.evaluation.compare import paired_bootstrap, read_per_image

    out = Path(out)
    found: list[dict[str, Any]] = []
    for p in PROTOCOLS:
        names = [str(r["name"]) for r in rows if r["protocol"] == p]
        if "bevnet" not in names:
            continue
        others = [n for n in COMPARED_WITH if n in names]
        others += [n for n in names if n != "bevnet" and n.startswith(("bevnet", "recipe-"))]
        base = out / "eval" / p / "bevnet" / "per_image.csv"
        if not base.is_file():
            continue
        a = read_per_image(base)
        for n in others:
            f = out / "eval" / p / n / "per_image.csv"
            if f.is_file():
                found.append({"a": "bevnet", "b": n, "protocol": p, **paired_bootstrap(a, read_per_image(f))})
    return found


# --------------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------------


def machine_description(device: str = "cpu", note: str = "") -> str:
    """One line: the CPU model and cores (or the CUDA device), torch's version, and ``note``."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    text = f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}"
    if device.startswith("cuda") and torch.cuda.is_available():
        text = f"{torch.cuda.get_device_name(torch.device(device))}; host {text}"
    return f"{text}; {note}" if note else text


def study_json(result: StudyResult, machine: str, command: str) -> dict[str, Any]:
    """``{"rows": [{"name", "protocol", "chamfer_m", "dn_pct", "risk_iou_pct", "bev_mse",
    "global_risk_mse", "images"}, ...], "machine", "command", "minutes", "comparisons", "image_size"}``
    (``image_size`` the data's ``[H, W]``); a comparison
    is :func:`study_comparisons`' record (``a``, ``b``, ``protocol``, ``chamfer_m`` and ``risk_iou_pct``
    each with ``mean_difference``, ``ci95``, ``significant``, ``a_better_images``, ``images``).

    ``bev_mse`` and ``global_risk_mse`` are the plain means (not ×1e-7 / ×1e-4); a value that is not
    finite is ``null``; ``minutes`` is the training wall time of all runs together (from their
    checkpoints, so it counts every resumed session).
    """
    return {
        "rows": result.rows,
        "machine": machine,
        "command": command,
        "minutes": round(result.train_minutes, 3),
        "comparisons": result.comparisons,
        "image_size": list(result.image_size) if result.image_size else None,
    }


def _cell(v: float | None, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)


_TABLE_HEAD = (
    "| Type | Method | BEV heatmap MSE ×1e-7 ↓ | Chamfer D (m) / D_n % ↓ | Local risk IoU % ↑ "
    "| Global risk MSE ×1e-4 ↓ | images |"
)


def study_tables(
    rows: Sequence[Mapping[str, Any]], comparisons: Sequence[Mapping[str, Any]] = (), heading: str = "##"
) -> str:
    """The study's tables in Markdown: Table 1's layout per protocol (``rows`` of :func:`study_json`),
    then the paired comparisons; ``heading`` is the sections' Markdown level. ``docs/results.md`` holds
    this text of the committed ``study.json`` (a test compares them)."""
    head = _TABLE_HEAD
    lines: list[str] = []
    for p in PROTOCOLS:
        lines += [f"{heading} {_PROTOCOL_TITLES[p]}", "", head, "|---|---|---:|---:|---:|---:|---:|"]
        for r in (r for r in rows if r["protocol"] == p):
            bev = None if r["bev_mse"] is None else r["bev_mse"] * 1e7
            grisk = None if r["global_risk_mse"] is None else r["global_risk_mse"] * 1e4
            chamfer = f"{_cell(r['chamfer_m'], '.2f')} / {_cell(r['dn_pct'], '.1f')}"
            lines.append(
                f"| {row_type(r['name'])} | {r['name']} | {_cell(bev, '.2f')} | {chamfer} "
                f"| {_cell(r['risk_iou_pct'], '.2f')} | {_cell(grisk, '.2f')} | {r['images']} |"
            )
        lines.append("")
    if comparisons:
        lines += [
            f"{heading} Paired comparisons (bevnet minus the row, same test images)",
            "",
            "Mean per-image difference and its 95 % paired-bootstrap interval; * where the interval "
            "excludes 0. Chamfer D: negative = bevnet better; risk IoU: positive = bevnet better.",
            "",
            "| Protocol | bevnet minus | Δ Chamfer D (m) | bevnet closer on | Δ risk IoU (points) "
            "| bevnet higher on |",
            "|---|---|---:|---:|---:|---:|",
        ]
        for c in comparisons:
            cells = []
            for k in ("chamfer_m", "risk_iou_pct"):
                v = c[k]
                lo, hi = v["ci95"]
                star = "*" if v["significant"] else ""
                cells += [
                    f"{v['mean_difference']:+.2f}{star} [{lo:+.2f}, {hi:+.2f}]",
                    f"{v['a_better_images']} / {v['images']}",
                ]
            lines.append(f"| {c['protocol']} | {c['b']} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def study_markdown(result: StudyResult, machine: str, command: str, budget_minutes: float) -> str:
    """``study.md``: Table 1's layout per protocol, the paper's Table 1 beside as a reference block."""
    lines = [
        "# Table 1 study (`sdca study`)",
        "",
        f"- command: `{command}`",
        f"- machine: {machine}",
        f"- training: {result.train_minutes:.1f} min of wall time over {len(result.runs)} runs (budget "
        f"{budget_minutes:g} min, split equally); evaluation {result.eval_minutes:.1f} min",
        "",
    ]
    lines += study_tables(result.rows, result.comparisons).splitlines()
    head = _TABLE_HEAD
    if result.skipped:
        lines += ["Rows not run:", "", *(f"- {s}" for s in result.skipped), ""]
    lines += [
        "## Reference: the paper's Table 1 (CityUHK-X-BEV, not this data set)",
        "",
        head.replace(" | images |", " |"),
        "|---|---|---:|---:|---:|---:|",
    ]
    for t, name, bev, d, dn, iou, gr in PAPER_TABLE1:
        lines.append(f"| {t} | {name} | {bev:g} | {d:.2f} / {dn:.1f} | {iou:.2f} | {gr:g} |")
    lines += ["", _PAPER_UNSEEN, ""]
    return "\n".join(lines)


@torch.no_grad()
def draw_study_figure(
    path: str | os.PathLike,
    dataset: Any,
    model: Any,
    magnification: float,
    count: int,
    cfg: Any = None,
    baseline: str = "cc-oracle",
) -> Path:
    """Paper Fig. 7: for the first ``count`` images of ``dataset``, the image, the GT, BEV-Net and
    ``baseline`` BEV maps, and their risk maps with the risk masks (contours), side by side."""
    import numpy as np

    import sdca_geom as g
    from sdca_models.data import camera_from_batch, collate_sdca
    from sdca_models.evaluation.evaluate import baseline_predictor, model_predictor
    from sdca_models.evaluation.pictures import denormalize
    from sdca_models.evaluation.protocol import EvalConfig
    from sdca_models.plotting import plt as _plt
    from sdca_models.plotting import save_figure

    cfg = cfg or EvalConfig()
    n = min(count, len(dataset))
    batch = collate_sdca([dataset[i] for i in range(n)])
    maps = {
        "GT": batch["bev_map"].float(),
        "BEV-Net": model_predictor(model, magnification=magnification)(batch).float().cpu(),
        baseline: baseline_predictor(baseline)(batch).float().cpu(),
    }
    cams = camera_from_batch(batch)
    plt = _plt()
    cols = 1 + 2 * len(maps)
    fig, axes = plt.subplots(n, cols, figsize=(2.3 * cols, 2.2 * n), squeeze=False)
    for j in range(n):
        cam = cams[j]
        s = cam.bev_scale(maps["GT"].shape[-2])
        axes[j, 0].imshow(denormalize(batch["image"][j]))
        axes[j, 0].set_title(f"image {j}: {int(batch['num_people'][j])} people", fontsize=8)
        gt_mask = None
        # One colour scale per row and kind (the ground truth's), so an empty prediction looks empty.
        gt = maps["GT"][j : j + 1]
        bev_max = max(float(gt.max()), 1e-12)
        risk_max = max(float(g.risk_map(gt, s, cfg.safe_distance).max()), cfg.risk_threshold)
        for k, (label, bev) in enumerate(maps.items()):
            b = bev[j : j + 1]
            risk = g.risk_map(b, s, cfg.safe_distance)
            mask = g.risk_mask(risk, cfg.risk_threshold)
            gt_mask = mask if gt_mask is None else gt_mask
            iou = float(g.mask_iou(mask, gt_mask)[0])
            axes[j, 1 + k].imshow(b[0, 0].numpy(), cmap="viridis", vmin=0.0, vmax=bev_max)
            axes[j, 1 + k].set_title(f"{label} BEV (sum {float(b.sum()):.1f})", fontsize=8)
            ax = axes[j, 1 + len(maps) + k]
            ax.imshow(risk[0, 0].numpy(), cmap="inferno", vmin=0.0, vmax=risk_max)
            ax.contour(mask[0, 0].numpy().astype(np.float64), levels=[0.5], colors="cyan", linewidths=0.6)
            ax.set_title(f"{label} risk" + ("" if k == 0 else f" (IoU {100 * iou:.0f} %)"), fontsize=8)
    for a in axes.flat:
        a.set_xticks([])
        a.set_yticks([])
    fig.suptitle(
        f"BEV and risk maps of {n} test images (risk mask: risk >= {cfg.risk_threshold})", fontsize=9
    )
    fig.tight_layout()
    return save_figure(fig, path)


def draw_study_curves(
    path: str | os.PathLike, out: str | os.PathLike, plans: Mapping[str, Sequence[str]]
) -> Path | None:
    """Validation Chamfer D and risk IoU per epoch of every BEV-Net row (its ``epochs.csv``), one panel
    pair per protocol: how far each row got within the budget and whether it was still improving. Epochs
    count from the start of the shared pretraining, whose own epochs (no BEV output yet) are not drawn.
    None when no run has an epoch yet."""

    from sdca_models.plotting import plt as _plt
    from sdca_models.plotting import save_figure

    out = Path(out)
    curves: dict[str, dict[str, tuple[list[int], list[float], list[float]]]] = {}
    for p in PROTOCOLS:
        pre = len(_epoch_rows(out / "runs" / p / "pretrain" / "epochs.csv"))
        for n in plans.get(p, []):
            rows = [r for r in _epoch_rows(out / "runs" / p / n / "epochs.csv") if r.get("val/chamfer")]
            if not rows:
                continue
            e = [pre + int(r["epoch"]) for r in rows]
            ch = [float(r["val/chamfer"]) for r in rows]
            iou = [100.0 * float(r["val/risk_iou"]) for r in rows]
            curves.setdefault(p, {})[n] = (e, ch, iou)
    if not curves:
        return None
    plt = _plt()
    fig, axes = plt.subplots(len(curves), 2, figsize=(10, 3.4 * len(curves)), squeeze=False)
    for i, (p, rows) in enumerate(curves.items()):
        for n, (e, ch, iou) in rows.items():
            style = "-" if n == "bevnet" else ("--" if n.startswith("recipe-") else ":")
            axes[i, 0].plot(e, ch, style, marker="o", ms=3, label=n, lw=2 if n == "bevnet" else 1.2)
            axes[i, 1].plot(e, iou, style, marker="o", ms=3, label=n, lw=2 if n == "bevnet" else 1.2)
        axes[i, 0].set_ylabel(f"{p}: validation Chamfer D (m)")
        axes[i, 1].set_ylabel(f"{p}: validation risk IoU (%)")
        for a in axes[i]:
            a.set_xlabel("epoch (pretraining included)")
            a.grid(alpha=0.3)
        axes[i, 1].legend(fontsize=7, loc="best")
    fig.suptitle("BEV-Net rows within the study's budget: validation scores per epoch", fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _epoch_rows(path: Path) -> list[dict[str, str]]:
    """The epoch records of a run's ``epochs.csv`` (none when it is absent)."""
    import csv

    if not path.is_file():
        return []
    with path.open(newline="") as fh:
        return [r for r in csv.DictReader(fh) if r.get("kind") == "epoch"]


def write_outputs(
    result: StudyResult, out: str | os.PathLike, machine: str, command: str, budget_minutes: float
) -> tuple[Path, Path]:
    """Write ``study.json`` and ``study.md`` into ``out`` (each through a temporary file and a rename)."""
    out = Path(out)
    paths = []
    for name, text in (
        ("study.json", json.dumps(study_json(result, machine, command), indent=2) + "\n"),
        ("study.md", study_markdown(result, machine, command, budget_minutes)),
    ):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        os.replace(tmp, out / name)
        paths.append(out / name)
    return paths[0], paths[1]
