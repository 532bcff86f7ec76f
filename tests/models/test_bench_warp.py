"""Tests of the warp benchmark's machinery (sdca_models.benchmarks_warp): what it times and reports."""

from __future__ import annotations

import argparse
import json
import os

import pytest
import torch

from sdca_models import benchmarks_warp as bw


def test_timing_runs_at_torchs_thread_count():
    # torch.utils.benchmark.Timer defaults to ONE thread; the issue asks for torch's default threads.
    seen = []
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        bw.time_blocks({"probe": lambda: seen.append(torch.get_num_threads())}, 1, 1, lambda _: None)
    finally:
        torch.set_num_threads(threads)
    assert seen and set(seen) == {2}


def test_every_method_computes_the_same_warp():
    # Independent implementations (grid_sample in both layouts, Kornia, a naive gather) agree with
    # bev_warp on a small problem; Kornia differs only behind the camera, where it has no depth test.
    p = bw.make_problem(B=2, C=4, H=12, W=16)
    diffs = bw.check_agreement(p)
    assert set(diffs) == {bw.OURS_CL, bw.OURS_PLAN, bw.GS_CAT, bw.GS_CL, bw.GS_EXP, bw.KORNIA, bw.NAIVE}
    for name, d in diffs.items():
        if name != bw.KORNIA:
            assert d < 2e-4, (name, d)
    ms = bw.methods(p)
    out = ms[bw.OURS]["fwd"]()
    assert out.shape == (2, p["M"], 4, 12, 16)
    assert torch.equal(ms[bw.OURS_CL]["fwd"](), out) and torch.equal(ms[bw.OURS_PLAN]["fwd"](), out)
    for name in (bw.OURS, bw.OURS_CL, bw.OURS_PLAN, bw.GS_CAT):
        ms[name]["fb"]()  # forward+backward runs


def _fake(times_ms: dict[str, tuple[float, float | None]]) -> dict:
    sec = lambda t: {"median_s": t / 1e3, "min_s": t / 1e3, "max_s": t / 1e3, "n": 1, "number": 1}
    return {
        "fwd": {k: sec(f) for k, (f, _) in times_ms.items()},
        "fwd_bwd": {k: sec(b) for k, (_, b) in times_ms.items() if b is not None},
    }


def test_targets_verdicts_follow_the_ratios():
    r = _fake(
        {
            bw.OURS: (100.0, 300.0),
            bw.GS_CAT: (240.0, 1000.0),
            bw.GS_EXP: (400.0, 1200.0),
            bw.FLOOR: (60.0, None),
            bw.OURS_CL: (80.0, 280.0),
            bw.GS_CL: (200.0, 1100.0),
        }
    )
    text = bw.targets(r)
    assert "2.40× (**not met**)" in text  # 240 / 100 against 2.5
    assert "3.33× (met)" in text  # 1000 / 300 against 3
    assert "1.67× (met)" in text  # 100 / 60 within 2
    assert "4.00×" in text  # the floor's bound: 240 / 60
    assert "forward 2.50×" in text and "forward+backward 3.57×" in text  # 200 / 80, 1000 / 280


def test_readme_parts_per_memory_policy(tmp_path):
    # Each policy's run replaces only its own part; text outside the section is kept; an old
    # single-run section is replaced by the two-part layout.
    readme = tmp_path / "README.md"
    readme.write_text(
        f"# Benchmarks\n\nintro\n\n{bw.MARK_BEGIN}\nold single run\n{bw.MARK_END}\n\n### Notes\nkept\n"
    )
    bw.write_readme(readme, "RETAIN TABLE 1", "cmd-r", "retain")
    s = readme.read_text()
    assert "old single run" not in s and "RETAIN TABLE 1" in s and "Command: `cmd-r`" in s
    assert "Not run yet: `SDCA_MALLOC=system python benchmarks/bench_warp.py`." in s
    assert s.startswith("# Benchmarks\n\nintro\n\n") and s.endswith("### Notes\nkept\n")
    bw.write_readme(readme, "SYSTEM TABLE", "cmd-s", "system")
    bw.write_readme(readme, "RETAIN TABLE 2", "cmd-r2", "retain")
    s = readme.read_text()
    assert "RETAIN TABLE 1" not in s and "RETAIN TABLE 2" in s and "SYSTEM TABLE" in s
    assert s.index("RETAIN TABLE 2") < s.index("SYSTEM TABLE") < s.index("### Notes")
    assert s.count(bw.MARK_BEGIN) == 1 and s.count("<!-- bench_warp:system:begin -->") == 1
    with pytest.raises(ValueError, match="policy must be one of"):
        bw.write_readme(readme, "x", "c", "hugepages")


def test_results_are_named_for_the_run_policy(tmp_path, monkeypatch):
    # A run under glibc's default must not overwrite the retained-heap run's JSON and plot.
    fake = {"machine": {}, "workloads": {}}
    monkeypatch.setattr(bw, "run", lambda **kw: fake)
    monkeypatch.setattr(bw, "table", lambda r: "TABLE")
    monkeypatch.setattr(bw, "plot", lambda r, path: path.write_bytes(b"png"))
    args = argparse.Namespace(threads=None, quick=False, workloads=None, write=False, no_write=False)
    args.out_dir = tmp_path
    for retaining, stem in ((False, "bench_warp_system"), (True, "bench_warp")):
        monkeypatch.setattr(bw.allocator, "retaining", lambda r=retaining: r)
        assert bw.main_from_args(args, "cmd") == 0
        assert json.loads((tmp_path / "results" / f"{stem}.json").read_text()) == fake
        assert (tmp_path / "results" / f"{stem}.png").exists()
    s = (tmp_path / "README.md").read_text()
    assert s.count("TABLE") == 2 and "Not run yet" not in s


def test_peak_memory_and_the_profilers_stderr(capfd):
    # The profiler's own start/stop lines are dropped; anything else written meanwhile comes through.
    def fn():
        os.write(2, b"USDT:2026 profiler_start\nkept line\n")
        return torch.ones(1 << 20)  # 4 MiB, held until fn's result is dropped

    peak = bw.forward_peak_bytes(fn)
    err = capfd.readouterr().err
    assert peak >= 4 * 2**20
    assert "kept line" in err and "USDT" not in err and "STAGE" not in err
