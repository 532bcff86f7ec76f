import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch.autograd import gradcheck

from sdca_geom import GroundCamera, render_bev_map, render_heatmap, world_to_image
from sdca_geom import metrics as M
from sdca_geom.metrics import SDCAAccumulator, chamfer_distance, evaluate_sdca, mask_iou

from .test_heatmaps import brute_peaks
from .test_risk import brute_risk


def brute_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    t1 = np.mean([min(np.hypot(*(p - q)) for q in b) for p in a])
    t2 = np.mean([min(np.hypot(*(p - q)) for p in a) for q in b])
    return float(t1 + t2)


point_sets = st.integers(1, 25).flatmap(
    lambda n: st.lists(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), min_size=n, max_size=n)
)


class TestChamferDistance:
    def test_smoke(self, dtype):
        a = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=dtype)
        b = torch.tensor([[0.0, 1.0]], dtype=dtype)
        d = chamfer_distance(a, b)
        assert d.shape == () and d.dtype == dtype
        assert float(d) == pytest.approx((1 + math.sqrt(2)) / 2 + 1, rel=1e-6)

    @given(point_sets, point_sets)
    def test_matches_brute_force_and_is_symmetric(self, a, b):
        A, B = np.array(a), np.array(b)
        d_ab = float(chamfer_distance(torch.tensor(A), torch.tensor(B)))
        assert d_ab == pytest.approx(brute_chamfer(A, B), rel=1e-12, abs=1e-12)
        assert d_ab == pytest.approx(float(chamfer_distance(torch.tensor(B), torch.tensor(A))), abs=1e-12)

    @given(point_sets, st.floats(-100, 100), st.floats(-100, 100), st.floats(0, 2 * math.pi))
    def test_zero_for_identical_and_rigid_invariant(self, a, tx, ty, angle):
        A = torch.tensor(a, dtype=torch.float64)
        assert float(chamfer_distance(A, A.clone())) == 0.0
        B = A.flip(0) + torch.tensor([0.3, -0.2], dtype=torch.float64)
        c, s = math.cos(angle), math.sin(angle)
        R = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
        t = torch.tensor([tx, ty], dtype=torch.float64)
        d = float(chamfer_distance(A, B))
        assert float(chamfer_distance(A + t, B + t)) == pytest.approx(d, abs=1e-9)
        assert float(chamfer_distance(A @ R.T + t, B @ R.T + t)) == pytest.approx(d, abs=1e-9)

    def test_empty_sets(self):
        e = torch.zeros(0, 2, dtype=torch.float64)
        p = torch.tensor([[1.0, 2.0], [30.0, 0.0]], dtype=torch.float64)
        assert float(chamfer_distance(e, e)) == 0.0
        assert float(chamfer_distance(e, p)) == M.EMPTY_DISTANCE == float(chamfer_distance(p, e))
        # The same wherever the people (and so the camera) are.
        assert float(chamfer_distance(e, p + 1e3)) == M.EMPTY_DISTANCE
        assert float(chamfer_distance(e, p, empty_distance=3.0)) == 3.0
        assert math.isinf(float(chamfer_distance(e, p, empty_distance=float("inf"))))

    def test_blocked_computation(self, monkeypatch):
        rng = np.random.default_rng(0)
        A, B = rng.uniform(0, 20, (37, 2)), rng.uniform(0, 20, (23, 2))
        full = float(chamfer_distance(torch.tensor(A), torch.tensor(B)))
        monkeypatch.setattr(M, "_BLOCK", 50)  # 2 rows per block
        assert float(chamfer_distance(torch.tensor(A), torch.tensor(B))) == pytest.approx(full, abs=1e-12)
        assert full == pytest.approx(brute_chamfer(A, B), abs=1e-12)

    def test_gradcheck(self):
        a = torch.tensor([[0.0, 0.0], [1.0, 0.3], [4.0, 1.0]], dtype=torch.float64, requires_grad=True)
        b = torch.tensor([[0.2, 1.0], [3.0, -1.0]], dtype=torch.float64, requires_grad=True)
        assert gradcheck(chamfer_distance, (a, b))

    def test_exception(self):
        p = torch.zeros(2, 2)
        with pytest.raises(ValueError, match="pred"):
            chamfer_distance(torch.zeros(2, 3), p)
        with pytest.raises(TypeError, match="dtype"):
            chamfer_distance(p, p.double())
        with pytest.raises(ValueError, match="finite"):
            chamfer_distance(p, torch.tensor([[float("nan"), 0.0]]))
        with pytest.raises(ValueError, match="empty_distance"):
            chamfer_distance(p, p, empty_distance=-1.0)
        with pytest.raises(ValueError, match="empty_distance"):
            chamfer_distance(p, p, empty_distance=float("nan"))


