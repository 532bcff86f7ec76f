import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch.autograd import gradcheck

import sdca_geom as g
from sdca_geom import homography as H_

from . import reference as ref

DEG = math.pi / 180

# Whole documented pose range (hypothesis), plus intrinsics around a 384x512 CityUHK-X image.
pitches = st.floats(1 * DEG, 89 * DEG)
heights = st.floats(0.5, 50.0)
focals = st.floats(100.0, 2000.0)
centres = st.floats(10.0, 800.0)
bev_sizes = st.tuples(st.integers(8, 600), st.integers(8, 800))


def _cam(B=3, dtype=torch.float64, seed=0):
    gen = torch.Generator().manual_seed(seed)
    r = lambda lo, hi: lo + (hi - lo) * torch.rand(B, generator=gen, dtype=dtype)
    return dict(
        height=r(2.2, 16.0),
        pitch=r(10 * DEG, 65 * DEG),
        fu=r(300.0, 700.0),
        fv=r(300.0, 700.0),
        uc=r(200.0, 300.0),
        vc=r(150.0, 250.0),
    )


def _apply(Hm: torch.Tensor, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    Hn = Hm.detach().numpy()
    hom = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ Hn.T
    return hom[:, :2] / hom[:, 2:], hom[:, 2]


class TestImageFromWorld:
    @given(heights, pitches, focals, focals, centres, centres, st.floats(0.0, 0.95), st.integers(0, 2**31))
    def test_matches_full_pinhole_projection(self, h, th, fu, fv, uc, vc, plane_frac, seed):
        h0 = plane_frac * h  # planes below the camera
        Hm = g.image_from_world(
            torch.tensor(h, dtype=torch.float64), torch.tensor(th, dtype=torch.float64), fu, fv, uc, vc, h0
        )[0]
        rng = np.random.default_rng(seed)
        hp = h - h0
        # World points in front of the camera (depth > 0) on the plane z = h0, over a wide area.
        x = hp * math.tan(math.pi / 2 - th) * rng.uniform(0.2, 4.0, 20)
        y = rng.uniform(-3, 3, 20) * (x + hp)
        pts = np.stack([x, y], 1)
        uv, w = _apply(Hm, pts)
        uv_ref, depth = ref.project(np.concatenate([pts, np.full((20, 1), h0)], 1), h, th, fu, fv, uc, vc)
        np.testing.assert_allclose(uv, uv_ref, rtol=0, atol=1e-9 * max(1.0, np.abs(uv_ref).max() / 1e3))
        # The third homogeneous coordinate is the depth along the optical axis.
        np.testing.assert_allclose(w, depth, rtol=1e-12, atol=1e-12 * hp)

    def test_matches_kornia_pinhole_camera(self):
        from kornia.geometry.camera import PinholeCamera

        h, th, fu, fv, uc, vc = 7.0, 0.6, 500.0, 480.0, 256.0, 192.0
        R = torch.tensor(ref.rotation_world_to_camera(th), dtype=torch.float64)
        t = -R @ torch.tensor([0.0, 0.0, h], dtype=torch.float64)
        ext = torch.eye(4, dtype=torch.float64)
        ext[:3, :3], ext[:3, 3] = R, t
        K = torch.eye(4, dtype=torch.float64)
        K[0, 0], K[1, 1], K[0, 2], K[1, 2] = fu, fv, uc, vc
        one = torch.ones(1, dtype=torch.float64)
        cam = PinholeCamera(K[None], ext[None], 384 * one, 512 * one)
        pts = torch.tensor([[12.0, 3.0, 0.0], [20.0, -5.0, 0.0], [8.0, 0.5, 0.0]], dtype=torch.float64)
        uv_k = cam.project(pts[None])[0]
        uv, _ = _apply(
            g.image_from_world(torch.tensor(h, dtype=torch.float64), th, fu, fv, uc, vc)[0],
            pts[:, :2].numpy(),
        )
        np.testing.assert_allclose(uv, uv_k.numpy(), atol=1e-9)

    def test_supplement_matrix_entries(self):
        h, h0, th, fu, fv, uc, vc = 9.0, 1.5, 0.7, 410.0, 430.0, 250.0, 190.0
        a, b, hp = math.cos(th), math.sin(th), h - h0
        expected = torch.tensor(
            [[uc * a, -fu, uc * hp * b], [vc * a - fv * b, 0, hp * (fv * a + vc * b)], [a, 0, hp * b]],
            dtype=torch.float64,
        )
        got = g.image_from_world(torch.tensor([h], dtype=torch.float64), th, fu, fv, uc, vc, h0)[0]
        torch.testing.assert_close(got, expected, rtol=1e-14, atol=1e-12)


class TestBevScaleAndCentre:
    @given(heights, pitches, focals, centres, st.integers(4, 2000))
    def test_scale_matches_defining_property(self, h, th, fv, vc, H_B):
        s = g.bev_scale(torch.tensor(h, dtype=torch.float64), th, fv, vc, H_B)
        s_ref = ref.bev_scale_by_bisection(h, th, fv, vc, H_B)
        assert s.shape == (1,)
        assert float(s[0]) == pytest.approx(s_ref, rel=1e-9)

    def test_paper_equation_when_bev_height_is_image_height(self):
        h, th, fv, vc = 6.0, 0.5, 450.0, 192.0
        a, b = math.cos(th), math.sin(th)
        paper = h / (b * (vc * a + fv * b))
        assert float(g.bev_scale(torch.tensor(h, dtype=torch.float64), th, fv, vc, 384)[0]) == pytest.approx(
            paper
        )

    def test_centre(self):
        c = g.bev_center(
            torch.tensor([4.0, 10.0], dtype=torch.float64), torch.tensor([0.3, 1.2], dtype=torch.float64)
        )
        torch.testing.assert_close(
            c, torch.tensor([[4 / math.tan(0.3), 0.0], [10 / math.tan(1.2), 0.0]], dtype=torch.float64)
        )

    @given(heights, pitches, focals, focals, centres, centres, bev_sizes, st.floats(0.0, 2.0))
    def test_bev_centre_and_bottom_centre_align_with_image(self, h, th, fu, fv, uc, vc, size, h0):
        # The BEV grid is the ground's for every plane; alignment is a property of the ground plane.
        H_B, W_B = size
        Hm = g.image_from_bev(torch.tensor(h, dtype=torch.float64), th, fu, fv, uc, vc, size)[0]
        uv, _ = _apply(Hm, np.array([[W_B / 2, H_B / 2], [W_B / 2, H_B]]))
        np.testing.assert_allclose(uv[0], [uc, vc], atol=1e-9 * max(1, uc, vc))
        np.testing.assert_allclose(uv[1], [uc, 2 * vc], atol=1e-9 * max(1, uc, vc))

    def test_world_from_bev_matches_definition(self):
        cam = _cam()
        size = (96, 160)
        T = g.world_from_bev(cam["height"], cam["pitch"], cam["fv"], cam["vc"], size)
        pts = np.array([[0.0, 0.0], [159.0, 95.0], [80.0, 48.0], [13.5, 70.25]])
        for i in range(3):
            xy, w = _apply(T[i], pts)
            xy_ref, _ = ref.bev_to_world(
                pts,
                float(cam["height"][i]),
                float(cam["pitch"][i]),
                float(cam["fv"][i]),
                float(cam["vc"][i]),
                size,
            )
            np.testing.assert_allclose(xy, xy_ref, rtol=1e-12)
            np.testing.assert_allclose(w, 1.0)


class TestImageFromBev:
    @given(
        heights,
        pitches,
        focals,
        focals,
        centres,
        centres,
        bev_sizes,
        st.floats(0.0, 0.95),
        st.integers(0, 2**31),
    )
    def test_composition_of_wTB_and_pinhole(self, h, th, fu, fv, uc, vc, size, plane_frac, seed):
        h0 = plane_frac * h
        Hm = g.image_from_bev(torch.tensor(h, dtype=torch.float64), th, fu, fv, uc, vc, size, h0)[0]
        rng = np.random.default_rng(seed)
        H_B, W_B = size
        uvb = np.stack([rng.uniform(0, W_B, 30), rng.uniform(0, H_B, 30)], 1)
        xy, _ = ref.bev_to_world(uvb, h, th, fv, vc, size)
        uv_ref, depth = ref.project(np.concatenate([xy, np.full((30, 1), h0)], 1), h, th, fu, fv, uc, vc)
        keep = depth > 1e-6 * h
        uv, w = _apply(Hm, uvb)
        scale = max(1.0, np.abs(uv_ref[keep]).max() / 1e3) if keep.any() else 1.0
        np.testing.assert_allclose(uv[keep], uv_ref[keep], rtol=0, atol=1e-9 * scale)
        np.testing.assert_allclose(w, depth, rtol=1e-9, atol=1e-9 * h)

    def test_separable_structure(self):
        Hm = g.image_from_bev(**_cam(), bev_size=(48, 64), plane_height=[0.0, 1.1, 1.8])
        assert torch.all(Hm[..., 1, 0] == 0) and torch.all(Hm[..., 2, 0] == 0)

    def test_head_plane_uses_ground_bev_grid(self):
        cam = _cam()
        size = (64, 80)
        H_head = g.image_from_bev(**cam, bev_size=size, plane_height=1.7)
        composed = g.image_from_world(**cam, plane_height=1.7) @ g.world_from_bev(
            cam["height"], cam["pitch"], cam["fv"], cam["vc"], size
        )
        torch.testing.assert_close(H_head, composed, rtol=1e-12, atol=1e-9)


class TestPlaneGroups:
    def test_group_shapes_and_values(self):
        cam = _cam(B=3)
        planes = [0.0, 1.1, 1.45, 1.8]
        Hg = g.image_from_bev(**cam, bev_size=(48, 64), plane_height=planes)
        assert Hg.shape == (3, 4, 3, 3)
        for m, p in enumerate(planes):
            torch.testing.assert_close(Hg[:, m], g.image_from_bev(**cam, bev_size=(48, 64), plane_height=p))

    def test_group_of_size_B_is_still_a_group(self):
        cam = _cam(B=3)
        Hg = g.image_from_world(**cam, plane_height=torch.tensor([0.0, 1.0, 1.5], dtype=torch.float64))
        assert Hg.shape == (3, 3, 3, 3)
        torch.testing.assert_close(Hg[2, 1], g.image_from_world(**cam, plane_height=1.0)[2])

    def test_per_image_groups(self):
        cam = _cam(B=2)
        ph = torch.tensor([[0.0, 1.2], [0.5, 1.7]], dtype=torch.float64)
        Hg = g.image_from_bev(**cam, bev_size=(32, 32), plane_height=ph)
        assert Hg.shape == (2, 2, 3, 3)
        torch.testing.assert_close(Hg[1, 1], g.image_from_bev(**cam, bev_size=(32, 32), plane_height=1.7)[1])

    def test_zero_dim_tensor_is_a_single_plane(self):
        cam = _cam(B=2)
        assert g.image_from_world(**cam, plane_height=torch.tensor(1.0, dtype=torch.float64)).shape == (
            2,
            3,
            3,
        )


class TestInverses:
    @pytest.mark.parametrize("planes", [0.0, [0.0, 1.1, 1.8], "per-image"])
    def test_products_are_identity(self, planes):
        cam = _cam(B=4)
        if planes == "per-image":
            planes = torch.rand(4, 3, dtype=torch.float64) * 2
        size = (384, 512)
        eye = torch.eye(3, dtype=torch.float64)
        pairs = [
            (g.image_from_world(**cam, plane_height=planes), g.world_from_image(**cam, plane_height=planes)),
            (
                g.image_from_bev(**cam, bev_size=size, plane_height=planes),
                g.bev_from_image(**cam, bev_size=size, plane_height=planes),
            ),
        ]
        wtb = g.world_from_bev(cam["height"], cam["pitch"], cam["fv"], cam["vc"], size)
        btw = g.bev_from_world(cam["height"], cam["pitch"], cam["fv"], cam["vc"], size)
        pairs.append((wtb, btw))
        for A, Ainv in pairs:
            torch.testing.assert_close(A @ Ainv, eye.expand_as(A), atol=1e-9, rtol=0)
            torch.testing.assert_close(Ainv @ A, eye.expand_as(A), atol=1e-9, rtol=0)

    def test_inverse_w_is_inverse_depth(self):
        cam = _cam(B=1)
        Hinv = g.world_from_image(**cam)[0]
        uv = np.array([[100.0, 300.0], [250.0, 200.0]])
        xy, w = _apply(Hinv, uv)
        _, depth = ref.project(
            np.concatenate([xy, np.zeros((2, 1))], 1),
            float(cam["height"][0]),
            float(cam["pitch"][0]),
            float(cam["fu"][0]),
            float(cam["fv"][0]),
            float(cam["uc"][0]),
            float(cam["vc"][0]),
        )
        np.testing.assert_allclose(w, 1 / depth, rtol=1e-10)

    def test_inverse_needs_plane_off_the_camera(self):
        with pytest.raises(ValueError, match="plane_height"):
            g.world_from_image(2.0, 0.5, 400.0, 400.0, 256.0, 192.0, plane_height=2.0)
        with pytest.raises(ValueError, match="plane_height"):
            g.bev_from_image(2.0, 0.5, 400.0, 400.0, 256.0, 192.0, (10, 10), plane_height=[0.0, 2.0])


class TestJacobian:
    @pytest.mark.parametrize("planes", [0.0, 1.75, [0.0, 1.1, 1.8]])
    def test_matches_autograd(self, planes):
        cam = _cam(B=3, seed=5)
        size = (48, 64)
        dH_dh, dH_dt = g.image_from_bev_jacobian(**cam, bev_size=size, plane_height=planes)

        def f(h, th):
            return g.image_from_bev(h, th, cam["fu"], cam["fv"], cam["uc"], cam["vc"], size, planes)

        jh, jt = torch.autograd.functional.jacobian(f, (cam["height"], cam["pitch"]))
        # Diagonal over the batch: image b depends on camera b only.
        idx = torch.arange(3)
        torch.testing.assert_close(dH_dh, jh[idx, ..., idx].movedim(0, 0), rtol=1e-10, atol=1e-8)
        torch.testing.assert_close(dH_dt, jt[idx, ..., idx], rtol=1e-10, atol=1e-8)


class TestGradcheck:
    def test_all_functions(self):
        cam = {k: v[:2].clone().requires_grad_(True) for k, v in _cam(B=2, seed=3).items()}
        ph = torch.tensor([0.2, 1.3], dtype=torch.float64, requires_grad=True)
        size = (20, 30)
        fns = [
            lambda h, t, fu, fv, uc, vc, p: g.image_from_world(h, t, fu, fv, uc, vc, p),
            lambda h, t, fu, fv, uc, vc, p: g.world_from_image(h, t, fu, fv, uc, vc, p),
            lambda h, t, fu, fv, uc, vc, p: g.image_from_bev(h, t, fu, fv, uc, vc, size, p),
            lambda h, t, fu, fv, uc, vc, p: g.bev_from_image(h, t, fu, fv, uc, vc, size, p),
            lambda h, t, fu, fv, uc, vc, p: g.image_from_bev_jacobian(h, t, fu, fv, uc, vc, size, p),
            lambda h, t, fu, fv, uc, vc, p: g.world_from_bev(h, t, fv, vc, size),
            lambda h, t, fu, fv, uc, vc, p: g.bev_from_world(h, t, fv, vc, size),
            lambda h, t, fu, fv, uc, vc, p: g.bev_scale(h, t, fv, vc, 20),
            lambda h, t, fu, fv, uc, vc, p: g.bev_center(h, t),
        ]
        args = (cam["height"], cam["pitch"], cam["fu"], cam["fv"], cam["uc"], cam["vc"], ph)
        for fn in fns:
            assert gradcheck(fn, args, eps=1e-6, atol=1e-6, rtol=1e-5)


class TestDtypeDevice:
    def test_dtype_follows_tensors(self, dtype):
        h = torch.tensor([5.0, 8.0], dtype=dtype)
        for out in [
            g.image_from_world(h, 0.5, 400.0, 400.0, 256.0, 192.0),
            g.image_from_bev(h, 0.5, 400.0, 400.0, 256.0, 192.0, (48, 64), [0.0, 1.5]),
            g.bev_from_image(h, 0.5, 400.0, 400.0, 256.0, 192.0, (48, 64)),
            g.world_from_bev(h, 0.5, 400.0, 192.0, (48, 64)),
            g.bev_scale(h, 0.5, 400.0, 192.0, 48),
            g.bev_center(h, 0.5),
        ]:
            assert out.dtype == dtype
            assert out.shape[0] == 2

    def test_python_numbers_use_default_dtype_and_batch_one(self):
        out = g.image_from_bev(10.0, 0.5, 400, 400, 256, 192, (48, 64))
        assert out.dtype == torch.get_default_dtype() and out.shape == (1, 3, 3)

    def test_length_one_tensors_broadcast(self):
        out = g.image_from_world(
            torch.tensor([5.0, 6.0, 7.0]), torch.tensor([0.5]), 400.0, 400.0, 256.0, 192.0
        )
        assert out.shape == (3, 3, 3)


class TestFiniteness:
    @given(
        st.floats(1e-3, math.pi / 2),
        st.floats(1e-2, 1e4),
        st.floats(50.0, 5000.0),
        st.floats(-2.0, 1.0),
        st.sampled_from([torch.float32, torch.float64]),
    )
    def test_finite_over_domain(self, th, h, f, plane_frac, dt):
        # Planes below, at and above the camera: values stay finite (forward maps never divide by h').
        ph = [0.0, plane_frac * h, h, 2 * h]
        t = lambda x: torch.tensor([x], dtype=dt)
        outs = [
            g.image_from_world(t(h), t(th), f, f, 256.0, 192.0, ph),
            g.image_from_bev(t(h), t(th), f, f, 256.0, 192.0, (384, 512), ph),
            *g.image_from_bev_jacobian(t(h), t(th), f, f, 256.0, 192.0, (384, 512), ph),
            g.world_from_bev(t(h), t(th), f, 192.0, (384, 512)),
            g.bev_from_world(t(h), t(th), f, 192.0, (384, 512)),
            g.world_from_image(t(h), t(th), f, f, 256.0, 192.0, 0.0),
            g.bev_from_image(t(h), t(th), f, f, 256.0, 192.0, (384, 512), 0.0),
        ]
        for o in outs:
            assert torch.isfinite(o).all()

    def test_nadir_is_allowed_in_float32(self):
        out = g.image_from_bev(
            torch.tensor([5.0]), torch.tensor([math.pi / 2]), 400.0, 400.0, 256.0, 192.0, (8, 8)
        )
        assert torch.isfinite(out).all()


class TestBadInput:
    def test_shapes(self):
        with pytest.raises(ValueError, match="height must be a scalar or a tensor of shape"):
            g.image_from_world(torch.ones(2, 2), 0.5, 400.0, 400.0, 256.0, 192.0)
        with pytest.raises(ValueError, match="pitch has batch size 3 but height has 2"):
            g.image_from_world(torch.ones(2) * 5, torch.ones(3) * 0.5, 400.0, 400.0, 256.0, 192.0)
        with pytest.raises(ValueError, match=r"plane_height of shape \(B, M\)"):
            g.image_from_world(torch.ones(2) * 5, 0.5, 400.0, 400.0, 256.0, 192.0, torch.zeros(3, 2))
        with pytest.raises(ValueError, match="empty group"):
            g.image_from_world(5.0, 0.5, 400.0, 400.0, 256.0, 192.0, [])
        with pytest.raises(ValueError, match="plane_height must be a scalar"):
            g.image_from_world(5.0, 0.5, 400.0, 400.0, 256.0, 192.0, torch.zeros(1, 1, 1))

    @pytest.mark.parametrize("size", [(0, 4), (4,), (4.0, 4), "ab", (4, -1), 5, (True, 4)])
    def test_bev_size(self, size):
        with pytest.raises(ValueError, match="bev_size must be two positive integers"):
            g.image_from_bev(5.0, 0.5, 400.0, 400.0, 256.0, 192.0, size)

    def test_dtypes_and_devices(self):
        with pytest.raises(TypeError, match="height must be a floating-point tensor"):
            g.image_from_world(torch.tensor([5]), 0.5, 400.0, 400.0, 256.0, 192.0)
        with pytest.raises(TypeError, match="pitch has dtype torch.float64 but height has torch.float32"):
            g.image_from_world(
                torch.tensor([5.0]), torch.tensor([0.5], dtype=torch.float64), 400.0, 400.0, 256.0, 1.0
            )
        with pytest.raises(TypeError, match="fu must be a Python number or a tensor"):
            g.image_from_world(5.0, 0.5, "400", 400.0, 256.0, 192.0)
        with pytest.raises(ValueError, match="is on meta but height is on cpu"):
            g.bev_center(torch.tensor([5.0]), torch.tensor([0.5], device="meta"))

    @pytest.mark.parametrize(
        ("kw", "msg"),
        [
            ({"pitch": 0.0}, "pitch must lie in"),
            ({"pitch": -0.2}, "pitch must lie in"),
            ({"pitch": 1.7}, "pitch must lie in"),
            ({"height": 0.0}, "height must be > 0"),
            ({"height": -3.0}, "height must be > 0"),
            ({"fu": 0.0}, "fu must be > 0"),
            ({"fv": -1.0}, "fv must be > 0"),
            ({"uc": float("nan")}, "uc must be finite"),
            ({"height": float("inf")}, "height must be finite"),
        ],
    )
    def test_domain(self, kw, msg):
        args = dict(height=5.0, pitch=0.5, fu=400.0, fv=400.0, uc=256.0, vc=192.0)
        args.update(kw)
        with pytest.raises(ValueError, match=msg):
            g.image_from_bev(**args, bev_size=(8, 8))

    def test_nan_plane_height(self):
        with pytest.raises(ValueError, match="plane_height must be finite"):
            g.image_from_world(5.0, 0.5, 400.0, 400.0, 256.0, 192.0, [0.0, float("nan")])

    def test_bad_bev_height(self):
        with pytest.raises(ValueError, match="bev_height must be a positive integer"):
            g.bev_scale(5.0, 0.5, 400.0, 192.0, 0)


def test_internal_builders_broadcast():
    # The unchecked internals used by the warp take any broadcastable shape.
    h = torch.rand(2, 1, dtype=torch.float64) + 3
    hp = h - torch.tensor([[0.0, 1.0, 1.5]], dtype=torch.float64)
    a, b = (
        torch.cos(torch.tensor(0.5, dtype=torch.float64)),
        torch.sin(torch.tensor(0.5, dtype=torch.float64)),
    )
    one = torch.ones((), dtype=torch.float64)
    out = H_._iHB(h, hp, a, b, 400 * one, 400 * one, 256 * one, 192 * one, (48, 64))
    assert out.shape == (2, 3, 3, 3)


class TestIssue17:
    """Defects found by review (issue 17), each failing before its fix."""

    @pytest.mark.parametrize("vc", [-6.0, 0.0])
    def test_vc_must_be_positive_everywhere(self, vc):
        # bev_scale(vc=-6) returned a positive scale where bev_warp raises: one rule, vc > 0.
        with pytest.raises(ValueError, match="vc must be > 0"):
            g.bev_scale(5.0, 0.5, 400.0, vc, 48)
        with pytest.raises(ValueError, match="vc must be > 0"):
            g.image_from_bev(5.0, 0.5, 400.0, 400.0, 256.0, vc, (48, 64))
        with pytest.raises(ValueError, match="vc must be > 0"):
            g.GroundCamera.create(5.0, 0.5, 400.0, 400.0, 256.0, vc)
        with pytest.raises(ValueError, match="vc must be > 0"):
            g.bev_warp(torch.zeros(1, 1, 8, 8), 5.0, 0.5, 400.0, 400.0, 256.0, vc)

    def test_overflowing_float32_inputs_are_refused(self):
        # float32 height 1e38 gave a non-finite matrix silently.
        h = torch.tensor([1e38], dtype=torch.float32)
        for call in (
            lambda: g.image_from_bev(h, 0.5, 400.0, 400.0, 256.0, 192.0, (48, 64)),
            lambda: g.image_from_world(h, 0.5, 400.0, 400.0, 256.0, 192.0),
            lambda: g.bev_scale(h, 0.5, 400.0, 192.0, 48),
            lambda: g.bev_center(h, 0.001),
        ):
            with pytest.raises(
                ValueError, match=r"the camera arguments .* give a non-finite result in torch"
            ):
                call()
        # the same camera in float64 is representable
        assert torch.isfinite(g.image_from_bev(h.double(), 0.5, 400.0, 400.0, 256.0, 192.0, (48, 64))).all()
