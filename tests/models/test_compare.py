"""``sdca_models.evaluation.compare``: the paired bootstrap of two evaluations — its mean difference and
counts against a by-hand computation, its 95 % interval's coverage on data of a known mean difference
(honest: about 95 %, and narrower than ignoring the pairing), and its refusals."""

from __future__ import annotations

import numpy as np
import pytest

from sdca_models.evaluation.compare import paired_bootstrap, read_per_image


def _rows(chamfer, iou, prefix="s/"):
    pairs = enumerate(zip(chamfer, iou, strict=True))
    return [{"id": f"{prefix}{i}", "chamfer": c, "risk_iou": u} for i, (c, u) in pairs]


def test_mean_difference_and_counts_by_hand():
    a = _rows([1.0, 2.0, 3.0, 4.0], [0.5, 0.6, 0.2, 0.9])
    b = _rows([2.0, 2.0, 1.0, 5.0], [0.4, 0.7, 0.2, 0.5])
    res = paired_bootstrap(a, b, draws=2000)
    c, u = res["chamfer_m"], res["risk_iou_pct"]
    assert c["mean_difference"] == pytest.approx((-1 + 0 + 2 - 1) / 4)
    assert c["a_better_images"] == 2 and c["images"] == 4  # strictly closer: images 0 and 3
    assert u["mean_difference"] == pytest.approx(100 * (0.1 - 0.1 + 0.0 + 0.4) / 4)
    assert u["a_better_images"] == 2  # strictly higher IoU: images 0 and 3
    for v in res.values():
        lo, hi = v["ci95"]
        assert lo <= v["mean_difference"] <= hi
        assert v["significant"] == (lo > 0 or hi < 0)


def test_identical_methods_give_a_zero_interval():
    a = _rows([1.0, 3.0, 2.0], [0.2, 0.5, 0.9])
    res = paired_bootstrap(a, [dict(r) for r in a])
    assert res["chamfer_m"]["ci95"] == [0.0, 0.0] and not res["chamfer_m"]["significant"]


def test_coverage_is_honest_and_pairing_narrows_the_interval():
    """Images share a difficulty (a hard crowd is hard for both methods); the true mean difference is
    0.3 m. Over 300 test sets of 80 images the 95 % interval must hold it about 95 % of the time."""
    rng = np.random.default_rng(1)
    hits, widths, unpaired = 0, [], []
    trials, n, true = 300, 80, 0.3
    for t in range(trials):
        hard = rng.gamma(2.0, 1.0, n)  # shared per-image difficulty, large
        da = rng.normal(true, 0.5, n)  # a's own excess, mean 0.3
        a = _rows(hard + da, np.full(n, 0.5))
        b = _rows(hard, np.full(n, 0.5))
        lo, hi = paired_bootstrap(a, b, draws=1000, seed=t)["chamfer_m"]["ci95"]
        hits += lo <= true <= hi
        widths.append(hi - lo)
        # Ignoring the pairing: the two means' standard errors add, the shared difficulty included.
        se = np.sqrt(np.var(hard + da, ddof=1) / n + np.var(hard, ddof=1) / n)
        unpaired.append(2 * 1.96 * se)
    assert 0.91 <= hits / trials <= 0.98
    assert np.mean(widths) < 0.5 * np.mean(unpaired)


def test_refuses_different_images_and_none():
    a = _rows([1.0, 2.0], [0.1, 0.2])
    with pytest.raises(ValueError, match="different images"):
        paired_bootstrap(a, _rows([1.0, 2.0], [0.1, 0.2], prefix="t/"))
    with pytest.raises(ValueError, match="different images"):
        paired_bootstrap(a, a[::-1])
    with pytest.raises(ValueError, match="no image"):
        paired_bootstrap([], [])


def test_reads_a_reports_per_image_csv(tmp_path):
    f = tmp_path / "per_image.csv"
    f.write_text("id,bev_mse,chamfer,risk_iou\nscene_000/0,1e-05,1.5,0.25\nscene_000/1,0.0,2.0,1.0\n")
    rows = read_per_image(f)
    assert rows == [
        {"id": "scene_000/0", "bev_mse": 1e-05, "chamfer": 1.5, "risk_iou": 0.25},
        {"id": "scene_000/1", "bev_mse": 0.0, "chamfer": 2.0, "risk_iou": 1.0},
    ]
