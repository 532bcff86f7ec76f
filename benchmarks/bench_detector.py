"""Recall and precision of the HOG people detector (sdca_models.app.detectors.hog) on synthetic scenes.

For each image of a synthetic data set (``sdca synth``) and each ``--upscale``, the detector runs once at
``--min-score`` (the lowest threshold reported); higher thresholds filter its boxes afterwards (greedy NMS
commutes with a score threshold: a box below the threshold never suppresses one above it).

**Matching.** A person's pixel height ``h`` is ``v_feet - v_head`` of the annotations (head centre to
feet). A detection's feet are its box's bottom centre. Detections, best score first, each take the nearest
unmatched person whose feet lie within ``--match-radius`` × ``h`` of the detection's feet and whose height
is within a factor 2 of the box height (so a large box does not claim a small person's feet); one
detection per person at most. Recall: matched people / people, by ``h`` bin; and, among the people at
least ``--min-height`` px tall (so that size does not confound them: small people are far away, where
the crowd looks sparse in units of their height), by crowding (the distance from a person's feet to the
nearest other person's feet, in units of ``h``: below 0.5 the two bodies overlap in the image) and for
people whose feet are hidden. Precision: matched detections / detections, by box-height bin (the box
height of a tight box is ≈ 15/14 ``h``).

``--cache FILE.npz`` keeps the detections of each upscale, so a second run only re-scores them.

Run (≈ 8 min on 2 busy cores for 60 images at four scales):

    sdca synth /tmp/hogbench --num-scenes 6 --images-per-scene 10 --image-size 384 512 --seed 123
    python benchmarks/bench_detector.py --data /tmp/hogbench --upscale 1 1.5 2 3 --json /tmp/hog.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from sdca_models.app.detectors import detect_people

HEIGHT_BINS = (0, 16, 32, 64, 128, 10_000)  # person pixel heights (head centre to feet)
CROWD_BINS = (0.0, 0.5, 1.0, 1e9)  # nearest other feet, in person heights
PITCH_BINS = (0.0, 25.0, 45.0, 90.0)  # camera pitch, degrees below the horizon


def _bin_name(edges: tuple, i: int, unit: str = "") -> str:
    lo, hi = edges[i], edges[i + 1]
    if i == 0:
        return f"< {hi:g}{unit}"
    if i == len(edges) - 2:
        return f">= {lo:g}{unit}"
    return f"{lo:g}–{hi:g}{unit}"


def match(
    boxes: np.ndarray, head: np.ndarray, feet: np.ndarray, radius: float
) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Greedy matching of detections (best score first) to people.

    Returns ``(people_matched, dets_matched, feet_errors)``, the errors of the matched pairs in person
    heights."""
    h = np.maximum(feet[:, 1] - head[:, 1], 1.0)
    taken = np.zeros(len(feet), dtype=bool)
    hit = np.zeros(len(boxes), dtype=bool)
    errors: list[float] = []
    for d in np.argsort(-boxes[:, 4], kind="stable"):
        x1, y1, x2, y2 = boxes[d, :4]
        f = np.array([(x1 + x2) / 2, y2])
        dist = np.linalg.norm(feet - f, axis=1)
        bh = y2 - y1
        ok = (~taken) & (dist <= radius * h) & (bh <= 2 * h * 15 / 14) & (bh >= 0.5 * h * 15 / 14)
        if ok.any():
            j = np.flatnonzero(ok)[np.argmin(dist[ok])]
            taken[j] = hit[d] = True
            errors.append(float(dist[j] / h[j]))
    return taken, hit, errors


