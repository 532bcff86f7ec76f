"""Tests of the synthetic crowd-scene generator (sdca_models.data.synthetic) and its scene files.

References are independent of the generator: the full pinhole camera of tests/geom/reference.py (rotation
+ translation, not the supplement's matrices), brute-force ray/ellipsoid intersection per pixel, and
direct counting.
"""

from __future__ import annotations

import math
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import sdca_geom as g
from sdca_models.data import synthetic as S
from sdca_models.data.h5io import REQUIRED_KEYS, SceneFormatError, open_scene, validate_scene, write_scene
from sdca_models.data.synthetic.bodies import pixel_boxes, raster_ellipse
from sdca_models.data.synthetic.camera import project as project_with
from tests.geom.reference import backproject_to_plane, project

SMALL = S.SynthConfig.preset("small", num_scenes=3, images_per_scene=3, seed=7)


@pytest.fixture(scope="module")
def scene_arrays():
    """Two scenes of the small preset, generated once for the module."""
    return [S.generate_scene(SMALL, i) for i in range(2)]


def _cam(height, pitch, size):
    fu = g.focal_from_fov(size[1], g.CITYUHK_FOV_DEG[0])
    fv = g.focal_from_fov(size[0], g.CITYUHK_FOV_DEG[1])
    return fu, fv, size[1] / 2.0, size[0] / 2.0


# ------------------------------------------------------------------------------------------------
# Projection matrix and exact ellipsoid images.
# ------------------------------------------------------------------------------------------------


class TestProjectionMatrix:
    @settings(max_examples=30)
    @given(h=st.floats(2.2, 16.0), pitch=st.floats(math.radians(10), math.radians(65)))
    def test_matches_pinhole(self, h, pitch):
        cfg = S.SynthConfig.preset("small")
        cam = S.make_camera(h, pitch, cfg.image_size)
        P = S.projection_matrix(cam)[0]
        rng = np.random.default_rng(0)
        X = np.column_stack([rng.uniform(3, 40, 50), rng.uniform(-10, 10, 50), rng.uniform(0, 2, 50)])
        uv, depth = project_with(P, X)
        ref_uv, ref_depth = project(X, h, pitch, *_cam(h, pitch, cfg.image_size))
        np.testing.assert_allclose(uv, ref_uv, rtol=1e-9, atol=1e-7)
        np.testing.assert_allclose(depth, ref_depth, rtol=1e-9, atol=1e-9)


