"""Baselines: the CC oracle's BEV-Transform against an independent pinhole projection + scipy bilinear
sampling, its renormalisation against a brute-force count inside the ground ROI, the mass-preserving area
ratio against finite differences, the point oracle against similar triangles, the DET adapter and the
pseudo-detector against the feet they come from, and the IV-Net adapters."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.ndimage import map_coordinates
from torch import nn

import sdca_geom as g
from sdca_models.evaluation.baselines import (
    BASELINES,
    MODEL_BASELINES,
    PseudoDetector,
    baseline_bev,
    boxes_to_bev_density,
    homography_area_ratio,
    iv_roi_mask,
    points_to_bev_density,
    pseudo_boxes,
    renormalise_to_roi,
    warp_density,
)


@pytest.fixture(scope="module")
def batch(tmp_path_factory) -> dict:
    from sdca_models.data import CityUHKBEV, collate_sdca
    from sdca_models.data.synthetic import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("tinydata")
    cfg = SynthConfig(
        image_size=(64, 96), num_scenes=2, images_per_scene=3, people_range=(2, 10), seed=8, compression=None
    )
    generate_dataset(root, cfg, workers=1, progress=False)
    ds = CityUHKBEV(Path(root))
    return collate_sdca([ds[i] for i in range(len(ds))])


# --------------------------------------------------------------------------------------------------
# An independent camera: full pinhole projection, and the BEV grid of docs/geometry.md.
# --------------------------------------------------------------------------------------------------


def pinhole(X: np.ndarray, h: float, th: float, fu: float, fv: float, uc: float, vc: float):
    """World points (..., 3) → (u, v, depth); camera at (0, 0, h), optical axis pitched down by th."""
    axis = np.array([math.cos(th), 0.0, -math.sin(th)])
    right = np.array([0.0, -1.0, 0.0])
    down = np.array([-math.sin(th), 0.0, -math.cos(th)])
    P = X - np.array([0.0, 0.0, h])
    z = P @ axis
    return uc + fu * (P @ right) / z, vc + fv * (P @ down) / z, z


def bev_world(h: float, th: float, fv: float, vc: float, bev_size: tuple[int, int]):
    """World (x, y) of every BEV pixel centre: x = x_c + s (H_B/2 − v^B), y = s (W_B/2 − u^B)."""
    H_B, W_B = bev_size
    s = (2 * vc / H_B) * h / (math.sin(th) * (vc * math.cos(th) + fv * math.sin(th)))
    vB, uB = np.meshgrid(np.arange(H_B, dtype=float), np.arange(W_B, dtype=float), indexing="ij")
    return h / math.tan(th) + s * (H_B / 2 - vB), s * (W_B / 2 - uB), s


def cam_numbers(batch: dict, b: int):
    H, W = batch["image"].shape[-2:]
    return (
        float(batch["camera_height"][b]),
        float(batch["camera_angle"][b]),
        float(batch["camera_fu"][b]),
        float(batch["camera_fv"][b]),
        W / 2.0,
        H / 2.0,
    )


def reference_warp(img: np.ndarray, cam, plane: float, bev_size) -> np.ndarray:
    h, th, fu, fv, uc, vc = cam
    x, y, _ = bev_world(h, th, fv, vc, bev_size)
    u, v, z = pinhole(np.stack([x, y, np.full_like(x, plane)], -1), h, th, fu, fv, uc, vc)
    # "grid-constant": zero padding with interpolation across the border, as grid_sample(zeros).
    out = map_coordinates(
        img, [np.where(z > 0, v, -10), np.where(z > 0, u, -10)], order=1, mode="grid-constant", cval=0.0
    )
    return np.where(z > 0, out, 0.0)


# --------------------------------------------------------------------------------------------------


class TestCCOracle:
    def test_matches_pinhole_and_bilinear_sampling(self, batch):
        out = baseline_bev("cc-oracle-plain", batch)
        assert out.shape == batch["bev_map"].shape and out.dtype == torch.float32
        for b in range(out.shape[0]):
            ref = reference_warp(
                batch["head_map"][b, 0].double().numpy(), cam_numbers(batch, b), 1.75, tuple(out.shape[-2:])
            )
            scale = float(batch["head_map"][b].max())
            np.testing.assert_allclose(out[b, 0].numpy(), ref, atol=2e-4 * scale, rtol=0)
            assert float(out[b].max()) > 0.1 * scale  # the people land on the map

    def test_feet_oracle_uses_the_ground_plane(self, batch):
        out = baseline_bev("feet-oracle", batch)
        ref = reference_warp(
            batch["feet_map"][0, 0].double().numpy(), cam_numbers(batch, 0), 0.0, tuple(out.shape[-2:])
        )
        np.testing.assert_allclose(out[0, 0].numpy(), ref, atol=2e-4 * float(batch["feet_map"][0].max()))

    def test_gt_bev(self, batch):
        assert torch.equal(baseline_bev("gt-bev", batch), batch["bev_map"])


class TestAreaRatio:
    def test_against_finite_differences(self, batch):
        cam = cam_numbers(batch, 1)
        h, th, fu, fv, uc, vc = cam
        size = (16, 24)
        gcam = g.GroundCamera.create(h, th, fu, fv, uc, vc).to(torch.float64)
        ratio = homography_area_ratio(gcam.image_from_bev(size, plane_height=1.75), size)[0, 0].numpy()
        x, y, s = bev_world(h, th, fv, vc, size)
        # d(x, y)/d(u^B, v^B) = diag(-s, -s) (axes swapped): central differences in the world instead.
        eps = 1e-4

        def uv(dx, dy):
            X = np.stack([x + dx, y + dy, np.full_like(x, 1.75)], -1)
            u, v, _ = pinhole(X, h, th, fu, fv, uc, vc)
            return u, v

        u_vb = [(a - b) / (2 * eps) * -s for a, b in zip(uv(eps, 0), uv(-eps, 0), strict=True)]  # ∂/∂v^B
        u_ub = [(a - b) / (2 * eps) * -s for a, b in zip(uv(0, eps), uv(0, -eps), strict=True)]  # ∂/∂u^B
        det = np.abs(u_ub[0] * u_vb[1] - u_vb[0] * u_ub[1])
        np.testing.assert_allclose(ratio, det, rtol=1e-5)

    def test_mass_preserving_warp_keeps_a_person(self):
        cam = g.GroundCamera.from_fov(8.0, 0.6, (96, 128))
        # A head 1.75 m above a ground point well inside both views.
        world = torch.tensor([[[cam.bev_center()[0, 0].item() + 1.0, 0.5]]], dtype=torch.float64)
        uv, _ = cam.to(torch.float64).world_to_image(world, plane_height=1.75)
        head = g.render_heatmap(uv, (96, 128), sigma=4.0).float()
        plain = warp_density(head, cam.to(torch.float32), 1.75)
        kept = warp_density(head, cam.to(torch.float32), 1.75, preserve_mass=True)
        assert float(kept.sum()) == pytest.approx(1.0, abs=0.03)
        assert abs(float(plain.sum()) - 1.0) > 0.1  # the plain BEV-Transform changes the mass


class TestPointOracle:
    @pytest.mark.parametrize("head_height", [1.75, 1.55])
    def test_peak_where_similar_triangles_put_it(self, head_height):
        h, th, size = 9.0, 0.55, (96, 128)
        cam = g.GroundCamera.from_fov(h, th, size)
        fu, fv = float(cam.fu[0]), float(cam.fv[0])
        x0, y0 = h / math.tan(th) + 2.0, -1.3
        u, v, _ = pinhole(np.array([x0, y0, head_height]), h, th, fu, fv, 64.0, 48.0)
        pts = torch.tensor([[[u, v]]], dtype=torch.float32)
        out = points_to_bev_density(pts, torch.tensor([1]), cam, 1.75, size, sigma=2.0)
        # The ray through the head meets the 1.75 m plane at t = (h − 1.75)/(h − z_head).
        t = (h - 1.75) / (h - head_height)
        x, y, s = bev_world(h, th, fv, 48.0, size)
        target = np.unravel_index(np.argmin((x - t * x0) ** 2 + (y - t * y0) ** 2), size)
        peak = np.unravel_index(int(out[0, 0].argmax()), size)
        assert peak == target
        assert float(out.sum()) == pytest.approx(1.0, abs=1e-5)
        if head_height != 1.75:
            assert math.hypot((t - 1) * x0, (t - 1) * y0) > 2 * s  # the error is visible on the map


class _Stub(nn.Module):
    """A 'model' returning the batch's own maps and pose (magnified like BEV-Net)."""

    def __init__(self, batch: dict, dh: float = 0.0, dth: float = 0.0):
        super().__init__()
        self.batch = batch
        self.dh = dh
        self.dth = dth
        self.p = nn.Parameter(torch.zeros(()))

    def forward(self, image, camera, teacher_forcing=False):
        b = self.batch
        return {
            "head_map": 100 * b["head_map"],
            "feet_map": 100 * b["feet_map"],
            "bev_map": 100 * b["bev_map"],
            "height": b["camera_height"] + self.dh,
            "pitch": b["camera_angle"] + self.dth,
        }