class TestMaskIoU:
    @given(st.integers(0, 2**31 - 1), st.floats(0.0, 1.0), st.floats(0.0, 1.0))
    def test_matches_numpy_and_lies_in_unit_interval(self, seed, fa, fb):
        rng = np.random.default_rng(seed)
        a = rng.uniform(size=(3, 1, 7, 9)) < fa
        b = rng.uniform(size=(3, 1, 7, 9)) < fb
        got = mask_iou(torch.tensor(a), torch.tensor(b)).numpy()
        for k in range(3):
            union = (a[k] | b[k]).sum()
            ref = 1.0 if union == 0 else (a[k] & b[k]).sum() / union
            assert got[k] == pytest.approx(ref, abs=1e-15)
        assert bool(((got >= 0) & (got <= 1)).all())

    def test_both_empty_is_one_and_one_empty_is_zero(self):
        e = torch.zeros(1, 1, 3, 3, dtype=torch.bool)
        f = torch.ones(1, 1, 3, 3, dtype=torch.bool)
        assert mask_iou(e, e).tolist() == [1.0] and mask_iou(e, f).tolist() == [0.0]

    def test_exception(self):
        with pytest.raises(TypeError, match="bool"):
            mask_iou(torch.zeros(1, 1, 2, 2), torch.zeros(1, 1, 2, 2, dtype=torch.bool))
        with pytest.raises(ValueError, match="shape"):
            mask_iou(torch.zeros(1, 1, 2, 2, dtype=torch.bool), torch.zeros(2, 1, 2, 2, dtype=torch.bool))


# --------------------------------------------------------------------------------------------------
# evaluate_sdca against an independent numpy/scipy evaluation
# --------------------------------------------------------------------------------------------------

BEV = (96, 128)


def _cameras():
    # About 0.08, 0.15 and 0.5 m per BEV pixel at 96x128: disc radii of 17.7, 10.2 and 3.0 px.
    return GroundCamera.from_fov(
        torch.tensor([4.0, 6.0, 12.0], dtype=torch.float64),
        torch.tensor([0.5, 0.45, 0.3], dtype=torch.float64),
        BEV,
    )


def _scene(seed, n=15, drop=0.3, jitter=1.5):
    """Ground truth rendered from people on the BEV grid; a prediction with moved, missed and false people
    and a faint background."""
    rng = np.random.default_rng(seed)
    cam = _cameras()
    H, W = BEV
    gt_uv = rng.uniform([-4, -4], [W + 4, H + 4], (3, n, 2))  # a few just outside the canvas
    world = cam.bev_to_world(torch.tensor(gt_uv), BEV)
    feet, _ = world_to_image(world, *cam.as_tuple())
    target = render_bev_map(feet, cam, BEV)
    keep = rng.uniform(size=(3, n)) > drop
    pred_uv = np.concatenate(
        [gt_uv + rng.normal(0, jitter, gt_uv.shape), rng.uniform([0, 0], [W, H], (3, 3, 2))], 1
    )
    valid = torch.tensor(np.concatenate([keep, np.ones((3, 3), bool)], 1))
    pred = render_heatmap(torch.tensor(pred_uv), BEV, valid=valid)
    pred = pred + torch.tensor(rng.uniform(0, 4e-4, pred.shape))
    return cam, pred, target, world


