"""The multi-task loss (paper §4.4) against hand computations, closed forms and gradcheck."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from sdca_models.network.losses import (
    LOSS_TERMS,
    MAGNIFICATION,
    BEVNetLoss,
    LossWeights,
    bevnet_loss,
    heatmap_loss,
    pose_loss,
)

ALPHA = 1.25e-6

# A worked example, computed by hand in the comments.
PRED = torch.tensor([[[[1.0, 2.0], [3.0, 4.0]]], [[[0.0, 0.0], [0.0, 100.0]]]], dtype=torch.float64)
TARGET = torch.tensor([[[[0.01, 0.0], [0.02, 0.03]]], [[[0.0, 0.0], [0.0, 1.0]]]], dtype=torch.float64)
# m·TARGET = [[1, 0], [2, 3]] and [[0, 0], [0, 100]]: squared errors 0, 4, 1, 1 and 0, 0, 0, 0 -> 6 / 8.
PIXEL_MSE = 0.75
# Counts: prediction / m sums to 0.10 and 1.00, targets 0.06 and 1.00: (0.04² + 0²) / 2.
COUNT_MSE = 0.0008


def test_magnification_is_the_papers_m_everywhere():
    # §4.4: "We amplify ground-truth heatmaps by a factor of m = 100"; one constant feeds every default.
    import inspect

    from sdca_models.network.bevnet import density

    assert MAGNIFICATION == 100.0
    assert LossWeights().magnification == MAGNIFICATION
    assert inspect.signature(heatmap_loss).parameters["magnification"].default == MAGNIFICATION
    assert inspect.signature(density).parameters["magnification"].default == MAGNIFICATION


class TestHeatmapLoss:
    def test_hand_computation(self):
        total, mse, count = heatmap_loss(PRED, TARGET)
        assert mse.item() == pytest.approx(PIXEL_MSE, rel=1e-12)
        assert count.item() == pytest.approx(COUNT_MSE, rel=1e-9)
        assert total.item() == pytest.approx(PIXEL_MSE + ALPHA * COUNT_MSE, rel=1e-12)
        total, _, _ = heatmap_loss(PRED, TARGET, alpha=0.5)
        assert total.item() == pytest.approx(0.75 + 0.0004, rel=1e-9)

    def test_magnification(self):
        # m = 10: m·TARGET = [[0.1, 0, 0.2, 0.3], [0, 0, 0, 10]].
        _, mse, count = heatmap_loss(PRED, TARGET, magnification=10.0)
        sq = [0.9**2, 2**2, 2.8**2, 3.7**2, 0, 0, 0, 90**2]
        assert mse.item() == pytest.approx(sum(sq) / 8, rel=1e-12)
        assert count.item() == pytest.approx(((1.0 - 0.06) ** 2 + (10.0 - 1.0) ** 2) / 2, rel=1e-12)

    @given(
        c=st.floats(-5.0, 5.0),
        hw=st.tuples(st.integers(1, 6), st.integers(1, 6)),
        b=st.integers(1, 3),
        alpha=st.floats(0.0, 1.0),
    )
    def test_constant_offset_closed_form(self, c, hw, b, alpha):
        # M̂ = mM + c on N pixels: pixel MSE c², count error N c / m per image.
        g = torch.Generator().manual_seed(0)
        target = torch.rand(b, 1, *hw, generator=g, dtype=torch.float64)
        n = hw[0] * hw[1]
        total, mse, count = heatmap_loss(100.0 * target + c, target, alpha=alpha)
        assert mse.item() == pytest.approx(c * c, rel=1e-9, abs=1e-12)
        assert count.item() == pytest.approx((n * c / 100.0) ** 2, rel=1e-9, abs=1e-12)
        assert total.item() == pytest.approx(c * c + alpha * (n * c / 100.0) ** 2, rel=1e-9, abs=1e-12)

    def test_gradcheck(self):
        pred = torch.randn(2, 1, 3, 4, dtype=torch.float64, requires_grad=True)
        target = torch.rand(2, 1, 3, 4, dtype=torch.float64)
        assert torch.autograd.gradcheck(lambda p: heatmap_loss(p, target, alpha=0.3)[0], (pred,))

    def test_float32(self):
        total, _, _ = heatmap_loss(PRED.float(), TARGET.float())
        assert total.dtype == torch.float32
        assert total.item() == pytest.approx(PIXEL_MSE, rel=1e-5)

    def test_errors(self):
        with pytest.raises(ValueError, match="one shape"):
            heatmap_loss(torch.zeros(2, 1, 4, 4), torch.zeros(2, 1, 4, 5))
        with pytest.raises(TypeError, match="floating point"):
            heatmap_loss(torch.zeros(2, 1, 2, 2), torch.zeros(2, 1, 2, 2, dtype=torch.long))


class TestPoseLoss:
    def test_hand_computation(self):
        hp, h = torch.tensor([8.0, 5.0]), torch.tensor([7.0, 6.0])  # squared errors 1, 1
        tp, t = torch.tensor([0.5, 0.7]), torch.tensor([0.4, 0.4])  # squared errors 0.01, 0.09
        total, angle, height = pose_loss(hp, tp, h, t)
        assert angle.item() == pytest.approx(0.05, rel=1e-6)
        assert height.item() == pytest.approx(1.0, rel=1e-6)
        assert total.item() == pytest.approx(2.0 * 0.05 + 0.02 * 1.0, rel=1e-6)
        total, _, _ = pose_loss(hp, tp, h, t, lambda_angle=1.0, lambda_height=1.0)
        assert total.item() == pytest.approx(1.05, rel=1e-6)

    def test_gradcheck(self):
        hp = torch.rand(3, dtype=torch.float64, requires_grad=True)
        tp = torch.rand(3, dtype=torch.float64, requires_grad=True)
        h, t = torch.rand(3, dtype=torch.float64), torch.rand(3, dtype=torch.float64)
        assert torch.autograd.gradcheck(lambda a, b: pose_loss(a, b, h, t)[0], (hp, tp))

    def test_errors(self):
        with pytest.raises(ValueError, match="height must both be"):
            pose_loss(torch.zeros(2), torch.zeros(2), torch.zeros(3), torch.zeros(2))


def _outputs_and_batch():
    out = {
        "bev_map": PRED,
        "head_map": torch.zeros_like(PRED),
        "feet_map": 100.0 * TARGET,
        "height": torch.tensor([8.0, 5.0], dtype=torch.float64),
        "pitch": torch.tensor([0.5, 0.7], dtype=torch.float64),
    }
    batch = {
        "bev_map": TARGET.float(),
        "head_map": TARGET.float(),
        "feet_map": TARGET.float(),
        "camera_height": torch.tensor([7.0, 6.0]),
        "camera_angle": torch.tensor([0.4, 0.4]),
    }
    return out, batch


class TestTotal:
    def test_hand_computation(self):
        out, batch = _outputs_and_batch()
        terms = bevnet_loss(out, batch)
        assert tuple(terms) == LOSS_TERMS
        # head: M̂ = 0, so the pixel MSE is mean((m M)²) = (1 + 4 + 9 + 100²) / 8; counts 0 vs 0.06, 1.
        head_mse, head_count = (1 + 4 + 9 + 100**2) / 8, (0.06**2 + 1.0) / 2
        l_bev = PIXEL_MSE + ALPHA * COUNT_MSE
        l_head = head_mse + ALPHA * head_count
        l_pose = 2.0 * 0.05 + 0.02 * 1.0
        expect = {
            "bev": l_bev,
            "bev_mse": PIXEL_MSE,
            "bev_count": COUNT_MSE,
            "head": l_head,
            "head_mse": head_mse,
            "head_count": head_count,
            "feet": 0.0,
            "feet_mse": 0.0,
            "feet_count": 0.0,
            "pose": l_pose,
            "pose_angle": 0.05,
            "pose_height": 1.0,
            "loss": 8.0 * l_bev + l_head + 0.0 + l_pose,
        }
        for k, v in expect.items():
            assert terms[k].item() == pytest.approx(v, rel=1e-6, abs=1e-9), k
            assert terms[k].dim() == 0

    def test_weights(self):
        out, batch = _outputs_and_batch()
        w = LossWeights(bev=1.0, head=0.0, feet=3.0, pose=0.0, alpha=0.0)
        terms = BEVNetLoss(w)(out, batch)
        assert terms["loss"].item() == pytest.approx(PIXEL_MSE, rel=1e-6)
        terms = BEVNetLoss(angle=0.0, height=1.0)(out, batch)
        assert terms["pose"].item() == pytest.approx(1.0, rel=1e-6)
        assert "bev=8" in repr(BEVNetLoss())

    def test_absent_branch(self):
        out, batch = _outputs_and_batch()
        del out["head_map"]  # a "Feet only" model
        terms = bevnet_loss(out, batch)
        assert terms["head"].item() == 0.0 and terms["head_mse"].item() == 0.0
        full = bevnet_loss(*_outputs_and_batch())
        assert terms["loss"].item() == pytest.approx(full["loss"].item() - full["head"].item(), rel=1e-9)

    def test_gradient_flows_to_every_prediction(self):
        out, batch = _outputs_and_batch()
        out = {k: v.clone().requires_grad_() for k, v in out.items()}
        bevnet_loss(out, batch)["loss"].backward()
        for k, v in out.items():
            assert v.grad is not None and v.grad.abs().sum() > 0, k

    def test_errors(self):
        out, batch = _outputs_and_batch()
        del batch["feet_map"]
        with pytest.raises(KeyError, match="feet_map"):
            bevnet_loss(out, batch)
        with pytest.raises(ValueError, match="alpha"):
            LossWeights(alpha=-1.0)
        with pytest.raises(ValueError, match="magnification"):
            LossWeights(magnification=0.0)
        with pytest.raises(ValueError, match="either"):
            BEVNetLoss(LossWeights(), bev=1.0)
