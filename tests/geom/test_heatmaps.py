import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch.autograd import gradcheck

from sdca_geom.heatmaps import render_heatmap


def brute_heatmap(points: np.ndarray, valid: np.ndarray, size, sigma: float) -> np.ndarray:
    """The definition written out with loops over people and every pixel of the map (float64)."""
    H, W = size
    B, N = valid.shape
    out = np.zeros((B, 1, H, W))
    vv, uu = np.mgrid[0:H, 0:W].astype(np.float64)
    for b in range(B):
        for j in range(N):
            if not valid[b, j]:
                continue
            u, v = points[b, j]
            if not (-0.5 <= u < W - 0.5 and -0.5 <= v < H - 0.5):
                continue
            r2 = (uu - u) ** 2 + (vv - v) ** 2
            g = np.where(r2 <= (3 * sigma) ** 2, np.exp(-r2 / (2 * sigma**2)), 0.0)
            out[b, 0] += g / g.sum()
    return out


def _random_points(B, N, size, seed, margin=20.0):
    rng = np.random.default_rng(seed)
    H, W = size
    u = rng.uniform(-margin, W + margin, (B, N))
    v = rng.uniform(-margin, H + margin, (B, N))
    return np.stack([u, v], -1)


class TestRenderHeatmap:
    def test_smoke(self, dtype):
        pts = torch.tensor([[[10.3, 20.7], [100.0, 50.0]]], dtype=dtype)
        m = render_heatmap(pts, (64, 128))
        assert m.shape == (1, 1, 64, 128) and m.dtype == dtype
        assert float(m.sum()) == pytest.approx(2.0, abs=1e-5)

    @pytest.mark.parametrize("sigma", [5.0, 2.0, 0.7, 3.3])
    def test_matches_brute_force(self, sigma):
        size = (40, 56)
        pts = _random_points(3, 12, size, seed=int(sigma * 10))
        valid = np.random.default_rng(1).uniform(size=(3, 12)) < 0.8
        pts_t = torch.tensor(pts)
        pts_t[~torch.tensor(valid)] = float("nan")  # padding may hold anything
        got = render_heatmap(pts_t, size, sigma=sigma, valid=torch.tensor(valid))
        ref = brute_heatmap(pts, valid, size, sigma)
        np.testing.assert_allclose(got.numpy(), ref, rtol=0, atol=1e-12)

    def test_counts_equal_mask(self):
        size = (30, 30)
        pts = torch.tensor(_random_points(2, 5, size, seed=3, margin=0.0))
        counts = torch.tensor([3, 0])
        mask = torch.arange(5)[None] < counts[:, None]
        np.testing.assert_array_equal(
            render_heatmap(pts, size, valid=counts).numpy(), render_heatmap(pts, size, valid=mask).numpy()
        )
        assert float(render_heatmap(pts, size, valid=counts)[1].abs().sum()) == 0.0

    def test_float32_close_to_float64(self):
        size = (48, 64)
        pts = torch.tensor(_random_points(2, 30, size, seed=5))
        m64 = render_heatmap(pts, size)
        m32 = render_heatmap(pts.float(), size)
        np.testing.assert_allclose(m32.double().numpy(), m64.numpy(), rtol=0, atol=2e-7)

    def test_kernel_support_is_the_31x31_disc(self):
        m = render_heatmap(torch.tensor([[[40.0, 30.0]]], dtype=torch.float64), (61, 81))[0, 0]
        nz = torch.nonzero(m)
        dv, du = nz[:, 0] - 30, nz[:, 1] - 40
        assert int(dv.abs().max()) == 15 and int(du.abs().max()) == 15
        # Exactly the lattice points of the closed disc of radius 15.
        lattice = sum(1 for a in range(-15, 16) for b in range(-15, 16) if a * a + b * b <= 225)
        assert len(nz) == lattice
        assert bool(((dv**2 + du**2) <= 225).all())
        # Peak value of a centred Gaussian: 1 / (sum of the truncated kernel).
        k = sum(
            math.exp(-(a * a + b * b) / 50.0)
            for a in range(-15, 16)
            for b in range(-15, 16)
            if a * a + b * b <= 225
        )
        assert float(m[30, 40]) == pytest.approx(1.0 / k, rel=1e-12)

    @given(st.floats(15.5, 48.5), st.floats(15.5, 32.5))
    def test_subpixel_centre_is_the_centroid(self, u, v):
        # Far from the border the centroid is the exact centre, up to the small asymmetry of the lattice
        # points inside the truncation disc (< 4e-3 px at sigma = 5); a centre truncated to the pixel
        # grid would be off by up to 0.5 px.
        m = render_heatmap(torch.tensor([[[u, v]]], dtype=torch.float64), (48, 64))[0, 0]
        vv, uu = torch.meshgrid(torch.arange(48.0), torch.arange(64.0), indexing="ij")
        vv, uu = vv.double(), uu.double()
        assert float((m * uu).sum()) == pytest.approx(u, abs=5e-3)
        assert float((m * vv).sum()) == pytest.approx(v, abs=5e-3)

    @given(st.integers(0, 2**31 - 1), st.floats(0.3, 8.0))
    def test_sum_is_the_number_of_people_inside(self, seed, sigma):
        size = (20, 33)
        pts = torch.tensor(_random_points(2, 10, size, seed, margin=4.0))
        m = render_heatmap(pts, size, sigma=sigma)
        u, v = pts[..., 0], pts[..., 1]
        inside = ((u >= -0.5) & (u < size[1] - 0.5) & (v >= -0.5) & (v < size[0] - 0.5)).sum(1)
        np.testing.assert_allclose(m.sum((1, 2, 3)).numpy(), inside.double().numpy(), atol=1e-9)
        assert bool((m >= 0).all())

    def test_inside_is_half_open_in_the_pixel_centre_convention(self):
        H, W = 10, 12
        cases = {
            (-0.5, 5.0): 1.0,
            (W - 0.5, 5.0): 0.0,
            (-0.5 - 1e-9, 5.0): 0.0,
            (W - 0.5 - 1e-9, 5.0): 1.0,
            (3.0, -0.5): 1.0,
            (3.0, H - 0.5): 0.0,
        }
        for (u, v), expected in cases.items():
            m = render_heatmap(torch.tensor([[[u, v]]], dtype=torch.float64), (H, W))
            assert float(m.sum()) == pytest.approx(expected, abs=1e-12), (u, v)

    def test_gradcheck(self):
        pts = torch.tensor([[[3.3, 4.6], [9.7, 2.2]], [[0.2, 7.9], [5.5, 5.1]]], dtype=torch.float64)
        pts.requires_grad_(True)
        assert gradcheck(lambda p: render_heatmap(p, (9, 12), sigma=1.3), (pts,), eps=1e-6, atol=1e-6)

    def test_gradient_ignores_padding(self):
        pts = torch.tensor([[[3.3, 4.6], [float("nan"), 1.0]]], dtype=torch.float64, requires_grad=True)
        render_heatmap(pts, (9, 12), valid=torch.tensor([1])).pow(2).sum().backward()
        assert bool(torch.isfinite(pts.grad).all()) and float(pts.grad[0, 1].abs().sum()) == 0.0

    def test_empty(self):
        assert render_heatmap(torch.zeros(2, 0, 2), (5, 6)).shape == (2, 1, 5, 6)
        assert float(render_heatmap(torch.zeros(2, 0, 2), (5, 6)).abs().sum()) == 0.0

    def test_exception(self):
        ok = torch.zeros(1, 2, 2)
        with pytest.raises(ValueError, match="points"):
            render_heatmap(torch.zeros(2, 2), (5, 5))
        with pytest.raises(TypeError, match="floating"):
            render_heatmap(torch.zeros(1, 2, 2, dtype=torch.long), (5, 5))
        with pytest.raises(ValueError, match="size"):
            render_heatmap(ok, (5, 0))
        with pytest.raises(ValueError, match="sigma"):
            render_heatmap(ok, (5, 5), sigma=0.1)
        with pytest.raises(ValueError, match="finite"):
            render_heatmap(torch.tensor([[[float("nan"), 1.0]]]), (5, 5))
        with pytest.raises(ValueError, match="counts"):
            render_heatmap(ok, (5, 5), valid=torch.tensor([3]))
        with pytest.raises(ValueError, match="mask"):
            render_heatmap(ok, (5, 5), valid=torch.ones(1, 3, dtype=torch.bool))
        with pytest.raises(TypeError, match="valid"):
            render_heatmap(ok, (5, 5), valid=torch.ones(1, 2))
