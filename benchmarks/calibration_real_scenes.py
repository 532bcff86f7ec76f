"""Head/feet calibration on the three real CityUHK-X-BEV scenes (the figures of docs/calibration.md).

For each scene: the pooled fit of all ``Valid`` pairs (estimate ± sd, images as clusters of the
covariance), the per-image fits and their spread, and held-out quality: fit on a random half of the
images, predict the other half's heads from their feet, report the median pixel error relative to each
person's pixel height (head–feet distance). Honesty of the sds: the pooled sd (model-based and reported)
against the scatter of fits on complementary image halves, and each image's sd against its image's
deviation from the pooled fit. Nothing is tuned to these scenes; the defaults of ``calibrate_head_feet``
are used throughout (head height ``sdca_geom.HEAD_CENTRE_HEIGHT_M``, 1.60 m: CityUHK-X marks head centres).

    python benchmarks/calibration_real_scenes.py [--data DIR] [--splits 5] [--halves 20] [--all-types]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

import sdca_geom as g
from sdca_models.app.calibration_file import read_pairs_csv

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "cityuhk-x-bev-annotations"
H, W = 1536, 2048


def relative_errors(cal, head, feet) -> np.ndarray:
    pred = g.predict_heads(cal, torch.from_numpy(feet)).numpy()
    return np.linalg.norm(pred - head, axis=1) / np.linalg.norm(feet - head, axis=1)


def robust_spread(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def half_split_scatter(p, head, feet, K, halves: int, seed: int = 1) -> dict:
    """Fit ``halves`` random complementary pairs of image halves at once; the sd of (A − B) / 2."""
    rng = np.random.default_rng(seed)
    sels = []
    for _ in range(halves):
        order = rng.permutation(len(p.images))
        a = np.isin(p.image, order[: len(order) // 2])
        sels += [a, ~a]
    n = max(int(s.sum()) for s in sels)
    hb = torch.zeros(len(sels), n, 2, dtype=torch.float64)
    fb = torch.zeros(len(sels), n, 2, dtype=torch.float64)
    vb = torch.zeros(len(sels), n, dtype=torch.bool)
    gb = torch.zeros(len(sels), n, dtype=torch.long)
    for j, s in enumerate(sels):
        k = int(s.sum())
        hb[j, :k], fb[j, :k], vb[j, :k], gb[j, :k] = head[s], feet[s], True, torch.from_numpy(p.image[s])
    fits = g.calibrate_head_feet_batch(hb, fb, *K, valid=vb, groups=gb)
    hs = np.array([c.height for c in fits]).reshape(halves, 2)
    ts = np.degrees([c.pitch for c in fits]).reshape(halves, 2)
    # sd of (A - B) / 2 about 0 (its mean is 0 by symmetry): rms.
    rms = lambda x: float(np.sqrt(np.mean(x * x)))
    return {"height_sd": rms((hs[:, 0] - hs[:, 1]) / 2), "pitch_sd": rms((ts[:, 0] - ts[:, 1]) / 2)}


def scene_report(path: Path, splits: int, all_types: bool = False, halves: int = 20) -> dict:
    fu, fv = g.focal_from_fov(W, g.CITYUHK_FOV_DEG[0]), g.focal_from_fov(H, g.CITYUHK_FOV_DEG[1])
    p = read_pairs_csv(path, all_types=all_types)
    head, feet = torch.from_numpy(p.head), torch.from_numpy(p.feet)
    pooled = g.calibrate_head_feet(head, feet, fu, fv, W / 2, H / 2, groups=p.image)
    # Per image (images with at least 5 pairs: fewer scatter by degrees and say so in their warnings).
    counts = np.bincount(p.image, minlength=len(p.images))
    keep = [i for i, n in enumerate(counts) if n >= 5]
    K = int(counts[keep].max())
    hb = torch.zeros(len(keep), K, 2, dtype=torch.float64)
    fb = torch.zeros(len(keep), K, 2, dtype=torch.float64)
    vb = torch.zeros(len(keep), K, dtype=torch.bool)
    for j, i in enumerate(keep):
        sel = p.image == i
        n = int(sel.sum())
        hb[j, :n], fb[j, :n], vb[j, :n] = head[sel], feet[sel], True
    per = g.calibrate_head_feet_batch(hb, fb, fu, fv, W / 2, H / 2, valid=vb)
    ph = np.array([c.height for c in per])
    pt = np.degrees([c.pitch for c in per])
    # Honesty on real data: each image's pitch against the pooled one, in units of the image's own sd
    # (reported, and the model-based one of before the cluster-robust covariance).
    z = np.array([(c.pitch - pooled.pitch) / c.pitch_sd for c in per])
    z_model = np.array([math.degrees(c.pitch - pooled.pitch) / c.extra["model_pitch_sd_deg"] for c in per])
    z_spread = (robust_spread(z), robust_spread(z_model))
    zh = np.array([(c.height - pooled.height) / c.height_sd for c in per])
    zh_model = np.array([(c.height - pooled.height) / c.extra["model_height_sd_m"] for c in per])
    zh_spread = (robust_spread(zh), robust_spread(zh_model))
    # Honesty of the pooled sd: complementary random halves of the images, A and B, fitted apart. Each
    # half has about twice the pooled variance, so (A − B) / 2 scatters like the pooled estimate itself.
    half = half_split_scatter(p, head, feet, (fu, fv, W / 2, H / 2), halves)
    # Held out: random halves of the images.
    rng = np.random.default_rng(0)
    held, train_fit = [], []
    for _ in range(splits):
        order = rng.permutation(len(p.images))
        a = np.isin(p.image, order[: len(order) // 2])
        cal = g.calibrate_head_feet(head[a], feet[a], fu, fv, W / 2, H / 2)
        held.append(float(np.median(relative_errors(cal, p.head[~a], p.feet[~a]))))
        train_fit.append((cal.height, math.degrees(cal.pitch)))
    # Context: the same held-out metric under the centre of the data set's stated ranges (9.1 m, 37.5°).
    centre = g.Calibration(
        height=9.1, pitch=math.radians(37.5), covariance=torch.zeros(2, 2, dtype=torch.float64),
        fu=fu, fv=fv, uc=W / 2, vc=H / 2, head_height=g.HEAD_CENTRE_HEIGHT_M,
    )  # fmt: skip
    return {
        "scene": path.stem,
        "pairs": p.n,
        "images": len(p.images),
        "pooled": pooled,
        "per_image_n": len(per),
        "per_image_height": (float(np.median(ph)), float(ph.std(ddof=1))),
        "per_image_pitch": (float(np.median(pt)), float(pt.std(ddof=1))),
        "z_spread": z_spread,
        "zh_spread": zh_spread,
        "half": half,
        "held_out": (float(np.mean(held)), float(np.min(held)), float(np.max(held))),
        "half_fits": train_fit,
        "baseline": float(np.median(relative_errors(centre, p.head, p.feet))),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA))
    ap.add_argument("--splits", type=int, default=5)
    ap.add_argument("--halves", type=int, default=20, help="complementary image halves for the pooled sd")
    ap.add_argument("--all-types", action="store_true")
    args = ap.parse_args()
    rows = [
        scene_report(p, args.splits, args.all_types, args.halves)
        for p in sorted(Path(args.data).glob("scene_*.csv"))
    ]
    print(
        "| scene | pairs / images | pooled height (m) | pooled pitch (°) | corr | inliers | rms px | "
        "held-out median rel. error | same, stated-range centre camera |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        c, ho = r["pooled"], r["held_out"]
        print(
            f"| {r['scene']} | {r['pairs']} / {r['images']} | {c.height:.2f} ± {c.height_sd:.3f} | "
            f"{math.degrees(c.pitch):.2f} ± {math.degrees(c.pitch_sd):.2f} | {c.correlation:+.2f} | "
            f"{c.n_inliers}/{c.n_pairs} | {c.rms_px:.1f} | "
            f"{100 * ho[0]:.1f} % ({100 * ho[1]:.1f}–{100 * ho[2]:.1f}) | {100 * r['baseline']:.1f} % |"
        )
    print()
    print(
        "| scene | pooled height sd (m): model-based → reported | half-split scatter (m) | "
        "pooled pitch sd (°): model-based → reported | half-split scatter (°) |"
    )
    print("|---|---|---|---|---|")
    for r in rows:
        c, hf = r["pooled"], r["half"]
        print(
            f"| {r['scene']} | {c.extra['model_height_sd_m']:.3f} → {c.height_sd:.3f} | "
            f"{hf['height_sd']:.3f} | "
            f"{c.extra['model_pitch_sd_deg']:.2f} → {math.degrees(c.pitch_sd):.2f} | {hf['pitch_sd']:.2f} |"
        )
    print()
    print(
        "| scene | per-image height median ± sd (m) | per-image pitch median ± sd (°) | "
        "height z spread: model-based → reported | pitch z spread: model-based → reported |"
    )
    print("|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['scene']} | {r['per_image_height'][0]:.2f} ± {r['per_image_height'][1]:.2f} "
            f"({r['per_image_n']} images) | {r['per_image_pitch'][0]:.1f} ± {r['per_image_pitch'][1]:.1f} | "
            f"{r['zh_spread'][1]:.2f} → {r['zh_spread'][0]:.2f} | "
            f"{r['z_spread'][1]:.2f} → {r['z_spread'][0]:.2f} |"
        )
    for r in rows:
        fits = ", ".join(f"{h:.2f} m / {t:.2f}°" for h, t in r["half_fits"])
        print(
            f"<!-- {r['scene']} half-image fits: {fits}; warnings: {list(r['pooled'].warnings)}; "
            f"{r['pooled'].extra['covariance']} -->"
        )


if __name__ == "__main__":
    torch.set_num_threads(1)
    main()
