"""The warp benchmark's harness (used by ``bench_warp.py``): methods, measurement, verdicts, README writer.

Workloads, float32, torch's default threads: ``bevnet`` (B = 8, C = 512, a 48×64 stride-8 map, the 9-plane
group of the 8 head planes and the ground, BEV 48×64) and ``small`` (B = 1, C = 64). The problem and the
basic methods come from the package's ``sdca bench warp`` (:mod:`sdca_models.app.commands.bench`); added
here: channels-last input, Kornia's ``warp_perspective`` per plane, a naive gather, the forward's peak
memory (the profiler's allocator records), each method's max abs error against a float64 ``grid_sample``
reference on the same inputs, the targets of issue 16 and the README section of the machine kind.

One run measures both memory policies: the parent starts one child process per policy
(``SDCA_MALLOC=retain`` — the ``sdca`` commands' — and ``system``, glibc's default as a library user has
it), each child times every method and returns JSON; ``--isa avx2`` runs the children with ATen, oneDNN,
FBGEMM and MKL held to AVX2 (``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2
FBGEMM_ENABLE_INSTRUCTIONS=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2``), and ``--profile`` records where a forward
spends its time with ``perf`` and says which ISA the ATen and MKL kernels ran in.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F

from sdca_models.app import allocator
from sdca_models.app.commands import bench as core

WORKLOADS = core.WORKLOADS
OURS, OURS_OUT, OURS_PLAN = core.OURS, core.OURS_OUT, core.OURS_PLAN
GS_CAT, GS_EXP, FLOOR = core.GS_CAT, core.GS_EXP, core.FLOOR
OURS_CL = "sdca bev_warp, channels-last input"
GS_CL = "grid_sample, grids concatenated, channels-last input"
KORNIA = "kornia warp_perspective per plane"
NAIVE = "naive per-plane gather loop"
OURS_EB = "sdca bev_warp, embedding_bag gather (no in-place product)"
#: ``--quick`` times these only (the other baselines take seconds).
QUICK_METHODS = (OURS, OURS_EB, OURS_OUT, OURS_PLAN, GS_CAT, GS_EXP, FLOOR)
#: The environment that holds ATen, oneDNN and FBGEMM (its own dispatch) to AVX2.
AVX2_ENV = {
    "ATEN_CPU_CAPABILITY": "avx2",
    "ONEDNN_MAX_CPU_ISA": "AVX2",
    "FBGEMM_ENABLE_INSTRUCTIONS": "AVX2",
    "MKL_ENABLE_INSTRUCTIONS": "AVX2",  # MKL's sparse product (the gather) has its own dispatch too
}
POLICIES = ("retain", "system")
#: ``(rounds, samples per round)`` of the forward and of forward+backward, per workload (default
#: ``(3, 4), (2, 3)``). A small-case call takes milliseconds, and this VM's speed drifts over seconds (the
#: same code measured 8.9 and 13.5 ms minutes apart): many short rounds put every method under the same
#: drifts, where a few long ones let one method's block fall in a slow spell.
ROUNDS = {"small": ((8, 2), (8, 2))}
#: Pairs of adjacent blocks (``core.paired_ratio``) that measure the ratios the targets compare closely: the
#: forward over the memory floor, and for the small case grid_sample on the expanded input over the warp
#: (``--quick``: 3). ``name -> (part, numerator, denominator)``, per workload; ``part`` is the methods'
#: key (``"fwd"``, ``"fb"``), :data:`RESULT_PART` the results' key for it.
PAIRS = 12
PAIRED = {
    "bevnet": {"floor": ("fwd", OURS, FLOOR)},
    "small": {"gs_exp_fwd": ("fwd", GS_EXP, OURS), "gs_exp_fb": ("fb", GS_EXP, OURS)},
}
RESULT_PART = {"fwd": "fwd", "fb": "fwd_bwd"}
MARK_BEGIN, MARK_END = "<!-- bench_warp:begin -->", "<!-- bench_warp:end -->"


# --------------------------------------------------------------------------------------------------
# Methods.
# --------------------------------------------------------------------------------------------------


def _kornia(p: dict, x: torch.Tensor, Minv: torch.Tensor) -> torch.Tensor:
    from kornia.geometry.transform import warp_perspective

    dsize = (p["H"], p["W"])
    return torch.stack([warp_perspective(x, Minv[:, m], dsize, align_corners=True) for m in range(p["M"])], 1)


def _naive(p: dict, x: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
    B, H, W = p["B"], p["H"], p["W"]
    xp = F.pad(x, (1, 1, 1, 1))  # a zero border: out-of-image corners read 0
    b = torch.arange(B).view(B, 1, 1)
    outs = []
    for m in range(p["M"]):
        u = pix[:, m, ..., 0].clamp(-1, W) + 1
        v = pix[:, m, ..., 1].clamp(-1, H) + 1
        u0, v0 = u.floor().clamp(0, W), v.floor().clamp(0, H)
        au, av = (u - u0).unsqueeze(-1), (v - v0).unsqueeze(-1)
        u0, v0 = u0.long(), v0.long()
        val = lambda vv, uu: xp[b, :, vv, uu]  # (B, H_B, W_B, C)
        o = (1 - av) * ((1 - au) * val(v0, u0) + au * val(v0, u0 + 1)) + av * (
            (1 - au) * val(v0 + 1, u0) + au * val(v0 + 1, u0 + 1)
        )
        outs.append(o.permute(0, 3, 1, 2))
    return torch.stack(outs, 1)


def _without_mkl(fn: Callable) -> Callable:
    """``fn`` run with the gather of earlier sessions: ``embedding_bag`` into its own (4 KiB-page) output
    instead of MKL's sparse product written in place into a huge-page one (``sdca_geom._sampling``)."""
    from sdca_geom import _sampling

    def run(*args):
        saved, _sampling._MKL = _sampling._MKL, False
        try:
            return fn(*args)
        finally:
            _sampling._MKL = saved

    return run