def reference_evaluate(pred, target, cam, gt_world=None):
    p, t = pred.numpy(), target.numpy()
    H, W = BEV
    h, th = cam.height.numpy(), cam.pitch.numpy()
    fv, vc = cam.fv.numpy(), cam.vc.numpy()
    # Paper eq. (bev_scale) generalised to H_B, and eq. (BEVh): written out, not taken from the package.
    s = (2 * vc / H) * h / (np.sin(th) * (vc * np.cos(th) + fv * np.sin(th)))
    xc = h / np.tan(th)
    risk_p, risk_t = brute_risk(p, s, 1.5), brute_risk(t, s, 1.5)
    rows = []
    for b in range(p.shape[0]):
        mp, mt = risk_p[b, 0] >= 1.8, risk_t[b, 0] >= 1.8
        union = (mp | mt).sum()
        iou = 1.0 if union == 0 else (mp & mt).sum() / union
        gp = (p[b, 0] * mp).sum() / (H * W * s[b] ** 2)
        gt = (t[b, 0] * mt).sum() / (H * W * s[b] ** 2)

        def world(uv, b=b):
            uv = np.array(uv, dtype=np.float64).reshape(-1, 2)
            return np.stack([xc[b] + s[b] * (H / 2 - uv[:, 1]), s[b] * (W / 2 - uv[:, 0])], 1)

        P = world(brute_peaks(p[b, 0], 5, 1e-3))
        G = world(brute_peaks(t[b, 0], 5, 1e-3)) if gt_world is None else gt_world[b]
        if len(P) and len(G):
            D = brute_chamfer(P, G)
        else:
            D = 0.0 if len(P) == len(G) == 0 else M.EMPTY_DISTANCE
        rows.append(
            dict(
                bev_mse=np.mean((p[b] - t[b]) ** 2),
                chamfer=D,
                chamfer_n=D / 3.0,
                risk_iou=iou,
                global_risk_pred=gp,
                global_risk_gt=gt,
                global_risk_se=(gp - gt) ** 2,
                num_pred=len(P),
                num_gt=len(G),
            )
        )
    return rows


