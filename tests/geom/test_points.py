import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import sdca_geom as g

from . import reference as ref

DEG = math.pi / 180
F64 = torch.float64


def _t(x):
    return torch.tensor([x], dtype=F64)


class TestWorldImage:
    @given(st.floats(0.5, 50.0), st.floats(1 * DEG, 89 * DEG), st.floats(0.0, 0.9), st.integers(0, 2**31))
    def test_projection_and_back(self, h, th, frac, seed):
        fu, fv, uc, vc = 480.0, 470.0, 256.0, 192.0
        h0 = frac * h
        rng = np.random.default_rng(seed)
        x = rng.uniform(-3, 30, 40) * h
        y = rng.uniform(-20, 20, 40) * h
        pts = torch.tensor(np.stack([x, y], 1)[None], dtype=F64)
        uv, front = g.world_to_image(pts, _t(h), _t(th), fu, fv, uc, vc, plane_height=h0)
        uv_ref, depth = ref.project(
            np.concatenate([pts[0].numpy(), np.full((40, 1), h0)], 1), h, th, fu, fv, uc, vc
        )
        np.testing.assert_array_equal(front[0].numpy(), depth > 0)
        ok = depth > 1e-3 * h
        np.testing.assert_allclose(uv[0].numpy()[ok], uv_ref[ok], rtol=1e-9, atol=1e-7)
        xy, front2 = g.image_to_world(uv, _t(h), _t(th), fu, fv, uc, vc, plane_height=h0)
        assert front2[0][ok].all()
        np.testing.assert_allclose(xy[0].numpy()[ok], pts[0].numpy()[ok], rtol=1e-7, atol=1e-7 * h)

    def test_image_to_world_matches_ray_intersection_and_horizon(self):
        h, th, fu, fv, uc, vc = 6.0, 0.3, 500.0, 500.0, 256.0, 192.0
        # Rows above the horizon (v < vc - fv tan θ) see the sky: their ray misses the ground in front.
        v_hor = vc - fv * math.tan(th)
        uv = torch.tensor([[[100.0, v_hor + 5], [300.0, 380.0], [200.0, v_hor - 5], [10.0, 0.0]]], dtype=F64)
        xy, front = g.image_to_world(uv, _t(h), _t(th), fu, fv, uc, vc)
        assert front[0].tolist() == [True, True, False, False]
        xy_ref, t = ref.backproject_to_plane(uv[0].numpy(), h, th, fu, fv, uc, vc, 0.0)
        np.testing.assert_array_equal(t > 0, front[0].numpy())
        np.testing.assert_allclose(xy[0].numpy()[:2], xy_ref[:2], rtol=1e-10)

    def test_camera_below_plane(self):
        # A 1.8 m head plane seen from a camera at 1.5 m: only rays going up meet it in front.
        h, th = 1.5, 0.2
        uv = torch.tensor([[[256.0, 10.0], [256.0, 380.0]]], dtype=F64)
        _, front = g.image_to_world(uv, _t(h), _t(th), 400.0, 400.0, 256.0, 192.0, plane_height=1.8)
        assert front[0].tolist() == [True, False]
        world = torch.tensor([[[10.0, 0.0]]], dtype=F64)
        uvp, front = g.world_to_image(world, _t(h), _t(th), 400.0, 400.0, 256.0, 192.0, plane_height=1.8)
        assert front.item() is True and uvp[0, 0, 1] < 192.0  # above the image centre

    def test_points_behind_camera_are_flagged(self):
        world = torch.tensor([[[-50.0, 0.0], [20.0, 0.0]]], dtype=F64)
        uv, front = g.world_to_image(world, _t(5.0), _t(0.4), 400.0, 400.0, 256.0, 192.0)
        assert front[0].tolist() == [False, True]
        assert torch.isfinite(uv).all()

    def test_per_point_plane_heights(self):
        cam = g.GroundCamera.from_fov(
            torch.tensor([5.0, 9.0], dtype=F64), torch.tensor([0.4, 0.9], dtype=F64), (384, 512)
        )
        world = torch.tensor([[[10.0, 1.0], [14.0, -2.0], [7.0, 0.0]]] * 2, dtype=F64)
        heights = torch.tensor([[1.2, 1.7, 1.95], [1.1, 1.5, 1.8]], dtype=F64)
        uv, _ = cam.world_to_image(world, plane_height=heights)
        for b in range(2):
            for n in range(3):
                one, _ = cam[b].world_to_image(world[b : b + 1, n : n + 1], plane_height=float(heights[b, n]))
                torch.testing.assert_close(uv[b, n], one[0, 0])


