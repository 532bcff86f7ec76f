# ruff: noqa: NPY002  (the legacy global numpy generator is what the RNG capture must cover)
"""Checkpoints: atomic writes, crash during a save, clear errors on bad files, RNG capture, and
resume == an uninterrupted run, bit for bit (tiny model, tiny synthetic data)."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import sdca_models.training.checkpoint as ck
from sdca_models.training.checkpoint import (
    CheckpointError,
    atomic_save,
    load_checkpoint,
    rng_state,
    set_rng_state,
)
from sdca_models.training.config import config_from_dict
from sdca_models.training.trainer import Trainer

TIME_KEYS = {"time_s", "train_time_s", "epoch_time_s"}


# Trains, so oneDNN runs: a native crash fails one test, not the suite (see tests/conftest.py).
pytestmark = pytest.mark.isolated


def tiny_config(data: Path, out: Path, **runtime) -> dict:
    return {
        "seed": 5,
        "out_dir": str(out),
        "data": {"root": str(data), "batch_size": 2, "hflip": 0.5},
        "model": {"preset": "bevnet-tiny"},  # pose_dropout 0.2: dropout draws from the global RNG
        "stages": [
            {"name": "pretrain", "epochs": 1, "train": ["head", "feet", "pose"], "loss": {"bev": 0.0}},
            {"name": "bev", "epochs": 1, "train": ["bev"], "teacher_forcing": True},
            {"name": "joint", "epochs": 2, "train": ["bev"], "unfreeze": [["pose", "head", "feet"]]},
        ],
        "log": {"progress": False, "plot": False},
        "runtime": {"device": "cpu", **runtime},
    }


def run(data: Path, out: Path, resume: bool = False, **runtime) -> dict:
    cfg = config_from_dict(tiny_config(data, out, **runtime))
    return Trainer(cfg, resume=resume).fit()


def records(out: Path) -> list[dict]:
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIME_KEYS} for r in rows]


def assert_same_state(a: dict, b: dict) -> None:
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), f"model tensor {k} differs"
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys()
    for i in sa:
        for k in sa[i]:
            assert torch.equal(sa[i][k], sb[i][k]), f"optimizer state {i}/{k} differs"
    assert a["optimizer"]["param_groups"][0]["lr"] == b["optimizer"]["param_groups"][0]["lr"]
    for k in ("epoch", "step", "step_in_epoch", "epoch_sums", "best", "finished"):
        assert a["progress"][k] == b["progress"][k], k


# --------------------------------------------------------------------------------------------------
# atomic_save / load_checkpoint
# --------------------------------------------------------------------------------------------------


def _ckpt(value: float) -> dict:
    return {
        "format": ck.FORMAT,
        "kind": "weights",
        "config": {"seed": 0},
        "model_config": {},
        "model": {"w": torch.full((3,), value)},
        "progress": {"epoch": 1},
    }


# A save killed (SIGKILL: no cleanup can run) after its temporary file is written, before the rename.
_KILLED_SAVE = """
import os, signal, sys, torch
from sdca_models.training import checkpoint as ck
real = torch.save
def dying(obj, fh, *a, **k):
    real(obj, fh, *a, **k)
    fh.flush()
    os.kill(os.getpid(), signal.SIGKILL)