def methods(p: dict) -> dict[str, dict[str, Callable[[], object]]]:
    """``name -> {"fwd": fn[, "fb": fn]}``: the package's methods and the baselines added here.

    Every forward returns ``(B, M, C, H_B, W_B)`` (views where the method's layout differs).
    """
    cam, x0 = p["cam"], p["feats"]
    h, th = cam.height, cam.pitch
    Minv = torch.linalg.inv(p["Hm"].double()).float()
    xcl = x0.contiguous(memory_format=torch.channels_last)  # a channels-last backbone's features
    base = core.methods(p)
    out = {k: base[k] for k in (OURS, OURS_OUT, OURS_PLAN, GS_CAT)}
    out[OURS_EB] = core.closures(_without_mkl(lambda *a: core.ours(p, *a)), x0, h, th)
    out[OURS_CL] = core.closures(lambda *a: core.ours(p, *a), xcl, h, th)
    out[GS_CL] = core.closures(lambda *a: core.gs_cat(p, *a), xcl, p["grid"])
    out[GS_EXP] = base[GS_EXP]
    out[KORNIA] = core.closures(lambda *a: _kornia(p, *a), x0, Minv)
    out[NAIVE] = core.closures(lambda *a: _naive(p, *a), x0, p["pix"])
    out[FLOOR] = base[FLOOR]
    return out


def reference64(p: dict) -> torch.Tensor:
    """The float64 reference: ``grid_sample`` of the float64 features on the float64 grid."""
    return core.gs_cat(p, p["feats"].double(), p["grid64"])


def errors(p: dict, ms: dict) -> dict[str, float]:
    """Each method's max abs error against :func:`reference64` (Kornia has no depth test)."""
    ref = reference64(p)
    res = {}
    for name, fns in ms.items():
        if name == FLOOR:
            continue
        res[name] = float((fns["fwd"]().double() - ref).abs().max())
    return res


