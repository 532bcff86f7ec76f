r"""Data-parallel training under ``torchrun``: process group, sampler, synchronised BatchNorm, helpers.

``sdca train CONFIG`` run as ``torchrun --nproc-per-node N -m sdca_models train CONFIG`` (or
``torchrun --nproc-per-node N $(which sdca) train CONFIG``) finds ``RANK``, ``WORLD_SIZE`` and
``LOCAL_RANK`` in the environment and:

* joins a process group — ``gloo`` on the CPU, ``nccl`` on CUDA (each rank on ``cuda:LOCAL_RANK``);
* wraps the model in :class:`torch.nn.parallel.DistributedDataParallel` (gradients averaged over ranks);
* draws batches with :class:`EpochSampler`, a :class:`torch.utils.data.DistributedSampler` whose global
  order per epoch is the single-process order and that can start mid-epoch (resume);
* keeps BatchNorm statistics global with :class:`SyncBatchNorm2d` (``runtime.sync_bn``).

**Why a BatchNorm of our own.** With plain BatchNorm each rank normalises by the statistics of its own
``B / N`` images, so ``N`` ranks do not compute what one process computes on the global batch of ``B``
(and running statistics drift apart between ranks). ``torch.nn.SyncBatchNorm`` fixes that but runs only
on CUDA. :class:`SyncBatchNorm2d` does the same on any backend: each rank all-reduces the per-channel
``(count, Σx, Σx²)`` with an all-reduce whose backward all-reduces the gradients (an autograd
function of our own: ``torch.distributed.nn.functional.all_reduce`` is deprecated), so the forward
pass and the gradients are those of BatchNorm over the global batch. On CUDA
:func:`convert_sync_batchnorm` uses ``torch.nn.SyncBatchNorm`` instead (its kernels are faster there).
Both keep the state-dict keys of ``nn.BatchNorm2d``, so checkpoints load into an unwrapped model.

Equality with a single-process run then holds up to floating-point summation order (the all-reduces
sum in another order than one process does); ``tests/models/test_distributed.py`` checks it in float64
(``runtime.dtype``), to 1e-8 after every stage of the recipe. In float32 the agreement is to rounding
only, and AdamW amplifies the rounding noise of gradients that are exactly zero in exact arithmetic (the
VGG conv biases right before BatchNorm, the shared attention net's last bias) into ±lr steps of
arbitrary sign, so float32 parameters of the two runs drift apart by O(lr) in those tensors (harmless:
BatchNorm or the softmax removes them) and, through eval-mode BatchNorm of frozen branches, slightly
elsewhere.
"""

from __future__ import annotations

import datetime
import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DistributedSampler

__all__ = [
    "DistEnv",
    "EpochSampler",
    "SyncBatchNorm2d",
    "all_gather_objects",
    "all_reduce_mean",
    "any_rank",
    "barrier",
    "convert_sync_batchnorm",
    "destroy",
    "init_distributed",
    "resolve_device",
]


@dataclass(frozen=True)
class DistEnv:
    """Where this process stands: ``rank`` of ``world_size`` processes, its ``device`` and ``backend``."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    backend: str = ""

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def resolve_device(name: str, local_rank: int = 0) -> torch.device:
    """``"auto"`` → ``cuda:LOCAL_RANK`` when CUDA is available, else CPU; ``"cuda"`` → ``cuda:LOCAL_RANK``."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        name = f"cuda:{local_rank}"
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {name!r} requested but CUDA is not available in this torch build")
    return dev