def crowding(head: np.ndarray, feet: np.ndarray) -> np.ndarray:
    """Distance from each person's feet to the nearest other person's feet, in the person's heights."""
    h = np.maximum(feet[:, 1] - head[:, 1], 1.0)
    if len(feet) < 2:
        return np.full(len(feet), np.inf)
    d = np.linalg.norm(feet[:, None] - feet[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d.min(1) / h


def load(data: str, max_images: int) -> list[dict]:
    from sdca_models.data import CityUHKBEV

    ds = CityUHKBEV(data, normalize=False)
    n = len(ds) if max_images <= 0 else min(max_images, len(ds))
    out = []
    for i in range(n):
        it = ds[i]
        k = int(it["num_people"])
        out.append(
            {
                "image": (it["image"].permute(1, 2, 0).numpy() * 255 + 0.5).clip(0, 255).astype(np.uint8),
                "head": it["head_points"][:k].double().numpy(),
                "feet": it["feet_points"][:k].double().numpy(),
                "visible": it["feet_visible"][:k].numpy().astype(bool),
                "pitch_deg": float(np.degrees(float(it["camera_angle"]))),
            }
        )
    return out


def detect_all(images: list[dict], upscale: float, min_score: float, args: argparse.Namespace, cache: dict):
    """The detections of every image at ``upscale`` and the mean seconds per image (cached by settings)."""
    key = f"u{upscale:g}_s{min_score:g}_w{args.win_stride}_p{args.scale:g}_n{args.nms_iou:g}_i{len(images)}"
    if key in cache:
        return cache[key]
    dets, seconds = [], []
    for im in images:
        t0 = time.perf_counter()
        dets.append(
            detect_people(
                im["image"],
                upscale=upscale,
                win_stride=args.win_stride,
                scale=args.scale,
                min_score=min_score,
                nms_iou=args.nms_iou,
            )
        )
        seconds.append(time.perf_counter() - t0)
    cache[key] = (dets, float(np.mean(seconds)))
    return cache[key]


def load_cache(path: str | None) -> dict:
    if not path:
        return {}
    try:
        z = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        return {}
    out = {}
    for k in z.files:
        if k.endswith("__s"):
            base = k[:-3]
            n = int(z[base + "__n"])
            out[base] = ([z[f"{base}__{i}"] for i in range(n)], float(z[k]))
    return out


def save_cache(path: str | None, cache: dict) -> None:
    if not path:
        return
    arrays = {}
    for k, (dets, sec) in cache.items():
        arrays[k + "__s"] = np.array(sec)
        arrays[k + "__n"] = np.array(len(dets))
        arrays.update({f"{k}__{i}": d for i, d in enumerate(dets)})
    np.savez_compressed(path, **arrays)


def run(images: list[dict], upscale: float, min_score: float, args: argparse.Namespace, cache: dict) -> dict:
    dets, seconds = detect_all(images, upscale, min_score, args, cache)
    by_threshold = {}
    for thr in args.thresholds:
        rows = {
            "h": [],
            "crowd": [],
            "visible": [],
            "pitch": [],
            "matched": [],
            "box_h": [],
            "hit": [],
            "feet_err": [],
        }
        for im, b in zip(images, dets, strict=True):
            b = b[b[:, 4] >= thr]
            taken, hit, errors = match(b, im["head"], im["feet"], args.match_radius)
            h = np.maximum(im["feet"][:, 1] - im["head"][:, 1], 1.0)
            rows["h"].append(h)
            rows["crowd"].append(crowding(im["head"], im["feet"]))
            rows["visible"].append(im["visible"])
            rows["pitch"].append(np.full(len(h), im["pitch_deg"]))
            rows["matched"].append(taken)
            rows["box_h"].append(b[:, 3] - b[:, 1])
            rows["hit"].append(hit)
            rows["feet_err"].extend(errors)
        cat = {k: np.concatenate(v) if k != "feet_err" else np.array(v) for k, v in rows.items()}
        by_threshold[str(thr)] = summarise(cat, args.min_height)
    return {
        "upscale": upscale,
        "s_per_image": seconds,
        "thresholds": by_threshold,
    }


def summarise(c: dict, min_height: float) -> dict:
    def rate(mask_num: np.ndarray, mask_den: np.ndarray) -> list[float | int]:
        n = int(mask_den.sum())
        return [float(mask_num[mask_den].mean()) if n else float("nan"), n]

    out = {
        "people": len(c["h"]),
        "detections": len(c["hit"]),
        "recall": float(c["matched"].mean()) if len(c["h"]) else float("nan"),
        "precision": float(c["hit"].mean()) if len(c["hit"]) else float("nan"),
        "median_feet_error_h": float(np.median(c["feet_err"])) if len(c["feet_err"]) else float("nan"),
        "recall_by_height": {},
        "precision_by_box_height": {},
        "recall_by_crowding": {},
        "recall_by_pitch": {},
        "recall_feet_hidden": rate(c["matched"], ~c["visible"] & (c["h"] >= min_height)),
        "recall_feet_visible": rate(c["matched"], c["visible"] & (c["h"] >= min_height)),
    }
    for i in range(len(HEIGHT_BINS) - 1):
        name = _bin_name(HEIGHT_BINS, i)
        lo, hi = HEIGHT_BINS[i], HEIGHT_BINS[i + 1]
        out["recall_by_height"][name] = rate(c["matched"], (c["h"] >= lo) & (c["h"] < hi))
        bh = c["box_h"] * 14 / 15  # a tight box spans ≈ 15/14 of head-centre-to-feet
        out["precision_by_box_height"][name] = rate(c["hit"], (bh >= lo) & (bh < hi))
    for i in range(len(CROWD_BINS) - 1):
        lo, hi = CROWD_BINS[i], CROWD_BINS[i + 1]
        name = _bin_name(CROWD_BINS, i, " h")
        sel = (c["crowd"] >= lo) & (c["crowd"] < hi) & (c["h"] >= min_height)
        out["recall_by_crowding"][name] = rate(c["matched"], sel)
    for i in range(len(PITCH_BINS) - 1):
        lo, hi = PITCH_BINS[i], PITCH_BINS[i + 1]
        sel = (c["pitch"] >= lo) & (c["pitch"] < hi) & (c["h"] >= min_height)
        out["recall_by_pitch"][_bin_name(PITCH_BINS, i, "°")] = rate(c["matched"], sel)
    return out


def _pct(v: list) -> str:
    r, n = v
    return "–" if n == 0 or r != r else f"{100 * r:.0f} % ({n})"


def tables(results: list[dict], thr: str, min_height: float) -> str:
    lines = []
    hb = list(results[0]["thresholds"][thr]["recall_by_height"])
    lines.append(
        "| upscale | s / image | people | recall | precision | feet error (× h) | "
        + " | ".join(f"recall h {b} px" for b in hb)
        + " |"
    )
    lines.append("|---" * (6 + len(hb)) + "|")
    for r in results:
        s = r["thresholds"][thr]
        lines.append(
            f"| {r['upscale']:g} | {r['s_per_image']:.2f} | {s['people']} | {100 * s['recall']:.1f} % | "
            f"{100 * s['precision']:.1f} % | {s['median_feet_error_h']:.2f} | "
            + " | ".join(_pct(s["recall_by_height"][b]) for b in hb)
            + " |"
        )
    lines.append("")
    lines.append("| upscale | " + " | ".join(f"precision, box {b} px" for b in hb) + " |")
    lines.append("|---" * (1 + len(hb)) + "|")
    for r in results:
        s = r["thresholds"][thr]
        cells = " | ".join(_pct(s["precision_by_box_height"][b]) for b in hb)
        lines.append(f"| {r['upscale']:g} | {cells} |")
    lines.append("")
    cb = list(results[0]["thresholds"][thr]["recall_by_crowding"])
    pb = list(results[0]["thresholds"][thr]["recall_by_pitch"])
    lines.append(f"Recall of the people at least {min_height:g} px tall:")
    lines.append("")
    lines.append(
        "| upscale | "
        + " | ".join(f"nearest feet {b}" for b in cb)
        + " | feet visible | feet hidden | "
        + " | ".join(f"pitch {b}" for b in pb)
        + " |"
    )
    lines.append("|---" * (3 + len(cb) + len(pb)) + "|")
    for r in results:
        s = r["thresholds"][thr]
        lines.append(
            f"| {r['upscale']:g} | "
            + " | ".join(_pct(s["recall_by_crowding"][b]) for b in cb)
            + f" | {_pct(s['recall_feet_visible'])} | {_pct(s['recall_feet_hidden'])} | "
            + " | ".join(_pct(s["recall_by_pitch"][b]) for b in pb)
            + " |"
        )
    return "\n".join(lines)


def threshold_table(results: list[dict]) -> str:
    thrs = list(results[0]["thresholds"])
    lines = ["| upscale | " + " | ".join(f"min_score {t}: R / P" for t in thrs) + " |"]
    lines.append("|---" * (1 + len(thrs)) + "|")
    for r in results:
        cells = []
        for t in thrs:
            s = r["thresholds"][t]
            cells.append(f"{100 * s['recall']:.1f} / {100 * s['precision']:.1f} %")
        lines.append(f"| {r['upscale']:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="a synthetic data set (sdca synth)")
    p.add_argument("--max-images", type=int, default=60)
    p.add_argument("--upscale", type=float, nargs="+", default=[1.0, 1.5, 2.0])
    p.add_argument("--thresholds", type=float, nargs="+", default=[0.0, 0.5, 1.0])
    p.add_argument("--win-stride", type=int, default=8)
    p.add_argument("--scale", type=float, default=1.05)
    p.add_argument("--nms-iou", type=float, default=0.45)
    p.add_argument("--match-radius", type=float, default=0.5, help="feet distance, share of the height")
    p.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: a shared machine)")
    p.add_argument("--min-height", type=float, default=32.0, help="people in the crowding columns (px)")
    p.add_argument("--json", default=None, help="write the results here")
    p.add_argument("--cache", default=None, help="an .npz of detections to reuse and extend")
    args = p.parse_args()
    args.thresholds = sorted(args.thresholds)

    import cv2

    cv2.setNumThreads(args.threads)
    images = load(args.data, args.max_images)
    cache = load_cache(args.cache)
    results = []
    for u in args.upscale:
        results.append(run(images, u, args.thresholds[0], args, cache))
        save_cache(args.cache, cache)
    machine = f"{platform.processor() or platform.machine()}, {cv2.__version__=}, threads={args.threads}"
    print(f"{len(images)} images of {images[0]['image'].shape[:2]} from {args.data}; {machine}\n")
    print(f"min_score {args.thresholds[0]}:\n")
    print(tables(results, str(args.thresholds[0]), args.min_height))
    print("\nrecall / precision by min_score:\n")
    print(threshold_table(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"images": len(images), "args": vars(args), "machine": machine, "results": results}, f)


if __name__ == "__main__":
    main()