class TestIVNet:
    def test_perfect_iv_net_is_the_oracle(self, batch):
        stub = _Stub(batch)
        torch.testing.assert_close(baseline_bev("ivnet-head", batch, stub), baseline_bev("cc-oracle", batch))
        cam = g.GroundCamera.create(
            batch["camera_height"], batch["camera_angle"], batch["camera_fu"], batch["camera_fv"], 48.0, 32.0
        )
        feet = renormalise_to_roi(baseline_bev("feet-oracle", batch), batch["feet_map"], cam)
        torch.testing.assert_close(baseline_bev("ivnet-feet", batch, stub), feet)

    def test_uses_the_predicted_pose(self, batch):
        off = baseline_bev("ivnet-head", batch, _Stub(batch, dh=2.0))
        assert not torch.allclose(off, baseline_bev("cc-oracle", batch))

    def test_errors(self, batch):
        with pytest.raises(ValueError, match="unknown baseline"):
            baseline_bev("magic", batch)
        with pytest.raises(ValueError, match="needs a trained model"):
            baseline_bev("ivnet-head", batch)

        class NoHead(_Stub):
            def forward(self, *a, **k):
                out = super().forward(*a, **k)
                del out["head_map"]
                return out

        with pytest.raises(ValueError, match="no head branch"):
            baseline_bev("ivnet-head", batch, NoHead(batch))
        assert set(BASELINES) >= {"cc-oracle", "ivnet-head", "ivnet-feet", "feet-oracle", "gt-bev"}

    def test_real_model_runs(self, batch):
        from sdca_models.network.bevnet import build_bevnet

        torch.manual_seed(0)
        out = baseline_bev("ivnet-head", batch, build_bevnet("bevnet-tiny"))
        assert (
            out.shape == batch["bev_map"].shape and bool(torch.isfinite(out).all()) and float(out.min()) >= 0
        )


