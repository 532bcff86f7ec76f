"""Helpers of ``benchmarks/run_acceptance.sh`` (issue 6 acceptance: bevnet-small vs the CC oracle).

Subcommands:

* ``settings CONFIG`` — print the acceptance settings of the config's ``[notes.acceptance]`` table as
  shell assignments (``eval "$(python benchmarks/acceptance.py settings CONFIG)"``).
* ``data CONFIG [--set K=V ...]`` — generate ``data.root`` from the config's ``[synth]`` table unless it
  already holds scene files (:func:`sdca_models.training.datasets.ensure_data`).
* ``curve-points OUT N`` — pick up to ``N`` snapshot checkpoints of ``OUT/train`` spread evenly over the
  training time (always including the last one) and print their paths.
* ``average OUT N`` — write ``OUT/train/swa.pt``, the mean weights of the last ``N`` snapshots
  (:func:`sdca_models.training.checkpoint.average_weights`), and print its path (nothing when there are none).
* ``report OUT [--readme FILE] [--label TEXT]`` — read every ``OUT/eval/*/metrics.json``, write
  ``OUT/acceptance.md`` (comparison table, verdict, metric-versus-time curve data) and
  ``OUT/curve.png``, and append the result to ``FILE`` (e.g. ``benchmarks/README.md``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
from pathlib import Path

# Display names of the evaluation folders, in table order.
NAMES = {
    "bevnet-best": "BEV-Net (`bevnet-small`, best on val)",
    "bevnet-last": "BEV-Net (`bevnet-small`, end of budget)",
    "bevnet-best-tf": "BEV-Net best, GT pose for the warp (diagnostic)",
    "bevnet-swa": "BEV-Net, mean weights of the last 5 snapshots (diagnostic)",
    "bevnet-best-ext": "BEV-Net best on val, run resumed past the budget",
    "bevnet-last-ext": "BEV-Net at the end of the resumed run",
    "ivnet-head": "IV-Net (Head): own head map + predicted pose",
    "ivnet-feet": "IV-Net (Feet): own feet map + predicted pose",
    "cc-oracle": "**CC oracle** (GT head map + GT pose, paper)",
    "cc-oracle-jacobian": "CC oracle, mass-preserving warp",
    "cc-oracle-points": "CC oracle, GT head points at 1.75 m",
    "feet-oracle": "Feet oracle (GT feet map + GT pose)",
    "gt-bev": "GT BEV map (protocol ceiling)",
}


def _config(path: str, overrides=()):
    from sdca_models.training.config import load_config

    return load_config(path, overrides)


def cmd_settings(args) -> int:
    cfg = _config(args.config)
    acc = dict(cfg.notes.get("acceptance", {}))
    values = {
        "DATA": cfg.data.root,
        "TRAIN_MINUTES": acc.get("train_minutes", 30),
        "BASELINES": " ".join(acc.get("baselines", ["cc-oracle"])),
        "CURVE_POINTS": acc.get("curve_points", 8),
        "PICTURES": acc.get("pictures", 4),
        "SPLIT": acc.get("split", "test"),
    }
    for k, v in values.items():
        print(f"{k}={json.dumps(str(v))}")
    return 0


def cmd_data(args) -> int:
    from sdca_models.training.datasets import ensure_data

    cfg = _config(args.config, args.set or [])
    made = ensure_data(cfg, progress=True)
    print(f"data: {cfg.data.root} ({'generated' if made else 'already there'})")
    return 0


def _progress(path: Path) -> dict:
    import torch

    ck = torch.load(path, map_location="cpu", weights_only=True)
    return dict(ck["progress"])


def cmd_curve_points(args) -> int:
    run = Path(args.out) / "train"
    snaps = sorted(run.glob("epoch_*.pt"))
    if not snaps:
        return 0
    times = [(_progress(p)["wall_time_s"], p) for p in snaps]
    n = max(1, int(args.n))
    if len(times) <= n:
        chosen = [p for _, p in times]
    else:
        t_end = times[-1][0]
        chosen = []
        for k in range(1, n + 1):
            target = t_end * k / n
            best = min(times, key=lambda tp: abs(tp[0] - target))[1]
            if best not in chosen:
                chosen.append(best)
    for p in chosen:
        print(p)
    return 0


def cmd_average(args) -> int:
    from sdca_models.training.checkpoint import atomic_save, average_weights

    run = Path(args.out) / "train"
    snaps = sorted(run.glob("epoch_*.pt"))[-max(1, args.n) :]
    if not snaps:
        return 0
    dest = atomic_save(average_weights(snaps), run / "swa.pt")
    print(dest)
    return 0


def _load_evals(out: Path) -> dict[str, dict]:
    evals = {}
    for m in sorted((out / "eval").glob("*/metrics.json")):
        evals[m.parent.name] = json.loads(m.read_text())
    return evals


def _machine() -> str:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    return (
        f"{os.cpu_count()} cores ({cpu}), torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"load average now {load[0]:.1f} / {load[1]:.1f} / {load[2]:.1f} (1 / 5 / 15 min)"
    )


def cmd_report(args) -> int:
    from sdca_models.evaluation.evaluate import markdown_table
    from sdca_models.training.plots import plot_metric_curve

    out = Path(args.out)
    evals = _load_evals(out)
    if "cc-oracle" not in evals:
        print(f"report: {out}/eval/cc-oracle/metrics.json is missing", file=sys.stderr)
        return 2
    rows = []
    for key in [*NAMES, *sorted(k for k in evals if k not in NAMES and not k.startswith("curve-"))]:
        if key in evals:
            rows.append({**evals[key], "name": NAMES.get(key, key)})
    oracle = evals["cc-oracle"]["metrics"]
    model_key = "bevnet-best" if "bevnet-best" in evals else "bevnet-last"
    verdict_lines = []
    for key in ("bevnet-best", "bevnet-last", "bevnet-swa", "bevnet-best-ext", "bevnet-last-ext"):
        if key not in evals:
            continue
        m = evals[key]["metrics"]
        beats_d = m["chamfer"] < oracle["chamfer"]
        beats_iou = m["risk_iou"] > oracle["risk_iou"]
        prog = evals[key].get("checkpoint_progress") or {}
        verdict_lines.append(
            f"* {NAMES[key]} (epoch {prog.get('epoch')}, {prog.get('wall_time_s', 0) / 60:.1f} min): "
            f"Chamfer D {m['chamfer']:.3f} m vs oracle {oracle['chamfer']:.3f} m — "
            f"{'**beats**' if beats_d else '**does not beat**'}; risk IoU {100 * m['risk_iou']:.2f} % vs "
            f"{100 * oracle['risk_iou']:.2f} % — {'**beats**' if beats_iou else '**does not beat**'}."
        )

    # Metric versus training time: the snapshots, closed by the end of the budget (and of a resumed run).
    def point(e: dict) -> dict:
        prog = e.get("checkpoint_progress") or {}
        return {
            "minutes": prog.get("wall_time_s", 0.0) / 60,
            "epoch": prog.get("epoch"),
            "chamfer": e["metrics"]["chamfer"],
            "risk_iou": e["metrics"]["risk_iou"],
        }

    curve = [point(e) for key, e in evals.items() if key.startswith("curve-")]
    for key in ("bevnet-last", "bevnet-last-ext"):
        if key in evals and all(p["epoch"] != point(evals[key])["epoch"] for p in curve):
            curve.append(point(evals[key]))
    curve.sort(key=lambda p: p["minutes"])
    crossing = next(
        (p for p in curve if p["chamfer"] < oracle["chamfer"] and p["risk_iou"] > oracle["risk_iou"]), None
    )
    refs = {"CC oracle": oracle}
    if "gt-bev" in evals:
        refs["GT BEV map (ceiling)"] = evals["gt-bev"]["metrics"]
    if curve:
        plot_metric_curve(curve, out / "curve.png", refs, title="bevnet-small on the synthetic test split")
    summary = (
        json.loads((out / "train" / "summary.json").read_text())
        if (out / "train" / "summary.json").is_file()
        else {}
    )
    cmd = args.command_line or "benchmarks/run_acceptance.sh"
    lines = [
        f"### {args.label} — {datetime.date.today().isoformat()}",
        "",
        f"Command: `{cmd}`. Machine: {_machine()}.",
        f"Training: {summary.get('status', '?')} after {summary.get('epoch', '?')} epochs / "
        f"{summary.get('step', '?')} steps, {summary.get('wall_time_s', 0) / 60:.1f} min wall "
        f"({summary.get('train_time_s', 0) / 60:.1f} min in optimisation steps). Test split: "
        f"{int(oracle.get('num_images', 0))} images.",
        "",
        markdown_table(rows).rstrip(),
        "",
        *verdict_lines,
    ]
    if curve:
        lines += [
            "",
            "Metric versus training time (snapshots on the test split; `curve.png`):",
            "",
            "| minutes | epoch | Chamfer D (m) | risk IoU % |",
            "|---:|---:|---:|---:|",
        ]
        lines += [
            f"| {p['minutes']:.1f} | {p['epoch']} | {p['chamfer']:.3f} | {100 * p['risk_iou']:.2f} |"
            for p in curve
        ]
        lines += [
            "",
            (
                f"First snapshot beating the oracle on both: {crossing['minutes']:.1f} min (epoch "
                f"{crossing['epoch']})."
                if crossing
                else "No snapshot beats the oracle on both Chamfer D and risk IoU within the budget."
            ),
        ]
    text = "\n".join(lines) + "\n"
    (out / "acceptance.md").write_text(text)
    print(text)
    if args.readme:
        readme = Path(args.readme)
        with readme.open("a") as fh:
            fh.write("\n" + text)
        print(f"appended to {readme}")
    return 0 if model_key in evals else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("settings")
    s.add_argument("config")
    s.set_defaults(func=cmd_settings)
    s = sub.add_parser("data")
    s.add_argument("config")
    s.add_argument("--set", action="append")
    s.set_defaults(func=cmd_data)
    s = sub.add_parser("curve-points")
    s.add_argument("out")
    s.add_argument("n", type=int)
    s.set_defaults(func=cmd_curve_points)
    s = sub.add_parser("average")
    s.add_argument("out")
    s.add_argument("n", type=int)
    s.set_defaults(func=cmd_average)
    s = sub.add_parser("report")
    s.add_argument("out")
    s.add_argument("--readme", default=None)
    s.add_argument("--label", default="Acceptance run")
    s.add_argument("--command-line", default=None)
    s.set_defaults(func=cmd_report)
    args = p.parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