def _ellipsoid_surface(c, axes, yaw, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    return c + (d * axes) @ R.T, R


class TestEllipsoidConics:
    @settings(max_examples=25)
    @given(
        x=st.floats(2.0, 30.0),
        y=st.floats(-5.0, 5.0),
        z=st.floats(0.05, 1.8),
        a=st.floats(0.03, 0.6),
        b=st.floats(0.03, 0.6),
        c=st.floats(0.03, 0.6),
        yaw=st.floats(0, 6.28),
    )
    def test_outline_is_the_silhouette(self, x, y, z, a, b, c, yaw):
        """Every projected surface point lies inside the conic (r² ≤ 1) and the outline is reached."""
        h, pitch = 6.0, math.radians(35)
        size = (192, 256)
        cam = S.make_camera(h, pitch, size)
        P = S.projection_matrix(cam)[0]
        centre, axes = np.array([[x, y, z]]), np.array([[a, b, c]])
        C, _, q_m, bbox, ok = S.ellipsoid_conics(P, centre, axes, np.array([yaw]))
        assert ok[0]
        pts, _ = _ellipsoid_surface(centre[0], axes[0], yaw)
        uv, depth = project(pts, h, pitch, *_cam(h, pitch, size))
        assert (depth > 0).all()
        hom = np.column_stack([uv, np.ones(len(uv))])
        r2 = 1.0 - np.einsum("ni,ij,nj->n", hom, C[0], hom) / q_m[0]
        assert r2.max() <= 1.0 + 1e-6
        assert r2.max() >= 0.99  # dense surface samples reach the outline
        # Tangent bounding box: contains every projection, and is touched.
        span = max(bbox[0, 1] - bbox[0, 0], bbox[0, 3] - bbox[0, 2])
        assert uv[:, 0].min() >= bbox[0, 0] - 1e-6 * span - 1e-9
        assert uv[:, 0].max() <= bbox[0, 1] + 1e-6 * span + 1e-9
        assert uv[:, 1].min() >= bbox[0, 2] - 1e-6 * span - 1e-9
        assert uv[:, 1].max() <= bbox[0, 3] + 1e-6 * span + 1e-9
        assert uv[:, 0].max() - uv[:, 0].min() >= 0.97 * (bbox[0, 1] - bbox[0, 0])

    def test_raster_matches_ray_intersection(self):
        """Pixel centres filled by the rasteriser = pixels whose ray hits the ellipsoid (brute force)."""
        h, pitch = 4.0, math.radians(28)
        size = (96, 128)
        cam = S.make_camera(h, pitch, size)
        P = S.projection_matrix(cam)[0]
        rng = np.random.default_rng(3)
        fu, fv, uc, vc = _cam(h, pitch, size)
        filled = 0
        for _ in range(6):
            c = np.array([rng.uniform(4, 9), rng.uniform(-1.5, 1.5), rng.uniform(0.3, 1.5)])
            axes = rng.uniform(0.1, 0.5, 3)
            yaw = rng.uniform(0, 6.28)
            C, _, q_m, bbox, _ = S.ellipsoid_conics(P, c[None], axes[None], np.array([yaw]))
            box = pixel_boxes(bbox, *size)[0]
            raster = np.zeros(size, bool)
            r = raster_ellipse(C[0], q_m[0], box)
            if r is not None:
                v0, u0, mask, _ = r
                raster[v0 : v0 + mask.shape[0], u0 : u0 + mask.shape[1]] = mask
            # Brute force: rays through every pixel centre, in the ellipsoid's unit-sphere frame.
            vv, uu = np.mgrid[0 : size[0], 0 : size[1]]
            uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(float)
            far, _ = backproject_to_plane(uv, h, pitch, fu, fv, uc, vc, plane_height=-1.0)
            ray = np.column_stack([far, np.full(len(far), -1.0)]) - np.array([0, 0, h])
            R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
            o = ((np.array([0, 0, h]) - c) @ R) / axes
            d = (ray @ R) / axes
            A = (d * d).sum(1)
            B = 2 * (d * o).sum(1)
            Cq = (o * o).sum() - 1
            hit = (B * B - 4 * A * Cq >= 0).reshape(size)
            diff = raster != hit
            # Only pixel centres within rounding of the outline may disagree.
            assert diff.sum() <= 2, diff.sum()
            filled += int(hit.sum())
        assert filled > 200


# ------------------------------------------------------------------------------------------------
# Camera poses and min_bev_width_m.
# ------------------------------------------------------------------------------------------------


def _bev_width_ref(h: float, pitch: float, size: tuple[int, int]) -> float:
    """Width of the BEV map (BEV size = image size), metres: W_B times the supplement's scale
    s = (2 v_c / H_B) h / (sin θ (v_c cos θ + f_v sin θ))."""
    _, fv, _, vc = _cam(h, pitch, size)
    s = (2 * vc / size[0]) * h / (math.sin(pitch) * (vc * math.cos(pitch) + fv * math.sin(pitch)))
    return s * size[1]


class TestPoses:
    def test_base_poses_are_wide_enough(self):
        cfg = S.SynthConfig.preset("small", min_bev_width_m=20.0)
        for i in range(6):
            sc = S.sample_scene(cfg, i)
            assert _bev_width_ref(sc.height, sc.pitch, cfg.image_size) >= 20.0 - 1e-6

    def test_a_width_no_pose_reaches_is_refused(self):
        """min_bev_width_m = 1e6 was accepted and gave a 19.1 m BEV; the widest pose (16 m, 10°) is ~174 m."""
        widest = _bev_width_ref(16.0, math.radians(10.0), (96, 128))
        with pytest.raises(ValueError, match=r"min_bev_width_m = 1e\+06 m.*widest 174\.5 m"):
            S.SynthConfig.preset("small", min_bev_width_m=1e6)
        with pytest.raises(ValueError, match="min_bev_width_m"):
            S.SynthConfig.preset("small", min_bev_width_m=1.001 * widest)
        with pytest.raises(ValueError, match="min_bev_width_m"):
            S.SynthConfig.preset("small", min_bev_width_m=float("nan"))
        S.SynthConfig.preset("small", min_bev_width_m=0.999 * widest)  # reachable: accepted

    def test_a_width_only_a_sliver_reaches_raises_when_drawn(self):
        """Only poses within ~0.5 % of (16 m, 10°) are that wide: 200 draws miss, and the scene says so
        instead of keeping the last (narrow) draw."""
        widest = _bev_width_ref(16.0, math.radians(10.0), (96, 128))
        cfg = S.SynthConfig.preset("small", min_bev_width_m=0.995 * widest)
        with pytest.raises(ValueError, match=r"min_bev_width_m = .* none of 200 camera poses"):
            S.sample_scene(cfg, 0)

    def test_jitter_fallback_warns_and_keeps_the_base_pose(self, monkeypatch):
        from sdca_models.data.synthetic import poses

        cfg = S.SynthConfig.preset("small")
        base = (5.0, math.radians(30.0))
        # Every jittered pose is "too narrow", the base pose is not.
        monkeypatch.setattr(poses, "bev_width_m", lambda h, th, c: 1e3 if (h, th) == base else 0.0)
        with pytest.warns(RuntimeWarning, match="min_bev_width_m.*base pose unjittered"):
            assert poses.sample_pose(cfg, base, np.random.default_rng(0)) == base
        monkeypatch.setattr(poses, "bev_width_m", lambda h, th, c: 0.0)
        with pytest.raises(ValueError, match=r"min_bev_width_m.*base pose h = 5\.00 m"):
            poses.sample_pose(cfg, base, np.random.default_rng(0))


# ------------------------------------------------------------------------------------------------
# Generated scenes.
# ------------------------------------------------------------------------------------------------


class TestScenes:
    def test_deterministic(self, scene_arrays):
        again = S.generate_scene(SMALL, 1)
        for k, v in scene_arrays[1].items():
            np.testing.assert_array_equal(again[k], v, err_msg=k)
        other = S.generate_scene(S.SynthConfig(**{**SMALL.__dict__, "seed": 8}), 1)
        assert not np.array_equal(other["image"], scene_arrays[1]["image"])

    def test_schema(self, scene_arrays):
        info = validate_scene(scene_arrays[0], "<arrays>")
        assert info.image_size == SMALL.image_size and info.bev_size == SMALL.bev
        for k, (_, dtype) in REQUIRED_KEYS.items():
            assert scene_arrays[0][k].dtype == np.dtype(dtype), k

    def test_counts_and_poses(self, scene_arrays):
        lo, hi = SMALL.people_range
        for a in scene_arrays:
            n = a["num_annotations"]
            assert ((n >= lo) & (n <= hi)).all()
            assert (a["camera_height"] >= SMALL.height_range[0] - 1e-6).all()
            assert (a["camera_height"] <= SMALL.height_range[1] + 1e-6).all()
            deg = np.degrees(a["camera_angle"])
            assert ((deg >= 10 - 1e-4) & (deg <= 65 + 1e-4)).all()
            fu = g.focal_from_fov(SMALL.image_size[1], 57.7)
            np.testing.assert_allclose(a["camera_fu"], fu, rtol=1e-6)
            K = a["head_annotation"].shape[2]
            for i, k in enumerate(n):
                # Homogeneous third row: 1 for people, 0 for padding; padding all zero.
                for key in ("head_annotation", "feet_annotation", "world_coord", "bev_coord"):
                    np.testing.assert_array_equal(a[key][i, 2, :k], 1.0)
                    np.testing.assert_array_equal(a[key][i, :, k:K], 0.0)
            # Poses vary within a scene, around one base pose.
            assert np.ptp(a["camera_angle"]) > 0
            assert np.ptp(np.degrees(a["camera_angle"])) <= 2 * SMALL.pose_jitter_deg + 1e-4

    def test_annotations_inside_image(self, scene_arrays):
        """Heads inside the image; feet inside or (rarely, flagged occluded) below its bottom edge."""
        H, W = SMALL.image_size
        for a in scene_arrays:
            for i, k in enumerate(a["num_annotations"]):
                u, v = a["head_annotation"][i, 0, :k], a["head_annotation"][i, 1, :k]
                assert ((u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)).all()
                u, v = a["feet_annotation"][i, 0, :k], a["feet_annotation"][i, 1, :k]
                assert ((u >= 0) & (u <= W - 1) & (v >= 0)).all()
                below = v >= H - 0.5
                assert not a["feet_visible"][i, :k][below].any()
                assert below.mean() < 0.5

    def test_feet_backproject_to_world_and_heads_to_head_height(self, scene_arrays):
        """Independent pinhole back-projection of the annotations lands on the people's world positions."""
        for a in scene_arrays:
            for i, k in enumerate(a["num_annotations"]):
                h, th = float(a["camera_height"][i]), float(a["camera_angle"][i])
                intr = _cam(h, th, SMALL.image_size)
                world = a["world_coord"][i, :2, :k].T.astype(np.float64)
                feet = a["feet_annotation"][i, :2, :k].T.astype(np.float64)
                xy, t = backproject_to_plane(feet, h, th, *intr, plane_height=0.0)
                assert (t > 0).all()
                np.testing.assert_allclose(xy, world, atol=2e-3 * max(1.0, np.abs(world).max()))
                head = a["head_annotation"][i, :2, :k].T.astype(np.float64)
                for j in range(k):
                    hh = float(a["head_height"][i, j])
                    assert 1.0 <= hh <= 1.95
                    xy_h, _ = backproject_to_plane(head[j : j + 1], h, th, *intr, plane_height=hh)
                    np.testing.assert_allclose(
                        xy_h[0], world[j], atol=2e-3 * max(1.0, np.abs(world[j]).max())
                    )

    def test_bev_coords_follow_the_bev_definition(self, scene_arrays):
        a = scene_arrays[0]
        H_B, W_B = SMALL.bev
        for i, k in enumerate(a["num_annotations"]):
            h, th = float(a["camera_height"][i]), float(a["camera_angle"][i])
            _, fv, _, vc = _cam(h, th, SMALL.image_size)
            s = (2 * vc / H_B) * h / (math.sin(th) * (vc * math.cos(th) + fv * math.sin(th)))
            xc = h / math.tan(th)
            x, y = a["world_coord"][i, 0, :k], a["world_coord"][i, 1, :k]
            np.testing.assert_allclose(a["bev_coord"][i, 0, :k], W_B / 2 - y / s, rtol=1e-5, atol=1e-3)
            np.testing.assert_allclose(a["bev_coord"][i, 1, :k], H_B / 2 - (x - xc) / s, rtol=1e-5, atol=1e-3)
            np.testing.assert_allclose(a["bev_scale"][i], s, rtol=1e-5)
            np.testing.assert_allclose(a["bev_center"][i], [xc, 0.0, 1.0], rtol=1e-5, atol=1e-5)

    def test_maps_sum_to_in_map_counts(self, scene_arrays):
        def inside(u, v, H, W):
            cu, cv = np.floor(u + 0.5), np.floor(v + 0.5)
            return int(((cu >= 0) & (cu <= W - 1) & (cv >= 0) & (cv <= H - 1)).sum())

        H, W = SMALL.image_size
        H_B, W_B = SMALL.bev
        for a in scene_arrays:
            for i, k in enumerate(a["num_annotations"]):
                for m, key, (hh, ww) in (
                    ("head_map", "head_annotation", (H, W)),
                    ("feet_map", "feet_annotation", (H, W)),
                    ("bev_map", "bev_coord", (H_B, W_B)),
                ):
                    want = inside(a[key][i, 0, :k], a[key][i, 1, :k], hh, ww)
                    assert abs(float(a[m][i].sum()) - want) < 1e-3, (m, i)
            # Most people are inside the BEV region, so BEV maps are not empty.
            assert (a["bev_map"].sum(axis=(1, 2, 3)) > 0).all()

    def test_roi_mask_agrees_with_projection(self, scene_arrays):
        a = scene_arrays[0]
        H, W = SMALL.image_size
        i = 0
        h, th = float(a["camera_height"][i]), float(a["camera_angle"][i])
        cam = S.make_camera(h, th, SMALL.image_size)
        H_B, W_B = SMALL.bev
        vb, ub = np.mgrid[0:H_B, 0:W_B]
        world = cam.bev_to_world(
            torch.from_numpy(np.column_stack([ub.ravel(), vb.ravel()])[None]).double(), SMALL.bev
        )[0].numpy()
        uv, depth = project(np.column_stack([world, np.zeros(len(world))]), h, th, *_cam(h, th, (H, W)))
        seen = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        mismatch = (seen.reshape(H_B, W_B) != a["roi_mask"][i, 0].astype(bool)).sum()
        assert mismatch <= 0.002 * H_B * W_B  # only pixels on the outline, within rounding
        assert a["roi_mask"][i].sum() > 0.2 * H_B * W_B

    def test_groups_give_violations_and_safe_pairs(self):
        cfg = S.SynthConfig.preset("small", images_per_scene=6, seed=3)
        stats = [S.scene_stats(S.generate_scene(cfg, i)) for i in range(2)]
        people = sum(s["people"] for s in stats)
        viol = sum(s["violating"] for s in stats)
        assert 0.1 * people < viol < 0.95 * people


class TestOcclusion:
    def test_person_behind_another_has_hidden_feet(self):
        """Low camera, a person right behind another: the far one's feet are hidden, the near one's not."""
        cfg = S.SynthConfig.preset("small", image_size=(192, 256))
        scene = replace(S.sample_scene(cfg, 0), objects=S.SceneObjects.none())
        h, th = 2.5, math.radians(12)
        people = S.People(
            xy=np.array([[8.0, 0.0], [9.0, 0.05], [8.0, 2.5]]),
            height=np.array([1.8, 1.75, 1.7]),
            yaw=np.zeros(3),
            stride=np.zeros(3),
            build=np.ones(3),
            group=np.arange(3),
            colors=np.full((3, 5, 3), 0.5),
        )
        im = S.render_image(cfg, scene, 0, pose=(h, th), people=people)
        assert im.people.n == 3
        assert im.feet_visible.tolist() == [True, False, True]
        assert im.feet_visible_fraction[1] < 0.5 <= 0.9 < im.feet_visible_fraction[0]

    def test_occlusion_rate_is_plausible(self, scene_arrays):
        vis = np.concatenate(
            [a["feet_visible"][i, :k] for a in scene_arrays for i, k in enumerate(a["num_annotations"])]
        )
        assert vis.dtype == np.uint8 and 0.3 < vis.mean() <= 1.0


# ------------------------------------------------------------------------------------------------
# The files are the same as before the generator was split into modules.
# ------------------------------------------------------------------------------------------------

#: A tiny data set: 3 scenes (two with buildings, one open place; 1–6 scene objects) of 2 images.
FROZEN = S.SynthConfig.preset("small", image_size=(48, 64), num_scenes=3, images_per_scene=2, seed=5)
#: SHA-256 of every array (name, dtype, shape, bytes) and attribute of the scene files of FROZEN, then of
#: splits.json. Written by the single-file generator (``src/sdca_models/data/synthetic.py`` of commit
#: 95a5bc3, before the split into ``synthetic/``), not by the code under test: that old code is the
#: independent reference. Measured equal on a Xeon with numpy dispatching AVX-512 and with numpy/ATen
#: limited to AVX2 (``NPY_DISABLE_CPU_FEATURES``, ``ATEN_CPU_CAPABILITY=avx2``); numpy without AVX2/FMA
#: (SSE only) rounds 4 of the 18,432 image bytes differently, hence the skip below. numpy 2.4.6, torch 2.13.
FROZEN_SHA256 = "5844e1fb197d546831c5a8e53d08b546c0684bc1688812307aebc016ab599320"
#: Per-key sums over the three files, from the same old code (for machines where bytes may differ).
FROZEN_SUMS = {
    "bev_center": 75.49998569488525,
    "bev_coord": 7521.691144585609,
    "bev_map": 122.00000002238812,
    "bev_scale": 1.6986160576343536,
    "camera_angle": 4.3882341384887695,
    "camera_fu": 348.5259017944336,
    "camera_fv": 351.10828399658203,
    "camera_height": 63.57817220687866,
    "feet_annotation": 8166.199067831039,
    "feet_map": 142.99999993316305,
    "feet_visible": 134.0,
    "head_annotation": 7553.914324760437,
    "head_height": 220.2598798274994,
    "head_map": 143.0000000035143,
    "image": 7383010.0,
    "num_annotations": 143.0,
    "roi_mask": 16573.0,
    "world_coord": 2244.1796756498516,
}


def _numpy_has_avx2_fma() -> bool:
    import platform

    try:
        from numpy._core._multiarray_umath import __cpu_features__ as feats
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_features__ as feats
    x86 = platform.machine().lower() in ("x86_64", "amd64")
    return x86 and bool(feats.get("X86_V3", feats.get("AVX2") and feats.get("FMA3")))


@pytest.fixture(scope="module")
def frozen_root(tmp_path_factory):
    out = tmp_path_factory.mktemp("frozen")
    S.generate_dataset(out, FROZEN, workers=1, progress=False)
    return out


class TestSameFilesAsTheSingleFileGenerator:
    def test_arrays_hash_to_the_recorded_digest(self, frozen_root):
        import hashlib

        h = hashlib.sha256()
        for p in sorted(frozen_root.glob("scene_*.h5")):
            with h5py.File(p, "r") as f:
                for k in sorted(f):
                    a = f[k][()]
                    h.update(f"{p.name}/{k}/{a.dtype.str}/{a.shape}".encode())
                    h.update(np.ascontiguousarray(a).tobytes())
                for k in sorted(f.attrs):
                    h.update(f"{k}={f.attrs[k]}".encode())
        h.update((frozen_root / "splits.json").read_bytes())
        if h.hexdigest() != FROZEN_SHA256 and not _numpy_has_avx2_fma():
            pytest.skip("digest recorded with numpy's AVX2/FMA kernels; this CPU rounds pixels otherwise")
        assert h.hexdigest() == FROZEN_SHA256

    def test_array_sums_match_the_recorded_ones(self, frozen_root):
        sums = dict.fromkeys(FROZEN_SUMS, 0.0)
        for p in sorted(frozen_root.glob("scene_*.h5")):
            with h5py.File(p, "r") as f:
                assert sorted(f) == sorted(FROZEN_SUMS)
                for k in f:
                    sums[k] += float(np.asarray(f[k][()], dtype=np.float64).sum())
        for k, want in FROZEN_SUMS.items():
            # The image may differ by a rounding of a few pixels on another CPU; the rest to float32 error.
            tol = 0.001 * 3 * 2 * 3 * 48 * 64 if k == "image" else 1e-6 * max(1.0, abs(want))
            assert abs(sums[k] - want) <= tol, (k, sums[k], want)


# ------------------------------------------------------------------------------------------------
# Files.
# ------------------------------------------------------------------------------------------------


class TestFiles:
    def test_roundtrip(self, tmp_path, scene_arrays):
        path = write_scene(tmp_path / "scene_000.h5", scene_arrays[0])
        with open_scene(path) as f:
            info = validate_scene(f)
            assert info.n_images == SMALL.images_per_scene
            for k, v in scene_arrays[0].items():
                np.testing.assert_array_equal(f[k][()], v, err_msg=k)
        assert not list(tmp_path.glob(".*tmp"))  # no temp file left behind

    def test_missing_key_and_bad_shape_write_nothing(self, tmp_path, scene_arrays):
        a = dict(scene_arrays[0])
        del a["bev_scale"]
        with pytest.raises(SceneFormatError, match=r"scene_001\.h5.*bev_scale"):
            write_scene(tmp_path / "scene_001.h5", a)
        a = dict(scene_arrays[0])
        a["feet_map"] = a["feet_map"][:, :, :-1]
        with pytest.raises(SceneFormatError, match=r"'feet_map'.*H"):
            write_scene(tmp_path / "scene_001.h5", a)
        assert not list(tmp_path.iterdir())

    def test_truncated_and_foreign_files(self, tmp_path, scene_arrays):
        path = write_scene(tmp_path / "scene_000.h5", scene_arrays[0])
        data = path.read_bytes()
        (tmp_path / "scene_001.h5").write_bytes(data[: len(data) // 3])
        (tmp_path / "scene_002.h5").write_text("not hdf5")
        for name in ("scene_001.h5", "scene_002.h5", "scene_003.h5"):
            with pytest.raises(SceneFormatError, match=name.replace(".", r"\.")):
                with open_scene(tmp_path / name) as f:
                    validate_scene(f)

    def test_degrees_rejected(self, tmp_path, scene_arrays):
        a = dict(scene_arrays[0])
        a["camera_angle"] = np.degrees(a["camera_angle"]).astype(np.float32)
        with pytest.raises(SceneFormatError, match="camera_angle.*radians"):
            write_scene(tmp_path / "scene_000.h5", a)

    def test_interrupted_write_leaves_no_file(self, tmp_path, scene_arrays, monkeypatch):
        a = dict(scene_arrays[0])
        real = h5py.File.create_dataset

        def boom(self, name, *args, **kw):
            if name == "roi_mask":
                raise KeyboardInterrupt
            return real(self, name, *args, **kw)

        monkeypatch.setattr(h5py.File, "create_dataset", boom, raising=False)
        with pytest.raises(KeyboardInterrupt):
            write_scene(tmp_path / "scene_000.h5", a)
        assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------------------------------------
# A data set's folder: never two data sets mixed, nothing half-written.
# ------------------------------------------------------------------------------------------------

TINY = S.SynthConfig.preset("small", image_size=(48, 64), num_scenes=3, images_per_scene=1, seed=2)


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def _stems_in_splits(folder):
    import json

    prot = json.loads((folder / "splits.json").read_text())["protocols"]
    return {stem for parts in prot.values() for entries in parts.values() for stem, _ in entries}


class TestDatasetFolder:
    def test_a_folder_with_a_data_set_is_refused(self, tmp_path):
        """Two scenes into a folder of three used to overwrite scene_000/001 and splits.json and keep the old
        scene_002: two data sets mixed. Now nothing is written."""
        S.generate_dataset(tmp_path, TINY, workers=1, progress=False)
        before = _snapshot(tmp_path)
        with pytest.raises(FileExistsError, match=r"already holds a data set.*overwrite=True"):
            S.generate_dataset(tmp_path, replace(TINY, num_scenes=2, seed=3), workers=1, progress=False)
        assert _snapshot(tmp_path) == before
        (tmp_path / "scene_000.h5").unlink()
        (tmp_path / "scene_001.h5").unlink()
        (tmp_path / "scene_002.h5").unlink()
        with pytest.raises(FileExistsError, match="splits.json"):  # a split file alone is a user's data too
            S.generate_dataset(tmp_path, TINY, workers=1, progress=False)

    def test_overwrite_removes_the_old_data_set_first(self, tmp_path):
        S.generate_dataset(tmp_path, TINY, workers=1, progress=False)
        (tmp_path / "preview.png").write_bytes(b"old picture")
        (tmp_path / ".scene_007.h5.123.abcd.tmp").write_bytes(b"left by a killed run")
        (tmp_path / "notes.txt").write_text("the user's")
        S.generate_dataset(tmp_path, replace(TINY, num_scenes=2), workers=1, progress=False, overwrite=True)
        assert sorted(p.name for p in tmp_path.iterdir()) == [
            "notes.txt",
            "scene_000.h5",
            "scene_001.h5",
            "splits.json",
            "synth_summary.json",
        ]
        assert _stems_in_splits(tmp_path) == {"scene_000", "scene_001"}

    def test_a_file_as_out_dir_and_bad_workers(self, tmp_path):
        (tmp_path / "f").write_text("x")
        with pytest.raises(NotADirectoryError, match="not a folder"):
            S.generate_dataset(tmp_path / "f", TINY, workers=1, progress=False)
        with pytest.raises(ValueError, match="workers"):
            S.generate_dataset(tmp_path / "d", TINY, workers=0, progress=False)
        assert not (tmp_path / "d").exists()

    def test_no_more_workers_than_scenes(self, tmp_path):
        """workers=64 for one scene used to start a pool of 64 processes, each importing torch."""
        summary = S.generate_dataset(tmp_path, replace(TINY, num_scenes=1), workers=64, progress=False)
        assert summary["workers"] == 1

    @pytest.mark.slow
    def test_a_killed_run_leaves_only_complete_scene_files(self, tmp_path):
        """SIGKILL while the second scene file is being written (no handler runs): the first file is complete,
        the second exists only as a hidden temp file, there is no splits.json; --force cleans up."""
        import subprocess
        import sys
        import textwrap

        script = textwrap.dedent(
            f"""
            import os, signal, h5py
            from sdca_models.data import synthetic as S
            real = h5py.File.create_dataset
            def killing(self, name, *a, **k):
                if name == "roi_mask" and ".scene_001.h5." in self.filename:
                    os.kill(os.getpid(), signal.SIGKILL)
                return real(self, name, *a, **k)
            h5py.File.create_dataset = killing
            cfg = S.SynthConfig.preset("small", image_size=(48, 64), num_scenes=3, images_per_scene=1, seed=2)
            S.generate_dataset({str(tmp_path)!r}, cfg, workers=1, progress=False)
            """
        )
        proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=300)
        assert proc.returncode == -9, proc.stderr.decode()[-2000:]
        names = sorted(p.name for p in tmp_path.iterdir())
        assert names[0].startswith(".scene_001.h5.") and names[0].endswith(".tmp")
        assert names[1:] == ["scene_000.h5"]
        with open_scene(tmp_path / "scene_000.h5") as f:
            assert validate_scene(f).n_images == 1
        S.generate_dataset(tmp_path, TINY, workers=1, progress=False, overwrite=True)
        assert sorted(p.name for p in tmp_path.iterdir()) == [
            "scene_000.h5",
            "scene_001.h5",
            "scene_002.h5",
            "splits.json",
            "synth_summary.json",
        ]


def _synth(tmp_path, capsys, *argv):
    from sdca_models.app.cli import main

    capsys.readouterr()
    rc = main(["synth", *argv])
    return rc, capsys.readouterr().err


TINY_ARGS = ("--preset", "small", "--image-size", "48", "64", "--images-per-scene", "1", "--workers", "1")


class TestSynthCommand:
    def test_refuses_an_existing_data_set_unless_force(self, tmp_path, capsys):
        out = tmp_path / "data"
        rc, _ = _synth(tmp_path, capsys, str(out), *TINY_ARGS, "--num-scenes", "3", "--quiet")
        assert rc == 0
        before = _snapshot(out)
        rc, err = _synth(tmp_path, capsys, str(out), *TINY_ARGS, "--num-scenes", "2", "--quiet")
        assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err
        assert err.startswith("sdca synth: OUT_DIR: ") and "already holds a data set" in err
        assert "--force" in err
        assert _snapshot(out) == before
        rc, _ = _synth(tmp_path, capsys, str(out), *TINY_ARGS, "--num-scenes", "2", "--quiet", "--force")
        assert rc == 0
        assert sorted(p.name for p in out.glob("scene_*.h5")) == ["scene_000.h5", "scene_001.h5"]
        assert _stems_in_splits(out) == {"scene_000", "scene_001"}

    @pytest.mark.parametrize(
        "args, flag",
        [
            (("--num-scenes", "-1"), "--num-scenes"),
            (("--images-per-scene", "0"), "--images-per-scene"),
            (("--image-size", "0", "0"), "--image-size"),
            (("--image-size", "8", "640"), "--image-size"),
            (("--sigma", "nan"), "--sigma"),
            (("--sigma", "-1"), "--sigma"),
            (("--seed", "-1"), "--seed"),
            (("--workers", "0"), "--workers"),
        ],
    )
    def test_bad_options_are_one_line_exit_2(self, tmp_path, capsys, args, flag):
        rc, err = _synth(tmp_path, capsys, str(tmp_path / "data"), "--quiet", *args)
        assert rc == 2 and err.count("\n") == 1 and err.startswith(f"sdca synth: {flag}: expected")
        assert not (tmp_path / "data").exists()

    def test_out_dir_a_file_or_under_a_file(self, tmp_path, capsys):
        (tmp_path / "f").write_text("x")
        for out in (tmp_path / "f", tmp_path / "f" / "sub"):
            rc, err = _synth(tmp_path, capsys, str(out), "--quiet")
            assert rc == 2 and err.count("\n") == 1 and err.startswith("sdca synth: OUT_DIR: ")
        assert (tmp_path / "f").read_text() == "x"


@pytest.mark.slow
def test_cli_synth_with_preview(tmp_path):
    from sdca_models.app.cli import main

    out = tmp_path / "synth"
    rc = main(
        [
            "synth",
            str(out),
            "--preset",
            "small",
            "--num-scenes",
            "3",
            "--images-per-scene",
            "2",
            "--workers",
            "1",
            "--quiet",
            "--preview",
        ]
    )
    assert rc == 0
    assert sorted(p.name for p in out.glob("scene_*.h5")) == ["scene_000.h5", "scene_001.h5", "scene_002.h5"]
    assert (out / "preview.png").stat().st_size > 10_000
    assert (out / "splits.json").is_file() and (out / "synth_summary.json").is_file()


def test_config_errors():
    with pytest.raises(ValueError, match="preset"):
        S.SynthConfig.preset("huge")
    with pytest.raises(ValueError, match="people_range"):
        S.SynthConfig(people_range=(0, 5))
    with pytest.raises(ValueError, match="height_range"):
        S.SynthConfig(height_range=(1.5, 4.0))


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_scenes", -1),
        ("images_per_scene", 0),
        ("num_scenes", 2.5),
        ("image_size", (0, 0)),
        ("bev_size", (8, 8)),
        ("sigma", 0.0),
        ("sigma", float("nan")),
        ("seed", -1),
        ("seed", True),
        ("compression", "zip"),
        ("in_bev_fraction", 1.5),
        ("pose_jitter_deg", -1.0),
        ("fov_deg", (0.0, 44.6)),
    ],
)
def test_config_field_errors_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        S.SynthConfig(**{field: value})
