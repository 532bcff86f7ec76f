"""Tests of the warp benchmark: the harness in ``benchmarks/`` and the package's ``sdca bench warp``."""

from __future__ import annotations

import importlib.util
import json
import os
import sys
from pathlib import Path

import pytest
import torch

from sdca_models.app.cli import main
from sdca_models.app.commands import bench as core

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "warp_harness.py"
_spec = importlib.util.spec_from_file_location("warp_harness", _PATH)
harness = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("warp_harness", harness)
_spec.loader.exec_module(harness)


def test_timing_runs_at_torchs_thread_count():
    # torch.utils.benchmark.Timer defaults to ONE thread; the benchmark times at torch's threads.
    seen = []
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        core.time_blocks({"probe": lambda: seen.append(torch.get_num_threads())}, 1, 1, lambda _: None)
    finally:
        torch.set_num_threads(threads)
    assert seen and set(seen) == {2}


class _DriftingClock:
    """A fake clock: each call of a timed function costs its base time times the machine's "slowness",
    which doubles after every ``every`` calls (a VM whose speed drifts)."""

    def __init__(self, every: int):
        self.now, self.calls, self.every = 0.0, 0, every

    def __call__(self) -> float:
        return self.now

    def fn(self, cost: float):
        def run():
            self.now += cost * 2 ** (self.calls // self.every)
            self.calls += 1

        return run


def test_paired_ratio_holds_through_drift():
    # Two functions of 3 and 1 units: the speed halves after 200 calls, so medians of blocks measured
    # apart would be off by up to 2×; adjacent blocks (7 and 20 calls: at least 20 units a block) see the
    # true 3 in every pair but the one that straddles the change.
    clk = _DriftingClock(every=200)
    r = core.paired_ratio(clk.fn(3.0), clk.fn(1.0), pairs=9, block_s=20.0, clock=clk)
    assert len(r["ratios"]) == 9
    assert r["median"] == pytest.approx(3.0)
    assert r["q1"] <= r["median"] <= r["q3"]
    assert sum(x == pytest.approx(3.0) for x in r["ratios"]) == 8
    # The order alternates: b first in odd pairs (b's block then a's).
    order = []
    core.paired_ratio(lambda: order.append("a"), lambda: order.append("b"), pairs=2, block_s=0.0)
    assert order == ["a", "b", "a", "b", "a", "b", "b", "a"]  # warm-ups, sizing, pair 0, pair 1
    with pytest.raises(ValueError, match="pairs"):
        core.paired_ratio(lambda: None, lambda: None, pairs=0)


def test_every_method_computes_the_same_warp_and_its_error_is_measured():
    # Independent implementations (grid_sample in both layouts, Kornia, a naive gather) against the
    # float64 grid_sample reference; Kornia differs only behind the camera (no depth test). bev_warp's
    # float32 result is within 1e-5 of the reference (the sentence the tables used to assert unmeasured).
    p = core.make_problem(2, 4, 12, 16)
    ms = harness.methods(p)
    errs = harness.errors(p, ms)
    assert set(errs) == set(ms) - {harness.FLOOR}
    assert errs[harness.OURS] < 1e-5 and errs[harness.OURS_PLAN] < 1e-5 and errs[harness.OURS_OUT] < 1e-5
    for name, e in errs.items():
        if name != harness.KORNIA:
            assert e < 2e-4, (name, e)
    ref = harness.reference64(p)
    assert ref.dtype == torch.float64 and ref.shape == (2, p["M"], 4, 12, 16)
    out = ms[harness.OURS]["fwd"]()
    assert torch.equal(ms[harness.OURS_CL]["fwd"](), out) and torch.equal(ms[harness.OURS_PLAN]["fwd"](), out)
    assert torch.equal(ms[harness.OURS_OUT]["fwd"](), out)
    for name in (harness.OURS, harness.OURS_CL, harness.OURS_PLAN, harness.GS_CAT, harness.GS_EXP):
        ms[name]["fb"]()  # forward+backward runs


def _fake(times_ms: dict[str, tuple[float, float | None]]) -> dict:
    sec = lambda t: {"median_s": t / 1e3, "min_s": t / 1e3, "max_s": t / 1e3, "n": 1, "number": 1}
    return {
        "fwd": {k: sec(f) for k, (f, _) in times_ms.items()},
        "fwd_bwd": {k: sec(b) for k, (_, b) in times_ms.items() if b is not None},
    }


def test_verdicts_follow_the_ratios():
    r = _fake(
        {
            harness.OURS: (100.0, 300.0),
            harness.GS_CAT: (240.0, 1000.0),
            harness.GS_EXP: (400.0, 1500.0),
            harness.FLOOR: (60.0, None),
        }
    )
    retain = harness.verdicts("retain", "bevnet", r)
    assert [(round(v, 2), ok) for _, v, ok in retain] == [(2.4, False), (3.33, False), (1.67, True)]
    system = harness.verdicts("system", "bevnet", r)
    assert [(round(v, 2), ok) for _, v, ok in system] == [(1.67, False), (3.33, False)]
    small = harness.verdicts("system", "small", r)  # against grid_sample on the expanded input
    assert [(round(v, 2), ok) for _, v, ok in small] == [(4.0, True), (5.0, True)]
    # Where adjacent pairs of blocks measured a target's ratio, the target takes it.
    pair = lambda m: {"median": m, "q1": m, "q3": m, "ratios": [m] * 3}
    r["paired"] = {"floor": pair(2.1), "gs_exp_fwd": pair(1.4), "gs_exp_fb": pair(2.2)}
    assert harness.verdicts("retain", "bevnet", r)[2][1:] == (2.1, False)
    assert harness.verdicts("system", "bevnet", r)[0][1:] == (2.1, False)
    assert [(v, ok) for _, v, ok in harness.verdicts("system", "small", r)] == [(1.4, False), (2.2, True)]


@pytest.mark.skipif(not Path("/proc/stat").exists(), reason="needs /proc/stat")
def test_other_processes_cpu_time_marks_a_run_as_shared():
    # Another process's CPU time while a child measures shows in the share of the machine's CPU time
    # (nothing of it counts against the child's own time), and that share, not the lagging load
    # average, decides the "noisy" mark. The spinner burns a fixed amount of CPU time, not of wall
    # time: on a VM whose host steals cycles, a second of wall clock may hold half a second of CPU.
    # Its CPU time, as the kernel accounts it to this process's children, is the independent check.
    import subprocess

    spin = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.5: pass\n"
    before, start = os.times(), harness._cpu_seconds()
    subprocess.run([sys.executable, "-c", spin], check=True)
    end, after = harness._cpu_seconds(), os.times()
    child = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    share = harness._others_share(start, end)
    assert child >= 0.45 and share is not None  # 0.5 s spun, less rusage's rounding
    seen = share * (end[0] - start[0]) * (os.cpu_count() or 1)  # other processes' CPU seconds
    tick = 2.0 * (os.cpu_count() or 1) / os.sysconf("SC_CLK_TCK")  # /proc/stat's resolution, both ends
    # Other processes only add to it; the kernel's per-task and per-core clocks may differ a little.
    assert seen >= 0.8 * child - tick
    mi = {"cores": 2, "threads": 2}
    lagging = {"load_before": (1.9, 0, 0), "load_after": (1.9, 0, 0)}
    assert not harness._shared({**lagging, "others_cpu_share": 0.01}, mi)
    assert harness._shared({**lagging, "others_cpu_share": 0.3}, mi)
    assert harness._shared(lagging, mi)  # without the share: the load average


def test_readme_keeps_one_section_per_machine_kind(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(
        f"# Benchmarks\n\nintro\n\n{harness.MARK_BEGIN}\n<!-- bench_warp:retain:begin -->\nold layout\n"
        f"<!-- bench_warp:retain:end -->\n{harness.MARK_END}\n\n### Notes\nkept\n"
    )
    harness.write_readme(readme, "xeon-avx512", "XEON 1")
    harness.write_readme(readme, "xeon-avx2", "XEON AVX2")
    harness.write_readme(readme, "xeon-avx512", "XEON 2")
    s = readme.read_text()
    assert "old layout" not in s and "XEON 1" not in s and "XEON 2" in s and "XEON AVX2" in s
    assert s.startswith("# Benchmarks\n\nintro\n\n") and s.endswith("### Notes\nkept\n")
    assert s.count(harness.MARK_BEGIN) == 1 and s.count("<!-- bench_warp:kind:xeon-avx512:begin -->") == 1


def test_machine_kind_names_cpu_and_isa():
    mi = harness.machine_info("avx2")
    assert mi["isa"] == "avx2" and mi["isa_env"] == harness.AVX2_ENV
    assert harness.kind_slug(mi).endswith("-avx2") and " " not in harness.kind_slug(mi)


def test_peak_memory_and_the_profilers_stderr(capfd):
    # The profiler's own start/stop lines are dropped; anything else written meanwhile comes through.
    def fn():
        os.write(2, b"USDT:2026 profiler_start\nkept line\n")
        return torch.ones(1 << 20)  # 4 MiB, held until fn's result is dropped

    peak = harness.forward_peak_bytes(fn)
    err = capfd.readouterr().err
    assert peak >= 4 * 2**20
    assert "kept line" in err and "USDT" not in err and "STAGE" not in err


@pytest.fixture
def tiny_bench(monkeypatch):
    """``sdca bench warp`` on a tiny problem, each method called once instead of timed."""
    monkeypatch.setattr(core, "WORKLOADS", {"bevnet": (1, 4, 6, 8), "small": (1, 4, 6, 8)})

    def once(fns, rounds, per_block, progress):
        for fn in fns.values():
            fn()
        return {k: dict(median_s=1e-3, min_s=1e-3, max_s=1e-3, n=1, number=1) for k in fns}

    monkeypatch.setattr(core, "time_blocks", once)


def test_sdca_bench_warp_writes_only_where_told(tiny_bench, tmp_path, monkeypatch, capsys):
    # Without --quick and without --out it prints the table and writes nothing, in whatever folder.
    monkeypatch.chdir(tmp_path)
    assert main(["bench", "warp"]) == 0
    assert "| sdca bev_warp |" in capsys.readouterr().out
    assert list(tmp_path.iterdir()) == []
    out = tmp_path / "sub" / "warp.json"
    assert main(["bench", "warp", "--workloads", "small", "--out", str(out)]) == 0
    assert [p.relative_to(tmp_path) for p in tmp_path.rglob("*")] == [Path("sub"), Path("sub/warp.json")]
    saved = json.loads(out.read_text())
    assert set(saved) == {"small"} and core.OURS in saved["small"]["fwd"]


def test_sdca_bench_warp_user_errors(tiny_bench, tmp_path, capsys):
    assert main(["bench", "warp", "--out", str(tmp_path)]) == 2
    assert "--out" in capsys.readouterr().err
    assert main(["bench", "warp", "--threads", "0"]) == 2
    assert "--threads" in capsys.readouterr().err


def test_help_and_tables_do_not_name_issues(tiny_bench, capsys):
    with pytest.raises(SystemExit):
        main(["bench", "warp", "--help"])
    assert "issue" not in capsys.readouterr().out.lower()
    assert "issue" not in core.table({"small": {"shape": (1, 4, 6, 8), **_fake({core.OURS: (1.0, 2.0)})}})