class TestBev:
    @given(st.floats(0.5, 50.0), st.floats(1 * DEG, 89 * DEG), st.integers(0, 2**31))
    def test_round_trips(self, h, th, seed):
        size = (384, 512)
        rng = np.random.default_rng(seed)
        uvb = torch.tensor(np.stack([rng.uniform(0, 512, 25), rng.uniform(0, 384, 25)], 1)[None], dtype=F64)
        args = (_t(h), _t(th), 465.0, 468.0, 256.0, 192.0)
        xy = g.bev_to_world(uvb, _t(h), _t(th), 468.0, 192.0, size)
        xy_ref, _ = ref.bev_to_world(uvb[0].numpy(), h, th, 468.0, 192.0, size)
        np.testing.assert_allclose(xy[0].numpy(), xy_ref, rtol=1e-12, atol=1e-12 * h)
        torch.testing.assert_close(g.world_to_bev(xy, _t(h), _t(th), 468.0, 192.0, size), uvb)
        uv, front = g.bev_to_image(uvb, *args, size)
        back, front2 = g.image_to_bev(uv, *args, size)
        torch.testing.assert_close(back[front], uvb[front], rtol=1e-7, atol=1e-6)
        assert torch.equal(front, front2)

    def test_image_to_bev_equals_chain_through_world(self):
        cam = g.GroundCamera.from_fov(
            torch.tensor([8.0], dtype=F64), torch.tensor([0.6], dtype=F64), (384, 512)
        )
        uv = torch.tensor([[[100.0, 300.0], [256.0, 192.0], [500.0, 383.0]]], dtype=F64)
        for h0 in (0.0, 1.75):
            direct, _ = cam.image_to_bev(uv, (384, 512), plane_height=h0)
            xy, _ = cam.image_to_world(uv, plane_height=h0)
            chain = cam.world_to_bev(xy, (384, 512))
            torch.testing.assert_close(direct, chain)

    def test_camera_batch_of_one_broadcasts(self):
        pts = torch.rand(3, 5, 2, dtype=F64) * 100
        out = g.bev_to_world(pts, _t(5.0), _t(0.5), 400.0, 192.0, (384, 512))
        assert out.shape == (3, 5, 2)


class TestBadInput:
    def test_points_shape(self):
        with pytest.raises(ValueError, match=r"points must have shape \(B, N, 2\)"):
            g.world_to_image(torch.zeros(5, 2), 5.0, 0.5, 400.0, 400.0, 256.0, 192.0)
        with pytest.raises(TypeError, match="points must be a tensor"):
            g.world_to_image([[1.0, 2.0]], 5.0, 0.5, 400.0, 400.0, 256.0, 192.0)

    def test_batch_mismatch(self):
        with pytest.raises(ValueError, match="points have batch size 2 but the camera arguments have 3"):
            g.world_to_image(torch.zeros(2, 4, 2), torch.ones(3) * 5, 0.5, 400.0, 400.0, 256.0, 192.0)

    def test_plane_height_shape(self):
        with pytest.raises(ValueError, match=r"one height per point, shape \(B, N\)"):
            g.world_to_image(torch.zeros(2, 4, 2), 5.0, 0.5, 400.0, 400.0, 256.0, 192.0, torch.zeros(4))

    def test_integer_points(self):
        with pytest.raises(TypeError, match="points must be a floating-point tensor"):
            g.bev_to_world(torch.zeros(1, 4, 2, dtype=torch.long), 5.0, 0.5, 400.0, 192.0, (8, 8))


def test_dtype_preserved(dtype):
    pts = torch.rand(2, 3, 2, dtype=dtype) * 100
    uv, front = g.bev_to_image(pts, 5.0, 0.5, 400.0, 400.0, 256.0, 192.0, (96, 128))
    assert uv.dtype == dtype and front.dtype == torch.bool
