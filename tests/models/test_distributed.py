"""DDP on 2 CPU processes (gloo): the CPU-capable SyncBatchNorm equals BatchNorm on the global batch, and
a staged training run under torchrun keeps the ranks' parameters identical and equal to a
single-process run with the same global batch."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from torch import nn

from sdca_models.training.config import config_from_dict
from sdca_models.training.distributed import DistEnv, EpochSampler, SyncBatchNorm2d, convert_sync_batchnorm
from sdca_models.training.trainer import Trainer, build_model, seed_everything


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# Trains, so oneDNN runs: a native crash fails one test, not the suite (see tests/conftest.py).
pytestmark = pytest.mark.isolated


# --------------------------------------------------------------------------------------------------
# EpochSampler
# --------------------------------------------------------------------------------------------------


class TestEpochSampler:
    def test_ranks_partition_the_single_process_order(self):
        single = list(EpochSampler(12, seed=4, flip_probability=0.5))
        ranks = [list(EpochSampler(12, rank=r, world_size=3, seed=4, flip_probability=0.5)) for r in range(3)]
        # Position k of the global order is rank k % 3's item k // 3, flip included.
        merged = [ranks[k % 3][k // 3] for k in range(12)]
        assert merged == single
        assert sorted(i for i, _ in single) == list(range(12))

    def test_epochs_differ_and_repeat(self):
        a = EpochSampler(20, seed=1, flip_probability=0.5)
        first = list(a)
        a.set_epoch(1)
        second = list(a)
        a.set_epoch(0)
        assert list(a) == first and second != first

    def test_flips_follow_probability(self):
        s = EpochSampler(4000, seed=0, flip_probability=0.3)
        share = sum(f for _, f in s) / 4000
        assert abs(share - 0.3) < 0.03
        assert not any(f for _, f in EpochSampler(50, seed=0, flip_probability=0.0))

    def test_start_skips(self):
        s = EpochSampler(10, seed=2)
        full = list(s)
        s.set_start(4)
        assert list(s) == full[4:] and len(s) == 6


# --------------------------------------------------------------------------------------------------
# SyncBatchNorm2d on gloo
# --------------------------------------------------------------------------------------------------


def _syncbn_worker(rank: int, world: int, port: int, out: str) -> None:
    import torch.distributed as dist

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.manual_seed(0)
    x = torch.randn(8, 3, 5, 4, dtype=torch.float64) * 3 + 2
    w = torch.randn(8, 3, 5, 4, dtype=torch.float64)
    bn = nn.BatchNorm2d(3).double()
    with torch.no_grad():
        bn.weight.copy_(torch.tensor([0.5, 1.5, -1.0]))
        bn.bias.copy_(torch.tensor([0.1, -0.2, 0.3]))
    sync = convert_sync_batchnorm(bn, DistEnv(rank, world, rank, torch.device("cpu"), "gloo"))
    part = slice(rank * 8 // world, (rank + 1) * 8 // world)
    xr = x[part].clone().requires_grad_(True)
    y = sync(xr)
    (y * w[part]).sum().backward()
    y2 = sync(xr)  # second step: running statistics accumulate
    sync.eval()
    y_eval = sync(xr)
    torch.save(
        {
            "y": y.detach(),
            "y2": y2.detach(),
            "y_eval": y_eval.detach(),
            "xgrad": xr.grad,
            "wgrad": sync.weight.grad,
            "bgrad": sync.bias.grad,
            "rm": sync.running_mean,
            "rv": sync.running_var,
            "type": type(sync).__name__,
        },
        f"{out}/rank{rank}.pt",
    )
    dist.destroy_process_group()


@pytest.mark.slow
def test_sync_batchnorm_equals_global_batchnorm(tmp_path):
    world = 2
    mp.spawn(_syncbn_worker, args=(world, free_port(), str(tmp_path)), nprocs=world, join=True)
    r = [torch.load(tmp_path / f"rank{i}.pt") for i in range(world)]
    assert r[0]["type"] == "SyncBatchNorm2d"
    # Reference: one BatchNorm over the whole batch.
    torch.manual_seed(0)
    x = (torch.randn(8, 3, 5, 4, dtype=torch.float64) * 3 + 2).requires_grad_(True)
    w = torch.randn(8, 3, 5, 4, dtype=torch.float64)
    bn = nn.BatchNorm2d(3).double()
    with torch.no_grad():
        bn.weight.copy_(torch.tensor([0.5, 1.5, -1.0]))
        bn.bias.copy_(torch.tensor([0.1, -0.2, 0.3]))
    y = bn(x)
    (y * w).sum().backward()
    y2 = bn(x.detach())
    bn.eval()
    y_eval = bn(x.detach())
    cat = lambda k: torch.cat([r[0][k], r[1][k]])
    torch.testing.assert_close(cat("y"), y.detach(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(cat("y2"), y2.detach(), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(cat("y_eval"), y_eval, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(cat("xgrad"), x.grad, rtol=1e-10, atol=1e-10)
    # Each rank holds its share of the parameter gradients; DDP's all-reduce adds them.
    torch.testing.assert_close(r[0]["wgrad"] + r[1]["wgrad"], bn.weight.grad, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(r[0]["bgrad"] + r[1]["bgrad"], bn.bias.grad, rtol=1e-10, atol=1e-10)
    for i in range(world):
        torch.testing.assert_close(r[i]["rm"], bn.running_mean, rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(r[i]["rv"], bn.running_var, rtol=1e-10, atol=1e-12)


def test_sync_batchnorm_without_group_is_plain():
    torch.manual_seed(1)
    x = torch.randn(4, 2, 3, 3)
    a, b = nn.BatchNorm2d(2), SyncBatchNorm2d(2)
    torch.testing.assert_close(a(x), b(x))
    torch.testing.assert_close(a.running_var, b.running_var)
    assert set(a.state_dict()) == set(b.state_dict())


# --------------------------------------------------------------------------------------------------
# Staged training under torchrun == single process
# --------------------------------------------------------------------------------------------------


def ddp_config(data: Path, out: Path) -> dict:
    return {
        "seed": 11,
        "out_dir": str(out),
        "data": {"root": str(data), "batch_size": 4, "hflip": 0.5},
        # No dropout: each rank draws its own masks, a single process draws others.
        "model": {"preset": "bevnet-tiny", "arch": {"pose_dropout": 0.0}},
        "stages": [
            {"name": "pretrain", "epochs": 1, "train": ["head", "feet", "pose"], "loss": {"bev": 0.0}},
            {"name": "bev", "epochs": 1, "train": ["bev"]},
            {"name": "joint", "epochs": 2, "train": ["bev"], "unfreeze": [["pose", "head", "feet"]]},
        ],
        "log": {"progress": False, "plot": False},
        # float64: in float32 the two runs agree to rounding only, and AdamW turns the rounding noise of
        # gradients that are exactly zero in exact arithmetic (conv biases before BatchNorm, the shared
        # attention's last bias: softmax ignores a common shift) into ±lr steps whose signs depend on
        # the summation order. In float64 that noise stays far below AdamW's eps.
        "runtime": {"device": "cpu", "num_threads": 1, "dtype": "float64"},
    }


WORKER = textwrap.dedent(
    """
    import json, sys, torch
    from sdca_models.training.config import config_from_dict
    from sdca_models.training.distributed import destroy, init_distributed
    from sdca_models.training.trainer import Trainer

    cfg = config_from_dict(json.loads(open(sys.argv[1]).read()))
    env = init_distributed("cpu")
    trainer = Trainer(cfg, env=env)
    summary = trainer.fit()
    state = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    torch.save(state, f"{cfg.out_dir}/rank{env.rank}.pt")
    destroy()
    """
)


@pytest.mark.slow
def test_ddp_two_ranks_equal_single_process(tiny_data, tmp_path):
    cfg = ddp_config(tiny_data, tmp_path / "ddp")
    (tmp_path / "cfg.json").write_text(json.dumps(cfg))
    (tmp_path / "worker.py").write_text(WORKER)
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-addr",
        "127.0.0.1",
        "--master-port",
        str(free_port()),
        str(tmp_path / "worker.py"),
        str(tmp_path / "cfg.json"),
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr[-4000:]
    ranks = [torch.load(tmp_path / "ddp" / f"rank{r}.pt") for r in range(2)]
    for k in ranks[0]:
        assert torch.equal(ranks[0][k], ranks[1][k]), f"ranks differ in {k}"

    single_cfg = ddp_config(tiny_data, tmp_path / "single")
    trainer = Trainer(config_from_dict(single_cfg))
    trainer.fit()
    single = trainer.model.state_dict()
    assert ranks[0].keys() == single.keys()
    for k, v in single.items():
        assert v.dtype == ranks[0][k].dtype
        if v.is_floating_point():  # parameters and BatchNorm running statistics
            torch.testing.assert_close(ranks[0][k], v, rtol=1e-8, atol=1e-9, msg=f"DDP != single in {k}")
        else:
            assert torch.equal(ranks[0][k], v), k
    # The runs did train: every branch moved away from the initialisation.
    seed_everything(single_cfg["seed"])
    init = build_model(config_from_dict(single_cfg)).state_dict()
    for branch in ("head.", "feet.", "pose.", "bev_decoder.", "attention."):
        assert any(not torch.equal(init[k].double(), v) for k, v in single.items() if k.startswith(branch)), (
            branch
        )

    # Same losses step by step (rank 0 logs the mean over ranks = the global batch's loss).
    def steps(out):
        return [
            json.loads(line)
            for line in (out / "log.jsonl").read_text().splitlines()
            if '"kind": "step"' in line
        ]

    a, b = steps(tmp_path / "ddp"), steps(tmp_path / "single")
    assert len(a) == len(b) == 8
    for ra, rb in zip(a, b, strict=True):
        for term in ("loss", "bev", "head", "feet", "pose"):
            assert ra[term] == pytest.approx(rb[term], rel=1e-9, abs=1e-12), (ra["step"], term)
    # Only rank 0 wrote checkpoints and logs; validation metrics were gathered from both ranks.
    last = torch.load(tmp_path / "ddp" / "last.pt", weights_only=True)
    assert len(last["rng"]["ranks"]) == 2 and last["progress"]["finished"]
    epochs_ddp = [
        json.loads(x)
        for x in (tmp_path / "ddp" / "log.jsonl").read_text().splitlines()
        if '"kind": "epoch"' in x
    ]
    epochs_single = [
        json.loads(x)
        for x in (tmp_path / "single" / "log.jsonl").read_text().splitlines()
        if '"kind": "epoch"' in x
    ]
    for ea, eb in zip(epochs_ddp, epochs_single, strict=True):
        assert ea["val/num_gt"] == eb["val/num_gt"]
        assert ea["val/loss"] == pytest.approx(eb["val/loss"], rel=1e-9)
        assert ea["val/chamfer"] == pytest.approx(eb["val/chamfer"], rel=1e-6)
