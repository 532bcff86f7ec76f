import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy import ndimage
from torch.autograd import gradcheck

from sdca_geom import GroundCamera, world_to_image
from sdca_geom.heatmaps import bev_points, heatmap_peaks, render_bev_map, render_heatmap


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


def brute_peaks(x: np.ndarray, nms_size: int, threshold: float) -> list[tuple[int, int]]:
    """scipy maximum filter (border = -inf), then one pixel per 8-connected plateau: its raster-first."""
    mx = ndimage.maximum_filter(x, size=nms_size, mode="constant", cval=-np.inf)
    cand = (x == mx) & (x > threshold)
    labels, n = ndimage.label(cand, structure=np.ones((3, 3)))
    out = []
    for k in range(1, n + 1):
        vs, us = np.nonzero(labels == k)  # raster order
        out.append((int(us[0]), int(vs[0])))
    return sorted(out, key=lambda p: (p[1], p[0]))


class TestHeatmapPeaks:
    def test_smoke(self, dtype):
        m = torch.zeros(2, 1, 7, 9, dtype=dtype)
        m[0, 0, 3, 4] = 1.0
        pk = heatmap_peaks(m)
        assert len(pk) == 2 and pk[0].dtype == torch.long
        assert pk[0].tolist() == [[4, 3]] and pk[1].shape == (0, 2)

    @pytest.mark.parametrize("seed", range(4))
    @pytest.mark.parametrize("nms_size", [3, 5, 7])
    def test_matches_scipy_with_ties(self, seed, nms_size):
        rng = np.random.default_rng(seed)
        # Coarse quantisation: many equal neighbours, plateaus of all shapes, maxima on the border.
        x = np.round(rng.uniform(0, 1, (3, 1, 23, 31)) * rng.choice([2, 4, 8]), 0) / 8
        got = heatmap_peaks(torch.tensor(x), nms_size=nms_size, threshold=0.1)
        for b in range(3):
            assert [tuple(p) for p in got[b].tolist()] == brute_peaks(x[b, 0], nms_size, 0.1)

    @pytest.mark.parametrize("seed", range(3))
    def test_matches_scipy_on_gaussian_mixtures(self, seed):
        size = (60, 80)
        pts = torch.tensor(_random_points(2, 25, size, seed, margin=3.0))
        m = render_heatmap(pts, size, sigma=2.0)
        got = heatmap_peaks(m)
        for b in range(2):
            assert [tuple(p) for p in got[b].tolist()] == brute_peaks(m[b, 0].numpy(), 5, 1e-3)

    def test_border_and_plateau(self):
        m = torch.zeros(1, 1, 6, 6)
        m[0, 0, 0, 0] = 2.0  # corner: kornia's nms2d would drop it
        m[0, 0, 4, 3:6] = 1.0  # a 3-pixel plateau touching the right border
        m[0, 0, 5, 2] = 1.0  # touches the plateau diagonally: same component
        assert heatmap_peaks(m)[0].tolist() == [[0, 0], [3, 4]]

    def test_equal_maxima_that_do_not_touch_are_two_peaks(self):
        m = torch.zeros(1, 1, 5, 9)
        m[0, 0, 2, 3] = m[0, 0, 2, 5] = 1.0
        assert heatmap_peaks(m)[0].tolist() == [[3, 2], [5, 2]]

    def test_threshold_is_strict_and_exact_in_float32(self):
        m = torch.zeros(1, 1, 5, 5, dtype=torch.float64)
        m[0, 0, 2, 2] = 1e-3
        assert len(heatmap_peaks(m)[0]) == 0  # exactly the threshold: not above it
        m32 = m.float()  # float32(1e-3) = 1.0000000475e-3 > 1e-3
        assert len(heatmap_peaks(m32)[0]) == 1 == len(heatmap_peaks(m32.double())[0])
        m32[0, 0, 2, 2] = torch.nextafter(torch.tensor(1e-3, dtype=torch.float32), torch.tensor(0.0))
        assert len(heatmap_peaks(m32)[0]) == 0 == len(heatmap_peaks(m32.double())[0])

    @given(st.integers(0, 2**31 - 1), st.integers(1, 8))
    def test_recovers_well_separated_points_within_half_a_pixel(self, seed, n):
        H, W = 70, 90
        rng = np.random.default_rng(seed)
        pts: list[np.ndarray] = []
        for _ in range(200):  # rejection sampling: disjoint supports (distance > 31 px)
            p = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5])
            if all(np.hypot(*(p - q)) > 31.5 for q in pts):
                pts.append(p)
            if len(pts) == n:
                break
        P = np.array(pts)
        m = render_heatmap(torch.tensor(P[None]), (H, W))
        got = heatmap_peaks(m)[0].double().numpy()
        assert len(got) == len(P)
        for p in P:
            d = np.abs(got - p).max(axis=1)
            assert d.min() <= 0.5 + 1e-9

    def test_exception(self):
        with pytest.raises(ValueError, match="heatmap"):
            heatmap_peaks(torch.zeros(1, 2, 4, 4))
        with pytest.raises(ValueError, match="nms_size"):
            heatmap_peaks(torch.zeros(1, 1, 4, 4), nms_size=4)
        with pytest.raises(ValueError, match="finite"):
            heatmap_peaks(torch.full((1, 1, 4, 4), float("nan")))
        with pytest.raises(TypeError, match="floating"):
            heatmap_peaks(torch.zeros(1, 1, 4, 4, dtype=torch.long))


