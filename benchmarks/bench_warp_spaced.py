"""The BEV-Net warp forward with glibc's default allocator, back to back and with pauses between calls.

Why: with glibc's default ``malloc`` the 432 MiB output of the BEV-Net workload is a fresh mapping
whose pages fault in on first touch. ``bench_warp.py`` times calls back to back, where the kernel hands
the pages just freed straight back. In a training step or a video loop the warp runs once every second
or so, and on a virtual machine with free page reporting (virtio-balloon: free blocks of
``2^page_reporting_order`` pages are handed back to the host) the freed blocks are gone by the next
call, so even huge pages fault in from the host again. This script measures that for: ``bev_warp`` as
it is (it keeps a fresh output and writes into it again once the caller has dropped it,
``sdca_geom._sampling._kept_output``); ``bev_warp`` with each result held until the next call (so every
call gets a fresh output, advised onto huge pages); the ``embedding_bag`` gather into 4 KiB pages (the
path without the huge-page advice); ``out=`` into a tensor the caller keeps; and the floor (a fresh
tensor of the output's size allocated and filled).

Usage::

    python benchmarks/bench_warp_spaced.py                 # pauses of 0 and 3 s, 8 calls each
    python benchmarks/bench_warp_spaced.py --pauses 0 1 3 --calls 6

Prints a markdown table (medians, min-max, ms) with the machine and the page-reporting settings.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("SDCA_MALLOC", "system")  # glibc's default: what a library user has

try:
    from sdca_models.app import allocator
except ImportError:  # a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from sdca_models.app import allocator

REPORTING = Path("/sys/module/page_reporting/parameters")


def _reporting() -> dict[str, str]:
    """The kernel's free page reporting parameters (empty where the kernel has none)."""
    if not REPORTING.is_dir():
        return {}
    out = {}
    for name in ("page_reporting_order", "min_free_ms", "reported_kib"):
        try:
            out[name] = (REPORTING / name).read_text().strip()
        except OSError:
            pass
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pauses", type=float, nargs="+", default=[0.0, 3.0], help="seconds between calls")
    ap.add_argument("--calls", type=int, default=8, help="timed calls per method and pause")
    args = ap.parse_args(argv)
    if any(p < 0 for p in args.pauses) or args.calls < 1:
        print("bench_warp_spaced.py: --pauses must be >= 0 and --calls >= 1", file=sys.stderr)
        return 2
    allocator.configure_or_exit("bench_warp_spaced.py")
    import torch

    from sdca_geom import _sampling
    from sdca_models.app.commands import bench as core

    p = core.make_problem(*core.WORKLOADS["bevnet"])
    ms = core.methods(p)

    def without_huge_pages():
        saved, _sampling._MKL = _sampling._MKL, False
        try:
            return ms[core.OURS]["fwd"]()
        finally:
            _sampling._MKL = saved

    held: list = []

    def holding():  # the caller keeps each result until the next call: no kept output is free
        y = ms[core.OURS]["fwd"]()
        held[:] = [y]
        return y

    methods = {
        "bev_warp (default: the kept output, dropped by the caller, reused)": ms[core.OURS]["fwd"],
        "bev_warp, the previous result still held (a fresh output on huge pages)": holding,
        "bev_warp, embedding_bag gather (4 KiB pages)": without_huge_pages,
        "bev_warp, out= (a kept output)": ms[core.OURS_OUT]["fwd"],
        "memory floor (alloc + fill, 4 KiB pages)": ms[core.FLOOR]["fwd"],
    }
    rep0 = _reporting()
    rows = {}
    for pause in args.pauses:
        for name, fn in methods.items():
            fn()  # warm-up
            times = []
            for _ in range(args.calls):
                time.sleep(pause)
                t0 = time.perf_counter()
                y = fn()
                times.append(time.perf_counter() - t0)
                del y
            rows[(pause, name)] = times
            print(f"pause {pause:g} s: {name}: {statistics.median(times) * 1e3:.1f} ms", file=sys.stderr)
    rep1 = _reporting()
    cpu = next(
        (ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
        platform.processor(),
    )
    print(
        f"Machine: {cpu}, ISA {torch.backends.cpu.get_cpu_capability()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads; allocator: {allocator.describe()}."
    )
    if rep0:
        reported = int(rep1.get("reported_kib", 0)) - int(rep0.get("reported_kib", 0))
        print(
            f"Free page reporting: order {rep0.get('page_reporting_order')} (blocks of "
            f"{4 << int(rep0.get('page_reporting_order', 0))} KiB), min_free_ms "
            f"{rep0.get('min_free_ms')}; {reported / 1024:.0f} MiB reported to the host during the run."
        )
    else:
        print("Free page reporting: not in this kernel.")
    print()
    head = " | ".join(f"pause {p:g} s" for p in args.pauses)
    print(f"| BEV-Net forward, {args.calls} calls (median, min-max ms) | {head} |")
    print("|---|" + "---:|" * len(args.pauses))
    for name in methods:
        cells = []
        for pause in args.pauses:
            t = [x * 1e3 for x in rows[(pause, name)]]
            cells.append(f"{statistics.median(t):.0f} ({min(t):.0f}-{max(t):.0f})")
        print(f"| {name} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
