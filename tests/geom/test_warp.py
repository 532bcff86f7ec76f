"""Tests of sdca_geom.warp: bev_warp, warp_homography, image_warp, bev_roi_mask and the modules.

References are independent of the code under test: the plain ``grid_sample`` path (grid built from the
public ``image_from_bev``), a numpy pinhole camera with explicit bilinear loops (``reference.py``),
Kornia's ``warp_perspective`` and exact properties (bilinear interpolation reproduces affine maps).
"""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st
from torch.autograd import gradcheck

import sdca_geom as g
from sdca_geom import _sampling as S_
from sdca_geom import warp as W_

from . import reference as ref

DEG = math.pi / 180
f64 = torch.float64


# ------------------------------------------------------------------------------------------------
# References.
# ------------------------------------------------------------------------------------------------


def grid_sample_warp(features, Hm, dsize):
    """The plain path: homogeneous grid from ``Hm`` (B, M, 3, 3), mask depth <= 0, grid_sample."""
    B, C, H, W = features.shape
    M = Hm.shape[1]
    Hd, Wd = dsize
    dt = features.dtype
    ys, xs = torch.meshgrid(torch.arange(Hd, dtype=dt), torch.arange(Wd, dtype=dt), indexing="ij")
    pts = torch.stack([xs, ys, torch.ones_like(xs)], -1)
    hom = torch.einsum("bmij,hwj->bmhwi", Hm.to(dt), pts)
    behind = hom[..., 2] <= 0
    w = torch.where(behind, torch.ones_like(hom[..., 2]), hom[..., 2])
    gx = 2 * (hom[..., 0] / w) / (W - 1) - 1
    gy = 2 * (hom[..., 1] / w) / (H - 1) - 1
    # -10 (normalised) is far outside: all four taps read the zero padding.
    gx = torch.where(behind, torch.full_like(gx, -10.0), gx).clamp(-10, 10)
    gy = torch.where(behind, torch.full_like(gy, -10.0), gy).clamp(-10, 10)
    grid = torch.stack([gx, gy], -1).reshape(B, M * Hd, Wd, 2)
    out = F.grid_sample(features, grid, align_corners=True, padding_mode="zeros")
    return out.reshape(B, C, M, Hd, Wd).permute(0, 2, 1, 3, 4)


def reference_bev_warp(features, h, th, fu, fv, uc, vc, planes, bev_size):
    Hm = g.image_from_bev(h, th, fu, fv, uc, vc, bev_size, planes)
    return grid_sample_warp(features, Hm, bev_size)


def bilinear_np(img, u, v):
    """Zero-padded bilinear read of img (C, H, W) at one point, explicit corners."""
    C, H, W = img.shape
    u0, v0 = math.floor(u), math.floor(v)
    out = np.zeros(C)
    for dv in (0, 1):
        for du in (0, 1):
            uu, vv = u0 + du, v0 + dv
            wt = (1 - abs(u - uu)) * (1 - abs(v - vv))
            if 0 <= uu < W and 0 <= vv < H:
                out += wt * img[:, vv, uu]
    return out


def _cam(B=3, seed=0, dtype=f64, scale=1 / 8):
    """CityUHK-X-like cameras for a stride-8 48x64 map of a 384x512 image."""
    gen = torch.Generator().manual_seed(seed)
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(B, generator=gen, dtype=dtype)
    fu = r(400.0, 560.0) * scale
    return dict(height=r(2.2, 16.0), pitch=r(10 * DEG, 65 * DEG), fu=fu, fv=fu * r(0.95, 1.05))


# ------------------------------------------------------------------------------------------------
# bev_warp.
# ------------------------------------------------------------------------------------------------