# --------------------------------------------------------------------------------------------------
# Memory.
# --------------------------------------------------------------------------------------------------

#: Lines libkineto writes to stderr on every profiler start and stop, whatever KINETO_LOG_LEVEL says.
_PROFILER_NOISE = ("USDT:", "STAGE:")


@contextlib.contextmanager
def _quiet_profiler_log():
    """Capture file descriptor 2 while profiling and pass on every line but libkineto's chatter."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real stderr: nothing to filter
        yield
        return
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            sink.seek(0)
            kept = [
                ln
                for ln in sink.read().decode(errors="replace").splitlines(True)
                if not ln.startswith(_PROFILER_NOISE)
            ]
            if kept:
                sys.stderr.write("".join(kept))


def forward_peak_bytes(fn: Callable[[], object]) -> int:
    """Peak extra bytes held by the CPU allocator while ``fn`` runs (profiler memory records)."""
    from torch.profiler import ProfilerActivity, profile

    with _quiet_profiler_log(), profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        out = fn()
        del out
    fd, path = tempfile.mkstemp(suffix=".json")
    os.close(fd)
    try:
        prof.export_chrome_trace(path)
        with open(path) as fh:
            events = json.load(fh)["traceEvents"]
    finally:
        os.remove(path)
    mem = [e["args"] for e in events if e.get("name") == "[memory]" and e["args"].get("Device Type", 0) == 0]
    if not mem:
        return 0
    start = mem[0]["Total Allocated"] - mem[0]["Bytes"]
    return int(max(m["Total Allocated"] for m in mem) - start)


# --------------------------------------------------------------------------------------------------
# One policy's measurements (a child process).
# --------------------------------------------------------------------------------------------------


def allocator_info() -> str:
    """How large CPU allocations get their pages (the policy, and the knobs that change it)."""
    knobs = [f"{k}={os.environ[k]}" for k in ("THP_MEM_ALLOC_ENABLE", "LD_PRELOAD") if os.environ.get(k)]
    return ", ".join([allocator.describe(), *knobs])


def _cpu_seconds() -> tuple[float, float, float] | None:
    """``(wall, busy, own)`` seconds: the clock, the whole machine's busy CPU time (``/proc/stat``, all
    cores, steal left out) and this process's own CPU time; ``None`` without ``/proc/stat``."""
    try:
        with open("/proc/stat") as fh:
            user, nice, system, _idle, _iowait, irq, softirq = map(int, fh.readline().split()[1:8])
    except (OSError, ValueError):
        return None
    own = os.times()
    busy = (user + nice + system + irq + softirq) / os.sysconf("SC_CLK_TCK")
    return time.monotonic(), busy, own.user + own.system


def _others_share(start: tuple | None, end: tuple | None) -> float | None:
    """The share of the machine's CPU time that other processes used between two :func:`_cpu_seconds`."""
    if start is None or end is None or end[0] <= start[0]:
        return None
    wall = end[0] - start[0]
    others = (end[1] - start[1]) - (end[2] - start[2])
    return max(0.0, others) / (wall * (os.cpu_count() or 1))


