"""Machine-dependent runtime choices (sdca_models.training.runtime): channels-last is refused exactly where
oneDNN trains with its AVX2 kernels, whose channels-last 1x1-convolution weight gradient corrupts the heap
(docs/upstream-issues.md), and a channels-last run on that path completes instead of crashing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import warnings

import pytest
import torch

from sdca_models.training import runtime
from sdca_models.training.runtime import onednn_cpu_isa, use_channels_last

CPU = torch.device("cpu")


class TestOneDNNIsa:
    @pytest.mark.parametrize(
        ("hardware", "env", "expected"),
        [
            ("avx512", {}, "avx512"),
            ("avx512", {"ONEDNN_MAX_CPU_ISA": "AVX2"}, "avx2"),
            ("avx512", {"ONEDNN_MAX_CPU_ISA": "avx2_vnni"}, "avx2"),  # oneDNN reads it in any case
            ("avx512", {"DNNL_MAX_CPU_ISA": "AVX2"}, "avx2"),  # the old name
            ("avx512", {"ONEDNN_MAX_CPU_ISA": "AVX", "DNNL_MAX_CPU_ISA": "AVX2"}, "avx"),  # new name wins
            ("avx512", {"ONEDNN_MAX_CPU_ISA": "SSE41"}, "sse41"),
            ("avx512", {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE_AMX"}, "avx512"),
            ("avx512", {"ONEDNN_MAX_CPU_ISA": "ALL"}, "avx512"),
            ("avx512", {"ONEDNN_MAX_CPU_ISA": "banana"}, "avx512"),  # oneDNN ignores an unknown value
            ("avx512", {"ONEDNN_MAX_CPU_ISA": ""}, "avx512"),
            ("avx2", {}, "avx2"),  # e.g. AMD EPYC before Zen 4
            ("avx2", {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE"}, "avx2"),  # a cap never raises the hardware
            ("avx2", {"ONEDNN_MAX_CPU_ISA": "AVX"}, "avx"),
            ("none", {"ONEDNN_MAX_CPU_ISA": "AVX2"}, "none"),  # e.g. aarch64
        ],
    )
    def test_lower_of_hardware_and_cap(self, hardware, env, expected):
        assert onednn_cpu_isa(env, hardware) == expected

    def test_bad_hardware_name(self):
        with pytest.raises(ValueError, match="hardware: expected one of .* got 'avx9'"):
            onednn_cpu_isa({}, "avx9")

    def test_hardware_reads_cpuinfo_not_aten_capability(self, monkeypatch):
        # ATEN_CPU_CAPABILITY lowers ATen's capability only; oneDNN still sees the hardware.
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
        monkeypatch.setattr(torch.cpu, "_is_avx512_supported", lambda: True)
        monkeypatch.setattr(torch.cpu, "_is_avx2_supported", lambda: True)
        assert onednn_cpu_isa({}) == "avx512"
        monkeypatch.setattr(torch.cpu, "_is_avx512_supported", lambda: False)
        assert onednn_cpu_isa({}) == "avx2"
        monkeypatch.setattr(torch.cpu, "_is_avx2_supported", lambda: False)
        assert onednn_cpu_isa({}) == "none"

    def test_this_machine_agrees_with_proc_cpuinfo(self):
        flags = _cpuinfo_flags()
        if flags is None:
            pytest.skip("no /proc/cpuinfo")
        env = {k: v for k, v in os.environ.items() if k not in ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA")}
        if {"avx512f", "avx512bw", "avx512vl", "avx512dq"} <= flags:
            expected = "avx512"
        else:
            expected = "avx2" if "avx2" in flags else "none"
        assert onednn_cpu_isa(env) == expected


class TestUseChannelsLast:
    def test_avx2_cpu_falls_back_with_one_warning(self, monkeypatch):
        monkeypatch.delenv("ONEDNN_MAX_CPU_ISA", raising=False)
        monkeypatch.delenv("DNNL_MAX_CPU_ISA", raising=False)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            assert use_channels_last(True, CPU, isa="avx2", mkldnn_enabled=True) is False
        assert len(caught) == 1 and caught[0].category is UserWarning
        msg = str(caught[0].message)
        assert "runtime.channels_last = true ignored" in msg
        assert "this CPU has AVX2 but not AVX-512" in msg
        assert "docs/upstream-issues.md" in msg and "set runtime.channels_last = false" in msg

    def test_warning_names_the_env_cap(self, monkeypatch):
        monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
        with pytest.warns(
            UserWarning, match=r"oneDNN uses its AVX2 kernels here \(ONEDNN_MAX_CPU_ISA=AVX2\)"
        ):
            assert use_channels_last(True, CPU, mkldnn_enabled=True) is False

    @pytest.mark.parametrize("isa", ["avx512", "avx", "sse41", "none"])
    def test_other_isas_keep_channels_last(self, isa):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert use_channels_last(True, CPU, isa=isa, mkldnn_enabled=True) is True

    def test_oneDNN_disabled_keeps_channels_last(self):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert use_channels_last(True, CPU, isa="avx2", mkldnn_enabled=False) is True
            warnings.filterwarnings("ignore", message="TF32 acceleration")  # torch's, from flags()
            with torch.backends.mkldnn.flags(enabled=False):
                assert use_channels_last(True, CPU, isa="avx2") is True

    def test_cuda_and_not_requested_pass_through(self):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert use_channels_last(True, torch.device("cuda"), isa="avx2") is True
            assert use_channels_last(False, CPU, isa="avx2") is False
            assert use_channels_last(False, torch.device("cuda"), isa="avx2") is False

    def test_on_each_device(self, device):
        # Refused on the CPU's AVX2 path only; another device's kernels are not oneDNN's.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            granted = use_channels_last(True, device, isa="avx2", mkldnn_enabled=True)
        assert granted is (device.type != "cpu")
        assert len(caught) == int(device.type == "cpu")

    def test_default_detection_is_used(self, monkeypatch):
        monkeypatch.setattr(runtime, "onednn_cpu_isa", lambda: "avx2")
        with pytest.warns(UserWarning, match="channels_last = true ignored"):
            assert use_channels_last(True, CPU, mkldnn_enabled=True) is False
        monkeypatch.setattr(runtime, "onednn_cpu_isa", lambda: "avx512")
        assert use_channels_last(True, CPU, mkldnn_enabled=True) is True


def _cpuinfo_flags() -> set[str] | None:
    try:
        text = open("/proc/cpuinfo", encoding="utf-8").read()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


# The 2-step run of tests/models/test_train.py that died on an AVX2-only AMD EPYC: three stages with a
# teacher-forced BEV stage, hflip, one thread. With oneDNN capped to AVX2 it crashed here too (7 of 7 runs,
# Xeon AVX-512) before use_channels_last refused channels-last on that path.
_RUN = textwrap.dedent(
    """
    import json, sys, warnings
    import torch
    from sdca_models.training.config import config_from_dict
    from sdca_models.training.trainer import Trainer

    data, out = sys.argv[1], sys.argv[2]
    cfg = {
        "seed": 2,
        "out_dir": out,
        "data": {"root": data, "batch_size": 2, "hflip": 0.5},
        "model": {"preset": "bevnet-tiny"},
        "stages": [
            {"name": "pretrain", "epochs": 1, "train": ["head", "feet", "pose"], "loss": {"bev": 0.0}},
            {"name": "bev", "epochs": 1, "train": ["bev"], "teacher_forcing": True},
            {"name": "joint", "epochs": 1, "train": ["head", "feet", "pose", "bev"]},
        ],
        "log": {"progress": False, "plot": False},
        "runtime": {"device": "cpu", "channels_last": True, "num_threads": 1, "max_steps": 4},
    }
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        trainer = Trainer(config_from_dict(cfg))
        s = trainer.fit()
    w = trainer.model.head.encoder.features[0].weight
    print(json.dumps({
        "status": s["status"],
        "step": s["step"],
        "warnings": [str(c.message) for c in caught if "channels_last" in str(c.message)],
        "channels_last": w.is_contiguous(memory_format=torch.channels_last)
        and not w.is_contiguous(),
    }))
    """
)


@pytest.mark.slow  # not isolated: the training runs in its own subprocess already
def test_channels_last_training_on_the_avx2_path_completes(tiny_data, tmp_path):
    env = dict(os.environ, ONEDNN_MAX_CPU_ISA="AVX2", ATEN_CPU_CAPABILITY="avx2", LIBC_FATAL_STDERR_="1")
    proc = subprocess.run(
        [sys.executable, "-c", _RUN, str(tiny_data), str(tmp_path / "run")],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert proc.returncode == 0, f"rc {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["status"] == "stopped" and result["step"] == 4
    assert result["channels_last"] is False
    assert len(result["warnings"]) == 1 and "ONEDNN_MAX_CPU_ISA=AVX2" in result["warnings"][0]
