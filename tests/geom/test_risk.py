import itertools
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage
from torch.autograd import gradcheck

from sdca_geom import heatmap_peaks, render_heatmap
from sdca_geom.risk import global_risk, individual_risk, risk_map, risk_mask, violating_pairs


def disc_kernel(r2: float) -> np.ndarray:
    R = math.isqrt(math.floor(r2))
    dy, dx = np.mgrid[-R : R + 1, -R : R + 1]
    return ((dy**2 + dx**2) <= r2).astype(np.float64)


def brute_risk(x: np.ndarray, scales, d0: float) -> np.ndarray:
    """scipy correlation with the disc of each image (zero outside the map)."""
    out = np.zeros_like(x, dtype=np.float64)
    for b, s in enumerate(scales):
        out[b, 0] = ndimage.correlate(x[b, 0].astype(np.float64), disc_kernel((d0 / s) ** 2), mode="constant")
    return out


def loop_risk(x: np.ndarray, r2: float) -> np.ndarray:
    """The definition with explicit loops over pixels and offsets (tiny maps only)."""
    H, W = x.shape
    R = math.isqrt(int(r2))
    out = np.zeros((H, W))
    for v, u in itertools.product(range(H), range(W)):
        for dv, du in itertools.product(range(-R, R + 1), repeat=2):
            if dv * dv + du * du <= r2 and 0 <= v + dv < H and 0 <= u + du < W:
                out[v, u] += x[v + dv, u + du]
    return out


class TestRiskMap:
    def test_smoke(self, dtype):
        x = torch.rand(2, 1, 16, 20, dtype=dtype)
        r = risk_map(x, torch.tensor([0.3, 0.5], dtype=dtype))
        assert r.shape == x.shape and r.dtype == dtype

    def test_matches_loops_on_a_tiny_map(self):
        rng = np.random.default_rng(0)
        x = rng.uniform(0, 1, (1, 1, 9, 11))
        for s in (1.5 / 2.5, 0.5, 1.5 / 4.0):  # radii 2.5, 3 (exact integer: boundary included), 4
            got = risk_map(torch.tensor(x), s)[0, 0].numpy()
            np.testing.assert_allclose(got, loop_risk(x[0, 0], (1.5 / s) ** 2), atol=1e-12)

    @pytest.mark.parametrize("seed", range(3))
    def test_matches_scipy_with_per_image_radius(self, seed):
        rng = np.random.default_rng(seed)
        x = rng.uniform(0, 1, (4, 1, 37, 53)) * (rng.uniform(size=(4, 1, 37, 53)) < 0.2)
        # Radii from sub-pixel to larger than the map (the disc then covers everything in reach).
        scales = [1.5 / 0.7, 1.5 / 6.2, 1.5 / 19.0, 1.5 / 80.0]
        got = risk_map(torch.tensor(x), torch.tensor(scales)).numpy()
        np.testing.assert_allclose(got, brute_risk(x, scales, 1.5), atol=1e-11)

    def test_batched_equals_per_image(self):
        x = torch.rand(3, 1, 30, 40, dtype=torch.float64)
        s = torch.tensor([0.02, 0.1, 0.05], dtype=torch.float64)
        whole = risk_map(x, s, safe_distance=1.0)
        for b in range(3):
            np.testing.assert_allclose(
                whole[b].numpy(),
                risk_map(x[b : b + 1], s[b : b + 1], safe_distance=1.0)[0].numpy(),
                atol=1e-12,
            )

    def test_float32_close_and_non_negative(self):
        x = torch.zeros(1, 1, 64, 64)
        x[0, 0, 10, 10] = 1.0
        r = risk_map(x, 0.05)
        assert bool((r >= 0).all())
        assert 0.0 <= float(r[0, 0, 50, 50]) < 1e-12  # far from the only person: nobody, up to FFT rounding
        assert float(r[0, 0, 10, 10]) == pytest.approx(1.0, abs=1e-6)

    def test_single_person_has_risk_one_and_a_close_pair_two(self):
        s = 0.02  # r = 75 BEV px >> sigma, so the whole Gaussian is inside the disc
        m = render_heatmap(torch.tensor([[[100.0, 80.0]]], dtype=torch.float64), (160, 200))
        assert float(risk_map(m, s)[0, 0, 80, 100]) == pytest.approx(1.0, abs=1e-10)

    @settings(max_examples=15)
    @given(st.floats(0.008, 0.02), st.floats(0.0, 1.0), st.floats(0, 2 * math.pi), st.integers(0, 2**31 - 1))
    def test_people_closer_than_d0_have_risk_two(self, s, frac, angle, seed):
        # Two people closer than d0 with their whole kernels inside each other's disc: risk ~2 at both.
        r = 1.5 / s
        sep = frac * (r - 17.0)  # kernel radius 15 (+ rounding margin)
        rng = np.random.default_rng(seed)
        a = np.array([150.0, 150.0]) + rng.uniform(-0.5, 0.5, 2)
        b = a + sep * np.array([math.cos(angle), math.sin(angle)])
        assert sep * s < 1.5
        m = render_heatmap(torch.tensor(np.stack([a, b])[None]), (300, 300))
        risk = risk_map(m, s)
        for p in (a, b):
            u, v = (np.floor(p + 0.5)).astype(int)
            assert float(risk[0, 0, v, u]) == pytest.approx(2.0, abs=1e-9)
        assert bool(risk_mask(risk)[0, 0, int(np.floor(a[1] + 0.5)), int(np.floor(a[0] + 0.5))])

    def test_radius_uses_each_images_scale(self):
        # Two people 40 px apart: 1 m apart at s = 0.025 (r = 60 px: both count each other), 2 m apart at
        # s = 0.05 (r = 30 px: each is alone; only ground points between them are within d0 of both).
        pts = torch.tensor([[[60.0, 60.0], [100.0, 60.0]]] * 2, dtype=torch.float64)
        m = render_heatmap(pts, (120, 160), sigma=2.0)
        risk = risk_map(m, torch.tensor([0.025, 0.05], dtype=torch.float64))
        assert float(risk[0, 0, 60, 60]) == pytest.approx(2.0, abs=1e-9)
        assert float(risk[1, 0, 60, 60]) == pytest.approx(1.0, abs=1e-9)
        mask = risk_mask(risk)
        assert bool(mask[0, 0, 60, 60]) and bool(mask[0, 0, 60, 100])
        assert not bool(mask[1, 0, 60, 60]) and not bool(mask[1, 0, 60, 100]) and bool(mask[1, 0, 60, 80])

    def test_gradcheck(self):
        x = torch.rand(2, 1, 4, 5, dtype=torch.float64, requires_grad=True)
        assert gradcheck(lambda t: risk_map(t, torch.tensor([0.5, 0.8], dtype=torch.float64)), (x,))

    def test_exception(self):
        x = torch.rand(2, 1, 8, 8)
        with pytest.raises(ValueError, match="scale"):
            risk_map(x, 0.0)
        with pytest.raises(ValueError, match="scale"):
            risk_map(x, torch.tensor([0.1, -0.1]))
        with pytest.raises(ValueError, match="scale"):
            risk_map(x, torch.tensor([0.1, 0.1, 0.1]))
        with pytest.raises(ValueError, match="scale"):
            risk_map(x, float("nan"))
        with pytest.raises(ValueError, match="safe_distance"):
            risk_map(x, 0.1, safe_distance=0.0)
        with pytest.raises(ValueError, match="finite"):
            risk_map(torch.full((1, 1, 4, 4), float("nan")), 0.1)
        with pytest.raises(ValueError, match="shape"):
            risk_map(torch.rand(1, 2, 4, 4), 0.1)
        with pytest.raises(TypeError, match="scale"):
            risk_map(x, torch.tensor([1, 2]))