class TestBevWarp:
    def test_smoke_shapes_and_layout(self):
        f = torch.randn(2, 5, 12, 16)
        cam = _cam(2, dtype=torch.float32, scale=1 / 32)
        out = g.bev_warp(f, **cam, plane_heights=(0.0, 1.1, 1.8))
        assert out.shape == (2, 3, 5, 12, 16) and out.dtype == torch.float32
        # Documented layout: channels innermost; B * M merges into a channels-last 4-D view.
        assert out.stride(2) == 1
        assert out.reshape(6, 5, 12, 16).is_contiguous(memory_format=torch.channels_last)
        assert g.bev_warp(f, **cam, bev_size=(7, 9)).shape == (2, 1, 5, 7, 9)
        assert g.bev_warp(f, **cam, plane_heights=0.5).shape == (2, 1, 5, 12, 16)
        per_image = torch.tensor([[0.0, 1.0], [0.5, 1.5]])
        assert g.bev_warp(f, **cam, plane_heights=per_image).shape == (2, 2, 5, 12, 16)

    @settings(max_examples=30, deadline=None)
    @given(
        st.floats(0.5, 50.0),
        st.floats(1 * DEG, 90 * DEG),
        st.floats(20.0, 150.0),
        st.floats(0.8, 1.25),
        st.floats(-6.0, 6.0),
        st.floats(-6.0, 6.0),
        st.lists(st.floats(0.0, 3.0), min_size=1, max_size=4),
        st.tuples(st.integers(1, 30), st.integers(1, 30)),
        st.integers(0, 2**31 - 1),
    )
    def test_matches_grid_sample_float64(self, h, th, fu, ratio, duc, dvc, planes, bev, seed):
        # Poses over the CityUHK-X range and beyond (nadir, grazing), planes above the camera included.
        f = torch.randn(2, 3, 18, 24, dtype=f64, generator=torch.Generator().manual_seed(seed))
        args = (torch.tensor([h, 0.7 * h + 0.3], dtype=f64), torch.tensor([th, 0.5], dtype=f64))
        cam = (*args, fu, fu * ratio, 12.0 + duc, 9.0 + dvc)
        out = g.bev_warp(f, *cam, plane_heights=planes, bev_size=bev)
        expect = reference_bev_warp(f, *cam, planes, bev)
        torch.testing.assert_close(out, expect, rtol=0, atol=1e-10)

    @pytest.mark.parametrize("bev", [(48, 64), (30, 50), (64, 48)])
    def test_matches_reference_float32(self, bev):
        # float32 features and pose against the reference evaluated exactly (float64) on the same values:
        # within 1e-5. The float32 grid_sample path itself is off by up to ~1e-4 (float32 coordinates).
        gen = torch.Generator().manual_seed(1)
        f = torch.randn(3, 8, 48, 64, generator=gen)
        cam = _cam(3, seed=2, dtype=torch.float32)
        planes = [*g.HEAD_PLANE_HEIGHTS, 0.0]
        out = g.bev_warp(f, **cam, plane_heights=planes, bev_size=bev)
        c64 = [cam[k].double() for k in ("height", "pitch", "fu", "fv")]
        expect = reference_bev_warp(f.double(), *c64, 32.0, 24.0, planes, bev)
        assert out.dtype == torch.float32
        torch.testing.assert_close(out.double(), expect, rtol=0, atol=1e-5)
        assert (expect != 0).any() and (expect == 0).any()

    def test_matches_pinhole_brute_force(self):
        # Fully independent chain: BEV pixel -> world (x, y, h0) -> numpy pinhole -> explicit bilinear.
        rng = np.random.default_rng(3)
        f = torch.from_numpy(rng.standard_normal((1, 2, 10, 13)))
        h, th, fu, fv, uc, vc = 6.0, 0.55, 11.0, 12.0, 6.5, 5.0
        bev = (8, 9)
        planes = [0.0, 1.7, 6.0, 7.5]  # the last two: at and above the camera
        out = g.bev_warp(f, h, th, fu, fv, uc, vc, plane_heights=planes, bev_size=bev)[0].numpy()
        ub, vb = np.meshgrid(np.arange(bev[1]), np.arange(bev[0]))
        uvb = np.stack([ub.ravel(), vb.ravel()], 1).astype(float)
        xy, _ = ref.bev_to_world(uvb, h, th, fv, vc, bev)
        for m, h0 in enumerate(planes):
            uv, depth = ref.project(np.concatenate([xy, np.full((len(xy), 1), h0)], 1), h, th, fu, fv, uc, vc)
            for k in range(len(uvb)):
                e = bilinear_np(f[0].numpy(), *uv[k]) if depth[k] > 1e-9 else np.zeros(2)
                np.testing.assert_allclose(out[m, :, int(uvb[k, 1]), int(uvb[k, 0])], e, atol=1e-10)
        assert np.abs(out[0]).max() > 0

    def test_matches_kornia_warp_perspective_away_from_borders(self):
        from kornia.geometry.transform import warp_perspective

        f = torch.randn(2, 3, 48, 64, dtype=f64)
        cam = _cam(2, seed=4)
        bev = (48, 64)
        out = g.bev_warp(f, **cam, plane_heights=(0.0, 1.5), bev_size=bev)
        Hm = g.image_from_bev(*cam.values(), 32.0, 24.0, bev, [0.0, 1.5])
        interior = 0
        for m in range(2):
            # warp_perspective takes the source(image)->destination(BEV) map and inverts it itself.
            kw = warp_perspective(f, torch.linalg.inv(Hm[:, m]), bev, align_corners=True)
            ys, xs = torch.meshgrid(
                torch.arange(48.0, dtype=f64), torch.arange(64.0, dtype=f64), indexing="ij"
            )
            hom = torch.einsum("bij,hwj->bhwi", Hm[:, m], torch.stack([xs, ys, torch.ones_like(xs)], -1))
            u, v = hom[..., 0] / hom[..., 2], hom[..., 1] / hom[..., 2]
            keep = (hom[..., 2] > 0) & (u > 1) & (u < 62) & (v > 1) & (v < 46)
            keep = keep.unsqueeze(1).expand_as(kw)
            interior += int(keep.sum())
            torch.testing.assert_close(out[:, m][keep], kw[keep], rtol=0, atol=1e-9)
        assert interior > 1000

    def test_zero_where_not_in_front(self):
        # A steep camera at 2 m sees the ground behind its foot at the image bottom, so on planes at
        # 1.9 m, 2 m (through the camera) and 3 m (above it) part of the BEV grid lies behind the camera
        # (the ground plane is seen).
        # Ones in: zero wherever the numpy pinhole depth is <= 0, one where all taps are in the image.
        f = torch.ones(1, 1, 48, 64, dtype=f64)
        h, th, fu, fv = 2.0, 1.3, 56.0, 56.0
        planes = [0.0, 1.9, 2.0, 3.0]
        out = g.bev_warp(f, h, th, fu, fv, plane_heights=planes)[0, :, 0]
        ub, vb = np.meshgrid(np.arange(64), np.arange(48))
        uvb = np.stack([ub.ravel(), vb.ravel()], 1).astype(float)
        xy, _ = ref.bev_to_world(uvb, h, th, fv, 24.0, (48, 64))
        n_behind = n_seen = 0
        for m, h0 in enumerate(planes):
            uv, depth = ref.project(np.concatenate([xy, np.full((len(xy), 1), h0)], 1), h, th, fu, fv, 32, 24)
            behind = torch.from_numpy(depth.reshape(48, 64) <= 1e-12)
            seen = (depth > 1e-12) & (uv[:, 0] >= 0) & (uv[:, 0] <= 63) & (uv[:, 1] >= 0) & (uv[:, 1] <= 47)
            seen = torch.from_numpy(seen.reshape(48, 64))
            assert (out[m][behind] == 0).all()
            torch.testing.assert_close(out[m][seen], torch.ones_like(out[m][seen]), rtol=0, atol=1e-12)
            n_behind += int(behind.sum())
            n_seen += int(seen.sum())
        assert n_behind > 100 and n_seen > 100
        assert torch.isfinite(out).all()

    @pytest.mark.parametrize("planes", [(0.0,), (0.0, 1.2), (1.5, 1.8)])
    def test_gradcheck(self, planes):
        gen = torch.Generator().manual_seed(5)
        f = torch.randn(2, 2, 6, 7, dtype=f64, generator=gen, requires_grad=True)
        h = torch.tensor([4.0, 6.5], dtype=f64, requires_grad=True)
        th = torch.tensor([0.7, 0.45], dtype=f64, requires_grad=True)
        fu = torch.tensor([7.1, 6.3], dtype=f64, requires_grad=True)
        fv = torch.tensor([6.7, 7.4], dtype=f64, requires_grad=True)
        fn = lambda f, h, th, fu, fv: g.bev_warp(f, h, th, fu, fv, plane_heights=planes, bev_size=(5, 6))
        out = fn(f, h, th, fu, fv)
        assert (out != 0).float().mean() > 0.3  # the check looks at sampled pixels, not zero padding
        assert gradcheck(fn, (f, h, th, fu, fv), eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)

    @pytest.mark.slow
    def test_gradcheck_full_jacobian(self):
        f = torch.randn(1, 2, 5, 6, dtype=f64, requires_grad=True)
        pose = torch.tensor([4.0, 0.7, 6.0, 5.5], dtype=f64, requires_grad=True)
        fn = lambda f, p: g.bev_warp(
            f, p[0:1], p[1:2], p[2:3], p[3:4], plane_heights=(0.0, 1.6), bev_size=(4, 5)
        )
        assert gradcheck(fn, (f, pose), eps=1e-6, atol=1e-6, rtol=1e-5)

    def test_gradcheck_principal_point_and_plane_heights(self):
        f = torch.randn(1, 2, 6, 7, dtype=f64)
        uc = torch.tensor([3.4], dtype=f64, requires_grad=True)
        vc = torch.tensor([2.9], dtype=f64, requires_grad=True)
        ph = torch.tensor([0.3, 1.4], dtype=f64, requires_grad=True)
        fn = lambda uc, vc, ph: g.bev_warp(f, 5.0, 0.6, 6.8, 7.0, uc, vc, plane_heights=ph, bev_size=(5, 6))
        assert gradcheck(fn, (uc, vc, ph), eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)

    def test_gradients_match_grid_sample_path(self):
        # At a realistic size: every gradient equals autograd through the reference path.
        gen = torch.Generator().manual_seed(6)
        f = torch.randn(2, 4, 24, 32, dtype=f64, generator=gen)
        cam = {k: v / 2 if k in ("fu", "fv") else v for k, v in _cam(2, seed=7).items()}
        planes = (0.0, 1.3, 1.8)
        grads = []
        for fn in (
            lambda *a: g.bev_warp(*a, plane_heights=planes),
            lambda *a: reference_bev_warp(*a, 16.0, 12.0, planes, (24, 32)),
        ):
            leaves = [t.clone().requires_grad_() for t in (f, *cam.values())]
            out = fn(*leaves)
            out.backward(torch.cos(torch.arange(out.numel(), dtype=f64)).view_as(out))
            grads.append([t.grad for t in leaves])
        for a, b in zip(*grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)

    @settings(max_examples=40, deadline=None)
    @given(
        st.floats(-5.0, 60.0),
        st.floats(-1.0, 3.5),
        st.floats(1.0, 200.0),
        st.lists(st.floats(-1.0, 3.0), min_size=1, max_size=3),
        st.booleans(),
    )
    def test_finite_values_and_gradients_for_any_finite_pose(self, h, th, fu, planes, at_camera):
        # Predicted poses: pitch beyond [PITCH_MIN, pi/2], heights <= 0, camera at/below head planes.
        if at_camera:
            planes = [*planes, h]
        f = torch.randn(1, 3, 12, 16, dtype=torch.float32, requires_grad=True)
        leaves = [torch.tensor([v], requires_grad=True) for v in (h, th, fu, fu)]
        out = g.bev_warp(f, *leaves, plane_heights=planes)
        out.square().sum().backward()
        assert torch.isfinite(out).all()
        for t in (f, *leaves):
            assert t.grad is not None and torch.isfinite(t.grad).all()

    @pytest.mark.parametrize(
        ("pitch", "height"), [(0.0, 5.0), (1e-9, 5.0), (math.pi / 2, 5.0), (1.0, 0.0), (1.0, 1.8)]
    )
    def test_finite_at_the_edges_of_the_domain(self, pitch, height):
        f = torch.randn(1, 2, 12, 16, dtype=f64, requires_grad=True)
        h = torch.tensor([height], dtype=f64, requires_grad=True)
        th = torch.tensor([pitch], dtype=f64, requires_grad=True)
        out = g.bev_warp(f, h, th, 14.0, 14.0, plane_heights=g.HEAD_PLANE_HEIGHTS)
        out.sum().backward()
        assert torch.isfinite(out).all() and torch.isfinite(f.grad).all()
        assert torch.isfinite(h.grad).all() and torch.isfinite(th.grad).all()

    def test_documented_clamping(self):
        f = torch.randn(1, 2, 12, 16, dtype=f64)
        warp = lambda h, th: g.bev_warp(f, h, th, 14.0, 14.0, plane_heights=(0.0, 1.0))
        torch.testing.assert_close(warp(5.0, -0.3), warp(5.0, g.PITCH_MIN), rtol=0, atol=0)
        torch.testing.assert_close(warp(5.0, 2.0), warp(5.0, math.pi / 2), rtol=0, atol=0)
        torch.testing.assert_close(warp(-2.0, 0.6), warp(g.HEIGHT_MIN, 0.6), rtol=0, atol=0)
        th = torch.tensor([-0.3], dtype=f64, requires_grad=True)
        g.bev_warp(f, 5.0, th, 14.0, 14.0).sum().backward()
        assert th.grad.item() == 0.0  # clamped: no gradient, as torch.clamp

    def test_channels_last_and_noncontiguous_input(self):
        f = torch.randn(2, 6, 12, 16)
        cam = _cam(2, dtype=torch.float32, scale=1 / 32)
        base = g.bev_warp(f, **cam, plane_heights=(0.0, 1.6))
        cl = g.bev_warp(f.contiguous(memory_format=torch.channels_last), **cam, plane_heights=(0.0, 1.6))
        sliced = g.bev_warp(torch.randn(2, 12, 12, 16)[:, ::2] * 0 + f, **cam, plane_heights=(0.0, 1.6))
        assert torch.equal(base, cl) and torch.equal(base, sliced)

    @pytest.mark.parametrize(
        ("B", "K", "R", "dtype"),
        [
            (3, 32, 20, torch.float32),  # blocks of 16 along K (the channels)
            (2, 24, 16, torch.float64),  # blocks of 8 along K
            (2, 20, 48, torch.float32),  # 16 divides R only: blocks along R
            (2, 5, 7, torch.float32),  # neither: one permuted copy
            (1, 64, 6, torch.bfloat16),  # blocks of 32 two-byte values
        ],
    )
    @pytest.mark.parametrize("chunk_images", [None, 1, 2, "untiled"])  # one chunk; per image; 2 + rest
    def test_tiled_transpose_is_a_transpose(self, B, K, R, dtype, chunk_images, monkeypatch):
        # Tables that fit in cache take one permuted copy; the tiles are tested with that limit at 0.
        if chunk_images == "untiled":
            chunk_images = None
        else:
            monkeypatch.setattr(S_, "_TILED_MIN_BYTES", 0)
        x = torch.randn(B, K, R).to(dtype)
        x.view(-1)[::7] = float("nan")  # copies move bits: non-finite values stay where they are
        x.view(-1)[3::11] = float("inf")
        if chunk_images is not None:
            monkeypatch.setattr(S_, "_CHUNK_BYTES", chunk_images * K * R * x.element_size())
        got = S_._transpose_rows(x, B, R, K)
        expect = x.transpose(1, 2)
        assert got.is_contiguous() and got.shape == (B, R, K)
        assert torch.equal(got.isnan(), expect.isnan())
        assert torch.equal(torch.nan_to_num(got), torch.nan_to_num(expect))

    @pytest.mark.parametrize("C", [16, 6])  # tiled along the channels; along the pixels (H W = 192)
    def test_nchw_input_matches_channels_last_in_value_and_gradient(self, C):
        # NCHW input goes through the transposed table (_PixelRows), channels-last input through a view:
        # values and every gradient must be identical, and equal to the grid_sample reference.
        f = torch.randn(3, C, 12, 16, dtype=f64)
        cam = _cam(3, scale=1 / 32)
        planes = (0.0, 1.2, 1.7)
        c = (cam["height"], cam["pitch"], cam["fu"], cam["fv"], 8.0, 6.0)
        expect = reference_bev_warp(f, *c, planes, (12, 16))
        gout = torch.randn_like(expect)
        x = f.clone().requires_grad_()
        out = g.bev_warp(x, *c, plane_heights=planes)
        (out * gout).sum().backward()
        xc = f.contiguous(memory_format=torch.channels_last).requires_grad_()
        outc = g.bev_warp(xc, *c, plane_heights=planes)
        (outc * gout).sum().backward()
        torch.testing.assert_close(out, expect, atol=1e-10, rtol=0)
        assert torch.equal(out, outc) and torch.equal(x.grad, xc.grad)

    def test_table_workspace_is_reused_only_when_free(self, monkeypatch):
        # The NCHW table goes into a kept per-thread workspace (glibc's default malloc would fault in a
        # fresh mmap every call). It must be handed out again only when nothing else shares it: a graph
        # not yet run backward keeps its table, and both graphs' gradients stay those of the reference.
        monkeypatch.setattr(S_, "_WORKSPACE_MIN_BYTES", 1)
        S_._release_workspaces()
        f = torch.randn(2, 16, 12, 16, dtype=f64)
        cam = _cam(2, scale=1 / 32)
        c = (cam["height"], cam["pitch"], cam["fu"], cam["fv"], 8.0, 6.0)
        planes = (0.0, 1.5)
        t1 = S_._pixel_rows(f)
        ptr = t1.data_ptr()
        del t1
        t2 = S_._pixel_rows(f * 2)
        assert t2.data_ptr() == ptr  # free again: reused
        t3 = S_._pixel_rows(f * 3)
        assert t3.data_ptr() != ptr  # t2 still alive: a new table
        assert torch.equal(t2, (f * 2).permute(0, 2, 3, 1).reshape(-1, 16))
        del t2, t3
        x1, x2 = f.clone().requires_grad_(), (2 * f).requires_grad_()
        h1 = cam["height"].clone().requires_grad_()
        out1 = g.bev_warp(x1, h1, *c[1:], plane_heights=planes)  # its table saved for the backward
        out2 = g.bev_warp(x2, *c, plane_heights=planes)
        gout = torch.randn_like(out1)
        (out2 * gout).sum().backward()
        (out1 * gout).sum().backward()
        xr, hr = f.clone().requires_grad_(), cam["height"].clone().requires_grad_()
        (reference_bev_warp(xr, hr, *c[1:], planes, (12, 16)) * gout).sum().backward()
        torch.testing.assert_close(x1.grad, xr.grad, atol=1e-10, rtol=0)
        torch.testing.assert_close(x2.grad, xr.grad, atol=1e-10, rtol=0)  # linear in the features
        torch.testing.assert_close(h1.grad, hr.grad, atol=1e-8, rtol=1e-8)
        S_._release_workspaces()

    def test_table_workspace_made_in_inference_mode_serves_autograd(self, monkeypatch):
        # The kept table is written into by later calls: first made under inference_mode it must still
        # be an ordinary tensor (an inference tensor refuses in-place writes outside inference mode).
        monkeypatch.setattr(S_, "_WORKSPACE_MIN_BYTES", 1)
        S_._release_workspaces()
        f = torch.randn(2, 16, 12, 16, dtype=f64)
        cam = _cam(2, scale=1 / 32)
        with torch.inference_mode():
            a = g.bev_warp(f, **cam)
        x = f.clone().requires_grad_()
        b = g.bev_warp(x, **cam)
        b.sum().backward()
        assert torch.equal(a, b.detach()) and torch.isfinite(x.grad).all()
        torch.testing.assert_close(
            b.detach(), reference_bev_warp(f, *cam.values(), 8.0, 6.0, (0.0,), (12, 16)), atol=1e-10, rtol=0
        )
        S_._release_workspaces()

    def test_nchw_input_in_inference_mode(self):
        f = torch.randn(4, 16, 12, 16)
        cam = _cam(4, dtype=torch.float32, scale=1 / 32)
        with torch.inference_mode():
            out = g.bev_warp(f, **cam, plane_heights=(0.0, 1.5))
        expect = g.bev_warp(f.contiguous(memory_format=torch.channels_last), **cam, plane_heights=(0.0, 1.5))
        assert torch.equal(out, expect)

    @pytest.mark.parametrize("dtype", [f64, torch.float32])
    @pytest.mark.parametrize("int16_rows", [2**15 - 1, 0])  # the sort's 16-bit keys, or the indices'
    def test_table_gradient_equals_embedding_bags_own(self, dtype, int16_rows, monkeypatch):
        # _gather computes the table's gradient as a gather over the taps sorted by row; it must equal
        # embedding_bag's own backward and a brute-force scatter (repeated rows, unused rows, weight 0).
        monkeypatch.setattr(S_, "_INT16_ROWS", int16_rows)
        gen = torch.Generator().manual_seed(3)
        table = torch.randn(40, 5, dtype=dtype, generator=gen)
        idx = torch.randint(0, 30, (200, 4), generator=gen, dtype=torch.int32)  # rows 30-39 unused
        w = torch.rand(200, 4, dtype=dtype, generator=gen) * (torch.rand(200, 4, generator=gen) > 0.2)
        gout = torch.randn(200, 5, dtype=dtype, generator=gen)
        t1, w1 = table.clone().requires_grad_(), w.clone().requires_grad_()
        (S_._gather(idx, t1, w1) * gout).sum().backward()
        t2, w2 = table.clone().requires_grad_(), w.clone().requires_grad_()
        (F.embedding_bag(idx, t2, mode="sum", per_sample_weights=w2) * gout).sum().backward()
        brute = torch.zeros_like(table).index_add_(
            0, idx.reshape(-1).long(), (w[..., None] * gout[:, None]).reshape(-1, 5)
        )
        tol = dict(rtol=0, atol=1e-12 if dtype == f64 else 1e-5)
        torch.testing.assert_close(t1.grad, t2.grad, **tol)
        torch.testing.assert_close(t1.grad, brute, **tol)
        torch.testing.assert_close(w1.grad, w2.grad, **tol)  # ATen's sampled product (C <= 128)
        assert not t1.grad[30:].any()

    @pytest.mark.parametrize("k", [4, 3])  # a shift, or a division, for the output row of a tap
    def test_scatter_plan_is_a_stable_sort_of_the_taps(self, k, monkeypatch):
        # Against Python's stable sort: the same order for 16-bit keys and for the indices' own dtype,
        # every bag's taps in tap order, the output row of each tap, the bag starts.
        gen = torch.Generator().manual_seed(8)
        idx = torch.randint(0, 50, (300, k), generator=gen, dtype=torch.int32)
        flat = idx.reshape(-1).tolist()
        order = sorted(range(len(flat)), key=lambda i: flat[i])
        starts = [sum(r < b for r in flat) for b in range(60)]
        for int16_rows in (2**15 - 1, 0):
            monkeypatch.setattr(S_, "_INT16_ROWS", int16_rows)
            got = S_._scatter_plan(idx, 60)
            assert got.order.tolist() == order
            assert got.bags.tolist() == [i // k for i in order] and got.bags.dtype == idx.dtype
            assert got.offsets.tolist() == starts and got.offsets.dtype == idx.dtype

    @pytest.mark.parametrize("dtype", [f64, torch.float32])
    @pytest.mark.parametrize("channels", [5, 200])  # the sampled product; embedding_bag's kernel
    def test_tap_weight_gradient_is_the_tap_dot_products(self, dtype, channels):
        gen = torch.Generator().manual_seed(4)
        table = torch.randn(70, channels, dtype=dtype, generator=gen)
        idx = torch.randint(0, 70, (150, 4), generator=gen, dtype=torch.int32)
        wts = torch.rand(150, 4, dtype=dtype, generator=gen)
        grad = torch.randn(150, channels, dtype=dtype, generator=gen)
        expect = torch.einsum("nc,nkc->nk", grad, table[idx.long()])
        with torch.no_grad():
            got = S_._tap_dots(grad, table, idx, wts)
        torch.testing.assert_close(got, expect, rtol=0, atol=1e-12 if dtype == f64 else 2e-5)

    @staticmethod
    def _projection(row_shaped: bool, seed: int):
        # X, Y, w over 2 x 3 x 4 x 6 pixels of a 5 x 7 image: points inside, in the zero-padding bands,
        # past the clamp bounds, rows not in front (w <= 0, w at the threshold), X at u = -1 and u = W.
        gen = torch.Generator().manual_seed(seed)
        H, W = 5, 7
        shape = (2, 3, 4, 1 if row_shaped else 6)
        w = torch.rand(*shape, dtype=f64, generator=gen) * 2 + 0.5
        w[0, 1, 2], w[1, 2, 0] = -0.3, 0.0
        X = (torch.rand(2, 3, 4, 6, dtype=f64, generator=gen) * (W + 3) - 2) * w
        Y = (torch.rand(*shape, dtype=f64, generator=gen) * (H + 3) - 2) * w
        X[0, 0, 0, :2] = torch.tensor([-1.0, float(W)], dtype=f64) * w[0, 0, 0, 0]
        return X, Y, w, (H, W)

    @pytest.mark.parametrize("row_shaped", [True, False])  # the separable case's Y, w, or full ones
    @pytest.mark.parametrize("dtype", [f64, torch.float32])
    def test_projected_taps_gradient_in_closed_form_equals_autograds(self, row_shaped, dtype):
        # _ProjectedTaps's backward against autograd through the composed ops (_coords_at, then
        # _composed_weights), and the same indices and weights as _coords + _tap_table.
        X, Y, w, size = self._projection(row_shaped, 6)
        thr = 1e-9
        gen = torch.Generator().manual_seed(7)
        gw = torch.randn(X.numel(), 4, dtype=dtype, generator=gen)
        leaves1 = [t.clone().requires_grad_() for t in (X, Y, w)]
        idx, wts = S_._ProjectedTaps.apply(*leaves1, 2, size, dtype, torch.int32, thr)
        (wts * gw).sum().backward()
        leaves2 = [t.clone().requires_grad_() for t in (X, Y, w)]
        u, v = S_._coords_at(*leaves2, size, thr)
        (S_._composed_weights(u, v, 2, size, dtype, torch.int32) * gw).sum().backward()
        tol = dict(rtol=0, atol=1e-11 if dtype == f64 else 1e-5)
        for a, b in zip(leaves1, leaves2, strict=True):
            assert a.grad.dtype == f64 and a.grad.shape == a.shape
            torch.testing.assert_close(a.grad, b.grad, **tol)
        taps = S_._tap_table(*S_._coords_at(X, Y, w, size, thr), 2, size, dtype)
        assert torch.equal(idx, taps.idx) and torch.equal(wts.detach(), taps.wts)
        assert int(idx.min()) >= 0 and int(idx.max()) < 2 * 5 * 7

    def test_projected_taps_gradcheck(self):
        # float64 gradcheck and gradgradcheck (create_graph: the composed ops) on X, Y and w, with the
        # points moved off the integer lines and the clamp bounds, where floor and clamp jump.
        gen = torch.Generator().manual_seed(12)
        size = (5, 7)
        off = lambda *shape: 0.1 + 0.8 * torch.rand(*shape, generator=gen, dtype=f64)
        w = torch.rand(2, 3, 4, 1, generator=gen, dtype=f64) + 0.5  # in front, away from the threshold
        X = (torch.randint(-1, 7, (2, 3, 4, 6), generator=gen) + off(2, 3, 4, 6)) * w
        Y = (torch.randint(-1, 5, (2, 3, 4, 1), generator=gen) + off(2, 3, 4, 1)) * w
        fn = lambda a, b, c: S_._ProjectedTaps.apply(a, b, c, 2, size, f64, torch.int64, 1e-9)[1]
        ins = tuple(t.clone().requires_grad_() for t in (X, Y, w))
        assert torch.autograd.gradcheck(fn, ins)
        assert torch.autograd.gradgradcheck(fn, ins)

    @pytest.mark.parametrize("itype", [torch.int16, torch.int32, torch.int64])
    def test_bag_offsets_against_a_count(self, itype):
        # The binary search against a brute-force count, with empty bags at the start, in the middle
        # and at the end; offsets in the asked dtype.
        rows = torch.tensor([1, 1, 2, 2, 2, 5, 5, 6], dtype=itype)
        expect = [sum(int(r) < k for r in rows) for k in range(9)]
        for dtype in (None, torch.int32, torch.int64):
            got = S_._bag_offsets(rows, 9, dtype=dtype)
            assert got.dtype == (dtype or itype) and got.tolist() == expect

    @pytest.mark.parametrize("channels_last", [False, True])
    def test_second_derivatives_through_the_feature_gradient(self, channels_last):
        # d/dh <v, dL/df> and d2L/dh2 (float64 autograd with create_graph) against central differences;
        # the cross term d(dL/dh)/df is not supported and must raise, not silently vanish.
        gen = torch.Generator().manual_seed(5)
        f0 = torch.randn(2, 3, 12, 16, dtype=f64, generator=gen)
        if channels_last:
            f0 = f0.contiguous(memory_format=torch.channels_last)
        v = torch.randn(2, 3, 12, 16, dtype=f64, generator=gen)
        gout = torch.randn(2, 2, 3, 12, 16, dtype=f64, generator=gen)
        th = torch.tensor([0.6, 0.8], dtype=f64)
        warp = lambda f, h: g.bev_warp(f, h, th, 14.0, 14.0, plane_heights=(0.0, 1.5))

        def mixed(h):
            f = f0.clone().requires_grad_()
            (gf,) = torch.autograd.grad((warp(f, h) * gout).sum(), f, create_graph=True)
            return (gf * v).sum()

        def pose(h):
            (gh,) = torch.autograd.grad((warp(f0, h) * gout).sum(), h, create_graph=True)
            return gh.sum()

        h0, eps = torch.tensor([5.0, 7.0], dtype=f64), 1e-6
        for fn in (mixed, pose):
            h = h0.clone().requires_grad_()
            (d,) = torch.autograd.grad(fn(h), h)
            e = torch.eye(2, dtype=f64) * eps
            fd = [
                (fn((h0 + e[i]).requires_grad_()) - fn((h0 - e[i]).requires_grad_())) / (2 * eps)
                for i in range(2)
            ]
            torch.testing.assert_close(d, torch.stack(fd).detach(), rtol=1e-5, atol=1e-7)
        f = f0.clone().requires_grad_()
        h = h0.clone().requires_grad_()
        (gh,) = torch.autograd.grad((warp(f, h) * gout).sum(), h, create_graph=True)
        with pytest.raises(RuntimeError, match="second derivative of the pose gradient"):
            torch.autograd.grad(gh.sum(), f)

    def test_half_precision_features(self):
        f = torch.randn(1, 4, 12, 16)
        cam = _cam(1, dtype=torch.float32, scale=1 / 32)
        out = g.bev_warp(f.to(torch.bfloat16), **cam, plane_heights=(0.0, 1.5))
        assert out.dtype == torch.bfloat16
        expect = g.bev_warp(f, **cam, plane_heights=(0.0, 1.5))
        torch.testing.assert_close(out.float(), expect, atol=5e-2, rtol=2e-2)

    @pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
    def test_half_precision_gradient(self, dtype):
        # The feature gradient (sorted-gather scatter) in half precision, against float32's.
        cam = _cam(2, dtype=torch.float32, scale=1 / 32)
        f = torch.randn(2, 16, 12, 16)
        gout = torch.randn(2, 2, 16, 12, 16)
        xh, x32 = f.to(dtype).requires_grad_(), f.clone().requires_grad_()
        (g.bev_warp(xh, **cam, plane_heights=(0.0, 1.5)).float() * gout).sum().backward()
        (g.bev_warp(x32, **cam, plane_heights=(0.0, 1.5)) * gout).sum().backward()
        assert xh.grad.dtype == dtype
        torch.testing.assert_close(xh.grad.float(), x32.grad, atol=6e-2, rtol=3e-2)

    def test_exceptions(self):
        f = torch.randn(2, 3, 12, 16)
        cam = _cam(2, dtype=torch.float32, scale=1 / 32)
        with pytest.raises(ValueError, match="features"):
            g.bev_warp(f[0], **cam)
        with pytest.raises(TypeError, match="features"):
            g.bev_warp(torch.ones(2, 3, 12, 16, dtype=torch.int64), **cam)
        with pytest.raises(TypeError, match="features"):
            g.bev_warp(f.numpy(), **cam)
        with pytest.raises(ValueError, match="batch size"):
            g.bev_warp(torch.randn(3, 3, 12, 16), **cam)
        with pytest.raises(ValueError, match="plane_heights"):
            g.bev_warp(f, **cam, plane_heights=())
        with pytest.raises(ValueError, match="plane_heights"):
            g.bev_warp(f, **cam, plane_heights=torch.zeros(2, 0))
        for bad in [(0, 4), (4.0, 4), (4,), (1, 2, 3), "ab", (-1, 5)]:
            with pytest.raises(ValueError, match="bev_size"):
                g.bev_warp(f, **cam, bev_size=bad)
        with pytest.raises(TypeError, match="dtype"):
            g.bev_warp(f.double(), **cam)
        with pytest.raises(ValueError, match="height"):
            g.bev_warp(f, float("nan"), 0.5, 10.0, 10.0)
        with pytest.raises(ValueError, match="fu"):
            g.bev_warp(f, 5.0, 0.5, -10.0, 10.0)
        with pytest.raises(ValueError, match="plane_heights"):
            g.bev_warp(f, 5.0, 0.5, 10.0, 10.0, plane_heights=(0.0, float("inf")))
        with pytest.raises(ValueError, match="vc"):
            g.bev_warp(f, 5.0, 0.5, 10.0, 10.0, 8.0, -6.0)
        with pytest.raises(ValueError, match="homography"):
            g.bev_warp(f.double(), 5.0, 0.5, 1e200, 10.0)


# ------------------------------------------------------------------------------------------------
# warp_homography (the general path).
# ------------------------------------------------------------------------------------------------


class TestBevWarpPlan:
    @pytest.mark.parametrize("dtype", [f64, torch.float32, torch.bfloat16])
    @pytest.mark.parametrize("channels_last", [False, True])
    def test_equals_bev_warp_for_its_cameras(self, dtype, channels_last):
        # Per-image cameras (3 cameras, 3 frames), explicit principal point, BEV size and (B, M) planes.
        cam = _cam(3, dtype=torch.float32 if dtype == torch.bfloat16 else dtype, scale=1 / 32)
        planes = torch.tensor([[0.0, 1.2], [0.0, 1.5], [0.3, 1.8]], dtype=cam["height"].dtype)
        args = (cam["height"], cam["pitch"], cam["fu"], cam["fv"], 7.5, 6.5)
        f = torch.randn(3, 5, 12, 16).to(dtype)
        if channels_last:
            f = f.contiguous(memory_format=torch.channels_last)
        plan = g.bev_warp_plan((12, 16), *args, plane_heights=planes, bev_size=(10, 14))
        expect = g.bev_warp(f, *args, plane_heights=planes, bev_size=(10, 14))
        got = plan(f)
        assert got.shape == (3, 2, 5, 10, 14) and got.dtype == dtype
        assert torch.equal(got, expect) and torch.equal(plan(f), expect)  # the second call: kept taps
        assert got.permute(0, 1, 3, 4, 2).is_contiguous()  # bev_warp's layout

    def test_one_camera_applies_to_any_batch(self):
        # A fixed camera, a batch of frames: equal to bev_warp with the camera broadcast to the batch.
        plan = g.bev_warp_plan((12, 16), 6.0, 0.7, 14.0, 14.5, plane_heights=g.HEAD_PLANE_HEIGHTS)
        assert (plan.batch, plan.num_planes, plan.image_size, plan.bev_size) == (1, 8, (12, 16), (12, 16))
        for B in (1, 4):
            f = torch.randn(B, 3, 12, 16)
            expect = g.bev_warp(f, 6.0, 0.7, 14.0, 14.5, plane_heights=g.HEAD_PLANE_HEIGHTS)
            assert torch.equal(plan(f), expect)
        assert torch.equal(plan.to("cpu")(f), expect)
        assert "BEVWarpPlan(batch=1, num_planes=8" in repr(plan)

    def test_first_used_in_inference_mode_then_trained_through(self):
        # Taps kept from an inference-mode call must still serve a call that autograd records.
        plan = g.bev_warp_plan((12, 16), 6.0, 0.7, 14.0, 14.5, plane_heights=(0.0, 1.5))
        with torch.inference_mode():
            evaluated = plan(torch.randn(1, 3, 12, 16))  # B = 1: the kept taps are used as they are
        x = torch.randn(1, 3, 12, 16, requires_grad=True)
        plan(x).sum().backward()
        assert evaluated.shape == (1, 2, 3, 12, 16)
        assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0

    def test_int64_rows_past_the_int32_range(self, monkeypatch):
        # Tables past _INT32_ROWS rows are indexed with int64 (also where a one-camera plan spreads its
        # taps over a batch); lower the bar so that a small problem takes that path, values and gradients
        # unchanged.
        f = torch.randn(3, 4, 12, 16, dtype=f64)
        gout = torch.randn(3, 2, 4, 12, 16, dtype=f64)
        warp = lambda x: g.bev_warp(x, 6.0, 0.7, 14.0, 14.5, plane_heights=(0.0, 1.5))
        x0 = f.clone().requires_grad_()
        (warp(x0) * gout).sum().backward()
        plan = g.bev_warp_plan((12, 16), 6.0, 0.7, 14.0, 14.5, plane_heights=(0.0, 1.5))
        monkeypatch.setattr(S_, "_INT32_ROWS", 12 * 16 * 2)  # one frame fits, three do not
        assert plan._taps_for(f64)[0].dtype == torch.int32
        x1, x2 = f.clone().requires_grad_(), f.clone().requires_grad_()
        (warp(x1) * gout).sum().backward()
        (plan(x2) * gout).sum().backward()
        assert torch.equal(x1.grad, x0.grad) and torch.equal(x2.grad, x0.grad)
        seen = []
        gather = W_._gather_rows
        monkeypatch.setattr(W_, "_gather_rows", lambda f_, i, *a: seen.append(i.dtype) or gather(f_, i, *a))
        assert torch.equal(plan(f), warp(f)) and seen == [torch.int64]  # the plan's own indices widened

    @pytest.mark.parametrize("frames", [1, 3])  # the plan's own batch; one camera spread over 3 frames
    def test_kept_scatter_gives_the_same_gradient(self, frames, monkeypatch):
        # The table gradient's bags are sorted once per plan (and shifted per frame), not per backward;
        # the gradient equals bev_warp's, which sorts every time.
        calls = []
        plan_scatter = S_._scatter_plan
        monkeypatch.setattr(S_, "_scatter_plan", lambda *a: calls.append(1) or plan_scatter(*a))
        plan = g.bev_warp_plan((12, 16), 6.0, 0.7, 14.0, 14.5, plane_heights=(0.0, 1.5))
        gout = torch.randn(frames, 2, 5, 12, 16, dtype=f64)
        for _ in range(3):
            f = torch.randn(frames, 5, 12, 16, dtype=f64)
            x1, x2 = f.clone().requires_grad_(), f.clone().requires_grad_()
            (plan(x1) * gout).sum().backward()
            n_plan = len(calls)
            warp = g.bev_warp(x2, 6.0, 0.7, 14.0, 14.5, plane_heights=(0.0, 1.5))
            (warp * gout).sum().backward()
            assert torch.equal(x1.grad, x2.grad)
            del calls[n_plan:]  # bev_warp's own sort
        assert len(calls) == 1

    def test_gradient_reaches_the_features_only(self):
        cam = _cam(2, scale=1 / 32)
        h = cam["height"].clone().requires_grad_()
        plan = g.bev_warp_plan((12, 16), h, cam["pitch"], cam["fu"], cam["fv"], plane_heights=(0.0, 1.6))
        f = torch.randn(2, 4, 12, 16, dtype=f64)
        gout = torch.randn(2, 2, 4, 12, 16, dtype=f64)
        x1, x2 = f.clone().requires_grad_(), f.clone().requires_grad_()
        (plan(x1) * gout).sum().backward()
        warp = g.bev_warp(x2, cam["height"], cam["pitch"], cam["fu"], cam["fv"], plane_heights=(0.0, 1.6))
        (warp * gout).sum().backward()
        assert torch.equal(x1.grad, x2.grad) and h.grad is None
        assert gradcheck(lambda x: plan(x), (f[:, :2].clone().requires_grad_(),), eps=1e-6, atol=1e-8)

    def test_exceptions(self):
        plan = g.bev_warp_plan((12, 16), torch.tensor([5.0, 6.0]), 0.6, 14.0, 14.0)
        with pytest.raises(ValueError, match=r"spatial size \(12, 16\)"):
            plan(torch.randn(2, 3, 12, 15))
        with pytest.raises(ValueError, match="made for 2 cameras"):
            plan(torch.randn(3, 3, 12, 16))
        with pytest.raises(TypeError, match="floating-point"):
            plan(torch.zeros(2, 3, 12, 16, dtype=torch.int64))
        with pytest.raises(ValueError, match="at least one plane height"):
            g.bev_warp_plan((12, 16), 5.0, 0.6, 14.0, 14.0, plane_heights=())
        with pytest.raises(ValueError, match="image_size"):
            g.bev_warp_plan((12, 0), 5.0, 0.6, 14.0, 14.0)
        with pytest.raises(ValueError, match="fu"):
            g.bev_warp_plan((12, 16), 5.0, 0.6, -1.0, 14.0)
        with pytest.raises(ValueError, match="height"):
            g.bev_warp_plan((12, 16), float("nan"), 0.6, 14.0, 14.0)


class TestWarpHomography:
    def test_identity_and_shift(self):
        x = torch.randn(2, 3, 7, 9, dtype=f64)
        eye = torch.eye(3, dtype=f64).expand(2, 3, 3)
        assert torch.equal(g.warp_homography(x, eye, (7, 9)), x)
        shift = eye.clone()
        shift[:, 0, 2] = 2.0  # destination (x, y) reads source (x + 2, y)
        out = g.warp_homography(x, shift, (7, 9))
        assert torch.equal(out[..., :-2], x[..., 2:]) and (out[..., -2:] == 0).all()

    @settings(max_examples=25, deadline=None)
    @given(st.integers(0, 2**31 - 1), st.tuples(st.integers(1, 20), st.integers(1, 20)))
    def test_matches_grid_sample_for_arbitrary_homographies(self, seed, dsize):
        gen = torch.Generator().manual_seed(seed)
        x = torch.randn(2, 3, 11, 13, dtype=f64, generator=gen)
        Hm = torch.eye(3, dtype=f64) * torch.tensor([1.0, 1.0, 5.0], dtype=f64)
        Hm = Hm + 0.8 * torch.randn(2, 3, 3, 3, dtype=f64, generator=gen)
        Hm[..., 2, :2] *= 0.1  # mild perspective; some pixels still go behind (w <= 0)
        out = g.warp_homography(x, Hm, dsize)
        torch.testing.assert_close(out, grid_sample_warp(x, Hm, dsize), rtol=0, atol=1e-10)

    def test_matches_kornia_homography_warp(self):
        # Kornia's destination->source warp in pixel coordinates, where every w > 0 (Kornia ignores w).
        from kornia.geometry.transform import homography_warp

        gen = torch.Generator().manual_seed(11)
        x = torch.randn(2, 3, 20, 24, dtype=f64, generator=gen)
        Hm = torch.eye(3, dtype=f64) + 0.05 * torch.randn(2, 3, 3, dtype=f64, generator=gen)
        Hm[:, 2, :2] = 0.002 * torch.rand(2, 2, dtype=f64, generator=gen)
        out = g.warp_homography(x, Hm, (18, 22))
        kw = homography_warp(x, Hm, (18, 22), align_corners=True, normalized_coordinates=False)
        torch.testing.assert_close(out, kw, rtol=0, atol=1e-9)
        assert (out != 0).float().mean() > 0.5

    def test_min_depth(self):
        x = torch.ones(1, 1, 5, 5, dtype=f64)
        Hm = torch.eye(3, dtype=f64)[None].clone()
        Hm[0, 2, 1] = 1.0  # w = y + 1: rows y read at depth y + 1
        out = g.warp_homography(x, Hm, (5, 5), min_depth=2.5)[0, 0]
        assert (out[:2] == 0).all() and (out[2:, 0] == 1).all()

    def test_gradcheck(self):
        x = torch.randn(1, 2, 6, 7, dtype=f64, requires_grad=True)
        Hm = (torch.eye(3, dtype=f64) + 0.05 * torch.randn(1, 2, 3, 3, dtype=f64)).requires_grad_()
        fn = lambda x, Hm: g.warp_homography(x, Hm, (5, 6))
        assert gradcheck(fn, (x, Hm), eps=1e-6, atol=1e-6, fast_mode=True)

    def test_exceptions(self):
        x = torch.randn(2, 3, 7, 9)
        eye = torch.eye(3).expand(2, 3, 3)
        with pytest.raises(ValueError, match="homography"):
            g.warp_homography(x, torch.eye(3), (7, 9))
        with pytest.raises(ValueError, match="batch size"):
            g.warp_homography(x, torch.eye(3).expand(3, 3, 3), (7, 9))
        with pytest.raises(TypeError, match="dtype"):
            g.warp_homography(x, eye.double(), (7, 9))
        with pytest.raises(ValueError, match="dsize"):
            g.warp_homography(x, eye, (0, 9))
        with pytest.raises(ValueError, match="homography"):
            g.warp_homography(x, eye.unsqueeze(1)[:, :0], (7, 9))
        bad = eye.clone()
        bad[0, 0, 0] = float("nan")
        with pytest.raises(ValueError, match="homography"):
            g.warp_homography(x, bad, (7, 9))
        big = eye.double().clone()
        big[0, 0, 0] = 1e120
        with pytest.raises(ValueError, match="homography"):
            g.warp_homography(x.double(), big, (7, 9))


# ------------------------------------------------------------------------------------------------
# image_warp (BEV -> image).
# ------------------------------------------------------------------------------------------------


class TestImageWarp:
    def test_reproduces_affine_bev_maps_exactly(self):
        # Bilinear interpolation reproduces an affine map a + b u^B + c v^B exactly, so each image pixel
        # must receive that map evaluated at its BEV point, computed here with the numpy pinhole rays.
        h, th, fu, fv, uc, vc, h0 = 7.0, 0.25, 60.0, 62.0, 32.0, 24.0, 0.8  # horizon at row 8.2
        bev = (40, 56)
        vb, ub = torch.meshgrid(torch.arange(40.0, dtype=f64), torch.arange(56.0, dtype=f64), indexing="ij")
        maps = torch.stack([1.0 + 0.3 * ub - 0.2 * vb, -2.0 + 0.05 * ub + 0.7 * vb])[None]
        out = g.image_warp(maps, h, th, fu, fv, uc, vc, plane_height=h0, image_size=(48, 64))[0]
        iv, iu = np.meshgrid(np.arange(48.0), np.arange(64.0), indexing="ij")
        xy, t = ref.backproject_to_plane(np.stack([iu.ravel(), iv.ravel()], 1), h, th, fu, fv, uc, vc, h0)
        s = (2 * vc / bev[0]) * h / (math.sin(th) * (vc * math.cos(th) + fv * math.sin(th)))
        ubp = bev[1] / 2 - xy[:, 1] / s
        vbp = bev[0] / 2 - (xy[:, 0] - h / math.tan(th)) / s
        inside = (t > 0) & (ubp >= 0) & (ubp <= bev[1] - 1) & (vbp >= 0) & (vbp <= bev[0] - 1)
        expect = np.stack([1.0 + 0.3 * ubp - 0.2 * vbp, -2.0 + 0.05 * ubp + 0.7 * vbp])
        got = out.reshape(2, -1).numpy()
        assert inside.sum() > 500
        np.testing.assert_allclose(got[:, inside], expect[:, inside], atol=1e-9)
        # Above the horizon (rays that miss the plane) the picture is zero.
        assert (got[:, t <= 0] == 0).all() and (t <= 0).any()

    def test_shape_defaults_and_exceptions(self):
        maps = torch.rand(2, 3, 24, 32)
        out = g.image_warp(maps, torch.tensor([5.0, 9.0]), 0.6, 30.0, 30.0)
        assert out.shape == (2, 3, 24, 32) and torch.isfinite(out).all()
        assert g.image_warp(maps, 5.0, 0.6, 30.0, 30.0, image_size=(12, 20)).shape == (2, 3, 12, 20)
        with pytest.raises(ValueError, match="plane_height"):
            g.image_warp(maps, 5.0, 0.6, 30.0, 30.0, plane_height=5.0)
        with pytest.raises(ValueError, match="image_size"):
            g.image_warp(maps, 5.0, 0.6, 30.0, 30.0, image_size=(0, 3))
        with pytest.raises(ValueError, match="bev_maps"):
            g.image_warp(maps[0], 5.0, 0.6, 30.0, 30.0)

    def test_gradcheck(self):
        maps = torch.rand(1, 2, 6, 7, dtype=f64, requires_grad=True)
        h = torch.tensor([4.0], dtype=f64, requires_grad=True)
        th = torch.tensor([0.6], dtype=f64, requires_grad=True)
        fn = lambda m, h, th: g.image_warp(m, h, th, 6.5, 6.5, image_size=(6, 7))
        assert gradcheck(fn, (maps, h, th), eps=1e-6, atol=1e-6, fast_mode=True)


# ------------------------------------------------------------------------------------------------
# bev_roi_mask.
# ------------------------------------------------------------------------------------------------


class TestBevRoiMask:
    @pytest.mark.parametrize("h0", [0.0, 1.7])
    def test_mask_matches_point_map_and_warp_of_ones(self, h0):
        cam = _cam(2, seed=8, scale=1.0)
        uc, vc, isize, bev = 256.0, 192.0, (384, 512), (48, 64)
        mask, _ = g.bev_roi_mask(*cam.values(), uc, vc, isize, bev, plane_height=h0)
        vb, ub = torch.meshgrid(torch.arange(48.0, dtype=f64), torch.arange(64.0, dtype=f64), indexing="ij")
        pts = torch.stack([ub, vb], -1).reshape(1, -1, 2).expand(2, -1, -1)
        uv, front = g.bev_to_image(pts, *cam.values(), uc, vc, bev, plane_height=h0)
        inside = front & (uv[..., 0] >= 0) & (uv[..., 0] <= 511) & (uv[..., 1] >= 0) & (uv[..., 1] <= 383)
        assert torch.equal(mask.reshape(2, -1), inside)
        assert mask.any() and not mask.all()
        # Seen pixels are exactly those where the warp reads no zero padding.
        ones = torch.ones(2, 1, *isize, dtype=f64)
        warped = g.bev_warp(ones, *cam.values(), uc, vc, plane_heights=(h0,), bev_size=bev)[:, 0, 0]
        assert torch.equal(mask, warped > 1 - 1e-9)

    def test_outline_is_the_image_of_the_bev_rectangle(self):
        cam = _cam(1, seed=9, scale=1.0)
        bev = (48, 64)
        _, outlines = g.bev_roi_mask(*cam.values(), 256.0, 192.0, (384, 512), bev)
        corners = torch.tensor([[[0.0, 0.0], [63.0, 0.0], [63.0, 47.0], [0.0, 47.0]]], dtype=f64)
        uv, front = g.bev_to_image(corners, *cam.values(), 256.0, 192.0, bev)
        assert front.all()
        torch.testing.assert_close(outlines[0], uv[0], rtol=0, atol=1e-9)

    def test_outline_clipped_where_the_plane_is_behind_the_camera(self):
        # A steep camera whose bottom BEV rows lie behind its foot: on a plane just below the camera
        # the near part of the BEV rectangle is behind it; the outline keeps the part in front.
        h, th = torch.tensor([2.0], dtype=f64), torch.tensor([85 * DEG], dtype=f64)
        fu, fv, uc, vc = 300.0, 300.0, 256.0, 192.0
        bev = (48, 64)
        _, outlines = g.bev_roi_mask(h, th, fu, fv, uc, vc, (384, 512), bev, plane_height=1.95)
        poly = outlines[0]
        assert poly.shape[0] in (3, 4, 5) and torch.isfinite(poly).all()
        # Every vertex maps back to a BEV point in front of the camera, on the rectangle's boundary.
        Hbi = g.bev_from_image(h, th, fu, fv, uc, vc, bev, 1.95)[0]
        hom = torch.cat([poly, torch.ones(len(poly), 1, dtype=poly.dtype)], 1) @ Hbi.T
        assert (hom[:, 2] > 0).all()
        uvb = hom[:, :2] / hom[:, 2:]
        on_edge = (
            (uvb[:, 0].abs() < 1e-6)
            | ((uvb[:, 0] - 63).abs() < 1e-6)
            | (uvb[:, 1].abs() < 1e-6)
            | ((uvb[:, 1] - 47).abs() < 1e-6)
        )
        tol = 1e-6
        in_rect = (uvb[:, 0] > -tol) & (uvb[:, 0] < 63 + tol) & (uvb[:, 1] > -tol) & (uvb[:, 1] < 47 + tol)
        assert on_edge.all() and in_rect.all()
        Hib = g.image_from_bev(h, th, fu, fv, uc, vc, bev, 1.95)[0]
        depth_corners = Hib[2, 1] * torch.tensor([0.0, 47.0], dtype=f64) + Hib[2, 2]
        assert (depth_corners > 0).any() and (depth_corners <= 0).any()  # the case is really clipped

    def test_exceptions(self):
        with pytest.raises(ValueError, match="image_size"):
            g.bev_roi_mask(5.0, 0.5, 300.0, 300.0, 256.0, 192.0, (384,), (48, 64))
        with pytest.raises(ValueError, match="min_depth"):
            g.bev_roi_mask(5.0, 0.5, 300.0, 300.0, 256.0, 192.0, (384, 512), (48, 64), min_depth=0.0)


# ------------------------------------------------------------------------------------------------
# Modules.
# ------------------------------------------------------------------------------------------------


class TestModules:
    def test_bev_transform_equals_function(self):
        cam = g.GroundCamera.from_fov([6.0, 9.0], [0.5, 0.8], (384, 512)).scaled(1 / 8)
        f = torch.randn(2, 4, 48, 64)
        out = g.BEVTransform(plane_height=0.0)(f, cam)
        assert out.shape == (2, 4, 48, 64)
        assert torch.equal(out, g.bev_warp(f, *cam.as_tuple())[:, 0])
        assert g.BEVTransform(bev_size=(20, 30))(f, cam).shape == (2, 4, 20, 30)

    def test_group_transform_defaults_to_the_head_planes(self):
        assert g.HEAD_PLANE_HEIGHTS == (1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8)
        cam = g.GroundCamera.from_fov(7.0, 0.6, (384, 512)).scaled(1 / 8)
        f = torch.randn(1, 4, 48, 64)
        mod = g.GroupBEVTransform()
        out = mod(f, cam)
        assert out.shape == (1, 8, 4, 48, 64)
        assert torch.equal(out, g.bev_warp(f, *cam.as_tuple(), plane_heights=g.HEAD_PLANE_HEIGHTS))
        assert len(list(mod.parameters())) == 0 and "1.1" in repr(mod)

    def test_exceptions(self):
        with pytest.raises(ValueError, match="plane_heights"):
            g.GroupBEVTransform(plane_heights=())
        with pytest.raises(ValueError, match="bev_size"):
            g.BEVTransform(bev_size=(0, 3))
        with pytest.raises(TypeError, match="camera"):
            g.BEVTransform()(torch.randn(1, 2, 4, 4), (5.0, 0.5, 3.0, 3.0, 2.0, 2.0))

    def test_gradients_reach_the_camera(self):
        cam0 = g.GroundCamera.from_fov(7.0, 0.6, (384, 512)).scaled(1 / 8)
        h = torch.tensor([7.0], requires_grad=True)
        th = torch.tensor([0.6], requires_grad=True)
        cam = g.GroundCamera(h, th, *cam0.as_tuple()[2:])
        g.GroupBEVTransform((0.0, 1.5))(torch.randn(1, 3, 48, 64), cam).square().sum().backward()
        assert h.grad.abs() > 0 and th.grad.abs() > 0


def test_warp_module_all_is_exported():
    for name in W_.__all__:
        assert getattr(g, name) is getattr(W_, name)


# ------------------------------------------------------------------------------------------------
# A plane at or above the camera; out=; torch.compile.
# ------------------------------------------------------------------------------------------------


def _ramp(B=1, H=48, W=64, dtype=f64):
    """Channel 0: ones; channel 1: the image row index v (bilinear reads reproduce both exactly)."""
    v = torch.arange(H, dtype=dtype).view(1, 1, H, 1).expand(B, 1, H, W)
    return torch.cat([torch.ones(B, 1, H, W, dtype=dtype), v], 1).contiguous()


class TestPlaneAtOrAboveTheCamera:
    def test_plane_at_the_camera_height_repeats_the_horizon_row(self):
        # Every point of the plane z = h lies at the camera's height: ahead of the camera its depth is
        # positive and it projects onto the horizon row v_h = vc - fv tan(pitch) (pinhole, hand-derived).
        # The ramp's channel 1 / channel 0 is the row read: v_h wherever anything is read.
        h, th, fu, fv, vc = 5.0, 0.25, 56.0, 56.0, 24.0
        out = g.bev_warp(_ramp(), h, th, fu, fv, plane_heights=(h,))[0, 0]
        ones, rows = out[0], out[1]
        v_h = vc - fv * math.tan(th)
        read = ones > 0
        assert int(read.sum()) > 100  # not zero: the horizon row is inside the image here
        torch.testing.assert_close(rows[read], v_h * ones[read], rtol=0, atol=1e-9)
        assert (rows[~read] == 0).all()

    def test_plane_above_the_camera_is_seen_above_the_horizon(self):
        h, th, fu, fv, vc = 1.5, 0.25, 56.0, 56.0, 24.0
        out = g.bev_warp(_ramp(), h, th, fu, fv, plane_heights=(1.8,))[0, 0]
        read = out[0] > 0.5
        assert int(read.sum()) > 100
        assert (out[1][read] / out[0][read] < vc - fv * math.tan(th)).all()

    def test_horizon_outside_the_image_gives_zeros(self):
        # Pitched down 60 degrees with fv = 56: v_h = 24 - 97 < -1, so nothing of the plane is read.
        out = g.bev_warp(_ramp(), 5.0, math.pi / 3, 56.0, 56.0, plane_heights=(5.0,))
        assert (out == 0).all()


class TestOut:
    @pytest.mark.parametrize("piece_bytes", [1 << 23, 3000, 200])  # whole planes, rows of a plane, 1 row
    @pytest.mark.parametrize("channels_last", [False, True])
    def test_out_holds_the_result(self, piece_bytes, channels_last, monkeypatch):
        monkeypatch.setattr(S_, "_OUT_PIECE_BYTES", piece_bytes)
        f = torch.randn(3, 5, 12, 16, dtype=f64)
        if channels_last:
            f = f.contiguous(memory_format=torch.channels_last)
        cam = _cam(3, scale=1 / 32)
        planes = (0.0, 1.1, 1.8)
        ref_out = g.bev_warp(f, **cam, plane_heights=planes, bev_size=(10, 14))
        for out in (torch.full((3, 3, 5, 10, 14), 7.0, dtype=f64), torch.full_like(ref_out, 7.0)):
            got = g.bev_warp(f, **cam, plane_heights=planes, bev_size=(10, 14), out=out)
            assert got is out and torch.equal(out, ref_out)

    def test_plan_out_for_one_camera_and_for_a_batch(self, monkeypatch):
        monkeypatch.setattr(S_, "_OUT_PIECE_BYTES", 3000)
        f = torch.randn(3, 4, 12, 16)
        cam1 = dict(height=6.0, pitch=0.6, fu=14.0, fv=14.0)
        one = g.bev_warp_plan((12, 16), **cam1, plane_heights=(0.0, 1.5))
        out = torch.empty(3, 2, 4, 12, 16)
        assert one(f, out=out) is out
        assert torch.equal(out, g.bev_warp(f, **cam1, plane_heights=(0.0, 1.5)))
        cams = _cam(3, dtype=torch.float32, scale=1 / 32)
        many = g.bev_warp_plan((12, 16), **cams, plane_heights=(0.0, 1.5))
        many(f, out=out)
        assert torch.equal(out, g.bev_warp(f, **cams, plane_heights=(0.0, 1.5)))

    def test_out_in_half_precision(self):
        f = torch.randn(2, 4, 12, 16).to(torch.bfloat16)
        cam = _cam(2, dtype=torch.float32, scale=1 / 32)
        out = torch.empty(2, 1, 4, 12, 16, dtype=torch.bfloat16)
        assert torch.equal(g.bev_warp(f, **cam, out=out), g.bev_warp(f, **cam))

    def test_exceptions(self):
        f = torch.randn(2, 4, 12, 16)
        cam = _cam(2, dtype=torch.float32, scale=1 / 32)
        good = torch.empty(2, 1, 4, 12, 16)
        with pytest.raises(ValueError, match=r"out must have shape \(2, 1, 4, 12, 16\)"):
            g.bev_warp(f, **cam, out=torch.empty(2, 4, 12, 16))
        with pytest.raises(TypeError, match="out must have the features' dtype"):
            g.bev_warp(f, **cam, out=good.double())
        with pytest.raises(TypeError, match="out must be a tensor"):
            g.bev_warp(f, **cam, out=good.numpy())
        with pytest.raises(RuntimeError, match="out= does not support automatic differentiation"):
            g.bev_warp(f.requires_grad_(), **cam, out=good)
        h = cam["height"].clone().requires_grad_()
        with pytest.raises(RuntimeError, match="automatic differentiation"):
            g.bev_warp(f.detach(), h, cam["pitch"], cam["fu"], cam["fv"], out=good)
        with torch.no_grad():  # nothing is recorded: allowed
            g.bev_warp(f, h, cam["pitch"], cam["fu"], cam["fv"], out=good)
        plan = g.bev_warp_plan((12, 16), **cam)
        with pytest.raises(RuntimeError, match="automatic differentiation"):
            plan(f, out=good)
        with pytest.raises(ValueError, match="out must have shape"):
            plan(f.detach(), out=good[:1])


@pytest.mark.slow
class TestCompile:
    """``torch.compile(fullgraph=True)`` traces bev_warp, its backward and the plan without a graph break."""

    @staticmethod
    def _compile(fn):
        return torch.compile(fn, fullgraph=True, backend="aot_eager", dynamic=False)

    def test_bev_warp_forward_and_backward(self):
        cam = _cam(2, scale=1 / 32)
        h, th = cam["height"].requires_grad_(), cam["pitch"].requires_grad_()
        f = torch.randn(2, 3, 12, 16, dtype=f64, requires_grad=True)
        gout = torch.randn(2, 2, 3, 12, 16, dtype=f64)

        def fn(f, h, th):
            return g.bev_warp(f, h, th, cam["fu"], cam["fv"], plane_heights=(0.0, 1.5))

        grads = []
        for run in (fn, self._compile(fn)):
            out = run(f, h, th)
            grads.append((out, *torch.autograd.grad((out * gout).sum(), (f, h, th))))
        for a, b in zip(*grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
        explained = torch._dynamo.explain(fn)(f, h, th)
        assert explained.graph_break_count == 0, explained.break_reasons

    def test_bev_warp_value_checks_stay_in_the_graph(self):
        fn = self._compile(lambda f, h: g.bev_warp(f, h, 0.5, 14.0, 14.0))
        f = torch.randn(1, 2, 12, 16)
        fn(f, torch.tensor([5.0]))
        with pytest.raises(RuntimeError, match="camera arguments must be finite"):
            fn(f, torch.tensor([float("nan")]))

    @pytest.mark.parametrize("kept", [True, False])
    def test_plan_forward_and_backward(self, kept):
        plan = g.bev_warp_plan((12, 16), 6.0, 0.6, 14.0, 14.0, plane_heights=(0.0, 1.5))
        f = torch.randn(3, 4, 12, 16, requires_grad=True)
        if kept:  # taps and bags computed eagerly first, then read by the graph
            plan(f).sum().backward()
        fn = self._compile(lambda x: plan(x))
        out = fn(f)
        (gc,) = torch.autograd.grad(out.square().sum(), f)
        ref_out = g.bev_warp(f, 6.0, 0.6, 14.0, 14.0, plane_heights=(0.0, 1.5))
        (ge,) = torch.autograd.grad(ref_out.square().sum(), f)
        torch.testing.assert_close(out, ref_out, rtol=1e-6, atol=1e-6)
        torch.testing.assert_close(gc, ge, rtol=1e-5, atol=1e-5)


def _top_level_ops(fn, nested: bool = False) -> list[str]:
    """The ATen ops ``fn`` dispatches from Python (ops called inside other ATen ops left out unless
    ``nested``)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return [
        e.name
        for e in prof.events()
        if e.name.startswith("aten::")
        and (nested or e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))
    ]


class TestOverhead:
    """The small case is bound by the number of ops: keep the fixed work per call down (issue 16)."""

    def test_forward_under_autograd_runs_the_forward_only_gather(self):
        # embedding_bag with per-sample weights that require grad takes a recording path (3x slower at
        # B 1, C 64); the warp gathers on detached inputs and supplies both gradients itself.
        f = torch.randn(1, 8, 12, 16, requires_grad=True)
        cam = {k: v.float().requires_grad_() for k, v in _cam(1, scale=1 / 32).items()}
        ops = _top_level_ops(lambda: g.bev_warp(f, **cam, plane_heights=(0.0, 1.5)), nested=True)
        assert "aten::_embedding_bag_forward_only" in ops and "aten::_embedding_bag" not in ops

    def test_geometry_is_a_few_dozen_ops(self):
        # The camera check, clamps and the 9 planes' grid from the homography entries directly: 87 ops on
        # 2026-12-17 with the coefficients in floats (98 in tensor ops, 153 when the (B, M, 3, 3)
        # matrices were built, checked and applied).
        cam = _cam(1, dtype=torch.float32, scale=1 / 8)
        args = W_.CameraArgs(*cam.values(), None, None, (*g.HEAD_PLANE_HEIGHTS, 0.0))
        f = torch.randn(1, 4, 48, 64)
        with torch.no_grad():
            ops = _top_level_ops(lambda: W_._bev_geometry(f, (48, 64), (48, 64), args))
        assert len(ops) <= 95, len(ops)

    def test_grid_from_the_entries_equals_the_projected_homographies(self):
        # _bev_grid against _project(image_from_bev(...)), the matrices built and applied in full.
        cam = _cam(3, scale=1 / 8)
        planes = torch.tensor([[0.0, 1.2, 1.8], [0.5, 1.1, 9.0], [-1.0, 2.0, 3.0]], dtype=f64)
        c = W_._camera(None, W_.CameraArgs(*cam.values(), 30.0, 20.0, planes), (48, 64))
        got = W_._bev_grid(c, (40, 56))
        Hm = g.image_from_bev(c.height, c.pitch, c.fu, c.fv, c.uc, c.vc, (40, 56), planes)
        expect = S_._project(Hm, (40, 56))
        for a, b in zip(got[:3], expect, strict=True):
            assert a.shape == b.shape
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-9)

    @staticmethod
    def _camera_leaves(B: int, M: int, gen: torch.Generator, pitch=None):
        u = lambda lo, hi, *shape: lo + (hi - lo) * torch.rand(*(shape or (B,)), generator=gen, dtype=f64)
        th = u(W_.PITCH_MIN, math.pi / 2) if pitch is None else torch.full((B,), pitch, dtype=f64)
        # Plane heights up to 1.5 camera heights: planes above the camera too.
        h = u(0.5, 12.0)
        leaves = [
            h,
            th,
            u(5.0, 80.0),
            u(5.0, 80.0),
            u(-10.0, 40.0),
            u(1.0, 30.0),
            1.5 * h[:, None] * u(-1, 1, B, M),
        ]
        return [t.clone().requires_grad_() for t in leaves]

    def test_float_coefficients_equal_the_tensor_ops(self):
        # _CameraGrid (the CPU path: coefficients in Python floats) against _coefficients + _grid_rows (the
        # tensor ops autograd records, the path on accelerators and under torch.compile): values, and
        # gradients against autograd through the tensor ops.
        gen = torch.Generator().manual_seed(3)
        size = (40, 56)
        ins = self._camera_leaves(5, 3, gen)
        got = W_._CameraGrid.apply(*ins, size)
        expect = W_._grid_rows(*W_._coefficients(*ins, size), size)
        outs = [torch.randn(t.shape, generator=gen, dtype=f64) for t in expect]
        for a, b in zip(got, expect, strict=True):
            assert a.shape == b.shape
            torch.testing.assert_close(a, b, rtol=1e-15, atol=1e-12)  # libm's cos against ATen's
        ga = torch.autograd.grad(got, ins, outs)
        gb = torch.autograd.grad(expect, ins, outs)
        for a, b in zip(ga, gb, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11 * float(b.abs().max()))

    @settings(max_examples=40, deadline=None)
    @given(
        seed=st.integers(0, 2**31 - 1),
        pitch=st.one_of(st.none(), st.sampled_from([W_.PITCH_MIN, math.pi / 2])),  # and the ends
        planes=st.integers(1, 4),
        bev=st.tuples(st.integers(1, 9), st.integers(1, 9)),
    )
    def test_float_coefficient_gradients_over_the_pose_range(self, seed, pitch, planes, bev):
        # The closed-form reverse sweep against autograd through the tensor ops, over the whole pitch
        # range (both ends), heights, intrinsics, plane heights above and below the camera, BEV sizes.
        gen = torch.Generator().manual_seed(seed)
        ins = self._camera_leaves(2, planes, gen, pitch)
        got = W_._CameraGrid.apply(*ins, bev)
        outs = [torch.randn(t.shape, generator=gen, dtype=f64) for t in got]
        ga = torch.autograd.grad(got, ins, outs)
        gb = torch.autograd.grad(W_._grid_rows(*W_._coefficients(*ins, bev), bev), ins, outs)
        for a, b in zip(ga, gb, strict=True):
            assert torch.isfinite(a).all()
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9 * float(b.abs().max()))

    def test_float_coefficients_gradcheck(self):
        # float64 gradcheck, and gradgradcheck: under create_graph the backward runs the tensor ops.
        gen = torch.Generator().manual_seed(5)
        ins = tuple(self._camera_leaves(2, 2, gen))
        fn = lambda *a: W_._CameraGrid.apply(*a, (4, 5))
        assert torch.autograd.gradcheck(fn, ins)
        assert torch.autograd.gradgradcheck(fn, ins)

    def test_float_coefficients_check_the_entries(self):
        # The homography-entry check of the tensor ops holds on the float path: one clear ValueError.
        ins = [torch.tensor([v], dtype=f64) for v in (5.0, 0.5, 1e200, 10.0, 8.0, 6.0)]
        with pytest.raises(ValueError, match="entries below 1e\\+100"):
            W_._CameraGrid.apply(*ins, torch.zeros(1, 1, dtype=f64), (4, 5))

    def test_kept_ranges(self):
        # _steps: torch.arange's values, the same tensor again for the same range, at most _KEPT_STEPS
        # kept (the least recently used dropped), and ordinary tensors even when made in inference mode.
        S_._steps_kept.clear()
        with torch.inference_mode():
            a = S_._steps(10, 3, torch.int32, torch.device("cpu"))
        assert not a.is_inference() and torch.equal(a, torch.arange(0, 10, 3, dtype=torch.int32))
        assert S_._steps(10, 3, torch.int32, torch.device("cpu")) is a
        for n in range(S_._KEPT_STEPS + 3):
            S_._steps(100 + n, 1, torch.int64, torch.device("cpu"))
        assert len(S_._steps_kept) == S_._KEPT_STEPS
        assert S_._steps(10, 3, torch.int32, torch.device("cpu")) is not a  # dropped, made again

    def test_a_table_that_fits_in_cache_is_one_copy(self):
        # B 1, C 64, 48x64 (0.8 MiB): one permuted copy (2x faster there than the two tiled copies,
        # which win on tables past the cache); the 6 MiB table of B 2, C 256 keeps the tiles.
        small, large = torch.randn(1, 64, 3072), torch.randn(2, 256, 3072)
        ops = _top_level_ops(lambda: S_._transpose_rows(small, 1, 3072, 64))
        assert ops.count("aten::copy_") == 1, ops
        ops = _top_level_ops(lambda: S_._transpose_rows(large, 2, 3072, 256))
        assert ops.count("aten::copy_") == 2 * 2, ops  # two copies per chunk of ~4 MiB (one image)
        assert torch.equal(S_._transpose_rows(small, 1, 3072, 64), small.transpose(1, 2))


class TestDirectGather:
    """The gather written in place (``_bag_sum``: MKL's sparse-dense product) and its huge-page output."""

    @pytest.mark.parametrize("dtype", [torch.float32, f64])
    @pytest.mark.parametrize("itype", [torch.int32, torch.int64])
    def test_the_sparse_product_is_the_weighted_tap_sum(self, dtype, itype):
        if not S_._MKL:
            pytest.skip("this torch has no MKL")
        gen = torch.Generator().manual_seed(3)
        table = torch.randn(50, 7, dtype=dtype, generator=gen)
        idx = torch.randint(0, 50, (33, 4), generator=gen).to(itype)
        wts = torch.rand(33, 4, dtype=dtype, generator=gen)
        wts[::3, 1] = 0  # taps outside the image: weight 0 at a clamped row
        want = (table.double()[idx.long()] * wts.double()[..., None]).sum(1)  # independent: gather, sum
        out = torch.full((33, 7), float("nan"), dtype=dtype)
        assert S_._bag_sum(idx, table, wts, out) is out
        # to a few units of the last place of the sum of |terms| (cancellation makes relative errors large)
        scale = (table.double()[idx.long()].abs() * wts.double()[..., None]).sum(1)
        eps = torch.finfo(dtype).eps
        assert bool(((out.double() - want).abs() <= 4 * eps * scale).all())
        assert S_._bag_sum(idx[:0], table, wts[:0], out[:0]).shape == (0, 7)

    @staticmethod
    def _big():
        # an output of 9 planes x 256 channels x 64x64 float32 = 36 MiB: above _HUGE_MIN_BYTES
        f = torch.randn(1, 256, 64, 64, generator=torch.Generator().manual_seed(5))
        cam = _cam(1, dtype=torch.float32, scale=1 / 8)
        return f, {**cam, "plane_heights": (0.0, *g.HEAD_PLANE_HEIGHTS)}

    def test_a_large_fresh_output_is_written_in_place_and_equals_embedding_bags(self, monkeypatch):
        if not S_._MKL or S_._mincore() is None:
            pytest.skip("needs MKL and mincore")
        f, cam = self._big()
        monkeypatch.setattr(S_, "_mincore", lambda: lambda page: False)  # a fresh mapping, whatever malloc
        with torch.no_grad():
            ops = _top_level_ops(lambda: g.bev_warp(f, **cam), nested=True)
            direct = g.bev_warp(f, **cam)
        assert "aten::addmm" in ops and "aten::_embedding_bag_forward_only" not in ops
        monkeypatch.setattr(S_, "_mincore", lambda: lambda page: True)  # a resident heap block
        with torch.no_grad():
            ops = _top_level_ops(lambda: g.bev_warp(f, **cam), nested=True)
            bag = g.bev_warp(f, **cam)
        assert "aten::_embedding_bag_forward_only" in ops and "aten::addmm" not in ops
        torch.testing.assert_close(direct, bag, rtol=1e-6, atol=1e-6)
        # out= of the warp's own layout takes the in-place product too
        out = torch.empty_like(direct)
        with torch.no_grad():
            assert g.bev_warp(f, **cam, out=out) is out
        torch.testing.assert_close(out, bag, rtol=1e-6, atol=1e-6)
        monkeypatch.setattr(S_, "_MKL", False)  # without MKL: embedding_bag everywhere
        monkeypatch.setattr(S_, "_mincore", lambda: lambda page: False)
        with torch.no_grad():
            ops = _top_level_ops(lambda: g.bev_warp(f, **cam), nested=True)
        assert "aten::addmm" not in ops

    def test_the_gradients_of_the_in_place_path_are_those_of_embedding_bag(self, monkeypatch):
        if not S_._MKL:
            pytest.skip("needs MKL")
        f, cam = self._big()
        grads = []
        for fresh in (False, True):
            monkeypatch.setattr(S_, "_mincore", lambda fresh=fresh: lambda page: not fresh)
            x = f.clone().requires_grad_()
            h = cam["height"].clone().requires_grad_()
            out = g.bev_warp(x, h, cam["pitch"], cam["fu"], cam["fv"], plane_heights=cam["plane_heights"])
            out.square().sum().backward()
            grads.append((out.detach(), x.grad, h.grad))
        for a, b in zip(*grads, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)

    def test_a_fresh_output_is_kept_and_reused_only_when_nothing_holds_it(self, monkeypatch):
        # glibc's default malloc (a fresh mapping every call, here by mincore's word): the output is
        # kept; the next call writes into it only once the caller has dropped it and nothing of it is
        # saved by autograd; a live result is never overwritten; release_workspaces drops it.
        if not S_._MKL or S_._mincore() is None:
            pytest.skip("needs MKL and mincore")
        monkeypatch.setattr(S_, "_mincore", lambda: lambda page: False)
        g.release_workspaces()
        f, cam = self._big()
        with torch.no_grad():
            expect = g.bev_warp(f, **cam).clone()
            a = g.bev_warp(f, **cam)
            ptr = a.data_ptr()
            b = g.bev_warp(2 * f, **cam)  # a is alive: a fresh output, a untouched
            assert b.data_ptr() != ptr and torch.equal(a, expect)
            torch.testing.assert_close(b, 2 * expect, rtol=1e-6, atol=1e-5)
            del a, b
            c = g.bev_warp(f, **cam)  # b's storage is free now (the newest kept): reused
            assert torch.equal(c, expect)
            ptr_c = c.data_ptr()
            view = c[0, :1]  # a view keeps the storage in use
            del c
            d = g.bev_warp(f, **cam)
            assert d.data_ptr() != ptr_c and torch.equal(view, expect[0, :1])
            del d, view
        x = f.clone().requires_grad_()
        out = g.bev_warp(x, **cam)  # reuses a kept output under autograd too
        saved = out * 2.0  # autograd saves nothing of out here; the caller holds it
        with torch.no_grad():
            other = g.bev_warp(3 * f, **cam)
        assert other.data_ptr() != out.data_ptr() and torch.equal(out.detach(), expect)
        (out * saved).sum().backward()
        torch.testing.assert_close(saved.detach(), 2 * expect)
        del out, saved, other
        with torch.inference_mode():  # kept tensors are ordinary ones: written into under autograd later
            e = g.bev_warp(f, **cam)
            assert not e.is_inference() and torch.equal(e, expect)
        del e
        assert torch.equal(g.bev_warp(f.clone().requires_grad_(), **cam).detach(), expect)
        g.release_workspaces()
        assert not S_._workspaces.outputs and S_._workspaces.table is None

    def test_at_most_a_few_outputs_are_kept(self, monkeypatch):
        monkeypatch.setattr(S_, "_workspaces", threading.local())
        for n in range(S_._KEPT_OUTPUTS + 2):
            S_._keep_output(torch.empty(n + 1, 3))
        kept = S_._workspaces.outputs
        assert [k[0] for k in kept] == list(range(3, S_._KEPT_OUTPUTS + 3))  # the newest shapes
        t = torch.empty(4, 3)
        S_._keep_output(t)  # the newest of its shape replaces the older one
        assert len(kept) == S_._KEPT_OUTPUTS and kept[(4, 3, t.dtype, t.device)] is t
        like = torch.empty(0)
        v = S_._kept_output(4, 3, like)  # handed out as a view of the kept tensor
        assert v is not t and v.data_ptr() == t.data_ptr() and v.shape == (4, 3)
        assert S_._kept_output(4, 3, like) is None  # held by the caller (v)
        w = v[1:]
        del v
        assert S_._kept_output(4, 3, like) is None  # a view of it is still held (w)
        del w
        assert S_._kept_output(4, 3, like).data_ptr() == t.data_ptr()
        assert S_._kept_output(4, 3, torch.empty(0, dtype=f64)) is None  # another dtype

    def test_fresh_rows_advise_huge_pages_inside_their_own_pages(self, monkeypatch):
        calls = []
        monkeypatch.setattr(S_, "_madvise", lambda: lambda start, length: calls.append((start, length)) or 0)
        monkeypatch.setattr(S_, "_mincore", lambda: lambda page: False)
        like = torch.empty(0)
        n = S_._HUGE_MIN_BYTES // (4 * 64) + 3
        out = S_._fresh_rows(n, 64, like)
        assert out.shape == (n, 64) and out.dtype == torch.float32
        ((start, length),) = calls
        lo, hi = out.data_ptr(), out.data_ptr() + out.numel() * 4
        assert start % S_._PAGE == 0 and length % S_._PAGE == 0
        assert lo <= start < start + length <= hi and length >= hi - lo - 2 * S_._PAGE
        assert S_._fresh_rows(100, 64, like) is None  # small: from the heap
        monkeypatch.setattr(S_, "_mincore", lambda: lambda page: True)
        assert S_._fresh_rows(n, 64, like) is None  # resident: nothing to save
        monkeypatch.setattr(S_, "_mincore", lambda: None)
        assert S_._fresh_rows(n, 64, like) is None  # cannot tell: the ordinary path

    def test_mincore_tells_a_touched_page_from_an_untouched_one(self):
        resident = S_._mincore.__wrapped__()
        if resident is None:
            pytest.skip("no mincore here")
        t = torch.empty(S_._HUGE_MIN_BYTES // 4)  # a fresh mapping under glibc's default malloc
        first = -(-t.data_ptr() // S_._PAGE) * S_._PAGE
        t[(first - t.data_ptr()) // 4 :][:1].fill_(1.0)  # touch the first whole page
        assert resident(first) is True

    def test_huge_page_advice_is_accepted_by_this_kernel_or_declined_quietly(self):
        advise = S_._madvise.__wrapped__()  # uncached: what this machine offers
        if advise is None:
            pytest.skip("no transparent huge pages here")
        t = torch.empty(S_._HUGE_MIN_BYTES // 4)
        start = -(-t.data_ptr() // S_._PAGE) * S_._PAGE
        assert advise(start, 16 * S_._PAGE) in (0, -1)  # 0 where allowed; never raises
