r"""Every setting of a training run as nested dataclasses, loaded from TOML or YAML, with CLI overrides.

A config file is a TOML (``tomllib``; ``tomli`` on Python 3.10) or YAML (``pyyaml``, optional) document
whose tables mirror :class:`TrainConfig`::

    seed = 0
    out_dir = "runs/bevnet-small"

    [data]
    root = "data/synth-small"
    batch_size = 8

    [model]
    preset = "bevnet-small"
    [model.arch]            # BEVNetConfig fields replaced on the preset
    output_activation = "relu"

    [[stages]]              # the staged recipe of paper §5.1, in order
    name = "pretrain"
    epochs = 50
    train = ["head", "feet", "pose"]
    loss = { bev = 0.0 }

Overrides ``KEY=VALUE`` (``sdca train CONFIG --set optim.lr=4e-4 --set stages.0.epochs=2``) address a
field by its dotted path (list items by their index) and parse ``VALUE`` as a TOML value (``4e-4``,
``true``, ``[1, 2]``, ``"text"``); a bare word that is no TOML value is taken as a string.

Loading is strict: an unknown key, a value of the wrong type or a value out of range raises
:class:`ConfigError` naming the dotted path of the field and what was expected.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import sys
import types
import typing
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sdca_models.evaluation.protocol import EvalConfig
from sdca_models.network.bevnet import BRANCHES
from sdca_models.network.losses import LOSS_TERMS, LossWeights

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = [
    "POSE_PARTS",
    "TRAIN_UNITS",
    "VAL_KEYS",
    "CheckpointConfig",
    "ConfigError",
    "DataConfig",
    "EvalConfig",
    "LogConfig",
    "LossWeights",
    "ModelConfig",
    "OptimConfig",
    "RuntimeConfig",
    "StageConfig",
    "TrainConfig",
    "apply_overrides",
    "config_diff",
    "config_from_dict",
    "config_to_dict",
    "load_config",
    "parse_override",
    "read_config_file",
    "synth_settings",
]

#: Validation values besides the loss terms (:data:`~sdca_models.network.losses.LOSS_TERMS`): the mean
#: absolute errors of the predicted camera height (m) and pitch (degrees).
VAL_POSE_KEYS: tuple[str, ...] = ("height_abs", "pitch_abs_deg")
#: The SDCA metrics of validation (:class:`sdca_geom.SDCAAccumulator`'s means; ``sdca_bev_mse`` is its
#: unmagnified ``bev_mse``, apart from the loss's magnified ``bev_mse``).
VAL_SDCA_KEYS: tuple[str, ...] = (
    "sdca_bev_mse",
    "chamfer",
    "chamfer_n",
    "risk_iou",
    "global_risk_mse",
    "num_pred",
    "num_gt",
)
#: Keys of the validation record (``val/KEY`` in the log) that ``checkpoint.best_metric`` may name.
VAL_KEYS: tuple[str, ...] = LOSS_TERMS + VAL_POSE_KEYS + VAL_SDCA_KEYS
#: The pose branch's two parts, which a stage may train or unfreeze apart (the authors' recipe unfreezes
#: the pose decoder before the pose encoder): ``pose_encoder`` is its ResNet, ``pose_decoder`` its FC layers;
#: ``pose`` is both.
POSE_PARTS: tuple[str, ...] = ("pose_encoder", "pose_decoder")
#: The names ``stages.N.train`` and ``stages.N.unfreeze`` take, in the order a plan lists them.
TRAIN_UNITS: tuple[str, ...] = ("head", "feet", "pose", *POSE_PARTS, "bev")


class ConfigError(ValueError):
    """A config file, a field or an override that is not valid; the message names the dotted path."""


@dataclass
class DataConfig:
    """Where the data lives and how batches are drawn.

    Attributes:
        root: folder of ``scene_NNN.h5`` files and ``splits.json`` (``sdca synth`` writes one).
        protocol: ``"mixed"`` (the paper's setting) or ``"scene"`` (scene-disjoint).
        split_file: split file; ``""`` = ``root/splits.json``.
        train_split, val_split: parts of the split file for training and validation (train : val = 4 : 1
            in the files ``sdca synth`` writes, as in the paper).
        hflip: probability of the exact horizontal flip about ``u = W/2`` per training image.
        batch_size: the **global** batch size (paper: 8); under DDP each of ``N`` ranks takes
            ``batch_size / N`` images per step.
        val_batch_size: batch size of validation (per rank).
        num_workers: DataLoader worker processes (0 = load in the training process).
        drop_last: drop the last incomplete training batch of an epoch (BatchNorm needs > 1 image).
        val_max_images: validate on ``n`` validation images only, evenly spaced over the part (0 = all).
        cache_in_memory: keep every decoded item in memory after its first read (small data sets,
            ``num_workers = 0``).
    """

    root: str = "data/synth"
    protocol: str = "mixed"
    split_file: str = ""
    train_split: str = "train"
    val_split: str = "val"
    hflip: float = 0.5
    batch_size: int = 8
    val_batch_size: int = 8
    num_workers: int = 0
    drop_last: bool = True
    val_max_images: int = 0
    cache_in_memory: bool = False


@dataclass
class ModelConfig:
    """The network: a :data:`sdca_models.network.bevnet.PRESETS` name plus field overrides.

    Attributes:
        preset: ``"bevnet"`` (the paper's), ``"bevnet-small"`` or ``"bevnet-tiny"``.
        arch: :class:`sdca_models.network.bevnet.BEVNetConfig` fields replaced on the preset.
        vgg_weights, resnet_weights: optional local torchvision ImageNet weight files (``""`` = none).
        init_from: an sdca checkpoint whose model weights start a fresh run (``""`` = none): every
            parameter and buffer whose name and shape match is copied, the rest keep their seeded
            initialisation (an ablation's BEV branch). Ignored on resume (the run's own checkpoint
            holds the weights). ``sdca study`` starts every row from its protocol's shared pretraining.
    """

    preset: str = "bevnet-small"
    arch: dict = field(default_factory=dict)
    vgg_weights: str = ""
    resnet_weights: str = ""
    init_from: str = ""


@dataclass
class OptimConfig:
    """AdamW with an exponential learning-rate decay per epoch (paper §5.1: lr 8e-4, factor 0.98).

    Attributes:
        lr: initial learning rate.
        gamma: the learning rate of epoch ``e`` is ``lr · gamma^(e − e0)``, ``e0`` the start of the
            schedule (0, or the first epoch of the last stage with ``restart_lr``).
        weight_decay: AdamW's decoupled weight decay. The paper is silent; 0.01 is torch's AdamW default
            and this project's choice, the authors' code uses 1e-5 (``docs/training.md``, "The recipe").
        betas, eps: AdamW's.
        grad_clip: clip the global gradient norm to this value (0 = no clipping).
    """

    lr: float = 8e-4
    gamma: float = 0.98
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    grad_clip: float = 0.0


@dataclass
class StageConfig:
    """One stage of the staged recipe (paper §5.1).

    Attributes:
        name: a label for logs.
        epochs: epochs of this stage (0 skips it).
        train: branches trained from the stage's first epoch (``head``, ``feet``, ``pose``, ``bev``);
            the others are frozen (``requires_grad=False`` and BatchNorm in eval mode).
        unfreeze: groups of branches unfrozen step by step: group ``i`` joins at the start of epoch
            ``(i + 1) · unfreeze_every`` of the stage, or at ``unfreeze_at[i]`` when that is given. Besides
            :data:`~sdca_models.network.bevnet.BRANCHES`, ``train`` and ``unfreeze`` take the two parts
            of the pose branch, ``pose_encoder`` (its ResNet) and ``pose_decoder`` (its FC layers)
            (:data:`TRAIN_UNITS`).
        unfreeze_every: epochs between two unfreezing steps.
        unfreeze_at: fractions of the stage, one per ``unfreeze`` group, non-decreasing, in ``[0, 1)``:
            group ``i`` joins at the first epoch ``e`` of the stage with ``e >= unfreeze_at[i] · epochs``
            (the authors' recipe; ``[]`` = ``unfreeze_every``).
        teacher_forcing: warp with the ground-truth pose instead of the predicted one (the whole stage).
        teacher_forcing_until: warp with the ground-truth pose during the first fraction of the stage (the
            epochs ``e < teacher_forcing_until · epochs``), the predicted one after (0 = never; not with
            ``teacher_forcing``).
        restart_lr: restart the learning-rate schedule at this stage's first epoch.
        loss: :class:`~sdca_models.network.losses.LossWeights` fields replaced for this stage (e.g.
            ``{bev = 0.0}`` while the BEV branch is not trained; a zero BEV weight also stops gradients
            through the BEV branch).
        track_best: compare this stage's validation scores for ``best.pt``; default (None): when the
            stage's BEV loss weight is positive.
    """

    name: str = "joint"
    epochs: int = 1
    train: list[str] = field(default_factory=lambda: list(BRANCHES))
    unfreeze: list[list[str]] = field(default_factory=list)
    unfreeze_every: int = 1
    unfreeze_at: list[float] = field(default_factory=list)
    teacher_forcing: bool = False
    teacher_forcing_until: float = 0.0
    restart_lr: bool = False
    loss: dict = field(default_factory=dict)
    track_best: bool | None = None


@dataclass
class CheckpointConfig:
    """Checkpoints (written atomically; ``last.pt`` after every epoch).

    Attributes:
        every_steps: also write ``last.pt`` every ``n`` optimisation steps (0 = only at epoch ends).
        snapshot_every_epochs: keep a weights-only ``epoch_NNNN.pt`` every ``n`` epochs (0 = none); with
            the training time stored in each, they give metric-versus-time curves.
        best_metric: the validation value compared for ``best.pt`` (a key of the ``val/`` log record
            without the prefix: ``chamfer``, ``risk_iou``, ``loss``, ``bev``, ...).
        best_mode: ``"min"`` or ``"max"``.
    """

    every_steps: int = 0
    snapshot_every_epochs: int = 0
    best_metric: str = "chamfer"
    best_mode: str = "min"


@dataclass
class LogConfig:
    """Logging: ``log.jsonl``, ``steps.csv``, ``epochs.csv`` and ``loss_curves.png`` in ``out_dir``.

    Attributes:
        progress: tqdm progress bars (rank 0 only).
        every_steps: write a step record every ``n`` steps (epoch records always).
        plot: draw ``loss_curves.png`` at each stage end and at the end.
    """

    progress: bool = True
    every_steps: int = 1
    plot: bool = True


@dataclass
class RuntimeConfig:
    """Devices, precision and budgets.

    Attributes:
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; under torchrun
            each rank takes ``cuda:LOCAL_RANK``.
        amp: mixed precision on CUDA: ``"off"``, ``"bf16"`` or ``"fp16"`` (with a gradient scaler). On
            the CPU training always runs in float32 and a requested ``amp`` is ignored with a warning.
        channels_last: put the model and the images in ``torch.channels_last`` memory format.
        dtype: ``"float32"`` (training) or ``"float64"`` (numerical checks, e.g. DDP versus one process;
            not with ``amp``).
        num_threads: ``torch.set_num_threads`` (0 = leave torch's default).
        sync_bn: under DDP, synchronise BatchNorm statistics over the ranks (a CPU-capable
            implementation on gloo, ``torch.nn.SyncBatchNorm`` on CUDA) so that training equals a
            single-process run with the same global batch.
        max_minutes: stop (with a checkpoint) once the run's wall time exceeds this budget (0 = none).
        max_steps: stop (with a checkpoint) after this many optimisation steps in total (0 = none).
    """

    device: str = "auto"
    amp: str = "off"
    channels_last: bool = False
    dtype: str = "float32"
    num_threads: int = 0
    sync_bn: bool = True
    max_minutes: float = 0.0
    max_steps: int = 0


def _default_stages() -> list[StageConfig]:
    """The paper's recipe (§5.1): 50 + 5 + 195 epochs."""
    return [
        StageConfig(name="pretrain", epochs=50, train=["head", "feet", "pose"], loss={"bev": 0.0}),
        StageConfig(name="bev", epochs=5, train=["bev"]),
        StageConfig(
            name="joint", epochs=195, train=["bev"], unfreeze=[["pose"], ["feet"], ["head"]], unfreeze_every=1
        ),
    ]


@dataclass
class TrainConfig:
    """A whole training run.

    Attributes:
        seed: seeds the model initialisation, the data order and flips, and dropout.
        out_dir: where checkpoints, logs and plots go (not empty: a run never writes into the current
            folder unasked; ``"."`` asks).
        data, model, optim, checkpoint, log, eval, runtime: see their classes.
        loss: the loss constants, :class:`~sdca_models.network.losses.LossWeights` itself (paper §4.4).
        stages: the staged recipe, run in order.
        synth: optional ``sdca synth`` settings used by ``sdca train`` to generate ``data.root`` when it
            holds no scene files: ``preset`` (``"default"`` or ``"small"``), ``workers`` and any
            :class:`sdca_models.data.synthetic.SynthConfig` field, checked as strictly as every other
            table (:func:`synth_settings`).
        notes: free-form table (e.g. the acceptance run's budgets); not read by the trainer.
    """

    seed: int = 0
    out_dir: str = "runs/train"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossWeights = field(default_factory=LossWeights)
    optim: OptimConfig = field(default_factory=OptimConfig)
    stages: list[StageConfig] = field(default_factory=_default_stages)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    log: LogConfig = field(default_factory=LogConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    synth: dict = field(default_factory=dict)
    notes: dict = field(default_factory=dict)

    @property
    def total_epochs(self) -> int:
        return sum(s.epochs for s in self.stages)


# --------------------------------------------------------------------------------------------------
# Building dataclasses from plain dicts, strictly.
# --------------------------------------------------------------------------------------------------


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, path: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert it (int → float, list → tuple)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, path)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(
            errors[0] if len(errors) == 1 else f"{path}: expected {_type_name(tp)}, got {value!r}"
        )
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a table of {tp.__name__} fields, got {value!r}")
        return _build(tp, value, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ConfigError(f"{path}: expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    if tp is dict or origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{path}: expected a table, got {value!r}")
        return copy.deepcopy(dict(value))
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}: {value!r}")
            return tuple(
                _coerce(v, a, f"{path}.{i}") for i, (v, a) in enumerate(zip(value, args, strict=True))
            )
        item = args[0] if args else Any
        out = [_coerce(v, item, f"{path}.{i}") if item is not Any else v for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    return value


def _build(cls: type, data: Mapping[str, Any], path: str = "") -> Any:
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        where = f"{path}." if path else ""
        raise ConfigError(f"unknown key(s) {[where + k for k in unknown]}; {cls.__name__} has {names}")
    kwargs = {k: _coerce(v, hints[k], f"{path}.{k}" if path else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:  # a dataclass's own checks (LossWeights.__post_init__)
        raise ConfigError(f"{path or cls.__name__}: {exc}") from None


def _check(cfg: TrainConfig) -> None:
    """Range checks that need more than a type (each names the field)."""
    from sdca_models.network.bevnet import PRESETS, bevnet_config

    def bad(path: str, msg: str) -> None:
        raise ConfigError(f"{path}: {msg}")

    for key, value in (("out_dir", cfg.out_dir), ("data.root", cfg.data.root)):
        if not value.strip():
            bad(key, "expected a folder, got an empty string (write '.' for the current folder)")
    d = cfg.data
    if d.protocol not in ("mixed", "scene"):
        bad("data.protocol", f"expected 'mixed' or 'scene', got {d.protocol!r}")
    if not 0.0 <= d.hflip <= 1.0:
        bad("data.hflip", f"expected a probability in [0, 1], got {d.hflip}")
    for k in ("batch_size", "val_batch_size"):
        if getattr(d, k) < 1:
            bad(f"data.{k}", f"expected >= 1, got {getattr(d, k)}")
    if d.num_workers < 0 or d.val_max_images < 0:
        bad("data", "num_workers and val_max_images must be >= 0")
    if cfg.model.preset not in PRESETS:
        bad("model.preset", f"expected one of {sorted(PRESETS)}, got {cfg.model.preset!r}")
    try:
        bevnet_config(cfg.model.preset, **_arch_overrides(cfg.model.arch))
    except (TypeError, ValueError) as exc:
        bad("model.arch", str(exc))
    o = cfg.optim
    if not o.lr > 0:
        bad("optim.lr", f"expected > 0, got {o.lr}")
    if not 0 < o.gamma <= 1:
        bad("optim.gamma", f"expected a factor in (0, 1], got {o.gamma}")
    if o.weight_decay < 0 or o.eps <= 0 or o.grad_clip < 0:
        bad("optim", "weight_decay and grad_clip must be >= 0 and eps > 0")
    if not all(0 <= b < 1 for b in o.betas):
        bad("optim.betas", f"expected two values in [0, 1), got {o.betas}")
    if not cfg.stages:
        bad("stages", "expected at least one stage")
    loss_fields = {f.name for f in dataclasses.fields(LossWeights)}
    for i, s in enumerate(cfg.stages):
        p = f"stages.{i}"
        if s.epochs < 0:
            bad(f"{p}.epochs", f"expected >= 0, got {s.epochs}")
        if s.unfreeze_every < 1:
            bad(f"{p}.unfreeze_every", f"expected >= 1, got {s.unfreeze_every}")
        for name in [*s.train, *(n for g in s.unfreeze for n in g)]:
            if name not in TRAIN_UNITS:
                bad(p, f"unknown branch {name!r}; expected names from {TRAIN_UNITS}")
        if s.unfreeze_at:
            if len(s.unfreeze_at) != len(s.unfreeze):
                bad(
                    f"{p}.unfreeze_at",
                    f"expected one fraction per unfreeze group ({len(s.unfreeze)}), got {len(s.unfreeze_at)}",
                )
            if not all(0.0 <= f < 1.0 for f in s.unfreeze_at):
                bad(f"{p}.unfreeze_at", f"expected fractions of the stage in [0, 1), got {s.unfreeze_at}")
            if any(b < a for a, b in zip(s.unfreeze_at, s.unfreeze_at[1:], strict=False)):
                bad(f"{p}.unfreeze_at", f"expected non-decreasing fractions, got {s.unfreeze_at}")
        if not 0.0 <= s.teacher_forcing_until <= 1.0:
            bad(f"{p}.teacher_forcing_until", f"expected a fraction in [0, 1], got {s.teacher_forcing_until}")
        if s.teacher_forcing and s.teacher_forcing_until:
            bad(
                f"{p}.teacher_forcing_until",
                "teacher_forcing = true already forces the whole stage; set one of the two",
            )
        if not s.train and not s.unfreeze:
            bad(f"{p}.train", "a stage must train at least one branch")
        unknown = sorted(set(s.loss) - loss_fields)
        if unknown:
            bad(f"{p}.loss", f"unknown loss weight(s) {unknown}; expected names from {sorted(loss_fields)}")
        s.loss = {k: _coerce(v, float, f"{p}.loss.{k}") for k, v in s.loss.items()}
        try:
            dataclasses.replace(cfg.loss, **s.loss)
        except (TypeError, ValueError) as exc:
            bad(f"{p}.loss", str(exc))
    if cfg.total_epochs < 1:
        bad("stages", "the stages hold no epoch to train")
    c = cfg.checkpoint
    if c.every_steps < 0 or c.snapshot_every_epochs < 0:
        bad("checkpoint", "every_steps and snapshot_every_epochs must be >= 0")
    if c.best_metric not in VAL_KEYS:
        bad("checkpoint.best_metric", f"expected one of {VAL_KEYS}, got {c.best_metric!r}")
    if c.best_mode not in ("min", "max"):
        bad("checkpoint.best_mode", f"expected 'min' or 'max', got {c.best_mode!r}")
    if cfg.log.every_steps < 1:
        bad("log.every_steps", f"expected >= 1, got {cfg.log.every_steps}")
    if cfg.eval.gt_from not in ("points", "peaks"):
        bad("eval.gt_from", f"expected 'points' or 'peaks', got {cfg.eval.gt_from!r}")
    r = cfg.runtime
    if r.amp not in ("off", "bf16", "fp16"):
        bad("runtime.amp", f"expected 'off', 'bf16' or 'fp16', got {r.amp!r}")
    if r.dtype not in ("float32", "float64"):
        bad("runtime.dtype", f"expected 'float32' or 'float64', got {r.dtype!r}")
    if r.dtype == "float64" and r.amp != "off":
        bad("runtime.dtype", "float64 training cannot use mixed precision (runtime.amp)")
    if not (r.device in ("auto", "cpu", "cuda") or r.device.startswith("cuda:")):
        bad("runtime.device", f"expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {r.device!r}")
    if r.num_threads < 0 or r.max_minutes < 0 or r.max_steps < 0:
        bad("runtime", "num_threads, max_minutes and max_steps must be >= 0")
    if cfg.synth:
        synth_settings(cfg.synth)


def synth_settings(section: Mapping[str, Any]) -> tuple[Any, int | None]:
    """The :class:`sdca_models.data.synthetic.SynthConfig` and worker count of a ``[synth]`` table.

    The table holds ``preset`` (default ``"default"``), ``workers`` (processes; default: the
    generator's) and any ``SynthConfig`` field, which replaces the preset's value. Checked like every
    other table: an unknown key, a value of the wrong type or out of range raises :class:`ConfigError`
    naming ``synth.KEY``.
    """
    from sdca_models.data.synthetic import SynthConfig

    hints = typing.get_type_hints(SynthConfig)
    fields = [f.name for f in dataclasses.fields(SynthConfig) if f.init and f.name != "extra"]
    names = ["preset", "workers", *fields]
    unknown = sorted(set(section) - set(names))
    if unknown:
        raise ConfigError(f"unknown key(s) {['synth.' + k for k in unknown]}; [synth] takes {names}")
    preset = _coerce(section.get("preset", "default"), str, "synth.preset")
    workers = section.get("workers")
    if workers is not None:
        workers = _coerce(workers, int, "synth.workers")
        if workers < 1:
            raise ConfigError(f"synth.workers: expected >= 1, got {workers}")
    opts = {k: _coerce(v, hints[k], f"synth.{k}") for k, v in section.items() if k in fields}
    try:
        return SynthConfig.preset(preset, **opts), workers
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"synth: {exc}") from None


def _arch_overrides(arch: Mapping[str, Any]) -> dict[str, Any]:
    def tup(v: Any) -> Any:
        return tuple(tup(x) for x in v) if isinstance(v, list | tuple) else v

    return {k: tup(v) for k, v in arch.items()}


def config_from_dict(data: Mapping[str, Any]) -> TrainConfig:
    """A checked :class:`TrainConfig` from a nested dict (a parsed file or :func:`config_to_dict`)."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"a config must be a table of settings, got {type(data).__name__}")
    cfg = _build(TrainConfig, data)
    _check(cfg)
    return cfg


def config_to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """A plain dict of str/int/float/bool/list/dict (tuples become lists): TOML-, JSON- and
    ``torch.load(weights_only=True)``-safe."""

    def plain(v: Any) -> Any:
        if isinstance(v, Mapping):
            return {str(k): plain(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [plain(x) for x in v]
        return v

    return plain(dataclasses.asdict(cfg))


# --------------------------------------------------------------------------------------------------
# Files and overrides.
# --------------------------------------------------------------------------------------------------


def read_config_file(path: str | Path) -> dict[str, Any]:
    """Parse a ``.toml`` or ``.yaml``/``.yml`` file into a dict (no checking)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such config file")
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".yaml", ".yml"):
        raise ConfigError(f"{path}: expected a .toml, .yaml or .yml file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a text file (byte {exc.start} is no UTF-8)") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read: {exc.strerror or exc}") from None
    if suffix == ".toml":
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    try:
        import yaml
    except ImportError:
        raise ConfigError(f"{path}: YAML configs need pyyaml (pip install 'sdca[yaml]')") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        one_line = " ".join(str(exc).split())
        raise ConfigError(f"{path}: not valid YAML: {one_line}") from None
    return {} if data is None else data


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"optim.lr=4e-4"`` → ``(["optim", "lr"], 0.0004)``; the value is parsed as a TOML value."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected KEY=VALUE, e.g. optim.lr=4e-4")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise ConfigError(f"override {text!r}: expected a dotted key such as optim.lr")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word: a string
    return parts, value


def apply_overrides(data: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Apply ``KEY=VALUE`` overrides to a nested dict (a copy is returned).

    A key may address a field that the file leaves at its default (``data.hflip=0``): the missing
    tables are created. List items are addressed by index (``stages.1.epochs=3``); a stage the file
    does not list cannot be created this way.
    """
    out = copy.deepcopy(dict(data))
    for text in overrides:
        parts, value = parse_override(text)
        node: Any = out
        if parts[0] == "stages" and "stages" not in out:
            out["stages"] = [dataclasses.asdict(s) for s in _default_stages()]
        for i, p in enumerate(parts[:-1]):
            where = ".".join(parts[: i + 1])
            if isinstance(node, list):
                node = node[_index(p, node, where, text)]
            elif isinstance(node, dict):
                node = node.setdefault(p, {})
            else:
                raise ConfigError(f"override {text!r}: {where} is not a table or a list")
        last = parts[-1]
        if isinstance(node, list):
            node[_index(last, node, ".".join(parts), text)] = value
        elif isinstance(node, dict):
            node[last] = value
        else:
            raise ConfigError(f"override {text!r}: {'.'.join(parts[:-1])} is not a table or a list")
    return out


def _index(p: str, node: list, where: str, text: str) -> int:
    if not p.isdigit() or int(p) >= len(node):
        raise ConfigError(f"override {text!r}: {where}: expected an index in [0, {len(node) - 1}]")
    return int(p)


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> TrainConfig:
    """Read a config file (or start from the defaults with ``path=None``), apply overrides, check.

    Example:
        >>> cfg = load_config(None, ["optim.lr=4e-4", "model.preset=bevnet-tiny"])
        >>> cfg.optim.lr, cfg.model.preset
        (0.0004, 'bevnet-tiny')
    """
    data = read_config_file(path) if path is not None else {}
    data = apply_overrides(data, overrides)
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}" if path is not None else str(exc)) from None


def config_diff(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Dotted paths whose values differ between two config dicts (e.g. a checkpoint's and a file's)."""
    out: list[str] = []
    for k in sorted(set(a) | set(b)):
        p = f"{prefix}{k}"
        va, vb = a.get(k, None), b.get(k, None)
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += config_diff(va, vb, p + ".")
        elif va != vb:
            out.append(p)
    return out