def measure(quick: bool, workloads: list[str], progress: Callable[[str], None] = lambda _: None) -> dict:
    """Time, peak memory and errors of every method, in this process (its allocator policy)."""
    res: dict = {"allocator": allocator_info(), "load_before": os.getloadavg(), "workloads": {}}
    start = _cpu_seconds()
    for wl in workloads:
        p = core.make_problem(*WORKLOADS[wl])
        ms = methods(p)
        if quick:
            ms = {k: v for k, v in ms.items() if k in QUICK_METHODS}
        (rf, bf), (rb, bb) = ((1, 3), (1, 2)) if quick else ROUNDS.get(wl, ((3, 4), (2, 3)))
        fwd = core.time_blocks({k: v["fwd"] for k, v in ms.items()}, rf, bf, progress)
        fb = core.time_blocks({k: v["fb"] for k, v in ms.items() if "fb" in v}, rb, bb, progress)
        paired = {}
        for name, (part, a, b) in PAIRED.get(wl, {}).items():
            progress(f"{a} over {b} ({part}), in adjacent pairs of blocks")
            paired[name] = core.paired_ratio(ms[a][part], ms[b][part], 3 if quick else PAIRS)
        peaks = {k: forward_peak_bytes(v["fwd"]) for k, v in ms.items()}
        res["workloads"][wl] = {
            "shape": dict(zip("BCHW", WORKLOADS[wl], strict=True), M=p["M"]),
            "output_bytes": p["B"] * p["M"] * p["C"] * p["H"] * p["W"] * 4,
            "fwd": fwd,
            "fwd_bwd": fb,
            "paired": paired,
            "fwd_peak_bytes": peaks,
            "max_abs_error_vs_float64": errors(p, ms),
        }
    res["load_after"] = os.getloadavg()
    res["others_cpu_share"] = _others_share(start, _cpu_seconds())
    return res


#: What ``--profile`` records: the BEV-Net workload's forward, and the small case's forward+backward with
#: the pose's gradient (its backward's kernels: the sorted gather, MKL's sampled product, the taps).
PROFILES = {
    "bevnet forward": (
        "p = core.make_problem(*core.WORKLOADS['bevnet'])\n"
        "run = lambda: core.ours(p, p['feats'], p['cam'].height, p['cam'].pitch)\n"
        "torch.set_grad_enabled(False)\n"
    ),
    "small forward+backward": (
        "p = core.make_problem(*core.WORKLOADS['small'])\nrun = core.methods(p)[core.OURS]['fb']\n"
    ),
}


def profile_forward(seconds: float = 20.0, what: str = "bevnet forward") -> dict:
    """``perf record`` of repeated calls (in a child, :data:`PROFILES`): the hottest symbols and the ISA
    of ATen's and MKL's kernels.

    ATen compiles its CPU kernels once per capability, in namespaces ``at::native::AVX512``,
    ``AVX2`` and ``DEFAULT``: the samples in each tell which variant ran. FBGEMM's embedding kernels
    (``embedding_bag``) are generated at run time ("[JIT]" samples, no symbol); their ISA is FBGEMM's
    own choice, which ``FBGEMM_ENABLE_INSTRUCTIONS`` caps.
    """
    perf = shutil.which("perf")
    if perf is None:
        return {"error": "perf is not installed"}
    code = (
        "import time, torch, sdca_geom as g\n"
        "from sdca_models.app.commands import bench as core\n"
        f"{PROFILES[what]}"
        "t = time.time()\n"
        f"while time.time() - t < {seconds}: run()\n"
    )
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "perf.data")
        rec = subprocess.run(
            [perf, "record", "-F", "499", "-o", data, sys.executable, "-c", code],
            capture_output=True,
            text=True,
        )
        if rec.returncode != 0:
            return {"error": f"perf record failed: {rec.stderr.strip()[-300:]}"}
        rep = subprocess.run(
            [perf, "report", "-i", data, "--no-children", "--sort", "dso,sym", "--stdio"],
            capture_output=True,
            text=True,
        )
    rows = []
    for line in rep.stdout.splitlines():
        m = re.match(r"\s+([\d.]+)%\s+(\S+(?: tid \d+)?)\s+\[.\]\s+(.*)", line)
        if m:
            rows.append((float(m.group(1)), m.group(2), m.group(3)))
    # Shares of the samples in torch's own code (the interpreter's start-up and the OpenMP waits left out).
    rows = [r for r in rows if r[1].startswith(("libtorch_cpu", "[JIT]"))]
    total = sum(r[0] for r in rows) or 1.0
    isa = {"AVX512": 0.0, "AVX2": 0.0, "DEFAULT": 0.0}
    for pct, _, sym in rows:
        for k in isa:
            if f"at::native::{k}::" in sym or f"at::vec::{k}::" in sym:
                isa[k] += 100 * pct / total
                break
    jit = sum(100 * pct / total for pct, dso, _ in rows if dso.startswith("[JIT]"))
    # MKL (linked into libtorch_cpu) names its kernels by ISA: mkl_spblas_avx512_..., mkl_spblas_avx2_...
    mkl = {"avx512": 0.0, "avx2": 0.0, "other": 0.0}
    for pct, _, sym in rows:
        if sym.startswith("mkl_"):
            key = "avx512" if "avx512" in sym else "avx2" if "avx2" in sym else "other"
            mkl[key] += 100 * pct / total
    top = [f"{100 * pct / total:.1f}% {dso}: {sym[:140]}" for pct, dso, sym in rows[:12]]
    return {"aten_isa_percent": isa, "mkl_isa_percent": mkl, "jit_percent": jit, "top": top}


