"""Distance uncertainty under a pose covariance (``sdca_geom.uncertainty``).

References: Monte Carlo sampling of the pose with an independent numpy ground-point formula, and the exact
height scaling of ground distances (``d ∝ h`` for fixed pitch).
"""

import math

import numpy as np
import pytest
import torch

import sdca_geom as g

H, W = 384, 512
FU, FV = g.focal_from_fov(W, 57.7), g.focal_from_fov(H, 44.6)


def ground_np(uv, h, th):
    """Pixels → ground points for arrays of poses (numpy; broadcasting over leading axes)."""
    a = (uv[..., 1] - H / 2) / FV
    b = (uv[..., 0] - W / 2) / FU
    t = h / (np.sin(th) + a * np.cos(th))
    return np.stack([t * (np.cos(th) - a * np.sin(th)), -t * b], -1)


def camera(h, th):
    return g.GroundCamera.from_fov(
        torch.tensor([h], dtype=torch.float64), torch.tensor([th], dtype=torch.float64), (H, W)
    )


A = torch.tensor([[100.0, 300.0], [250.0, 250.0], [400.0, 370.0], [30.0, 200.0]], dtype=torch.float64)
B = torch.tensor([[160.0, 310.0], [260.0, 240.0], [10.0, 100.0], [500.0, 210.0]], dtype=torch.float64)


def test_sd_matches_monte_carlo_sampling_of_the_pose():
    h, th = 6.0, 0.5
    cov = np.array([[0.15**2, 0.6 * 0.15 * 0.004], [0.6 * 0.15 * 0.004, 0.004**2]])
    d, sd, valid = g.ground_distance_sd(A, B, camera(h, th), torch.tensor(cov))
    assert valid.all()
    rng = np.random.default_rng(0)
    pose = rng.multivariate_normal([h, th], cov, size=50_000)
    hs, ts = pose[:, :1], pose[:, 1:]
    dm = np.linalg.norm(ground_np(A.numpy()[None], hs, ts) - ground_np(B.numpy()[None], hs, ts), axis=-1)
    np.testing.assert_allclose(
        d.numpy(),
        np.linalg.norm(ground_np(A.numpy(), h, th) - ground_np(B.numpy(), h, th), axis=-1),
        rtol=1e-10,
    )
    np.testing.assert_allclose(sd.numpy(), dm.std(0), rtol=0.03)


def test_height_only_covariance_scales_exactly():
    # For a fixed pitch every ground distance is proportional to h: sd = d sd_h / h exactly.
    h, th = 9.0, 0.7
    d, sd, _ = g.ground_distance_sd(
        A, B, camera(h, th), torch.tensor([[0.3**2, 0.0], [0.0, 0.0]], dtype=torch.float64)
    )
    torch.testing.assert_close(sd, d * 0.3 / h, rtol=1e-10, atol=0)


def test_batched_cameras_and_points():
    cams = g.GroundCamera.from_fov(
        torch.tensor([5.0, 8.0], dtype=torch.float64), torch.tensor([0.4, 0.9], dtype=torch.float64), (H, W)
    )
    cov = torch.tensor([[[0.01, 0.0], [0.0, 1e-4]], [[0.04, 1e-4], [1e-4, 4e-4]]], dtype=torch.float64)
    d, sd, v = g.ground_distance_sd(torch.stack([A, A]), torch.stack([B, B]), cams, cov)
    assert d.shape == sd.shape == v.shape == (2, 4)
    for i in range(2):
        d1, s1, _ = g.ground_distance_sd(A, B, cams[i], cov[i])
        torch.testing.assert_close(d[i], d1)
        torch.testing.assert_close(sd[i], s1)


def test_points_above_the_horizon_are_flagged():
    th = math.radians(10.0)  # horizon at v = vc - fv tan θ ≈ 109
    a = torch.tensor([[256.0, 20.0], [256.0, 300.0]], dtype=torch.float64)
    b = torch.tensor([[300.0, 300.0], [300.0, 300.0]], dtype=torch.float64)
    d, sd, v = g.ground_distance_sd(a, b, camera(5.0, th), torch.eye(2, dtype=torch.float64) * 1e-4)
    assert v.tolist() == [False, True]
    assert math.isinf(d[0]) and math.isinf(sd[0]) and math.isfinite(d[1])
    assert g.probability_closer(d, sd)[0] == 0.0


def test_pairwise_is_symmetric_with_zero_diagonal():
    D, S, V = g.pairwise_distance_sd(A, camera(6.0, 0.5), torch.diag(torch.tensor([0.01, 1e-4])))
    torch.testing.assert_close(D, D.T)
    torch.testing.assert_close(S, S.T)
    assert (D.diagonal() == 0).all() and (S.diagonal() == 0).all() and V.all()
    d, s, _ = g.ground_distance_sd(A[:1], A[3:4], camera(6.0, 0.5), torch.diag(torch.tensor([0.01, 1e-4])))
    assert D[0, 3] == pytest.approx(float(d[0])) and S[0, 3] == pytest.approx(float(s[0]))


def test_probability_closer():
    d = torch.tensor([1.0, 1.5, 2.0, 1.0, 2.0, 1.5])
    s = torch.tensor([0.5, 0.5, 0.5, 0.0, 0.0, 0.0])
    p = g.probability_closer(d, s, safe_distance=1.5)
    want = [0.5 * (1 + math.erf(z / math.sqrt(2))) for z in (1.0, 0.0, -1.0)] + [1.0, 0.0, 0.5]
    np.testing.assert_allclose(p.numpy(), want, atol=1e-12)
    with pytest.raises(ValueError, match="safe_distance"):
        g.probability_closer(d, s, safe_distance=0.0)
    with pytest.raises(ValueError, match="sd"):
        g.probability_closer(d, -s - 1)


def test_bad_shapes_are_named():
    with pytest.raises(ValueError, match="points_a"):
        g.ground_distance_sd(A, B[:2], camera(6.0, 0.5), torch.eye(2))
    with pytest.raises(ValueError, match="covariance"):
        g.ground_distance_sd(A, B, camera(6.0, 0.5), torch.eye(3))
