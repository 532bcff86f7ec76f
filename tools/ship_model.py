"""Package a trained run as the shipped BEV-Net (docs/model.md): weights, SHA-256, manifest, test scores.

    python tools/ship_model.py RUN_DIR --data DATA_DIR [--checkpoint best.pt | --average K] [--max-images N]

1. reads ``RUN_DIR/best.pt`` (or ``--checkpoint``, or with ``--average K`` the mean of the weights of the
   run's last ``K`` epoch snapshots) and writes a weights-only checkpoint (no optimiser, no RNG state) to
   ``src/sdca_models/app/weights/bevnet-shipped.pt``, through a temporary file;
2. writes its SHA-256 into ``src/sdca_models/app/shipped.py`` (``SHA256 = "..."``);
3. scores the model (predicted pose, the paper's setting, and the true pose) and the baselines it must beat
   (the paper's ``cc-oracle``, ``cc-oracle-plain``, ``det-pseudo``, ``feet-oracle``) on the data set's test
   split, and writes the manifest ``bevnet-shipped.json``: training command, config, data seed, time,
   machine, the chosen epoch and these scores.
"""

from __future__ import annotations

import argparse
import json
import platform
import re
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = ROOT / "src" / "sdca_models" / "app" / "weights"
SHIPPED_PY = ROOT / "src" / "sdca_models" / "app" / "shipped.py"
BASELINES = ("cc-oracle", "cc-oracle-plain", "det-pseudo", "feet-oracle")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _run_facts(run: Path) -> dict:
    """Wall time, steps and epochs of the run, from its log."""
    steps = epochs = 0
    wall = 0.0
    for line in (run / "log.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if rec.get("kind") == "step":
            steps += 1
            wall = max(wall, float(rec.get("time_s", 0.0)))
        elif rec.get("kind") == "epoch":
            epochs += 1
    return {"steps": steps, "epochs": epochs, "wall_minutes": round(wall / 60, 1)}


def _scores(result) -> dict:
    t = result.table1
    return {k: (float(v) if isinstance(v, (int, float)) else v) for k, v in t.items()}


def _paired(model_rows: list[dict], base_rows: list[dict]) -> dict:
    """Model minus baseline, per image, for Chamfer D (m) and risk IoU (%): the mean difference and its
    95 % paired-bootstrap interval (:func:`sdca_models.evaluation.compare.paired_bootstrap`)."""
    from sdca_models.evaluation.compare import paired_bootstrap

    res = paired_bootstrap(model_rows, base_rows)
    for v in res.values():  # the manifest's key names
        v["model_better_images"] = v.pop("a_better_images")
        v.pop("significant")
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="the run folder of sdca train configs/bevnet-shipped.toml")
    ap.add_argument("--data", type=Path, required=True, help="the data set it was trained on")
    ap.add_argument("--checkpoint", type=Path, help="default RUN/best.pt")
    ap.add_argument(
        "--average",
        type=int,
        default=0,
        metavar="K",
        help="ship the mean of the weights of the run's last K epoch snapshots (RUN/epoch_*.pt) instead",
    )
    ap.add_argument("--max-images", type=int, default=0, help="score only the first N test images")
    ap.add_argument("--command", default="sdca train configs/bevnet-shipped.toml", help="for the manifest")
    args = ap.parse_args(argv)

    from sdca_models.app import shipped
    from sdca_models.app.cli import checkpoint_magnification
    from sdca_models.data import CityUHKBEV
    from sdca_models.evaluation.evaluate import baseline_predictor, evaluate, model_predictor
    from sdca_models.training.checkpoint import FORMAT, atomic_save, average_weights, load_checkpoint
    from sdca_models.training.loading import load_model

    if args.average:
        snaps = sorted(args.run.glob("epoch_*.pt"))[-args.average :]
        if len(snaps) < args.average:
            print(f"{args.run}: {len(snaps)} epoch snapshots, not --average {args.average}", file=sys.stderr)
            return 2
        ckpt = average_weights(snaps)
        chosen = {"averaged_epoch_snapshots": [p.name for p in snaps]}
    else:
        src = args.checkpoint or args.run / "best.pt"
        ckpt = load_checkpoint(src, map_location="cpu")
        chosen = {"checkpoint": src.name}
    weights = {
        "format": FORMAT,
        "kind": "weights",
        "config": ckpt["config"],
        "model_config": ckpt["model_config"],
        "model": {k: v.contiguous() for k, v in ckpt["model"].items()},
        "progress": ckpt["progress"],
    }
    WEIGHTS.mkdir(parents=True, exist_ok=True)
    atomic_save(weights, shipped.WEIGHTS)
    shipped.WEIGHTS.chmod(0o644)  # package data: readable by every user of an installed copy
    digest = shipped.sha256_of(shipped.WEIGHTS)
    text = SHIPPED_PY.read_text()
    new, n = re.subn(r'^SHA256 = "[0-9a-f]{64}"$', f'SHA256 = "{digest}"', text, flags=re.M)
    if n != 1:
        print(f"{SHIPPED_PY}: found {n} SHA256 lines, expected 1", file=sys.stderr)
        return 2
    SHIPPED_PY.write_text(new)
    print(f"wrote {shipped.WEIGHTS} ({shipped.WEIGHTS.stat().st_size / 1e6:.2f} MB), SHA-256 {digest}")

    model, _ = load_model(shipped.WEIGHTS)
    m = checkpoint_magnification(weights)
    cfg = weights["config"]
    protocol = cfg.get("data", {}).get("protocol", "mixed")
    test = CityUHKBEV(args.data, split="test", protocol=protocol, normalize=True)
    t0 = time.perf_counter()
    scores, rows = {}, {}
    for name, pred in [
        ("bevnet-shipped", model_predictor(model, teacher_forcing=False, magnification=m)),
        ("bevnet-shipped-true-pose", model_predictor(model, teacher_forcing=True, magnification=m)),
        *[(b, baseline_predictor(b)) for b in BASELINES],
    ]:
        res = evaluate(pred, test, name=name, batch_size=8, max_images=args.max_images, progress=True)
        scores[name] = {**_scores(res), **res.extra}
        rows[name] = res.rows
        print(name, json.dumps(scores[name]))
    manifest = {
        "file": shipped.WEIGHTS.name,
        "sha256": digest,
        "bytes": shipped.WEIGHTS.stat().st_size,
        "model": weights["model_config"],
        "parameters": sum(p.numel() for p in model.parameters()),
        "image_size": cfg.get("synth", {}).get("image_size"),
        "training": {
            "command": args.command,
            "data_command": (
                "sdca synth data/synth-192 --preset default --image-size 192 256 --num-scenes 40 "
                "--images-per-scene 60 --sigma 3 --seed 0"
            ),
            "data_seed": cfg.get("synth", {}).get("seed"),
            "config": cfg,
            "chosen": {**chosen, "progress_of_last": weights["progress"]},
            **_run_facts(args.run),
            "machine": f"{_cpu_model()}, {torch.get_num_threads()} threads, torch {torch.__version__}, "
            f"CPU capability {torch.backends.cpu.get_cpu_capability()}",
        },
        "test": {
            "split": f"test ({protocol} protocol) of {args.data.name}",
            "images": len(test) if not args.max_images else min(args.max_images, len(test)),
            "scores": scores,
            "paired": {b: _paired(rows["bevnet-shipped"], rows[b]) for b in ("cc-oracle", "det-pseudo")},
            "scoring_minutes": round((time.perf_counter() - t0) / 60, 1),
        },
    }
    shipped.MANIFEST.write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"wrote {shipped.MANIFEST}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