# --------------------------------------------------------------------------------------------------
# The parent: one child per policy, verdicts, README.
# --------------------------------------------------------------------------------------------------


def machine_info(isa: str | None) -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as fh:
            thp = fh.read().split("[", 1)[1].split("]", 1)[0]
    except (OSError, IndexError):
        thp = "unknown"
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "native_isa": torch.backends.cpu.get_cpu_capability(),
        "isa": isa or torch.backends.cpu.get_cpu_capability(),
        "isa_env": AVX2_ENV if isa == "avx2" else {},
        "python": platform.python_version(),
        "thp": thp,
    }


def kind_slug(mi: dict) -> str:
    """The machine kind a README section is kept for: the CPU model and the ISA the run used."""
    text = f"{mi['cpu']}-{mi['isa']}".lower()
    return re.sub(r"[^a-z0-9]+", "-", text).strip("-")


def run_children(args, env_extra: dict[str, str]) -> dict:
    """One child process per memory policy; their JSON results by policy."""
    results = {}
    script = Path(__file__).with_name("bench_warp.py")
    for policy in args.policies:
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "r.json"
            cmd = [sys.executable, str(script), "--child", str(out), "--workloads", *args.workloads]
            cmd += ["--quick"] if args.quick else []
            cmd += ["--threads", str(args.threads)] if args.threads else []
            env = {**os.environ, **env_extra, allocator.ENV: policy}
            print(f"bench_warp: measuring under SDCA_MALLOC={policy} ...", file=sys.stderr, flush=True)
            subprocess.run(cmd, env=env, check=True)
            results[policy] = json.loads(out.read_text())
    return results


def _ratio(r: dict, part: str, a: str, b: str) -> float:
    return r[part][a]["median_s"] / r[part][b]["median_s"]


def _medians_ratio(r: dict, wl: str, name: str) -> float:
    """The ratio :data:`PAIRED` names for workload ``wl``, from the two methods' medians in the tables."""
    part, a, b = PAIRED[wl][name]
    return _ratio(r, RESULT_PART[part], a, b)


def _close_ratio(r: dict, wl: str, name: str) -> float:
    """The ratio :data:`PAIRED` names for workload ``wl``: from its adjacent pairs of blocks where
    measured (``r["paired"][name]``), else from the two medians."""
    paired = r.get("paired", {}).get(name)
    return paired["median"] if paired else _medians_ratio(r, wl, name)


