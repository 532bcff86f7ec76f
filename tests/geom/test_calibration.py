"""Calibration from head/feet pairs and ground points (``sdca_geom.calibration``).

Synthetic data are projected with an independent numpy transcription of the pinhole model of
``docs/geometry.md`` (``X = -y``, ``Y = -x sin θ + (h - z) cos θ``, ``Z = x cos θ + (h - z) sin θ``), not
with the code under test.
"""

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import sdca_geom as g
from sdca_geom.calibration import Calibration

H, W = 384, 512
#: Mean height of the synthetic people's head points: the head centres' plane decided for the default of
#: ``calibrate_head_feet`` (1.60 m, docs/calibration.md), stated here independently of the code.
HEAD_MEAN = 1.60
FU, FV = g.focal_from_fov(W, 57.7), g.focal_from_fov(H, 44.6)
UC, VC = W / 2, H / 2


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """The fits are many small batched ops: intra-op threads only add overhead (about 10x on the shared
    2-core CI machine under load), so this module runs single-threaded."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def project(x, y, z, h, th, fu=FU, fv=FV, uc=UC, vc=VC):
    """World points ``(x, y, z)`` → pixels ``(u, v)`` (numpy reference)."""
    X = -y
    Y = -x * np.sin(th) + (h - z) * np.cos(th)
    Z = x * np.cos(th) + (h - z) * np.sin(th)
    return np.stack([fu * X / Z + uc, fv * Y / Z + vc], -1)


def ground_of(u, v, h, th, fu=FU, fv=FV, uc=UC, vc=VC):
    """Pixels → ground points (numpy reference: intersect the ray with z = 0)."""
    a, b = (v - vc) / fv, (u - uc) / fu
    # ray direction in world: x = cos θ - a sin θ, y = -b, z = -(sin θ + a cos θ) per unit depth
    dz = -(np.sin(th) + a * np.cos(th))
    t = -h / dz
    return np.stack([t * (np.cos(th) - a * np.sin(th)), -t * b], -1)


def people(rng, h, th, n, head_sd=0.07, px=1.0, head_mean=HEAD_MEAN):
    """``n`` people standing in view: image feet uniform below the horizon, heads ``head_mean ± head_sd``."""
    v_hor = VC - FV * math.tan(th)
    v0 = max(v_hor + 0.1 * H, 0.0)
    u = rng.uniform(0, W - 1, n)
    v = rng.uniform(v0, H - 1, n)
    gx = ground_of(u, v, h, th)
    hh = head_mean + head_sd * rng.standard_normal(n)
    feet = project(gx[:, 0], gx[:, 1], 0.0, h, th)
    head = project(gx[:, 0], gx[:, 1], hh, h, th)
    return head + px * rng.standard_normal((n, 2)), feet + px * rng.standard_normal((n, 2))


def robust_sd(x):
    x = np.asarray(x)
    return 1.4826 * np.median(np.abs(x - np.median(x)))


@pytest.fixture(scope="module")
def forty_cameras():
    rng = np.random.default_rng(18)
    B, N = 40, 25
    hs = rng.uniform(2.2, 16.0, B)
    ths = np.radians(rng.uniform(10.0, 65.0, B))
    pairs = [people(rng, hs[b], ths[b], N) for b in range(B)]
    head = torch.tensor(np.stack([p[0] for p in pairs]))
    feet = torch.tensor(np.stack([p[1] for p in pairs]))
    fits = g.calibrate_head_feet_batch(head, feet, FU, FV, UC, VC)
    return hs, ths, fits


@pytest.mark.slow
def test_recovers_pitch_and_height_of_random_cameras(forty_cameras):
    hs, ths, fits = forty_cameras
    good = [
        abs(math.degrees(c.pitch - t)) < 1.0 and abs(c.height - h) / h < 0.05
        for h, t, c in zip(hs, ths, fits, strict=True)
    ]
    assert sum(good) >= 36, f"{sum(good)} of 40 within 1° and 5 %"


@pytest.mark.slow
def test_reported_sd_is_honest(forty_cameras):
    hs, ths, fits = forty_cameras
    zh = [(c.height - h) / c.height_sd for h, c in zip(hs, fits, strict=True)]
    zt = [(c.pitch - t) / c.pitch_sd for t, c in zip(ths, fits, strict=True)]
    for z in (zh, zt):
        assert 0.5 <= robust_sd(z) <= 2.0, robust_sd(z)
        assert abs(np.median(z)) < 0.6


def correlated_cameras(rng, B, G, n, jitter_deg=2.0, jitter_logh=0.05, offset_sd=0.08, px=0.7, nu=3):
    """``B`` cameras, each seen in ``G`` images of ``n`` people, with errors shared within an image.

    Per image: the camera's pose jitters (pitch sd ``jitter_deg``, log-height sd ``jitter_logh``: a
    "fixed" camera that moves) and the annotator's heads sit ``offset_sd`` metres higher or lower for all
    its people; per person: head heights ±7 cm and Student-t (``nu``) pixel noise of scale ``px``.
    Returns the cameras' base poses ``(B,)``, head and feet ``(B, G n, 2)`` and image ids ``(B, G n)``.
    Vectorised over everything (the numpy reference projection broadcasts).
    """
    hs = rng.uniform(2.2, 16.0, B)
    ths = np.radians(rng.uniform(10.0, 65.0, B))
    th_i = (ths[:, None] + np.radians(jitter_deg) * rng.standard_normal((B, G)))[..., None]
    h_i = (hs[:, None] * np.exp(jitter_logh * rng.standard_normal((B, G))))[..., None]
    hh = HEAD_MEAN + offset_sd * rng.standard_normal((B, G, 1)) + 0.07 * rng.standard_normal((B, G, n))
    v0 = np.maximum(VC - FV * np.tan(th_i) + 0.1 * H, 0.0)
    u = rng.uniform(0, W - 1, (B, G, n))
    v = v0 + (H - 1 - v0) * rng.uniform(0, 1, (B, G, n))
    gx = ground_of(u, v, h_i, th_i)
    feet = project(gx[..., 0], gx[..., 1], 0.0, h_i, th_i) + px * rng.standard_t(nu, (B, G, n, 2))
    head = project(gx[..., 0], gx[..., 1], hh, h_i, th_i) + px * rng.standard_t(nu, (B, G, n, 2))
    images = np.broadcast_to(np.arange(G)[None, :, None], (B, G, n)).reshape(B, G * n)
    return hs, ths, head.reshape(B, G * n, 2), feet.reshape(B, G * n, 2), images


@pytest.mark.slow
def test_cluster_robust_sd_is_honest_when_errors_are_shared_within_images():
    # 40 cameras x 10 images x 15 people, errors correlated within each image and heavy-tailed. The
    # pooled estimate's z-scores against the base pose must have a robust spread in [0.5, 2] under the
    # reported (image-clustered) sd; the model-based sd of independent pairs (the covariance before
    # `groups`, kept in `extra`) fails on the same fits (on 6 seeds: 2.1-3.7 against 0.7-1.3).
    hs, ths, head, feet, images = correlated_cameras(np.random.default_rng(11), 40, 10, 15)
    fits = g.calibrate_head_feet_batch(
        torch.tensor(head), torch.tensor(feet), FU, FV, UC, VC, groups=torch.tensor(images), n_starts=1
    )
    assert all(c.extra["covariance"].startswith("cluster-robust (10 images)") for c in fits)
    est_h = np.array([c.height for c in fits])
    est_t = np.array([c.pitch for c in fits])
    new_h = robust_sd((est_h - hs) / np.array([c.height_sd for c in fits]))
    new_t = robust_sd((est_t - ths) / np.array([c.pitch_sd for c in fits]))
    old_h = robust_sd((est_h - hs) / np.array([c.extra["model_height_sd_m"] for c in fits]))
    old_t = robust_sd(np.degrees(est_t - ths) / np.array([c.extra["model_pitch_sd_deg"] for c in fits]))
    assert 0.5 <= new_h <= 2.0 and 0.5 <= new_t <= 2.0, (new_h, new_t)
    assert old_h > 2.0 and old_t > 2.0, (old_h, old_t)


def test_cluster_covariance_is_the_jackknife_of_the_fit():
    # Linear least squares (tiny whitened residuals: soft-L1 weights 1 to 1e-9) with clusters: the
    # covariance must equal the exact leave-one-cluster-out jackknife of the solution, computed by refits
    # with numpy: (G - 1)/G sum_c (b_-c - mean)(b_-c - mean)^T.
    from sdca_geom.calibration import _cluster_covariance

    rng = np.random.default_rng(0)
    N, G = 30, 6
    X = rng.standard_normal((N, 2, 2))  # pair, component, parameter
    e = 1e-4 * rng.standard_normal((N, 2))
    grp = rng.integers(0, G, N)
    grp[:G] = np.arange(G)
    beta = np.linalg.lstsq(X.reshape(-1, 2), e.reshape(-1), rcond=None)[0]
    r = e - X @ beta  # residuals at the solution (the fit's gradient is 0 there)
    loo = []
    for c in range(G):
        k = grp != c
        loo.append(np.linalg.lstsq(X[k].reshape(-1, 2), e[k].reshape(-1), rcond=None)[0])
    loo = np.array(loo)
    want = (G - 1) / G * (loo - loo.mean(0)).T @ (loo - loo.mean(0))
    J = torch.tensor(-X)[None]  # d residual / d parameter
    got, n_cl = _cluster_covariance(
        J, torch.tensor(r)[None], torch.ones(1, N, dtype=torch.bool), torch.tensor(grp)
    )
    assert int(n_cl[0]) == G
    np.testing.assert_allclose(got[0].numpy(), want, rtol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=8, max_size=8))
def test_robust_covariance_is_never_below_the_model_based(x):
    from sdca_geom.calibration import _at_least

    a = np.array(x[:4]).reshape(2, 2)
    b = np.array(x[4:]).reshape(2, 2)
    cov = a @ a.T + 1e-3 * np.eye(2)
    floor = b @ b.T + 1e-3 * np.eye(2)
    out = _at_least(torch.tensor(cov)[None], torch.tensor(floor)[None])[0].numpy()
    for other in (cov, floor):  # out - other is positive semi-definite
        assert np.linalg.eigvalsh(out - other).min() >= -1e-9 * np.abs(out).max()


def test_groups_labels_and_their_checks():
    _, _, head, feet, images = correlated_cameras(np.random.default_rng(5), 1, 6, 8)
    hd, ft = torch.tensor(head[0]), torch.tensor(feet[0])
    a = g.calibrate_head_feet(hd, ft, FU, FV, UC, VC, groups=images[0])
    b = g.calibrate_head_feet(hd, ft, FU, FV, UC, VC, groups=[f"img{i}.jpg" for i in images[0]])
    c = g.calibrate_head_feet(hd, ft, FU, FV, UC, VC, groups=np.array([f"{i}" for i in images[0]]))
    torch.testing.assert_close(a.covariance, b.covariance)
    torch.testing.assert_close(a.covariance, c.covariance)
    assert a.extra["covariance"].startswith("cluster-robust (6 images)")
    # The robust sd is never below the model-based one (the floor), and the pose does not depend on it.
    plain = g.calibrate_head_feet(hd, ft, FU, FV, UC, VC)
    assert plain.height == a.height and plain.pitch == a.pitch
    assert a.height_sd >= a.extra["model_height_sd_m"] * (1 - 1e-12)
    few = g.calibrate_head_feet(hd, ft, FU, FV, UC, VC, groups=images[0] % 3)
    assert few.extra["covariance"] == "model-based"
    assert any("only 3 images" in w for w in few.warnings)
    with pytest.raises(ValueError, match="groups"):
        g.calibrate_head_feet(hd, ft, FU, FV, UC, VC, groups=images[0][:5])
    with pytest.raises(ValueError, match="groups"):
        g.calibrate_head_feet(hd, ft, FU, FV, UC, VC, groups=np.zeros(len(hd)) + 0.5)


def test_batch_agrees_with_single_fits(forty_cameras):
    rng = np.random.default_rng(3)
    head, feet = people(rng, 6.0, math.radians(30), 25)
    one = g.calibrate_head_feet(torch.tensor(head), torch.tensor(feet), FU, FV, UC, VC)
    two = g.calibrate_head_feet_batch(torch.tensor(head)[None], torch.tensor(feet)[None], FU, FV, UC, VC)[0]
    assert one.height == pytest.approx(two.height, rel=1e-9)
    assert one.pitch == pytest.approx(two.pitch, rel=1e-9)


@pytest.mark.parametrize("h, pitch_deg", [(3.8, 4.0), (6.0, 30.0), (40.0, 80.0)])
def test_exact_pairs_give_the_exact_pose(h, pitch_deg):
    th = math.radians(pitch_deg)
    head, feet = people(np.random.default_rng(1), h, th, 30, head_sd=0.0, px=0.0)
    c = g.calibrate_head_feet(torch.tensor(head), torch.tensor(feet), FU, FV, UC, VC)
    assert c.height == pytest.approx(h, rel=1e-6)
    assert c.pitch == pytest.approx(th, abs=1e-7)
    assert c.rms_px < 1e-4
    if pitch_deg < 10:  # a real low camera is fitted, not clamped, and flagged
        assert any("outside the CityUHK-X stated range" in w for w in c.warnings)


def test_only_height_over_head_height_is_determined():
    # Scaling the head height (and its spread) scales the fitted height and leaves the pitch.
    head, feet = people(np.random.default_rng(2), 7.0, math.radians(25), 30)
    a = g.calibrate_head_feet(torch.tensor(head), torch.tensor(feet), FU, FV, UC, VC, head_height=1.75)
    b = g.calibrate_head_feet(
        torch.tensor(head), torch.tensor(feet), FU, FV, UC, VC, head_height=3.5, head_height_sd=0.14
    )
    assert b.height / a.height == pytest.approx(2.0, rel=1e-4)
    assert b.pitch == pytest.approx(a.pitch, abs=1e-6)


def test_outliers_are_flagged_and_do_not_move_the_fit():
    rng = np.random.default_rng(4)
    h, th = 8.0, math.radians(35)
    head, feet = people(rng, h, th, 40)
    head[:4, 1] -= 60.0  # four badly annotated heads
    c = g.calibrate_head_feet(torch.tensor(head), torch.tensor(feet), FU, FV, UC, VC)
    assert not c.inliers[:4].any()
    assert c.n_inliers >= 33
    assert abs(math.degrees(c.pitch - th)) < 1.0 and abs(c.height - h) / h < 0.05


def test_warnings_and_bad_input():
    head, feet = people(np.random.default_rng(5), 5.0, math.radians(30), 6)
    c = g.calibrate_head_feet(torch.tensor(head), torch.tensor(feet), FU, FV, UC, VC)
    assert any("only 6 pairs" in w for w in c.warnings)
    swapped = g.calibrate_head_feet(
        torch.tensor(np.concatenate([head, feet[:1]])),
        torch.tensor(np.concatenate([feet, head[:1]])),
        FU,
        FV,
        UC,
        VC,
    )
    assert any("head not above the feet" in w for w in swapped.warnings)
    with pytest.raises(ValueError, match="head"):
        g.calibrate_head_feet(torch.zeros(5, 3), torch.zeros(5, 3), FU, FV, UC, VC)
    with pytest.raises(ValueError, match="usable pairs"):
        g.calibrate_head_feet(torch.tensor(head[:1]), torch.tensor(feet[:1]), FU, FV, UC, VC)
    with pytest.raises(ValueError, match="head_height"):
        g.calibrate_head_feet(torch.tensor(head), torch.tensor(feet), FU, FV, UC, VC, head_height=-1.0)


def test_predict_heads_matches_the_reference():
    h, th = 9.0, math.radians(40)
    c = Calibration(
        height=h, pitch=th, covariance=torch.zeros(2, 2, dtype=torch.float64), fu=FU, fv=FV, uc=UC, vc=VC
    )
    feet = project(np.array([10.0, 20.0]), np.array([1.0, -3.0]), 0.0, h, th)
    want = project(np.array([10.0, 20.0]), np.array([1.0, -3.0]), 1.75, h, th)
    got = g.predict_heads(c, torch.tensor(feet), head_height=1.75).numpy()
    np.testing.assert_allclose(got, want, atol=1e-9)
    # A calibration without a head height (ground points) predicts head centres at 1.60 m.
    want = project(np.array([10.0, 20.0]), np.array([1.0, -3.0]), HEAD_MEAN, h, th)
    np.testing.assert_allclose(g.predict_heads(c, torch.tensor(feet)).numpy(), want, atol=1e-9)


def test_default_head_height_is_the_head_centre():
    # One definition of the head-height priors: head centres (the CityUHK-X annotation, the synthetic
    # scenes' head points) 1.60 m, tops of heads (person boxes) 1.70 m; the fit's default is the former.
    assert (g.HEAD_CENTRE_HEIGHT_M, g.HEAD_TOP_HEIGHT_M) == (1.60, 1.70)
    head, feet = people(np.random.default_rng(6), 6.5, math.radians(28), 30, head_sd=0.0, px=0.0)
    c = g.calibrate_head_feet(torch.tensor(head), torch.tensor(feet), FU, FV, UC, VC)
    assert c.head_height == 1.60 and c.to_dict()["head_height_m"] == 1.60
    assert c.height == pytest.approx(6.5, rel=1e-6)  # the old default 1.75 gave 6.5 · 1.75 / 1.60
    # The paper's 1.75 m convention: the same pitch, the height scaled by exactly 1.75 / 1.60.
    kw = {"head_height": 1.75, "head_height_sd": 0.07 * 1.75 / 1.60}
    d = g.calibrate_head_feet(torch.tensor(head), torch.tensor(feet), FU, FV, UC, VC, **kw)
    assert d.height == pytest.approx(6.5 * 1.75 / 1.60, rel=1e-6)
    assert d.pitch == pytest.approx(c.pitch, abs=1e-7)


# -- ground points ------------------------------------------------------------------------------


@pytest.mark.parametrize("mirrored", [False, True])
@pytest.mark.parametrize("n", [4, 7])
def test_ground_points_exact_in_a_rotated_shifted_frame(n, mirrored):
    rng = np.random.default_rng(n)
    h, th = 7.3, math.radians(33.0)
    world = np.stack([rng.uniform(8, 25, n), rng.uniform(-5, 5, n)], -1)
    uv = project(world[:, 0], world[:, 1], 0.0, h, th)
    phi = 2.1
    R = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    plan = world @ R.T + np.array([120.0, -45.0])
    if mirrored:
        plan[:, 1] = -plan[:, 1]
    c = g.calibrate_ground_points(torch.tensor(uv), torch.tensor(plan), FU, FV, UC, VC)
    assert c.height == pytest.approx(h, rel=1e-9)
    assert c.pitch == pytest.approx(th, abs=1e-9)
    assert c.rms_px < 1e-6
    assert c.extra["mirrored"] is mirrored
    assert c.method == "ground-points" and c.n_pairs == n


def test_ground_points_bad_input():
    uv = torch.tensor([[10.0, 300.0], [200.0, 300.0], [400.0, 300.0], [100.0, 350.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="at least 4"):
        g.calibrate_ground_points(uv[:3], uv[:3], FU, FV, UC, VC)
    line = torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="collinear"):
        g.calibrate_ground_points(uv, line, FU, FV, UC, VC)


# -- the Calibration record ---------------------------------------------------------------------


def _calibration():
    cov = torch.tensor([[0.04, 0.003], [0.003, 0.0004]], dtype=torch.float64)
    return Calibration(
        height=6.0, pitch=0.5, covariance=cov, fu=FU, fv=FV, uc=UC, vc=VC, image_size=(H, W),
        head_height=1.75, head_height_sd=0.07, n_pairs=3, inliers=torch.tensor([True, False, True]),
        rms_px=1.5, warnings=("w",),
    )  # fmt: skip


def test_dict_round_trip_and_derived_values():
    c = _calibration()
    d = c.to_dict()
    assert d["format"] == "sdca-calibration/1"
    assert d["height_sd_m"] == pytest.approx(0.2)
    assert d["pitch_sd_deg"] == pytest.approx(math.degrees(0.02))
    assert d["correlation"] == pytest.approx(0.003 / (0.2 * 0.02))
    assert d["n_inliers"] == 2 and d["image_size"] == [H, W]
    back = Calibration.from_dict(d)
    assert back.height == c.height and back.pitch == pytest.approx(c.pitch)
    torch.testing.assert_close(back.covariance, c.covariance)
    again = back.to_dict()
    assert again.keys() == d.keys()
    for k, v in d.items():
        assert again[k] == (pytest.approx(v, rel=1e-12) if isinstance(v, float) else v), k


def test_camera_rescales_the_intrinsics():
    c = _calibration()
    cam = c.camera((H // 4, W // 2))
    assert float(cam.fu[0]) == pytest.approx(FU / 2) and float(cam.fv[0]) == pytest.approx(FV / 4)
    assert float(cam.uc[0]) == pytest.approx(UC / 2) and float(cam.vc[0]) == pytest.approx(VC / 4)
    assert float(cam.height[0]) == 6.0 and float(cam.pitch[0]) == pytest.approx(0.5)


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("format", "sdca-calibration/0", "format"),
        ("pitch_deg", 95.0, "pitch_deg"),
        ("height_m", "six", "height_m"),
        ("image_size", [384], "image_size"),
        ("correlation", 1.5, "correlation"),
    ],
)
def test_from_dict_names_the_bad_key(key, value, match):
    d = _calibration().to_dict()
    d[key] = value
    with pytest.raises(ValueError, match=match):
        Calibration.from_dict(d)
    if key != "image_size":  # optional: None when not known
        d.pop(key)
        with pytest.raises(ValueError, match=key):
            Calibration.from_dict(d)


@settings(max_examples=10, deadline=None)
@given(
    h=st.floats(0.8, 60.0),
    pitch_deg=st.floats(3.0, 88.0),
    phi=st.floats(-math.pi, math.pi),
    shift=st.tuples(st.floats(-500, 500), st.floats(-500, 500)),
)
def test_ground_points_exact_over_poses(h, pitch_deg, phi, shift):
    th = math.radians(pitch_deg)
    v_hor = max(VC - FV * math.tan(th), -0.5)
    u = np.array([20.0, 490.0, 260.0, 60.0, 400.0])
    v = v_hor + (H - 1 - v_hor) * np.array([0.35, 0.4, 0.6, 0.95, 0.9])
    world = ground_of(u, v, h, th)
    R = np.array([[math.cos(phi), -math.sin(phi)], [math.sin(phi), math.cos(phi)]])
    plan = world @ R.T + np.array(shift)
    c = g.calibrate_ground_points(torch.tensor(np.stack([u, v], -1)), torch.tensor(plan), FU, FV, UC, VC)
    assert c.height == pytest.approx(h, rel=1e-6)
    assert c.pitch == pytest.approx(th, abs=1e-6)