# --------------------------------------------------------------------------------------------------
# The paper's CC oracle (renormalised inside the ground ROI) and the DET pipeline.
# --------------------------------------------------------------------------------------------------


def ground_of_pixels(u: np.ndarray, v: np.ndarray, h: float, th: float, fu, fv, uc, vc):
    """The ground point (x, y) of each pixel's ray and whether it is in front of the camera."""
    axis = np.array([math.cos(th), 0.0, -math.sin(th)])
    right = np.array([0.0, -1.0, 0.0])
    down = np.array([-math.sin(th), 0.0, -math.cos(th)])
    d = axis + ((u - uc) / fu)[..., None] * right + ((v - vc) / fv)[..., None] * down
    t = -h / np.where(d[..., 2] < 0, d[..., 2], -1e-300)
    return t * d[..., 0], t * d[..., 1], d[..., 2] < 0


def brute_force_roi(cam, image_size, bev_size) -> np.ndarray:
    """Pixels whose ground point lies in the BEV map's pixel area, from the pinhole model above."""
    h, th, fu, fv, uc, vc = cam
    H, W = image_size
    H_B, W_B = bev_size
    v, u = np.meshgrid(np.arange(H, dtype=float), np.arange(W, dtype=float), indexing="ij")
    x, y, front = ground_of_pixels(u, v, h, th, fu, fv, uc, vc)
    _, _, s = bev_world(h, th, fv, vc, bev_size)
    uB, vB = W_B / 2 - y / s, H_B / 2 - (x - h / math.tan(th)) / s
    return front & (uB >= -0.5) & (uB < W_B - 0.5) & (vB >= -0.5) & (vB < H_B - 0.5)


def nearest_bev_pixel(x0: float, y0: float, cam, bev_size) -> tuple[int, int]:
    h, th, _, fv, _, vc = cam
    x, y, _ = bev_world(h, th, fv, vc, bev_size)
    return np.unravel_index(np.argmin((x - x0) ** 2 + (y - y0) ** 2), bev_size)