class TestEvaluateSDCA:
    @pytest.mark.parametrize("seed", range(3))
    def test_matches_reference(self, seed):
        cam, pred, target, _ = _scene(seed)
        out = evaluate_sdca(pred, target, cam)
        ref = reference_evaluate(pred, target, cam)
        for b, row in enumerate(ref):
            for k, v in row.items():
                assert float(out[k][b]) == pytest.approx(v, rel=1e-9, abs=1e-12), (b, k)
        # The scene exercises the metrics: partial overlaps and real localisation errors.
        iou = out["risk_iou"]
        assert bool(((iou > 0) & (iou < 1)).any()) and float(out["chamfer"].max()) < M.EMPTY_DISTANCE

    def test_gt_points_instead_of_gt_peaks(self):
        cam, pred, target, world = _scene(4)
        H, W = BEV
        uv = cam.world_to_bev(world, BEV)
        inside = (uv[..., 0] >= -0.5) & (uv[..., 0] < W - 0.5) & (uv[..., 1] >= -0.5) & (uv[..., 1] < H - 0.5)
        gt_world = [world[b][inside[b]].numpy() for b in range(3)]
        out = evaluate_sdca(pred, target, cam, gt_points=world)
        ref = reference_evaluate(pred, target, cam, gt_world=gt_world)
        for b, row in enumerate(ref):
            assert float(out["chamfer"][b]) == pytest.approx(row["chamfer"], rel=1e-9)
            assert int(out["num_gt"][b]) == len(gt_world[b]) == int(inside[b].sum())
        # Counts and masks select people exactly like the mask form.
        counts = torch.tensor([5, 0, 15])
        by_count = evaluate_sdca(pred, target, cam, gt_points=world, gt_valid=counts)
        mask = torch.arange(15)[None] < counts[:, None]
        by_mask = evaluate_sdca(pred, target, cam, gt_points=world, gt_valid=mask)
        assert torch.equal(by_count["chamfer"], by_mask["chamfer"])
        assert float(by_count["chamfer"][1]) == M.EMPTY_DISTANCE

    def test_known_layout_in_metres(self):
        # People at known world positions: a perfect prediction's peaks are within half a BEV pixel of them.
        cam = _cameras()
        s = cam.bev_scale(BEV[0])
        uv = torch.tensor([[[20.3, 30.6], [70.8, 60.1], [110.4, 15.5]]] * 3, dtype=torch.float64)
        world = cam.bev_to_world(uv, BEV)
        feet, _ = world_to_image(world, *cam.as_tuple())
        m = render_bev_map(feet, cam, BEV)
        out = evaluate_sdca(m, m, cam, gt_points=world, details=True)
        for b in range(3):
            d = torch.cdist(out["pred_points"][b], world[b]).amin(0)
            assert float(d.max()) <= 0.5 * math.sqrt(2) * float(s[b]) + 1e-12
            assert float(out["chamfer"][b]) <= math.sqrt(2) * float(s[b])
        np.testing.assert_allclose(out["scale"].numpy(), s.numpy(), rtol=1e-12)

    def test_geometry_forms_agree(self):
        cam, pred, target, _ = _scene(5)
        a = evaluate_sdca(pred, target, cam)
        b = evaluate_sdca(pred, target, scale=cam.bev_scale(BEV[0]))
        c = evaluate_sdca(pred, target, world_from_bev=cam.world_from_bev(BEV))
        for k in ("bev_mse", "chamfer", "risk_iou", "global_risk_se"):
            np.testing.assert_allclose(b[k].numpy(), a[k].numpy(), rtol=1e-12, atol=1e-15)
            np.testing.assert_allclose(c[k].numpy(), a[k].numpy(), rtol=1e-12, atol=1e-15)

    def test_perfect_and_empty_predictions(self):
        cam, _, target, _ = _scene(6)
        perfect = evaluate_sdca(target, target, cam)
        assert float(perfect["bev_mse"].abs().max()) == 0.0 and float(perfect["chamfer"].max()) == 0.0
        assert perfect["risk_iou"].tolist() == [1.0] * 3 and float(perfect["global_risk_se"].max()) == 0.0
        empty = evaluate_sdca(torch.zeros_like(target), target, cam)
        assert empty["chamfer"].tolist() == [M.EMPTY_DISTANCE] * 3
        nobody = evaluate_sdca(torch.zeros_like(target), torch.zeros_like(target), cam)
        assert nobody["chamfer"].tolist() == [0.0] * 3 and nobody["risk_iou"].tolist() == [1.0] * 3

    def test_batch_equals_per_image_and_float32(self):
        cam, pred, target, _ = _scene(7)
        whole = evaluate_sdca(pred, target, cam)
        f32 = evaluate_sdca(pred.float(), target.float(), cam)
        for b in range(3):
            one = evaluate_sdca(pred[b : b + 1], target[b : b + 1], cam[b])
            for k in SDCAAccumulator.KEYS:
                assert float(one[k][0]) == pytest.approx(float(whole[k][b]), rel=1e-12, abs=1e-15), k
        assert torch.equal(f32["num_pred"], whole["num_pred"])
        np.testing.assert_allclose(f32["chamfer"].numpy(), whole["chamfer"].numpy(), rtol=1e-5)
        np.testing.assert_allclose(f32["bev_mse"].numpy(), whole["bev_mse"].numpy(), rtol=1e-4)

    def test_roi_mask_option(self):
        cam, pred, target, _ = _scene(8)
        roi = torch.zeros_like(target, dtype=torch.bool)
        roi[..., :48, :] = True
        base = evaluate_sdca(pred, target, cam)
        half = evaluate_sdca(pred, target, cam, roi_mask=roi)
        np.testing.assert_allclose(
            half["global_risk_gt"].numpy(), 2 * base["global_risk_gt"].numpy(), rtol=1e-12
        )

    def test_exception(self):
        cam, pred, target, world = _scene(9)
        with pytest.raises(ValueError, match="non-negative"):
            evaluate_sdca(pred - 1e-3, target, cam)
        bad = target.clone()
        bad[0, 0, 3, 3] = float("nan")
        with pytest.raises(ValueError, match="finite"):
            evaluate_sdca(pred, bad, cam)
        with pytest.raises(ValueError, match="shape"):
            evaluate_sdca(pred[:2], target, cam)
        with pytest.raises(ValueError, match="batch size"):
            evaluate_sdca(pred[:2], target[:2], cam)
        with pytest.raises(ValueError, match="scale"):
            evaluate_sdca(pred, target, scale=torch.tensor([0.1, 0.0, 0.1]))
        with pytest.raises(ValueError, match="scale"):
            evaluate_sdca(pred, target, scale=-0.1)
        with pytest.raises(ValueError, match="geometry"):
            evaluate_sdca(pred, target)
        with pytest.raises(ValueError, match="either"):
            evaluate_sdca(pred, target, cam, scale=0.1)
        with pytest.raises(ValueError, match="world_from_bev"):
            evaluate_sdca(pred, target, scale=0.1, gt_points=world)
        with pytest.raises(ValueError, match="disagrees"):
            evaluate_sdca(pred, target, scale=0.1, world_from_bev=cam.world_from_bev(BEV))
        with pytest.raises(ValueError, match="gt_points"):
            evaluate_sdca(pred, target, cam, gt_points=world[:2])
        with pytest.raises(TypeError, match="floating"):
            evaluate_sdca(pred.long(), target, cam)