def verdicts(policy: str, wl: str, r: dict) -> list[tuple[str, float, bool]]:
    """Issue 16's targets for this policy and workload: ``(what, value, met)``."""
    gs = [k for k in (GS_CAT, GS_EXP, GS_CL) if k in r["fwd"]]
    best_f = min(r["fwd"][k]["median_s"] for k in gs) / r["fwd"][OURS]["median_s"]
    best_b = min(r["fwd_bwd"][k]["median_s"] for k in gs) / r["fwd_bwd"][OURS]["median_s"]
    if wl == "small":
        f = _close_ratio(r, wl, "gs_exp_fwd")
        b = _close_ratio(r, wl, "gs_exp_fb")
        return [
            ("forward ≥ 1.5× grid_sample on the expanded input (predicted pose)", f, f >= 1.5),
            ("forward+backward ≥ 2× it", b, b >= 2),
        ]
    floor = _close_ratio(r, wl, "floor")
    if policy == "retain":
        return [
            ("forward ≥ 2.5× the best grid_sample path", best_f, best_f >= 2.5),
            ("forward+backward ≥ 4×", best_b, best_b >= 4),
            ("forward within 2× of the memory floor", floor, floor <= 2),
        ]
    return [
        ("forward within 1.25× of the memory floor", floor, floor <= 1.25),
        ("forward+backward ≥ 4× the best grid_sample path", best_b, best_b >= 4),
    ]


#: Other processes using more than this share of the machine's CPU time during a child's measurement
#: mark its tables as noisy.
OTHERS_MAX_SHARE = 0.05


def _shared(res: dict, mi: dict) -> bool:
    share = res.get("others_cpu_share")
    if share is not None:  # measured: CPU time of other processes while this child measured
        return share > OTHERS_MAX_SHARE
    # Else the 1-minute load average, which lags: the run itself adds about `threads` to it, and a child
    # started right after another inherits that one's load.
    spare = 0.5 * (mi["cores"] or 1)
    return res["load_before"][0] > spare or res["load_after"][0] > (mi["threads"] or 1) + spare