torch.save = dying
ck.atomic_save({"model": torch.ones(3)}, sys.argv[1])
"""


class TestAtomicSave:
    def test_round_trip(self, tmp_path):
        p = atomic_save(_ckpt(1.5), tmp_path / "a.pt")
        d = load_checkpoint(p)
        assert torch.equal(d["model"]["w"], torch.full((3,), 1.5))
        assert sorted(os.listdir(tmp_path)) == ["a.pt"]

    def test_crash_mid_save_keeps_previous(self, tmp_path, monkeypatch):
        path = tmp_path / "last.pt"
        atomic_save(_ckpt(1.0), path)
        before = path.read_bytes()
        real_save = torch.save

        def torn_save(obj, fh, *a, **k):
            real_save(obj, fh, *a, **k)
            fh.truncate(57)  # half a file on disk, then the process "dies"
            raise KeyboardInterrupt("simulated crash during the write")

        monkeypatch.setattr(ck.torch, "save", torn_save)
        with pytest.raises(KeyboardInterrupt):
            atomic_save(_ckpt(2.0), path)
        monkeypatch.undo()
        assert path.read_bytes() == before
        assert torch.equal(load_checkpoint(path)["model"]["w"], torch.full((3,), 1.0))
        assert sorted(os.listdir(tmp_path)) == ["last.pt"]  # the torn temp file was removed

    def test_killed_before_replace_leaves_previous(self, tmp_path, monkeypatch):
        path = tmp_path / "last.pt"
        atomic_save(_ckpt(1.0), path)

        def dead_replace(src, dst):
            raise SystemExit("killed between fsync and rename")

        monkeypatch.setattr(ck.os, "replace", dead_replace)
        with pytest.raises(SystemExit):
            atomic_save(_ckpt(2.0), path)
        monkeypatch.undo()
        assert torch.equal(load_checkpoint(path)["model"]["w"], torch.full((3,), 1.0))

    @pytest.mark.slow
    def test_hard_kill_leftover_is_removed_by_the_next_save(self, tmp_path):
        path = tmp_path / "last.pt"
        atomic_save(_ckpt(1.0), path)
        killed = subprocess.run([sys.executable, "-c", _KILLED_SAVE, str(path)], capture_output=True)
        assert killed.returncode == -signal.SIGKILL, killed.stderr
        leftovers = [n for n in os.listdir(tmp_path) if n != "last.pt"]
        assert len(leftovers) == 1 and leftovers[0].startswith(".last.pt.") and leftovers[0].endswith(".tmp")
        assert torch.equal(load_checkpoint(path)["model"]["w"], torch.full((3,), 1.0))
        atomic_save(_ckpt(2.0), path)
        assert sorted(os.listdir(tmp_path)) == ["last.pt"]
        assert torch.equal(load_checkpoint(path)["model"]["w"], torch.full((3,), 2.0))

    def test_which_temp_files_are_stale(self, tmp_path, monkeypatch):
        done = subprocess.Popen(["true"])
        done.wait()  # a process id that no longer runs
        pid, token = os.getpid(), ck._TOKEN
        names = {
            ".last.pt.k2j4_x9q.tmp": False,  # older versions: no writer id
            f".last.pt.{done.pid}-0123abcd.a1b2c3d4.tmp": False,  # its writer is gone
            f".last.pt.{pid}-{'f' * 8 if token != 'f' * 8 else 'e' * 8}.a1b2c3d4.tmp": False,  # pid reused
            f".last.pt.{pid}-{token}.a1b2c3d4.tmp": True,  # a save in progress in this process
            f".last.pt.{os.getppid()}-0123abcd.a1b2c3d4.tmp": True,  # a save in progress elsewhere
            f".best.pt.{done.pid}-0123abcd.a1b2c3d4.tmp": True,  # another file's
            ".last.pt.notes.txt": True,  # not a temporary file
            f".last.pt.x.{done.pid}-0123abcd.a1b2c3d4.tmp": True,  # last.pt.x's, not last.pt's
        }
        for name in names:
            (tmp_path / name).write_bytes(b"partial")
        old = tmp_path / f".last.pt.{os.getppid()}-4567abcd.a1b2c3d4.tmp"  # live writer, but 2 days old
        old.write_bytes(b"partial")
        os.utime(old, (time.time() - 2 * 86400,) * 2)
        atomic_save(_ckpt(1.0), tmp_path / "last.pt")
        kept = {n for n, keep in names.items() if keep} | {"last.pt"}
        assert set(os.listdir(tmp_path)) == kept

    def test_loads_onto_the_device(self, tmp_path, device):
        d = load_checkpoint(atomic_save(_ckpt(1.5), tmp_path / "a.pt"), map_location=device)
        assert d["model"]["w"].device.type == device.type
        assert torch.equal(d["model"]["w"].cpu(), torch.full((3,), 1.5))


class TestLoadErrors:
    def test_missing(self, tmp_path):
        with pytest.raises(CheckpointError, match="no such checkpoint"):
            load_checkpoint(tmp_path / "nope.pt")

    def test_empty(self, tmp_path):
        (tmp_path / "e.pt").write_bytes(b"")
        with pytest.raises(CheckpointError, match="empty file"):
            load_checkpoint(tmp_path / "e.pt")

    def test_truncated(self, tmp_path):
        p = atomic_save(_ckpt(1.0), tmp_path / "t.pt")
        p.write_bytes(p.read_bytes()[:200])
        with pytest.raises(CheckpointError, match=r"t\.pt.*truncated or corrupt"):
            load_checkpoint(p)

    def test_garbage(self, tmp_path):
        (tmp_path / "g.pt").write_bytes(os.urandom(1000))
        with pytest.raises(CheckpointError, match="truncated or corrupt"):
            load_checkpoint(tmp_path / "g.pt")

    def test_pickled_object_refused(self, tmp_path):
        from collections import OrderedDict  # not a forbidden object, but Path (a class) is

        torch.save({"format": ck.FORMAT, "obj": OrderedDict(p=Path("x"))}, tmp_path / "f.pt")
        with pytest.raises(CheckpointError, match=r"f\.pt: holds pickled code .*asks for pathlib\.\w*Path"):
            load_checkpoint(tmp_path / "f.pt")

    def test_pickled_code_refused_in_one_line(self, tmp_path):
        marker = tmp_path / "ran"

        class Payload:
            def __reduce__(self):
                return (os.system, (f"touch {marker}",))

        d = _ckpt(1.0)
        d["model"] = Payload()
        torch.save(d, tmp_path / "evil.pt")
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(tmp_path / "evil.pt")
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith(f"{tmp_path / 'evil.pt'}: holds pickled code")
        assert f"asks for {os.system.__module__}.system" in msg and msg.endswith("plain containers")
        assert "it was not loaded" in msg and "weights_only` set to `False" not in msg
        assert not marker.exists()

    def test_flipped_bytes_fail_the_crc(self, tmp_path):
        d = _ckpt(1.0)
        d["model"]["w"] = torch.arange(1000.0, 1064.0)
        p = atomic_save(d, tmp_path / "last.pt")
        raw = bytearray(p.read_bytes())
        at = raw.find(d["model"]["w"].numpy().tobytes())
        assert at > 0
        raw[at + 16 : at + 80] = bytes(b ^ 0xFF for b in raw[at + 16 : at + 80])  # 64 bytes of the weight
        p.write_bytes(bytes(raw))
        # torch.load itself reads other numbers without a word: the damage is silent without the CRC check.
        silent = torch.load(p, weights_only=True)["model"]["w"]
        assert not torch.equal(silent, d["model"]["w"])
        with pytest.raises(
            CheckpointError,
            match=r"last\.pt: corrupt checkpoint: archive entry '.*/data/0' does not match its CRC",
        ):
            load_checkpoint(p)

    @pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
    def test_non_finite_weights_refused(self, tmp_path, bad):
        d = _ckpt(1.0)
        d["model"]["bn.running_var"] = torch.tensor([1.0, bad, 2.0, bad])
        p = atomic_save(d, tmp_path / "n.pt")
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(p)
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith(
            f"{p}: model entry 'bn.running_var' holds 2 non-finite value"
        )
        assert "of 4; not loaded" in msg

    def test_model_not_a_state_dict(self, tmp_path):
        d = _ckpt(1.0)
        d["model"] = [1, 2]
        with pytest.raises(CheckpointError, match=r"m\.pt: 'model' is not a state dict"):
            load_checkpoint(atomic_save(d, tmp_path / "m.pt"))

    def test_not_sdca(self, tmp_path):
        torch.save({"state_dict": {}}, tmp_path / "x.pt")
        with pytest.raises(CheckpointError, match="not an sdca checkpoint"):
            load_checkpoint(tmp_path / "x.pt")

    def test_missing_keys(self, tmp_path):
        d = _ckpt(1.0)
        d["kind"] = "full"
        torch.save(d, tmp_path / "m.pt")
        with pytest.raises(CheckpointError, match=r"lacks key\(s\) \['optimizer', 'rng'\]"):
            load_checkpoint(tmp_path / "m.pt")


class TestRNG:
    def test_round_trip_through_file(self, tmp_path):
        torch.manual_seed(1)
        np.random.seed(2)
        random.seed(3)
        np.random.standard_normal()  # leaves a cached gaussian in numpy's state
        state = rng_state()
        atomic_save(
            {
                "format": ck.FORMAT,
                "kind": "weights",
                "config": {},
                "model_config": {},
                "model": {},
                "progress": {},
                "rng": state,
            },
            tmp_path / "r.pt",
        )
        first = (torch.rand(5), np.random.standard_normal(4), [random.random() for _ in range(3)])
        set_rng_state(load_checkpoint(tmp_path / "r.pt")["rng"])  # loaded with weights_only=True
        second = (torch.rand(5), np.random.standard_normal(4), [random.random() for _ in range(3)])
        assert torch.equal(first[0], second[0])
        assert np.array_equal(first[1], second[1])
        assert first[2] == second[2]


# --------------------------------------------------------------------------------------------------
# Resume equals an uninterrupted run
# --------------------------------------------------------------------------------------------------


@pytest.mark.slow
class TestResume:
    @pytest.fixture(scope="class")
    @classmethod
    def reference(cls, tiny_data, tmp_path_factory) -> Path:
        out = tmp_path_factory.mktemp("uninterrupted")
        s = run(tiny_data, out)
        assert s["status"] == "finished" and s["step"] == 20
        return out

    @pytest.mark.parametrize("stop", [7, 10], ids=["mid-epoch", "stage-boundary"])
    def test_bit_for_bit(self, tiny_data, tmp_path, reference, stop):
        out = tmp_path / "run"
        s = run(tiny_data, out, max_steps=stop)
        assert s["status"] == "stopped" and s["step"] == stop
        mid = load_checkpoint(out / "last.pt")
        assert mid["progress"]["step"] == stop and not mid["progress"]["finished"]
        s2 = run(tiny_data, out, resume=True)
        assert s2["status"] == "finished" and s2["step"] == 20
        assert_same_state(load_checkpoint(reference / "last.pt"), load_checkpoint(out / "last.pt"))
        assert records(reference) == records(out)  # the log was cut back and continued identically

    def test_seed_reproducible_and_matters(self, tiny_data, tmp_path, reference):
        a = load_checkpoint(reference / "last.pt")["model"]
        cfg = tiny_config(tiny_data, tmp_path / "other-seed", max_steps=3)
        cfg["seed"] = 6
        Trainer(config_from_dict(cfg)).fit()
        b = load_checkpoint(tmp_path / "other-seed" / "last.pt")["model"]
        assert any(not torch.equal(a[k], b[k]) for k in a)

    def test_resume_of_bad_checkpoint_is_clear(self, tiny_data, tmp_path):
        out = tmp_path / "bad"
        out.mkdir()
        (out / "last.pt").write_bytes(b"\x00" * 64)
        with pytest.raises(CheckpointError, match=r"last\.pt"):
            run(tiny_data, out, resume=True)
        with pytest.raises(CheckpointError, match="no such checkpoint"):
            run(tiny_data, tmp_path / "empty", resume=True)

    def test_crash_during_save_then_resume(self, tiny_data, tmp_path, reference, monkeypatch):
        out = tmp_path / "crash"
        run(tiny_data, out, max_steps=5)  # end of epoch 1: a good last.pt
        good = (out / "last.pt").read_bytes()
        real_save = torch.save
        calls = {"n": 0}

        def dying_save(obj, fh, *a, **k):
            calls["n"] += 1
            real_save(obj, fh, *a, **k)
            fh.truncate(100)
            raise KeyboardInterrupt("killed while writing")

        monkeypatch.setattr(ck.torch, "save", dying_save)
        with pytest.raises(KeyboardInterrupt):
            run(tiny_data, out, resume=True, max_steps=7)
        monkeypatch.undo()
        assert calls["n"] == 1 and (out / "last.pt").read_bytes() == good
        run(tiny_data, out, resume=True)
        assert_same_state(load_checkpoint(reference / "last.pt"), load_checkpoint(out / "last.pt"))


# --------------------------------------------------------------------------------------------------
# average_weights
# --------------------------------------------------------------------------------------------------


class TestAverageWeights:
    def _write(self, tmp_path, name, w, steps, epoch):
        c = _ckpt(0.0)
        c["model"] = {"w": w, "bn.num_batches_tracked": torch.tensor(steps)}
        c["progress"] = {"epoch": epoch}
        return atomic_save(c, tmp_path / name)

    def test_mean_of_floats_last_of_the_rest(self, tmp_path):
        g = torch.Generator().manual_seed(0)
        ws = [torch.randn(4, 3, generator=g) for _ in range(3)]
        paths = [self._write(tmp_path, f"e{i}.pt", w, 10 * (i + 1), i + 1) for i, w in enumerate(ws)]
        avg = ck.average_weights(paths)
        expected = (ws[0].double() + ws[1].double() + ws[2].double()) / 3
        torch.testing.assert_close(avg["model"]["w"], expected.float(), rtol=0, atol=1e-7)
        assert avg["model"]["w"].dtype == torch.float32
        assert int(avg["model"]["bn.num_batches_tracked"]) == 30
        assert avg["progress"] == {"epoch": 3} and avg["kind"] == "weights"
        # What it returns is a valid checkpoint once saved (the evaluation loads it like any other).
        back = load_checkpoint(atomic_save(avg, tmp_path / "swa.pt"))
        torch.testing.assert_close(back["model"]["w"], avg["model"]["w"], rtol=0, atol=0)
        assert back["averaged_from"] == [str(p) for p in paths]

    def test_one_checkpoint_is_itself(self, tmp_path):
        w = torch.randn(5)
        p = self._write(tmp_path, "a.pt", w, 1, 1)
        assert torch.equal(ck.average_weights([p])["model"]["w"], w)

    def test_mismatched_models_are_refused(self, tmp_path):
        a = self._write(tmp_path, "a.pt", torch.zeros(3), 1, 1)
        b = self._write(tmp_path, "b.pt", torch.zeros(4), 1, 2)
        with pytest.raises(CheckpointError, match=r"a\.pt: w is \(3,\)"):
            ck.average_weights([a, b])
        c = _ckpt(0.0)
        c["model"] = {"v": torch.zeros(3), "bn.num_batches_tracked": torch.tensor(1)}
        c_path = atomic_save(c, tmp_path / "c.pt")
        with pytest.raises(CheckpointError, match="keys differ"):
            ck.average_weights([c_path, b])
        with pytest.raises(CheckpointError, match="paths is empty"):
            ck.average_weights([])