def one_person_batch(h=8.0, th=0.6, size=(96, 128), dx=1.5, y0=-1.0, head_height=1.75, sigma=2.0):
    """A batch of one image with one person whose head is ``head_height`` above the feet."""
    cam = g.GroundCamera.from_fov(h, th, size)
    fu, fv = float(cam.fu[0]), float(cam.fv[0])
    numbers = (h, th, fu, fv, size[1] / 2, size[0] / 2)
    x0 = h / math.tan(th) + dx
    uh, vh, _ = pinhole(np.array([x0, y0, head_height]), *numbers)
    uf, vf, _ = pinhole(np.array([x0, y0, 0.0]), *numbers)
    head = torch.tensor([[[uh, vh]]], dtype=torch.float64)
    feet = torch.tensor([[[uf, vf]]], dtype=torch.float64)
    batch = {
        "image": torch.zeros(1, 3, *size),
        "head_map": g.render_heatmap(head, size, sigma=sigma).float(),
        "feet_map": g.render_heatmap(feet, size, sigma=sigma).float(),
        "bev_map": torch.zeros(1, 1, *size),
        "head_points": head.float(),
        "feet_points": feet.float(),
        "feet_visible": torch.ones(1, 1, dtype=torch.bool),
        "num_people": torch.tensor([1]),
        "camera_height": torch.tensor([h]),
        "camera_angle": torch.tensor([th]),
        "camera_fu": torch.tensor([fu]),
        "camera_fv": torch.tensor([fv]),
    }
    return batch, numbers, (x0, y0)


class TestPaperCCOracle:
    def test_roi_matches_a_brute_force_back_projection(self, batch):
        size = tuple(batch["image"].shape[-2:])
        cam = g.GroundCamera.create(
            batch["camera_height"], batch["camera_angle"], batch["camera_fu"], batch["camera_fv"], 48.0, 32.0
        )
        roi = iv_roi_mask(cam, size, size)
        for b in range(roi.shape[0]):
            ref = brute_force_roi(cam_numbers(batch, b), size, size)
            assert 0 < ref.sum() < ref.size
            assert int((roi[b, 0].numpy() != ref).sum()) <= 2  # points within rounding of the border

    def test_renormalisation_keeps_the_count_inside_the_roi(self, batch):
        out = baseline_bev("cc-oracle", batch).double()
        plain = baseline_bev("cc-oracle-plain", batch).double()
        size = tuple(batch["image"].shape[-2:])
        for b in range(out.shape[0]):
            roi = brute_force_roi(cam_numbers(batch, b), size, size)
            count = float(batch["head_map"][b, 0].double().numpy()[roi].sum())
            assert count > 0.5
            assert float(out[b].sum()) == pytest.approx(count, rel=1e-4)
            # the same map up to one factor, which is not 1: the plain warp changes the mass
            factor = float(out[b].sum() / plain[b].sum())
            torch.testing.assert_close(out[b], plain[b] * factor, rtol=1e-6, atol=1e-9)
            assert abs(factor - 1) > 0.05

    @pytest.mark.parametrize("name", ["cc-oracle", "cc-oracle-plain", "cc-oracle-jacobian"])
    def test_a_head_at_the_plane_lands_on_its_feet(self, name):
        one, numbers, (x0, y0) = one_person_batch(head_height=1.75)
        out = baseline_bev(name, one)[0, 0].double()
        size = tuple(out.shape)
        cam = g.GroundCamera.create(*numbers).to(torch.float64)
        feet = cam.world_to_bev(torch.tensor([[[x0, y0]]], dtype=torch.float64), size)[0, 0]
        # The warp stretches the blob along the ray, so its peak is within a pixel's diagonal of the feet
        # and its centre of mass within 0.75 pixel; a head 30 cm lower lands more than 2 pixels away.
        peak = torch.tensor(np.unravel_index(int(out.argmax()), size)[::-1], dtype=torch.float64)
        assert float((peak - feet).norm()) <= math.sqrt(2)
        v, u = torch.meshgrid(torch.arange(size[0]).double(), torch.arange(size[1]).double(), indexing="ij")
        centre = torch.stack([(out * u).sum(), (out * v).sum()]) / out.sum()
        assert float((centre - feet).norm()) < 0.75
        low, _, _ = one_person_batch(head_height=1.45)
        low_out = baseline_bev(name, low)[0, 0].double()
        low_centre = torch.stack([(low_out * u).sum(), (low_out * v).sum()]) / low_out.sum()
        assert float((low_centre - feet).norm()) > 2.0

    def test_a_head_point_at_the_plane_lands_on_its_feet(self):
        one, numbers, (x0, y0) = one_person_batch(head_height=1.75)
        out = baseline_bev("cc-oracle-points", one, sigma=2.0)
        size = tuple(out.shape[-2:])
        assert np.unravel_index(int(out[0, 0].argmax()), size) == nearest_bev_pixel(x0, y0, numbers, size)

    def test_a_map_without_mass_stays_empty(self):
        one, _, _ = one_person_batch()
        one["head_map"] = torch.zeros_like(one["head_map"])
        assert float(baseline_bev("cc-oracle", one).abs().sum()) == 0.0