def _cams(B=3):
    return GroundCamera.from_fov(
        torch.tensor([3.0, 8.0, 14.0][:B], dtype=torch.float64),
        torch.tensor([0.35, 0.6, 1.0][:B], dtype=torch.float64),
        (384, 512),
    )


def _world_people(cam: GroundCamera, bev_size, n, seed):
    """World points spread over the BEV canvas of each camera (uniform in BEV pixels)."""
    H, W = bev_size
    rng = np.random.default_rng(seed)
    uvb = torch.tensor(rng.uniform([10, 10], [W - 10, H - 10], (cam.batch_size, n, 2)))
    return cam.bev_to_world(uvb, bev_size), uvb


class TestBevPoints:
    def test_matches_the_geometry_core(self):
        cam = _cams()
        world, uvb = _world_people(cam, (384, 512), 7, seed=0)
        feet, front = world_to_image(world, *cam.as_tuple())
        assert bool(front.all())
        out = bev_points(feet, cam, (384, 512))
        np.testing.assert_allclose(out.bev.numpy(), uvb.numpy(), atol=1e-7)
        np.testing.assert_allclose(out.world.numpy(), world.numpy(), atol=1e-9)
        assert bool(out.valid.all())

    def test_above_the_horizon_and_padding_are_invalid(self):
        cam = _cams(1)
        feet = torch.tensor([[[256.0, 300.0], [256.0, -500.0], [float("nan"), 0.0]]], dtype=torch.float64)
        out = bev_points(feet, cam, (384, 512), valid=torch.tensor([2]))
        assert out.valid.tolist() == [[True, False, False]]

    def test_exception(self):
        with pytest.raises(TypeError, match="camera"):
            bev_points(torch.zeros(1, 2, 2), object(), (4, 4))
        with pytest.raises(ValueError, match="batch"):
            bev_points(torch.zeros(2, 2, 2, dtype=torch.float64), _cams(3), (4, 4))


class TestRenderBevMap:
    def test_is_render_heatmap_of_the_bev_points(self):
        cam = _cams()
        world, _ = _world_people(cam, (96, 128), 5, seed=1)
        feet, _ = world_to_image(world, *cam.as_tuple())
        m = render_bev_map(feet, cam, (96, 128))
        ref = render_heatmap(bev_points(feet, cam, (96, 128)).bev, (96, 128))
        np.testing.assert_allclose(m.numpy(), ref.numpy(), atol=1e-12)
        np.testing.assert_allclose(m.sum((1, 2, 3)).numpy(), 5.0, atol=1e-9)

    def test_known_world_positions_come_back_within_half_a_bev_pixel(self):
        # Scale correctness: people at known world positions, rendered from their image feet, recovered as
        # peaks and converted back to metres with each image's own scale.
        bev = (384, 512)
        cam = _cams()
        rng = np.random.default_rng(7)
        s = cam.bev_scale(bev[0])
        world_list = []
        for b in range(3):  # well separated on the BEV grid of each camera
            pts: list[np.ndarray] = []
            while len(pts) < 12:
                p = rng.uniform([20, 20], [bev[1] - 20, bev[0] - 20])
                if all(np.hypot(*(p - q)) > 32 for q in pts):
                    pts.append(p)
            world_list.append(cam[b].bev_to_world(torch.tensor(np.array(pts))[None], bev)[0])
        world = torch.stack(world_list)
        feet, _ = world_to_image(world, *cam.as_tuple())
        peaks = heatmap_peaks(render_bev_map(feet, cam, bev))
        for b in range(3):
            back = cam[b].bev_to_world(peaks[b][None].double(), bev)[0]
            d = torch.cdist(back, world[b]).amin(dim=0)
            assert len(peaks[b]) == 12
            assert float(d.max()) <= 0.5 * math.sqrt(2) * float(s[b]) + 1e-9