def section(mi: dict, results: dict, command: str, prof: dict | None, quick: bool) -> str:
    """The README section of this machine kind: the machine line, a table per policy and workload."""
    env = " ".join(f"{k}={v}" for k, v in mi["isa_env"].items())
    lines = [
        f"### {mi['cpu']}, {mi['isa'].upper()}" + (" (held to AVX2 on an AVX-512 CPU)" if env else ""),
        "",
        f"Command: `{command}`",
        "",
        f"Machine: {mi['cpu']}, {mi['cores']} cores, ISA {mi['isa']} (PyTorch CPU capability; native "
        f"{mi['native_isa']}{'; ' + env if env else ''}), torch {mi['torch']}, {mi['threads']} threads, "
        f"THP mode {mi['thp']}{' (--quick)' if quick else ''}.",
        "",
    ]
    for policy, res in results.items():
        title = "the `sdca` commands' policy" if policy == "retain" else "glibc's default, as a library user"
        load = f"load average {res['load_before'][0]:.1f} before, {res['load_after'][0]:.1f} after"
        if res.get("others_cpu_share") is not None:
            load += f"; other processes used {100 * res['others_cpu_share']:.1f} % of the CPU time meanwhile"
        lines += [f"#### `SDCA_MALLOC={policy}`: {title}", "", f"Allocator: {res['allocator']}; {load}.", ""]
        if _shared(res, mi):
            lines += ["*Measured while other jobs ran: times and ratios are noisy.*", ""]
        for wl, r in res["workloads"].items():
            s = r["shape"]
            lines += [
                f"**{wl}**: B = {s['B']}, C = {s['C']}, {s['H']}×{s['W']} map → {s['M']} planes, float32; "
                f"output {r['output_bytes'] / 2**20:.0f} MiB.",
                "",
                "| method | forward ms | fwd ratio | fwd+bwd ms | fwd+bwd ratio | forward peak MiB "
                "| max abs error vs float64 |",
                "|---|---:|---:|---:|---:|---:|---:|",
            ]
            of, ob = r["fwd"][OURS]["median_s"], r["fwd_bwd"][OURS]["median_s"]
            for name, t in r["fwd"].items():
                b = r["fwd_bwd"].get(name)
                bcols = f"{b['median_s'] * 1e3:.1f} | {b['median_s'] / ob:.2f}×" if b else "— | —"
                err = r["max_abs_error_vs_float64"].get(name)
                etxt = "—" if err is None else f"{err:.1e}"
                lines.append(
                    f"| {name} | {t['median_s'] * 1e3:.1f} | {t['median_s'] / of:.2f}× | {bcols} | "
                    f"{r['fwd_peak_bytes'][name] / 2**20:.0f} | {etxt} |"
                )
            lines.append("")
            if wl in ("bevnet", "small"):
                said = [
                    f"{w} — {v:.2f}× ({'met' if ok else '**not met**'})"
                    for w, v, ok in verdicts(policy, wl, r)
                ]
                lines.append("Targets: " + "; ".join(said) + ".")
                lines.append("")
            close = []
            for name, pr in r.get("paired", {}).items():
                part, num, den = PAIRED[wl][name]
                what = "forward" if part == "fwd" else "forward+backward"
                close.append(
                    f"{what}, {num} over {den}: {pr['median']:.2f}× (quartiles {pr['q1']:.2f}–"
                    f"{pr['q3']:.2f}×, {len(pr['ratios'])} pairs; the table's medians give "
                    f"{_medians_ratio(r, wl, name):.2f}×)"
                )
            if close:
                lines += [
                    "Ratios the targets take from adjacent pairs of blocks (the table's medians are "
                    "measured minutes apart, through this VM's drift in speed): " + "; ".join(close) + ".",
                    "",
                ]
    lines.append(
        "Ratios: each method's median time over `sdca bev_warp`'s (> 1: bev_warp is faster; the floor, "
        "allocating and filling a tensor of the output's size, < 1). Forward under `torch.no_grad`; "
        "fwd+bwd computes the gradients of the features and of the pose (bev_warp), grid (grid_sample, "
        "naive) or matrices (Kornia); of the features only for bev_warp_plan. `out=` writes into a tensor "
        "the caller keeps (no autograd). Forward peak: the profiler's allocator records, inputs excluded. "
        "Error: max abs difference from `grid_sample` of the float64 features on the float64 grid, on "
        "unit-variance features (Kornia's warp has no depth test, hence its error behind the camera)."
    )
    for what, one in (prof or {}).items():
        lines += [
            "",
            f"Profile of repeated calls, {what} (`perf record`, glibc default; shares of the samples in "
            "libtorch_cpu and in run-time generated code):",
        ]
        if "error" in one:
            lines.append(f"not taken: {one['error']}.")
        else:
            isa = ", ".join(f"{k} {v:.1f} %" for k, v in one["aten_isa_percent"].items())
            mkl = ", ".join(f"{k} {v:.1f} %" for k, v in one.get("mkl_isa_percent", {}).items())
            lines += [
                f"samples in ATen kernels by ISA: {isa}; in MKL kernels (sparse products, ISA capped by "
                f"`MKL_ENABLE_INSTRUCTIONS`): {mkl}; in run-time generated code (FBGEMM's "
                f"`embedding_bag` kernels, ISA capped by `FBGEMM_ENABLE_INSTRUCTIONS`): "
                f"{one['jit_percent']:.1f} %. Hottest:",
                "",
                *[f"    {t}" for t in one["top"]],
            ]
    return "\n".join(lines)