class TestDET:
    def test_pseudo_boxes_stand_on_the_feet_with_the_papers_aspect(self):
        head = torch.tensor([[40.0, 10.0], [70.0, 50.0]])
        feet = torch.tensor([[42.0, 40.0], [71.0, 60.0]])
        th = 0.7
        boxes = pseudo_boxes(head, feet, th)
        np.testing.assert_allclose((boxes[:, 0] + boxes[:, 2]) / 2, [42.0, 71.0])  # bottom centre = feet
        np.testing.assert_allclose(boxes[:, 3], [40.0, 60.0])
        np.testing.assert_allclose(boxes[:, 1], [10.0, 50.0])  # top at the head
        np.testing.assert_allclose(boxes[:, 2] - boxes[:, 0], np.array([30.0, 10.0]) / (3 * math.cos(th)))

    def test_a_box_maps_its_bottom_centre_to_the_feet(self):
        one, numbers, (x0, y0) = one_person_batch(dx=2.0, y0=1.5)
        cam = g.GroundCamera.create(*numbers)
        uf, vf = one["feet_points"][0, 0].tolist()
        box = torch.tensor([[uf - 6.0, vf - 25.0, uf + 6.0, vf, 0.9], [10.0, 10.0, 20.0, 40.0, 0.2]])
        out = boxes_to_bev_density([box], cam, (96, 128), sigma=2.0)
        assert float(out.sum()) == pytest.approx(1.0, abs=1e-5)  # the low-score box is left out
        assert np.unravel_index(int(out[0, 0].argmax()), (96, 128)) == nearest_bev_pixel(
            x0, y0, numbers, (96, 128)
        )
        # and the pseudo-detector's own box of this person does the same
        det = baseline_bev(
            "det-pseudo", one, sigma=2.0, detector=PseudoDetector(false_positives=0, noise=0, recall=1)
        )
        torch.testing.assert_close(det, out)

    def test_a_perfect_pseudo_detector_gives_the_ground_truth_points(self, batch):
        perfect = PseudoDetector(
            recall=1.0, occluded_recall=1.0, min_height=0.0, false_positives=0.0, noise=0.0
        )
        out = baseline_bev("det-pseudo", batch, sigma=2.5, detector=perfect)
        H, W = batch["image"].shape[-2:]
        for b in range(out.shape[0]):
            n = int(batch["num_people"][b])
            boxes = pseudo_boxes(
                batch["head_points"][b, :n], batch["feet_points"][b, :n], float(batch["camera_angle"][b])
            )
            inside = (boxes[:, 0] >= 0) & (boxes[:, 1] >= 0) & (boxes[:, 2] <= W) & (boxes[:, 3] <= H)
            assert int(inside.sum()) >= 1
            ref = g.render_heatmap(batch["bev_points"][b : b + 1, :n][:, inside].double(), (H, W), sigma=2.5)
            # the box's bottom centre sits on the feet annotation, whose BEV point the data set stores
            torch.testing.assert_close(out[b : b + 1].double(), ref, atol=2e-5, rtol=0)

    def test_recall_false_positives_and_noise(self):
        h, th, size = 10.0, 0.5, (384, 512)
        cam = g.GroundCamera.from_fov(h, th, size)
        numbers = (h, th, float(cam.fu[0]), float(cam.fv[0]), 256.0, 192.0)
        rng = np.random.default_rng(0)
        x = h / math.tan(th) + rng.uniform(-3, 3, 2000)
        y = rng.uniform(-4, 4, 2000)
        uh, vh, _ = pinhole(np.stack([x, y, np.full_like(x, 1.75)], -1), *numbers)
        uf, vf, _ = pinhole(np.stack([x, y, np.zeros_like(x)], -1), *numbers)
        head = torch.tensor(np.stack([uh, vh], -1))
        feet = torch.tensor(np.stack([uf, vf], -1))
        boxes = pseudo_boxes(head, feet, th)
        inside = (boxes[:, 0] > 0) & (boxes[:, 1] > 0) & (boxes[:, 2] < 512) & (boxes[:, 3] < 384)
        head, feet = head[inside], feet[inside]
        n = len(feet)
        assert n > 1000 and float((boxes[inside, 3] - boxes[inside, 1]).min()) > 0.05 * 384
        found = len(PseudoDetector(recall=0.6, false_positives=0, noise=0).boxes(head, feet, cam, size))
        assert abs(found / n - 0.6) < 4 * math.sqrt(0.6 * 0.4 / n)
        occluded = torch.zeros(n, dtype=torch.bool)
        found = len(
            PseudoDetector(occluded_recall=0.3, false_positives=0, noise=0).boxes(
                head, feet, cam, size, occluded
            )
        )
        assert abs(found / n - 0.3) < 4 * math.sqrt(0.3 * 0.7 / n)
        none, small = torch.zeros(0, 2), g.GroundCamera.from_fov(h, th, (48, 64))
        fps = PseudoDetector(false_positives=400.0).boxes(none, none, small, (48, 64))
        assert abs(len(fps) - 400) < 4 * math.sqrt(400)  # Poisson(400)
        # false positives stand on the ground region of interest, sized for a person there
        roi = brute_force_roi((h, th, float(small.fu[0]), float(small.fv[0]), 32.0, 24.0), (48, 64), (48, 64))
        u, v = ((fps[:, 0] + fps[:, 2]) / 2).round().long(), fps[:, 3].round().long()
        unclipped = (fps[:, 3] < 48) & (fps[:, 0] > 0) & (fps[:, 2] < 64)
        assert bool(torch.from_numpy(roi)[v[unclipped].clamp(max=47), u[unclipped].clamp(max=63)].all())
        noisy = PseudoDetector(recall=1.0, false_positives=0, noise=0.05).boxes(head, feet, cam, size)
        hgt = feet[:, 1] - head[:, 1]
        du = ((noisy[:, 0] + noisy[:, 2]) / 2 - feet[:, 0]) / hgt
        dv = (noisy[:, 3] - feet[:, 1]) / hgt
        assert float(du.std()) == pytest.approx(0.05 / math.sqrt(2), rel=0.1)
        assert float(dv.std()) == pytest.approx(0.05, rel=0.1)

    def test_draws_do_not_depend_on_the_batch(self, batch):
        det = PseudoDetector(recall=0.5, false_positives=2.0)
        whole = baseline_bev("det-pseudo", batch, detector=det)
        for b in range(whole.shape[0]):
            single = {k: v[b : b + 1] for k, v in batch.items()}
            torch.testing.assert_close(baseline_bev("det-pseudo", single, detector=det), whole[b : b + 1])
        assert not torch.equal(whole, baseline_bev("det-pseudo", batch, detector=PseudoDetector(seed=1)))

    def test_predicted_pose(self, batch):
        assert "det-pseudo-pred-pose" in MODEL_BASELINES
        det = PseudoDetector(noise=0.0)
        ref = baseline_bev("det-pseudo", batch, detector=det)
        torch.testing.assert_close(
            baseline_bev("det-pseudo-pred-pose", batch, _Stub(batch), detector=det), ref
        )
        # On the ground plane the camera height only scales the BEV grid: the BEV pixels of the feet do
        # not change with it (the metres do, on the ground truth's grid); the pitch moves them.
        same = baseline_bev("det-pseudo-pred-pose", batch, _Stub(batch, dh=2.0), detector=det)
        torch.testing.assert_close(same, ref, atol=1e-5, rtol=0)
        off = baseline_bev("det-pseudo-pred-pose", batch, _Stub(batch, dth=0.05), detector=det)
        assert float((off - ref).abs().max()) > 1e-3
        with pytest.raises(ValueError, match="needs a trained model"):
            baseline_bev("det-pseudo-pred-pose", batch)

    def test_bad_settings(self):
        with pytest.raises(ValueError, match="recall"):
            PseudoDetector(recall=1.5)
        with pytest.raises(ValueError, match="noise"):
            PseudoDetector(noise=float("nan"))
        with pytest.raises(ValueError, match="one \\(K, 5\\) tensor per camera"):
            boxes_to_bev_density([], g.GroundCamera.from_fov(5.0, 0.5, (32, 32)), (32, 32))