def init_distributed(device: str = "auto", timeout_s: float = 1800.0) -> DistEnv:
    """Join the torchrun process group when ``WORLD_SIZE > 1`` is set (else a single-process env).

    The backend is ``nccl`` for CUDA devices and ``gloo`` otherwise. Calling it again in a process whose
    group is already initialised returns the env of that group.
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = resolve_device(device, local)
    if world <= 1:
        return DistEnv(0, 1, 0, dev, "")
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    backend = "nccl" if dev.type == "cuda" else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(seconds=timeout_s))
    return DistEnv(dist.get_rank(), dist.get_world_size(), local, dev, dist.get_backend())


def destroy() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier(env: DistEnv) -> None:
    if env.distributed:
        dist.barrier()


def all_reduce_mean(values: Mapping[str, float], env: DistEnv) -> dict[str, float]:
    """Mean over ranks of a dict of numbers (one all-reduce)."""
    if not env.distributed or not values:
        return dict(values)
    keys = sorted(values)
    dev = env.device if env.backend == "nccl" else torch.device("cpu")
    t = torch.tensor([float(values[k]) for k in keys], dtype=torch.float64, device=dev)
    dist.all_reduce(t)
    t /= env.world_size
    return dict(zip(keys, t.cpu().tolist(), strict=True))


def any_rank(flag: bool, env: DistEnv) -> bool:
    """True on every rank when ``flag`` is True on at least one (e.g. a wall-time budget, whose clock
    each rank reads on its own: the ranks must stop at the same step or the next collective hangs)."""
    if not env.distributed:
        return bool(flag)
    dev = env.device if env.backend == "nccl" else torch.device("cpu")
    t = torch.tensor([1.0 if flag else 0.0], device=dev)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def all_gather_objects(obj: object, env: DistEnv) -> list[object]:
    """Every rank's ``obj`` (a list in rank order); ``[obj]`` in a single process."""
    if not env.distributed:
        return [obj]
    out: list[object] = [None] * env.world_size
    dist.all_gather_object(out, obj)
    return out


# --------------------------------------------------------------------------------------------------
# Sampler
# --------------------------------------------------------------------------------------------------


class EpochSampler(DistributedSampler):
    """A :class:`DistributedSampler` that yields ``(index, flip)`` pairs and can start mid-epoch.

    * Order: ``torch.randperm(n)`` seeded with ``seed + epoch`` (DistributedSampler's rule), padded to a
      multiple of ``world_size`` by repeating its start, rank ``r`` taking positions ``r, r + N, …``. So
      a global batch of ``B`` images at step ``k`` is the same set of dataset indices for any ``N`` that
      divides ``B`` (when ``n`` is a multiple of ``B``), and a resumed run sees the same order.
    * ``flip``: whether to mirror the image, drawn per dataset index from a generator seeded with
      ``(seed, epoch)`` — a pure function of the index and the epoch, independent of the rank, of the
      worker that loads the item and of any global RNG.
    * ``start``: skip the first ``start`` samples of this rank's order (resuming after ``k`` steps of
      ``b`` images per rank: ``start = k · b``).
    """

    def __init__(
        self,
        size: int,
        *,
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        seed: int = 0,
        flip_probability: float = 0.0,
    ) -> None:
        if size < 1:
            raise ValueError(f"the dataset must hold at least one item, got size {size}")
        super().__init__(
            range(size), num_replicas=world_size, rank=rank, shuffle=shuffle, seed=seed, drop_last=False
        )
        self.size = int(size)
        self.flip_probability = float(flip_probability)
        self.start = 0

    def set_start(self, start: int) -> None:
        self.start = int(start)

    def flips(self) -> Tensor:
        """``(n,)`` bool: which dataset items are mirrored this epoch."""
        if self.flip_probability <= 0:
            return torch.zeros(self.size, dtype=torch.bool)
        g = torch.Generator().manual_seed((self.seed * 1_000_003 + self.epoch * 7919 + 17) % (2**63))
        return torch.rand(self.size, generator=g) < self.flip_probability

    def __iter__(self) -> Iterator[tuple[int, bool]]:
        flips = self.flips()
        indices = list(super().__iter__())[self.start :]
        return iter([(int(i), bool(flips[i])) for i in indices])

    def __len__(self) -> int:
        return max(0, self.num_samples - self.start)


# --------------------------------------------------------------------------------------------------
# Synchronised BatchNorm that runs on the CPU (gloo) as well.
# --------------------------------------------------------------------------------------------------


class _AllReduceSum(torch.autograd.Function):
    """``all_reduce(SUM)`` with autograd: the gradient of every rank's input is the sum of the
    gradients of the (shared) output over the ranks."""

    @staticmethod
    def forward(ctx, tensor: Tensor, group) -> Tensor:
        ctx.group = group
        out = tensor.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(out, op=dist.ReduceOp.SUM, group=group)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        grad = grad.clone(memory_format=torch.contiguous_format)
        dist.all_reduce(grad, op=dist.ReduceOp.SUM, group=ctx.group)
        return grad, None