def write_readme(readme: Path, slug: str, text: str) -> None:
    """Replace (or add) this machine kind's part of the bench_warp section; keep the other kinds' parts.

    Parts are kept between ``<!-- bench_warp:kind:SLUG:begin/end -->`` markers; text outside the
    section's markers is left as it is; parts of an older layout (per policy only) are dropped.
    """
    old = readme.read_text() if readme.exists() else "# Benchmarks\n"
    head, inner, tail = old, None, ""
    if MARK_BEGIN in old and MARK_END in old.split(MARK_BEGIN, 1)[1]:
        head, rest = old.split(MARK_BEGIN, 1)
        inner, tail = rest.split(MARK_END, 1)
    parts: dict[str, str] = {}
    for block, kind in re.findall(
        r"(<!-- bench_warp:kind:([\w-]+):begin -->.*?<!-- bench_warp:kind:\2:end -->)", inner or "", re.S
    ):
        parts[kind] = block
    parts[slug] = f"<!-- bench_warp:kind:{slug}:begin -->\n{text}\n<!-- bench_warp:kind:{slug}:end -->"
    body = [
        MARK_BEGIN,
        "## BEV warp (`bench_warp.py`)",
        "",
        "One section per machine kind (CPU model and ISA), each written by one run of "
        "`python benchmarks/bench_warp.py` (add `--isa avx2` on an AVX-512 machine for its AVX2 section), "
        "which measures both memory policies in child processes. Raw results and plots: "
        "`results/bench_warp_<kind>.json` and `.png`. Design and the alternatives measured: `docs/warp.md`.",
        "",
        "\n\n".join(parts[k] for k in sorted(parts)),
        MARK_END,
    ]
    section_text = "\n".join(body)
    new = head + section_text + tail if inner is not None else old.rstrip("\n") + "\n\n" + section_text + "\n"
    _atomic_write(readme, new)


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = [(pol, wl, r) for pol, res in results.items() for wl, r in res["workloads"].items()]
    fig, axes = plt.subplots(1, len(cells), figsize=(6.5 * len(cells), 4.2), squeeze=False)
    for ax, (pol, wl, r) in zip(axes[0], cells, strict=True):
        names = list(r["fwd"])
        y = range(len(names))
        f_ms = [r["fwd"][n]["median_s"] * 1e3 for n in names]
        ax.barh([i + 0.2 for i in y], f_ms, height=0.4, label="forward")
        fb = [r["fwd_bwd"][n]["median_s"] * 1e3 if n in r["fwd_bwd"] else 0.0 for n in names]
        ax.barh([i - 0.2 for i in y], fb, height=0.4, label="forward+backward")
        ax.set_yticks(list(y), names, fontsize=7)
        ax.invert_yaxis()
        ax.set_xscale("log")
        ax.set_xlabel("median ms (log)")
        ax.set_title(f"{wl}, SDCA_MALLOC={pol}", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".png")
    os.close(fd)
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)


def main(args, command: str) -> int:
    """The parent: children per policy, the table printed, the README section and results written."""
    if args.isa == "avx2" and torch.backends.cpu.get_cpu_capability() not in ("AVX512", "AVX2"):
        print("bench_warp: --isa avx2 needs a CPU with AVX2", file=sys.stderr)
        return 2
    env_extra = AVX2_ENV if args.isa == "avx2" else {}
    mi = machine_info(args.isa)
    results = run_children(args, env_extra)
    prof = None
    if args.profile:
        with _env({**env_extra, allocator.ENV: "system"}):
            prof = {what: profile_forward(15.0, what) for what in PROFILES}
    text = section(mi, results, command, prof, args.quick)
    print(text)
    if args.no_write or (args.quick and not args.write):
        return 0
    slug = kind_slug(mi)
    out = args.out_dir
    write_readme(out / "README.md", slug, text)
    stem = f"bench_warp_{slug}"
    payload = {"machine": mi, "quick": args.quick, "policies": results, "profile": prof}
    _atomic_write(out / "results" / f"{stem}.json", json.dumps(payload, indent=1) + "\n")
    plot(results, out / "results" / f"{stem}.png")
    print(f"\nwrote {out / 'README.md'} (section {slug}), {out / 'results' / stem}.json and .png")
    return 0


@contextlib.contextmanager
def _env(extra: dict[str, str]):
    saved = {k: os.environ.get(k) for k in extra}
    os.environ.update(extra)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