class TestRiskMask:
    def test_threshold_inclusive_and_exact(self):
        r = torch.tensor([1.7999, 1.8, 2.5], dtype=torch.float64).view(1, 1, 1, 3)
        assert risk_mask(r).tolist() == [[[[False, True, True]]]]
        r32 = r.float()  # float32(1.8) < 1.8: below the threshold
        assert risk_mask(r32).tolist() == [[[[False, False, True]]]]

    def test_exception(self):
        with pytest.raises(ValueError, match="threshold"):
            risk_mask(torch.zeros(1, 1, 2, 2), float("inf"))


class TestGlobalRisk:
    def test_matches_definition(self):
        rng = np.random.default_rng(3)
        m = rng.uniform(0, 1e-2, (2, 1, 10, 12))
        mask = rng.uniform(size=m.shape) < 0.3
        s = np.array([0.05, 0.2])
        got = global_risk(torch.tensor(m), torch.tensor(mask), torch.tensor(s))
        ref = [(m[b] * mask[b]).sum() / (10 * 12 * s[b] ** 2) for b in range(2)]
        np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12)

    def test_roi_denominator(self):
        m = torch.ones(1, 1, 4, 5, dtype=torch.float64)
        mask = torch.ones(1, 1, 4, 5, dtype=torch.bool)
        roi = torch.zeros(1, 1, 4, 5, dtype=torch.bool)
        roi[..., :2, :] = True
        assert float(global_risk(m, mask, 0.5, roi_mask=roi)) == pytest.approx(20 / (10 * 0.25))
        assert float(global_risk(m, mask, 0.5, roi_mask=torch.zeros_like(roi))) == 0.0

    def test_counts_people_in_violation_per_square_metre(self):
        # Two close people and one alone on a 200x200 canvas at 2 cm per pixel.
        pts = torch.tensor([[[50.0, 50.0], [70.0, 50.0], [160.0, 160.0]]], dtype=torch.float64)
        m = render_heatmap(pts, (200, 200))
        g = global_risk(m, risk_mask(risk_map(m, 0.02)), 0.02)
        assert float(g) == pytest.approx(2.0 / (200 * 200 * 0.02**2), rel=1e-6)

    def test_exception(self):
        m = torch.zeros(1, 1, 4, 4)
        with pytest.raises(TypeError, match="mask"):
            global_risk(m, torch.zeros(1, 1, 4, 4), 0.1)
        with pytest.raises(ValueError, match="mask"):
            global_risk(m, torch.zeros(1, 1, 4, 3, dtype=torch.bool), 0.1)
        with pytest.raises(ValueError, match="scale"):
            global_risk(m, torch.zeros(1, 1, 4, 4, dtype=torch.bool), -1.0)