class TestSDCAAccumulator:
    def test_means_rows_and_table1_units(self):
        acc = SDCAAccumulator()
        results = []
        for seed in (0, 1):
            cam, pred, target, _ = _scene(seed)
            r = evaluate_sdca(pred, target, cam)
            results.append(r)
            acc.update(r, ids=[f"{seed}/{b}" for b in range(3)])
        assert len(acc) == 6 and acc.rows()[4]["id"] == "1/1"
        means = acc.compute()
        for k in SDCAAccumulator.KEYS:
            ref = torch.cat([r[k] for r in results]).mean()
            assert means[k] == pytest.approx(float(ref), rel=1e-12), k
        assert means["global_risk_mse"] == means["global_risk_se"] and means["num_images"] == 6
        t1 = acc.table1()
        assert t1["BEV heatmap MSE ×1e-7"] == pytest.approx(means["bev_mse"] * 1e7)
        assert t1["D_n %"] == pytest.approx(means["chamfer"] / 3.0 * 100)
        other = SDCAAccumulator()
        other.update(results[0])
        acc.merge(other)
        assert len(acc) == 9 and acc.rows()[6]["id"] == 0

    def test_exception(self):
        acc = SDCAAccumulator()
        with pytest.raises(ValueError, match="no images"):
            acc.compute()
        with pytest.raises(KeyError, match="evaluate_sdca"):
            acc.update({"bev_mse": torch.zeros(1)})
        cam, pred, target, _ = _scene(0)
        with pytest.raises(ValueError, match="ids"):
            acc.update(evaluate_sdca(pred, target, cam), ids=["a"])


class TestIssue17:
    """Defects found by review (issue 17), each failing before its fix."""

    def test_empty_batch(self):
        # B = 0 raised MKL's "DFTI ERROR" (evaluate_sdca) and a reshape error (mask_iou).
        empty = torch.zeros(0, 1, *BEV, dtype=torch.float64)
        out = evaluate_sdca(empty, empty, scale=0.1)
        for key in ("bev_mse", "chamfer", "chamfer_n", "risk_iou", "global_risk_se", "num_pred", "num_gt"):
            assert out[key].shape == (0,) and out[key].dtype == torch.float64, key
        cams = GroundCamera.create(torch.zeros(0, dtype=torch.float64) + 5.0, 0.5, 400.0, 400.0, 256.0, 192.0)
        out = evaluate_sdca(empty, empty, cams, details=True)
        assert out["chamfer"].shape == (0,) and out["pred_points"] == [] and out["gt_points"] == []
        m = torch.zeros(0, 1, 3, 3, dtype=torch.bool)
        assert mask_iou(m, m).shape == (0,)
        assert mask_iou(torch.zeros(0, dtype=torch.bool), torch.zeros(0, dtype=torch.bool)).shape == (0,)
        acc = SDCAAccumulator()
        acc.update(evaluate_sdca(empty, empty, scale=0.1))
        assert len(acc) == 0
