r"""Staged training of BEV-Net (paper §5.1): ``sdca train CONFIG``, single process or under torchrun.

The recipe is a list of stages (:class:`sdca_models.training.config.StageConfig`) run one after another; the
paper's is

1. **pretrain** (50 epochs): the head, feet and pose branches with their own losses; the BEV loss is off
   (weight 0), which also stops gradients through the untrained BEV branch into the encoders;
2. **bev** (5 epochs): the BEV branch alone, the other branches frozen (``requires_grad=False``, their
   BatchNorm in eval mode);
3. **joint** (195 epochs): the branches are unfrozen step by step (one group per ``unfreeze_every``
   epochs) and trained jointly with the full loss ``8 L_BEV + L_head + L_feet + L_pose``.

Every stage uses AdamW (lr 8e-4) whose learning rate decays by 0.98 per epoch (one schedule over the whole
run unless a stage sets ``restart_lr``), batches of 8 images and the train/val parts of the split file.

Checkpoints (:mod:`sdca_models.training.checkpoint`): ``last.pt`` after every epoch (and every
``checkpoint.every_steps`` steps, and when a time or step budget stops the run), ``best.pt`` when the
validation score improves, weights-only ``epoch_NNNN.pt`` snapshots if asked. ``best.pt`` is written
before ``last.pt``, and a resumed run takes the best score from ``best.pt`` itself: a kill between the two
writes never leaves ``best.pt`` behind the score the run and ``summary.json`` report. ``resume=True``
continues from ``last.pt`` bit for bit: the model, optimizer, gradient scaler, learning rate, stage, epoch,
step, position in the epoch's data order (a pure function of seed and epoch, :class:`EpochSampler`), the
running sums of the epoch's losses and the torch/numpy/python RNG states of every rank are restored, and
the logs are cut back to the checkpoint. A fresh run refuses an ``out_dir`` that holds a run unless
``force=True``, which deletes that run's files first (never other files).

Logs in ``out_dir`` (:class:`~sdca_models.training.runlog.RunLog`): ``log.jsonl`` (one record per step and
per epoch: every loss term, learning rate, times, validation losses and SDCA metrics), ``steps.csv``,
``epochs.csv``, ``loss_curves.png`` and ``summary.json``. Design decisions are in ``docs/training.md``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import random
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader

from sdca_models.network.backbones import WeightLoadError
from sdca_models.network.bevnet import BEVNet, build_bevnet
from sdca_models.network.losses import bevnet_loss
from sdca_models.training import distributed as D
from sdca_models.training.checkpoint import (
    FORMAT,
    CheckpointError,
    atomic_save,
    load_checkpoint,
    rng_state,
    set_rng_state,
)
from sdca_models.training.config import (
    VAL_POSE_KEYS,
    VAL_SDCA_KEYS,
    ConfigError,
    TrainConfig,
    _arch_overrides,
    config_diff,
    config_to_dict,
)
from sdca_models.training.datasets import build_datasets, ensure_data
from sdca_models.training.runlog import RunLog
from sdca_models.training.runtime import use_channels_last
from sdca_models.training.stages import EpochPlan, plan_epoch, trainable_parts

__all__ = [
    "Trainer",
    "build_model",
    "init_from_checkpoint",
    "model_parts",
    "run_files",
    "seed_everything",
    "train",
]


#: Settings a resumed run may change without changing what it computes (budgets, display).
_RESUME_NEUTRAL = {"runtime.max_steps", "runtime.max_minutes", "log.progress", "log.plot", "data.num_workers"}

#: The files a run writes in ``out_dir`` (``epoch_NNNN.pt`` snapshots and temporary files besides).
_RUN_FILES = ("last.pt", "best.pt", "log.jsonl", "steps.csv", "epochs.csv", "loss_curves.png", "summary.json")
_RUN_PATTERNS = ("epoch_[0-9][0-9][0-9][0-9].pt", ".*.tmp")


def seed_everything(seed: int) -> None:
    """Seed torch (CPU and CUDA), numpy's global generator and Python's ``random``."""
    random.seed(seed)
    np.random.seed(seed % (2**32))  # noqa: NPY002 (third-party code may use it)
    torch.manual_seed(seed)


def build_model(cfg: TrainConfig) -> BEVNet:
    """The BEV-Net of ``cfg.model`` (preset + ``arch`` overrides, optional local ImageNet weights).

    Raises:
        ConfigError: a weight file that is missing, unreadable or does not fit (the message names it).
    """
    m = cfg.model
    for key in ("vgg_weights", "resnet_weights"):
        path = getattr(m, key)
        if path and not Path(path).is_file():
            raise ConfigError(f"model.{key}: no such weight file {path!r}")
    if m.init_from and not Path(m.init_from).is_file():
        raise ConfigError(f"model.init_from: no such checkpoint {m.init_from!r}")
    try:
        return build_bevnet(
            m.preset,
            vgg_weights=m.vgg_weights or None,
            resnet_weights=m.resnet_weights or None,
            **_arch_overrides(m.arch),
        )
    except (OSError, WeightLoadError) as exc:
        named = [
            f"model.{k}"
            for k in ("vgg_weights", "resnet_weights")
            if getattr(m, k) and getattr(m, k) in str(exc)
        ]
        raise ConfigError(f"{' / '.join(named) or 'model weights'}: {exc}") from None


def init_from_checkpoint(model: nn.Module, path: str | os.PathLike) -> dict[str, int]:
    """Copy into ``model`` every parameter and buffer of checkpoint ``path``'s model whose name and shape
    match (``model.init_from``); the others keep their initialisation.

    Returns:
        ``{"copied": n, "kept": m}``: entries of ``model`` copied and left as they were.

    Raises:
        ConfigError: the file is no readable sdca checkpoint, or not one entry fits (another network).
    """
    try:
        ckpt = load_checkpoint(path)
    except CheckpointError as exc:
        raise ConfigError(f"model.init_from: {exc}") from None
    src = ckpt["model"]
    own = model.state_dict()
    fit = {k: v for k, v in src.items() if k in own and tuple(own[k].shape) == tuple(v.shape)}
    if not fit:
        raise ConfigError(
            f"model.init_from: {path}: not one weight fits this network (another preset or architecture?)"
        )
    with torch.no_grad():
        for k, v in fit.items():
            own[k].copy_(v)
    return {"copied": len(fit), "kept": len(own) - len(fit)}


def model_parts(model: BEVNet) -> dict[str, nn.Module]:
    """The modules a stage freezes and unfreezes: ``model.branches()`` with the pose branch split into
    ``pose_encoder`` (its ResNet) and ``pose_decoder`` (its FC layers); together they hold every parameter
    exactly once. Parts an ablation removed are absent."""
    parts: dict[str, nn.Module] = {}
    for name, module in model.branches().items():
        if name == "pose":
            parts["pose_encoder"] = module.backbone
            parts["pose_decoder"] = module.head
        else:
            parts[name] = module
    return parts


def run_files(out_dir: str | os.PathLike) -> list[Path]:
    """The files of a run in ``out_dir`` (checkpoints, snapshots, logs, plots, summary), sorted."""
    out = Path(out_dir)
    if not out.is_dir():
        return []
    found = {out / n for n in _RUN_FILES if (out / n).is_file()}
    for pattern in _RUN_PATTERNS:
        found.update(p for p in out.glob(pattern) if p.is_file())
    return sorted(found)


# --------------------------------------------------------------------------------------------------
# Trainer
# --------------------------------------------------------------------------------------------------


def _batch_to(batch: Mapping[str, Tensor], device: torch.device, dtype: torch.dtype) -> dict[str, Tensor]:
    nb = device.type == "cuda"
    return {
        k: v.to(device, dtype=dtype if v.is_floating_point() else None, non_blocking=nb)
        for k, v in batch.items()
    }


class Trainer:
    """One training run of :class:`~sdca_models.training.config.TrainConfig` (see the module docstring).

    Args:
        cfg: the run's configuration.
        resume: continue from ``out_dir/last.pt`` (error when it is missing or unreadable).
        force: start afresh in an ``out_dir`` that holds a run, deleting that run's files
            (:func:`run_files`); without it (and without ``resume``) such an ``out_dir`` is refused.
        env: the distributed environment (default: :func:`sdca_models.training.distributed.init_distributed`).
        progress: show tqdm bars (default ``cfg.log.progress``); only rank 0 shows them.

    Example:
        >>> summary = Trainer(load_config("configs/bevnet-small.toml")).fit()  # doctest: +SKIP
    """

    def __init__(
        self,
        cfg: TrainConfig,
        *,
        resume: bool = False,
        force: bool = False,
        env: D.DistEnv | None = None,
        progress: bool | None = None,
    ) -> None:
        if resume and force:
            raise ConfigError("resume and force exclude each other: continue a run, or start it over")
        self.cfg = cfg
        self.out = Path(cfg.out_dir)
        self.force = force
        if not resume and not force:
            found = run_files(self.out)
            if found:
                names = ", ".join(p.name for p in found[:4]) + (", ..." if len(found) > 4 else "")
                raise ConfigError(
                    f"out_dir: {self.out} already holds a run ({names}); continue it with --resume, or "
                    "start it over with --force (deletes its checkpoints and logs), or choose another --out"
                )
        self.env = env or D.init_distributed(cfg.runtime.device)
        self.device = self.env.device
        self.progress = cfg.log.progress if progress is None else bool(progress)
        self.resume = resume
        rt = cfg.runtime
        if rt.num_threads:
            torch.set_num_threads(rt.num_threads)
        self.amp = rt.amp if self.device.type == "cuda" else "off"
        self.dtype = torch.float64 if rt.dtype == "float64" else torch.float32
        if rt.amp != "off" and self.device.type != "cuda" and self.env.is_main:
            warnings.warn(
                f"runtime.amp={rt.amp!r} ignored on {self.device}: CPU training stays float32", stacklevel=2
            )
        if cfg.data.batch_size % self.env.world_size:
            raise ConfigError(
                f"data.batch_size={cfg.data.batch_size} (the global batch) must be a multiple of the "
                f"{self.env.world_size} ranks"
            )
        self.per_rank_batch = cfg.data.batch_size // self.env.world_size
        self.log = RunLog(self.out, self.env.is_main)

    # -- setup -------------------------------------------------------------------------------------
    def _setup(self) -> dict[str, Any] | None:
        cfg, env = self.cfg, self.env
        ckpt = None
        if self.resume:
            last = self.out / "last.pt"
            ckpt = load_checkpoint(last)
            if ckpt["kind"] != "full":
                raise CheckpointError(f"{last}: a weights-only snapshot cannot be resumed")
            diff = [k for k in config_diff(ckpt["config"], config_to_dict(cfg)) if k not in _RESUME_NEUTRAL]
            if diff and env.is_main:
                warnings.warn(
                    f"resuming {last} with a config that differs in {diff}: the run continues with the new "
                    "values and is no longer bit-for-bit the original",
                    stacklevel=3,
                )
        # The data first: a missing or unusable data set fails before any file is written.
        self.train_ds, self.val_ds = build_datasets(cfg)
        if env.is_main:
            if self.force and not self.resume:
                for p in run_files(self.out):
                    p.unlink()
            self.out.mkdir(parents=True, exist_ok=True)
        D.barrier(env)
        seed_everything(cfg.seed)
        model = build_model(cfg)
        if ckpt is None and cfg.model.init_from:
            self.init_report = init_from_checkpoint(model, cfg.model.init_from)
        self.channels_last = use_channels_last(cfg.runtime.channels_last, self.device)
        if self.channels_last:
            model = model.to(memory_format=torch.channels_last)
        model.to(device=self.device, dtype=self.dtype)
        if env.distributed and cfg.runtime.sync_bn:
            model = D.convert_sync_batchnorm(model, env)
        self.model: BEVNet = model
        o = cfg.optim
        self.optimizer = torch.optim.AdamW(
            model.parameters(), lr=o.lr, betas=tuple(o.betas), eps=o.eps, weight_decay=o.weight_decay
        )
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp == "fp16")
        self.sampler = D.EpochSampler(
            len(self.train_ds),
            rank=env.rank,
            world_size=env.world_size,
            shuffle=True,
            seed=cfg.seed,
            flip_probability=cfg.data.hflip,
        )
        per_rank = self.sampler.num_samples
        self.steps_per_epoch = (
            per_rank // self.per_rank_batch
            if cfg.data.drop_last
            else math.ceil(per_rank / self.per_rank_batch)
        )
        if self.steps_per_epoch < 1:
            raise ConfigError(
                f"data.batch_size={cfg.data.batch_size} is larger than the {len(self.train_ds)} training "
                "images (with drop_last): no step per epoch"
            )
        # Fresh runs draw dropout from a rank-specific stream; resumed runs restore the saved one.
        seed_everything(cfg.seed + 1 + env.rank)
        self.state = {
            "epoch": 0,
            "step": 0,
            "step_in_epoch": 0,
            "epoch_sums": {},
            "best": None,
            "wall_time_s": 0.0,
            "train_time_s": 0.0,
            "finished": False,
        }
        if ckpt is not None:
            self._restore(ckpt)
            self.log.restore(self.state["epoch"], self.state["step"])
        else:
            self.log.start_fresh()
        return ckpt

    def _restore(self, ckpt: Mapping[str, Any]) -> None:
        try:
            self.model.load_state_dict(ckpt["model"])
            self.optimizer.load_state_dict(ckpt["optimizer"])
        except (RuntimeError, ValueError, KeyError) as exc:
            raise CheckpointError(
                f"{self.out / 'last.pt'}: does not fit this model/optimizer: {exc}"
            ) from None
        if ckpt.get("scaler"):
            self.scaler.load_state_dict(ckpt["scaler"])
        self.state.update(ckpt["progress"])
        ranks = ckpt["rng"].get("ranks", [])
        if len(ranks) == self.env.world_size:
            set_rng_state(ranks[self.env.rank])
        elif self.env.is_main:
            warnings.warn(
                f"checkpoint holds RNG states of {len(ranks)} ranks, this run has {self.env.world_size}: "
                "dropout streams are reseeded (the data order is unaffected)",
                stacklevel=3,
            )
        self._reconcile_best()

    def _reconcile_best(self) -> None:
        """Make the run's best score the one ``best.pt`` holds.

        ``best.pt`` is written before ``last.pt`` (:meth:`_end_epoch`): a kill between the two leaves
        ``best.pt`` one epoch ahead of ``last.pt``'s record. The resumed run adopts ``best.pt``'s record,
        re-runs that epoch and rewrites ``best.pt`` with it (bit for bit the same weights), so ``best.pt``,
        the log and ``summary.json`` always describe one model. A ``best.pt`` that is missing or
        unreadable is forgotten with a warning: the next tracked epoch writes a new one.
        """
        path = self.out / "best.pt"
        recorded = self.state["best"]
        held = None
        if path.is_file():
            try:
                held = load_checkpoint(path)["progress"].get("best")
            except (CheckpointError, KeyError, AttributeError) as exc:
                if self.env.is_main:
                    warnings.warn(f"{path} is not usable ({exc}); a new one is written", stacklevel=4)
        elif recorded is not None and self.env.is_main:
            warnings.warn(f"{path} is missing; a new one is written at the next tracked epoch", stacklevel=4)
        self.state["best"] = dict(held) if isinstance(held, Mapping) else None

    # -- checkpoints -------------------------------------------------------------------------------
    def _progress(self) -> dict[str, Any]:
        s = dict(self.state)
        s["epoch_sums"] = dict(s["epoch_sums"])
        return s

    def _checkpoint(self, kind: str = "full") -> dict[str, Any]:
        cfg_model = self.model.config.to_dict()
        state: dict[str, Any] = {
            "format": FORMAT,
            "kind": kind,
            "config": config_to_dict(self.cfg),
            "model_config": cfg_model,
            "model": self.model.state_dict(),
            "progress": self._progress(),
            "torch_version": str(torch.__version__),  # TorchVersion is no primitive
        }
        if kind == "full":
            state["optimizer"] = self.optimizer.state_dict()
            state["scheduler"] = {
                "lr": float(self.optimizer.param_groups[0]["lr"]),
                "gamma": self.cfg.optim.gamma,
            }
            state["scaler"] = self.scaler.state_dict() if self.scaler.is_enabled() else {}
        return state

    def save(self, names: Sequence[str] = ("last.pt",), kind: str = "full") -> None:
        """Write a checkpoint (rank 0 writes, every rank contributes its RNG state)."""
        rngs = D.all_gather_objects(rng_state(), self.env)
        if self.env.is_main:
            state = self._checkpoint(kind)
            if kind == "full":
                state["rng"] = {"world_size": self.env.world_size, "ranks": rngs}
            for name in names:
                atomic_save(state, self.out / name)
        D.barrier(self.env)

    # -- one step ----------------------------------------------------------------------------------
    def _set_trainable(self, plan: EpochPlan) -> None:
        names = trainable_parts(plan.trainable)
        for n, module in model_parts(self.model).items():
            for p in module.parameters():
                p.requires_grad_(n in names)

    def _train_mode(self, plan: EpochPlan) -> None:
        self.model.train()
        names = trainable_parts(plan.trainable)
        for n, module in model_parts(self.model).items():
            if n not in names:
                module.eval()

    def _wrap(self) -> nn.Module:
        if not self.env.distributed:
            return self.model
        from torch.nn.parallel import DistributedDataParallel as DDP

        ids = [self.device.index] if self.device.type == "cuda" else None
        return DDP(self.model, device_ids=ids, broadcast_buffers=not self.cfg.runtime.sync_bn)

    def _forward(self, net: nn.Module, batch: Mapping[str, Tensor], teacher: bool) -> dict[str, Tensor]:
        from sdca_models.data import camera_from_batch

        image = batch["image"]
        if self.channels_last:
            image = image.contiguous(memory_format=torch.channels_last)
        cam = camera_from_batch(batch).to(device=self.device, dtype=self.dtype)
        ctx = (
            torch.autocast("cuda", dtype=torch.bfloat16 if self.amp == "bf16" else torch.float16)
            if self.amp != "off"
            else contextlib.nullcontext()
        )
        with ctx:
            out = net(image, cam, teacher_forcing=teacher)
        return {k: v.to(self.dtype) for k, v in out.items()}

    def _step(self, net: nn.Module, batch: Mapping[str, Tensor], plan: EpochPlan) -> dict[str, float]:
        out = self._forward(net, batch, plan.teacher_forcing)
        if plan.weights.bev == 0:
            # No gradient through the (frozen, untrained) BEV branch into the encoders and the pose.
            out["bev_map"] = out["bev_map"].detach()
        terms = bevnet_loss(out, batch, plan.weights)
        loss = terms["loss"]
        if not bool(torch.isfinite(loss)):
            bad = {k: float(v.detach()) for k, v in terms.items()}
            raise FloatingPointError(
                f"non-finite loss at step {self.state['step'] + 1} (stage {plan.stage.name!r}, epoch "
                f"{plan.epoch + 1}): {bad}; the last checkpoint is {self.out / 'last.pt'}"
            )
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        values = {k: float(v.detach()) for k, v in terms.items()}
        if self.cfg.optim.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            params = [p for p in self.model.parameters() if p.grad is not None]
            values["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, self.cfg.optim.grad_clip))
        self.scaler.step(self.optimizer)
        self.scaler.update()
        return values

    # -- validation --------------------------------------------------------------------------------
    @torch.no_grad()
    def validate(self, plan: EpochPlan) -> dict[str, float]:
        """Validation losses (with the epoch's loss weights) and SDCA metrics, mean over the val set."""
        from sdca_geom import SDCAAccumulator
        from sdca_models.data import camera_from_batch, collate_sdca
        from sdca_models.evaluation.evaluate import score_batch
        from sdca_models.network.bevnet import density

        env, cfg = self.env, self.cfg
        self.model.eval()
        n = len(self.val_ds)
        mine = list(range(env.rank, n, env.world_size))
        sums: dict[str, float] = {}
        acc = SDCAAccumulator()
        height_key, pitch_key = VAL_POSE_KEYS
        pose_err = {height_key: 0.0, pitch_key: 0.0}
        bs = cfg.data.val_batch_size
        for start in range(0, len(mine), bs):
            items = [self.val_ds[i] for i in mine[start : start + bs]]
            batch = _batch_to(collate_sdca(items), self.device, self.dtype)
            out = self._forward(self.model, batch, cfg.eval.teacher_forcing)
            terms = bevnet_loss(out, batch, plan.weights)
            b = len(items)
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v) * b
            cam = camera_from_batch(batch).to(dtype=self.dtype)
            pose_err[height_key] += float((out["height"] - cam.height).abs().sum())
            pose_err[pitch_key] += float((out["pitch"] - cam.pitch).abs().sum()) * 180 / math.pi
            acc.update(score_batch(density(out["bev_map"], plan.weights.magnification), batch, cfg.eval))
        parts = D.all_gather_objects((sums, pose_err, acc.rows(), len(mine)), env)
        total = sum(p[3] for p in parts)
        merged: dict[str, float] = {}
        for p in parts:
            for k, v in {**p[0], **p[1]}.items():
                merged[k] = merged.get(k, 0.0) + v
        result = {k: v / max(total, 1) for k, v in merged.items()}
        full = SDCAAccumulator()
        for p in parts:
            other = SDCAAccumulator()
            other._rows = list(p[2])
            full.merge(other)
        if len(full):
            m = full.compute()
            # "sdca_bev_mse": the protocol's unmagnified map MSE; "bev_mse" is the loss's magnified one.
            result["sdca_bev_mse"] = m["bev_mse"]
            for k in VAL_SDCA_KEYS[1:]:
                result[k] = m[k]
        return result

    # -- the loop ----------------------------------------------------------------------------------
    def fit(self) -> dict[str, Any]:
        """Train to the end of the last stage (or a budget); returns the run summary."""
        from tqdm import tqdm

        from sdca_models.data import collate_sdca

        cfg, env = self.cfg, self.env
        self._setup()
        st = self.state
        t_start = time.perf_counter()
        wall0 = st["wall_time_s"]

        def wall() -> float:
            return wall0 + time.perf_counter() - t_start

        budget_s = cfg.runtime.max_minutes * 60.0
        status = "finished"
        net: nn.Module | None = None
        trainable: tuple[str, ...] | None = None
        while st["epoch"] < cfg.total_epochs and status == "finished":
            plan = plan_epoch(cfg, st["epoch"])
            if plan.trainable != trainable:
                self._set_trainable(plan)
                net = None  # DDP registers the parameters that require gradients: rebuild the wrapper
                net = self._wrap()
                trainable = plan.trainable
            lr = cfg.optim.lr * cfg.optim.gamma**plan.lr_epoch
            for g in self.optimizer.param_groups:
                g["lr"] = lr
            self.sampler.set_epoch(plan.epoch)
            self.sampler.set_start(st["step_in_epoch"] * self.per_rank_batch)
            loader = DataLoader(
                self.train_ds,
                batch_size=self.per_rank_batch,
                sampler=self.sampler,
                collate_fn=collate_sdca,
                num_workers=cfg.data.num_workers,
                drop_last=cfg.data.drop_last,
                pin_memory=self.device.type == "cuda",
                persistent_workers=False,
                # Its own generator: creating a loader must not draw from the global RNG (dropout's),
                # or a resumed run, which creates one more loader, would diverge.
                generator=torch.Generator().manual_seed(cfg.seed + plan.epoch),
            )
            self._train_mode(plan)
            bar = tqdm(
                total=self.steps_per_epoch,
                initial=st["step_in_epoch"],
                leave=False,
                dynamic_ncols=True,
                desc=f"{plan.stage.name} epoch {plan.epoch + 1}/{cfg.total_epochs}",
                disable=not (self.progress and env.is_main),
                file=sys.stderr,
            )
            t_epoch = time.perf_counter()
            for batch in loader:
                t0 = time.perf_counter()
                batch = _batch_to(batch, self.device, self.dtype)
                values = self._step(net, batch, plan)
                values = D.all_reduce_mean(values, env)
                st["train_time_s"] += time.perf_counter() - t0
                st["step"] += 1
                st["step_in_epoch"] += 1
                sums = st["epoch_sums"]
                for k, v in values.items():
                    sums[k] = sums.get(k, 0.0) + v
                sums["_n"] = sums.get("_n", 0.0) + 1
                if st["step"] % cfg.log.every_steps == 0:
                    self.log.append(
                        {
                            "kind": "step",
                            "stage": plan.stage.name,
                            "epoch": plan.epoch + 1,
                            "step": st["step"],
                            "lr": lr,
                            "time_s": round(wall(), 3),
                            "train_time_s": round(st["train_time_s"], 3),
                            **values,
                        }
                    )
                bar.update(1)
                bar.set_postfix(loss=f"{values['loss']:.4g}", bev=f"{values['bev']:.3g}")
                stop = bool(cfg.runtime.max_steps and st["step"] >= cfg.runtime.max_steps)
                if budget_s:
                    stop = D.any_rank(stop or wall() >= budget_s, env)
                end_of_epoch = st["step_in_epoch"] >= self.steps_per_epoch
                if stop:
                    status = "stopped"
                    if not end_of_epoch:  # the epoch-end checkpoint below covers the other case
                        st["wall_time_s"] = wall()
                        self.save()
                    break
                if (
                    cfg.checkpoint.every_steps
                    and st["step"] % cfg.checkpoint.every_steps == 0
                    and not end_of_epoch
                ):
                    st["wall_time_s"] = wall()
                    self.save()
            bar.close()
            if st["step_in_epoch"] < self.steps_per_epoch:
                break  # stopped mid-epoch
            self._end_epoch(plan, lr, time.perf_counter() - t_epoch, wall)
        st["finished"] = st["epoch"] >= cfg.total_epochs
        st["wall_time_s"] = wall()
        if st["finished"]:
            self.save()
        self.log.write_csv()
        if env.is_main and cfg.log.plot:
            self._plot()
        summary = {
            "status": "finished" if st["finished"] else "stopped",
            "epoch": st["epoch"],
            "step": st["step"],
            "best": st["best"],
            "wall_time_s": st["wall_time_s"],
            "train_time_s": st["train_time_s"],
            "out_dir": str(self.out),
            "world_size": env.world_size,
        }
        if env.is_main:
            tmp = self.out / ".summary.json.tmp"
            tmp.write_text(json.dumps(summary, indent=2))
            os.replace(tmp, self.out / "summary.json")
        return summary

    def _end_epoch(self, plan: EpochPlan, lr: float, epoch_s: float, wall) -> None:
        cfg, st = self.cfg, self.state
        sums = st["epoch_sums"]
        n = max(sums.get("_n", 0.0), 1.0)
        record: dict[str, Any] = {
            "kind": "epoch",
            "stage": plan.stage.name,
            "epoch": plan.epoch + 1,
            "step": st["step"],
            "lr": lr,
            "trainable": "+".join(plan.trainable),
        }
        record.update({f"train/{k}": v / n for k, v in sums.items() if k != "_n"})
        val = self.validate(plan)
        record.update({f"val/{k}": v for k, v in val.items()})
        st["epoch"] += 1
        st["step_in_epoch"] = 0
        st["epoch_sums"] = {}
        # best.pt before last.pt: a kill between the writes leaves best.pt ahead of last.pt, which a
        # resumed run repairs (_reconcile_best); the other order would leave it behind for good.
        names = ["last.pt"]
        improved = False
        key = cfg.checkpoint.best_metric
        if plan.track_best and key in val and math.isfinite(val[key]):
            best = st["best"]
            lower = cfg.checkpoint.best_mode == "min"
            better = (
                best is None
                or best.get("epoch") == plan.epoch + 1  # this epoch again, resumed after a kill
                or (val[key] < best["value"] if lower else val[key] > best["value"])
            )
            if better:
                st["best"] = {"metric": key, "value": float(val[key]), "epoch": plan.epoch + 1}
                names.insert(0, "best.pt")
                improved = True
        st["wall_time_s"] = wall()
        record.update(
            {
                "time_s": round(st["wall_time_s"], 3),
                "train_time_s": round(st["train_time_s"], 3),
                "epoch_time_s": round(epoch_s, 3),
                "best": improved,
            }
        )
        self.log.append(record)
        self.save(names)
        k = cfg.checkpoint.snapshot_every_epochs
        if k and (plan.epoch + 1) % k == 0:
            self.save([f"epoch_{plan.epoch + 1:04d}.pt"], kind="weights")
        self.log.write_csv()
        if plan.last_of_stage and self.env.is_main and cfg.log.plot:
            self._plot()

    def _plot(self) -> None:
        try:
            from sdca_models.training.plots import plot_training_log

            plot_training_log(self.log.records, self.out / "loss_curves.png")
        except Exception as exc:  # a plot must never cost a run
            warnings.warn(f"could not draw loss curves: {exc}", stacklevel=2)


def train(
    cfg: TrainConfig, *, resume: bool = False, force: bool = False, progress: bool | None = None
) -> dict[str, Any]:
    """Run :class:`Trainer` (joining the torchrun process group when there is one); the summary.

    The ``out_dir`` check comes first; then ``data.root`` is generated from the config's ``[synth]``
    table when it holds no scene file; without one, a missing data set is a :class:`ConfigError` that
    gives the ``sdca synth`` command (:func:`~sdca_models.training.datasets.ensure_data`).
    """
    env = D.init_distributed(cfg.runtime.device)
    try:
        trainer = Trainer(cfg, resume=resume, force=force, env=env, progress=progress)
        ensure_data(cfg, env, progress=cfg.log.progress if progress is None else progress)
        return trainer.fit()
    finally:
        D.destroy()