class SyncBatchNorm2d(nn.BatchNorm2d):
    """BatchNorm over the union of the ranks' batches, on any backend (see the module docstring).

    Training mode: per channel, ``n = Σ_ranks B·H·W``, ``mean = Σx / n``, ``var = Σx² / n − mean²``
    (biased, used to normalise) — the statistics one process would compute on the concatenated batch —
    and the running variance is updated with the unbiased ``var · n / (n − 1)``, as ``nn.BatchNorm2d``
    does. The sums are all-reduced by :class:`_AllReduceSum` (autograd: the backward all-reduces the
    gradients of the sums), so gradients are those of the global batch.
    Eval mode, or no initialised process group: plain :func:`torch.nn.functional.batch_norm`.
    The state-dict keys are those of ``nn.BatchNorm2d``.
    """

    def __init__(self, *args, process_group=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.process_group = process_group

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 4:
            raise ValueError(f"SyncBatchNorm2d expects (B, C, H, W) input, got shape {tuple(x.shape)}")
        use_batch = self.training or not self.track_running_stats
        if not use_batch or not (dist.is_available() and dist.is_initialized()):
            return super().forward(x)
        if self.training and self.track_running_stats:
            self.num_batches_tracked.add_(1)
        # Sums in float64: Σx² − n·mean² cancels badly in float32 for channels with a large mean.
        xd = x.to(torch.float64)
        count = torch.full((1,), x.numel() / x.shape[1], dtype=torch.float64, device=x.device)
        local = torch.cat([count, xd.sum(dim=(0, 2, 3)), (xd * xd).sum(dim=(0, 2, 3))])
        total = _AllReduceSum.apply(local, self.process_group)
        C = x.shape[1]
        n = total[0]
        mean = total[1 : 1 + C] / n
        var = (total[1 + C :] / n - mean * mean).clamp_min(0.0)
        if self.training and self.track_running_stats:
            with torch.no_grad():
                m = self.momentum
                if m is None:  # cumulative moving average, as nn.BatchNorm2d
                    m = 1.0 / float(self.num_batches_tracked)
                unbiased = var * (n / (n - 1).clamp_min(1.0))
                self.running_mean.mul_(1 - m).add_(mean.to(self.running_mean.dtype), alpha=m)
                self.running_var.mul_(1 - m).add_(unbiased.to(self.running_var.dtype), alpha=m)
        # y = (x − mean)·(w / σ) + b with the subtraction in the input dtype: x − mean is nearly exact
        # there, while x·(w/σ) + (b − mean·w/σ) cancels badly for channels with |mean| ≫ σ.
        scale = torch.rsqrt(var + self.eps)
        if self.affine:
            scale = scale * self.weight.to(torch.float64)
        y = (x - mean.to(x.dtype).view(1, C, 1, 1)) * scale.to(x.dtype).view(1, C, 1, 1)
        if self.affine:
            y = y + self.bias.view(1, C, 1, 1)
        return y


def convert_sync_batchnorm(module: nn.Module, env: DistEnv, process_group=None) -> nn.Module:
    """Replace every ``nn.BatchNorm2d`` of ``module`` by a synchronised one sharing its parameters and
    buffers (``torch.nn.SyncBatchNorm`` on CUDA/nccl, :class:`SyncBatchNorm2d` otherwise).

    Returns the module (changed in place; the root is returned replaced if it is a BatchNorm itself).
    """
    if env.backend == "nccl":
        return nn.SyncBatchNorm.convert_sync_batchnorm(module, process_group)

    def convert(m: nn.Module) -> nn.Module:
        if isinstance(m, nn.BatchNorm2d) and not isinstance(m, SyncBatchNorm2d | nn.SyncBatchNorm):
            new = SyncBatchNorm2d(
                m.num_features,
                m.eps,
                m.momentum,
                m.affine,
                m.track_running_stats,
                process_group=process_group,
            )
            if m.affine:
                new.weight, new.bias = m.weight, m.bias
            if m.track_running_stats:
                new.running_mean, new.running_var = m.running_mean, m.running_var
                new.num_batches_tracked = m.num_batches_tracked
            new.train(m.training)
            return new
        for name, child in list(m.named_children()):
            setattr(m, name, convert(child))
        return m

    return convert(module)