class TestIndividualRisk:
    def test_reads_the_peak_pixels(self):
        pts = torch.tensor([[[50.0, 50.0], [70.0, 50.0], [160.0, 160.0]]], dtype=torch.float64)
        m = render_heatmap(pts, (200, 200))
        risk = risk_map(m, 0.02)
        vals = individual_risk(risk, heatmap_peaks(m))
        np.testing.assert_allclose(vals[0].numpy(), [2.0, 2.0, 1.0], atol=1e-9)
        np.testing.assert_allclose(individual_risk(risk, pts)[0].numpy(), [2.0, 2.0, 1.0], atol=1e-9)

    def test_exception(self):
        risk = torch.zeros(2, 1, 5, 5)
        with pytest.raises(ValueError, match="one point set per image"):
            individual_risk(risk, [torch.zeros(1, 2, dtype=torch.long)])
        with pytest.raises(ValueError, match="outside"):
            individual_risk(risk, [torch.tensor([[5, 0]]), torch.zeros(0, 2, dtype=torch.long)])


class TestViolatingPairs:
    @given(st.integers(0, 40), st.integers(0, 2**31 - 1))
    def test_matches_brute_force(self, n, seed):
        rng = np.random.default_rng(seed)
        p = rng.uniform(0, 8, (n, 2))
        pairs, dist = violating_pairs(torch.tensor(p))
        ref = [(i, j) for i in range(n) for j in range(i + 1, n) if np.hypot(*(p[i] - p[j])) < 1.5]
        assert [tuple(q) for q in pairs.tolist()] == ref
        np.testing.assert_allclose(dist.numpy(), [np.hypot(*(p[i] - p[j])) for i, j in ref], atol=1e-12)

    def test_strictly_closer_and_lists(self):
        p = torch.tensor([[0.0, 0.0], [1.5, 0.0], [0.0, 1.0]], dtype=torch.float64)
        out = violating_pairs([p, p[:1]], safe_distance=1.5)
        assert out[0][0].tolist() == [[0, 2]] and out[1][0].shape == (0, 2)

    def test_exception(self):
        with pytest.raises(ValueError, match="world_points"):
            violating_pairs(torch.zeros(3, 3))
        with pytest.raises(ValueError, match="finite"):
            violating_pairs(torch.tensor([[float("nan"), 0.0]]))


class TestIssue17:
    """Defects found by review (issue 17), each failing before its fix."""

    def test_empty_batch(self):
        # B = 0 raised MKL's "DFTI ERROR" from the FFT.
        out = risk_map(torch.zeros(0, 1, 8, 9), 0.1)
        assert out.shape == (0, 1, 8, 9)
        assert risk_map(torch.zeros(0, 1, 8, 9), torch.zeros(0) + 0.1).shape == (0, 1, 8, 9)
        mask = risk_mask(out)
        assert mask.shape == (0, 1, 8, 9)
        assert global_risk(out, mask, 0.1).shape == (0,)

    def test_negative_density_is_refused_by_global_risk(self):
        # A negative map gave R_g = -0.65 people per square metre.
        m = torch.zeros(1, 1, 4, 4, dtype=torch.float64)
        m[0, 0, 1, 1] = -1.0
        with pytest.raises(ValueError, match=r"bev_map must be non-negative .*, got a minimum of -1"):
            global_risk(m, torch.ones(1, 1, 4, 4, dtype=torch.bool), 0.1)


def test_risk_map_stays_linear_for_signed_maps():
    # risk_map is a convolution: a signed map (a difference of maps) keeps its sign, no clamp at 0.
    m = torch.zeros(1, 1, 5, 5, dtype=torch.float64)
    m[0, 0, 2, 2] = -1.0
    r = risk_map(m, 1.0, safe_distance=1.0)  # radius 1: the centre and its 4 neighbours
    assert float(r.sum()) == pytest.approx(-5.0, abs=1e-12)
    ref = np.zeros((5, 5))
    ref[2, 2] = ref[1, 2] = ref[3, 2] = ref[2, 1] = ref[2, 3] = -1.0
    np.testing.assert_allclose(r[0, 0].numpy(), ref, atol=1e-12)
