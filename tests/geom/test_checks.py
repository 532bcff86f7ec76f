"""The check layer of sdca_geom (``_checks.py``): structure checks, value checks, the switch, and that every
public function of the geometry modules rejects a wrong shape naming the argument."""

import math
import subprocess
import sys
import warnings

import pytest
import torch

import sdca_geom as g
from sdca_geom import _checks as C

F64 = torch.float64
CAM = (5.0, 0.5, 400.0, 400.0, 256.0, 192.0)  # height, pitch, fu, fv, uc, vc
GROUND = (5.0, 0.5, 400.0, 192.0)  # height, pitch, fv, vc
BEV = (48, 64)


@pytest.fixture(autouse=True)
def _checks_on():
    # Every test starts (and leaves) with the checks on, whatever the environment says.
    previous = g.set_checks("on")
    yield
    g.set_checks(previous)


class TestShape:
    def test_names_and_digits(self):
        assert C.check_shape(torch.zeros(2, 1, 4, 5), "x", ["B", "1", "H", "W"]) == {"B": 2, "H": 4, "W": 5}
        with pytest.raises(ValueError, match=r"^x must have shape \(B, 1, H, W\), got \(2, 3, 4, 5\)$"):
            C.check_shape(torch.zeros(2, 3, 4, 5), "x", ["B", "1", "H", "W"])
        with pytest.raises(ValueError, match=r"^x must have shape \(B, N, 2\), got \(3, 2\)$"):
            C.check_shape(torch.zeros(3, 2), "x", ["B", "N", "2"])

    def test_names_bind_across_arguments(self):
        dims = C.check_shape(torch.zeros(2, 1, 4, 5), "pred", ["B", "1", "H", "W"])
        with pytest.raises(ValueError, match=r"target must have shape \(B, 1, H, W\) = \(2, 1, 4, 5\)"):
            C.check_shape(torch.zeros(3, 1, 4, 5), "target", ["B", "1", "H", "W"], dims)
        with pytest.raises(ValueError, match=r"x must have shape \(N, N\) = \(2, 2\), got \(2, 3\)"):
            C.check_shape(torch.zeros(2, 3), "x", ["N", "N"])

    def test_trailing_ellipsis(self):
        assert C.check_shape(torch.zeros(2), "m", ["B", "..."]) == {"B": 2}
        assert C.check_shape(torch.zeros(2, 3, 4), "m", ["B", "..."]) == {"B": 2}
        with pytest.raises(ValueError, match="m must have shape"):
            C.check_shape(torch.zeros(()), "m", ["B", "..."])

    def test_tensor_and_dtype(self):
        with pytest.raises(TypeError, match=r"^p must be a tensor of shape \(K, 2\), got list$"):
            C.check_tensor([1.0, 2.0], "p", ["K", "2"])
        with pytest.raises(TypeError, match="^p must be a floating-point tensor, got dtype torch.int64$"):
            C.check_tensor(torch.zeros(1, 2, dtype=torch.long), "p", ["K", "2"], dtype="floating")
        with pytest.raises(TypeError, match="^m must be a bool tensor, got dtype torch.float32$"):
            C.check_tensor(torch.zeros(1, 2), "m", dtype="bool")


class TestNumber:
    @pytest.mark.parametrize("bad", [True, "1", None, torch.tensor(1.0), [1.0]])
    def test_wrong_type_is_type_error(self, bad):
        with pytest.raises(TypeError, match="^sigma must be a finite number > 0, got "):
            C.check_number(bad, "sigma", gt=0)

    @pytest.mark.parametrize("bad", [0.0, -1, float("nan"), float("inf")])
    def test_wrong_value_is_value_error(self, bad):
        with pytest.raises(ValueError, match="^sigma must be a finite number > 0, got "):
            C.check_number(bad, "sigma", gt=0)

    def test_integer_odd_and_infinite(self):
        assert C.check_number(5, "n", integer=True, odd=True) == 5
        with pytest.raises(ValueError, match="^n must be an odd integer, got 4$"):
            C.check_number(4, "n", integer=True, odd=True)
        with pytest.raises(TypeError, match="n must be an integer"):
            C.check_number(5.0, "n", integer=True)
        assert C.check_number(float("inf"), "d", ge=0, finite=False) == math.inf
        with pytest.raises(ValueError):
            C.check_number(float("nan"), "d", ge=0, finite=False)


class TestValueChecks:
    def test_eager_cpu_message_names_argument_and_values(self):
        with pytest.raises(ValueError, match=r"^height must be finite, got \[1.0, nan\]$"):
            C.check_finite(height=torch.tensor([1.0, math.nan]))
        # Many values: one short line with the count and the first offender, not the whole tensor.
        big = torch.zeros(1000)
        big[7] = -2.0
        with pytest.raises(ValueError, match=r"^x must be > 0, got 1000 such values of 1000, the first 0.0$"):
            C.check_positive(x=big)
        with pytest.raises(ValueError, match="^m must be non-negative, got a minimum of -2$"):
            C.check_nonnegative(m=big)

    def test_empty_passes(self):
        C.check_positive(x=torch.zeros(0))

    def test_meta_tensors_have_no_values_to_check(self):
        C.check_positive(x=torch.zeros(3, device="meta"))

    def test_off_skips_value_checks_only(self):
        with g.checks(False):
            assert g.checks_mode() == "off"
            C.check_positive(x=-torch.ones(3))
            s = g.bev_scale(-5.0, 0.5, 400.0, 192.0, 384)  # the height is not checked: a negative scale
            assert float(s) < 0
            with pytest.raises(ValueError, match=r"points must have shape \(B, N, 2\)"):
                g.world_to_bev(torch.zeros(4, 2), *GROUND, BEV)  # structure checks stay on
        assert g.checks_mode() == "on"
        with pytest.raises(ValueError, match="height must be > 0"):
            g.bev_scale(-5.0, 0.5, 400.0, 192.0, 384)

    def test_context_manager_restores_after_an_error(self):
        with pytest.raises(KeyError), g.checks("off"):
            raise KeyError
        assert g.checks_mode() == "on"

    def test_set_checks_returns_the_previous_mode(self):
        assert g.set_checks(False) == "on"
        assert g.set_checks("sync") == "off"
        assert g.checks_mode() == "sync"
        with pytest.raises(ValueError, match="height must be > 0"):  # sync reads on the host everywhere
            g.bev_scale(-5.0, 0.5, 400.0, 192.0, 384)
        with pytest.raises(ValueError, match="^mode must be one of 'on', 'off', 'sync'"):
            g.set_checks("maybe")

    @pytest.mark.parametrize(
        ("raw", "mode"),
        [
            (None, "on"),
            ("", "on"),
            ("1", "on"),
            ("ON", "on"),
            ("0", "off"),
            ("false", "off"),
            ("sync", "sync"),
        ],
    )
    def test_environment_variable(self, monkeypatch, raw, mode):
        if raw is None:
            monkeypatch.delenv(C.CHECKS_ENV, raising=False)
        else:
            monkeypatch.setenv(C.CHECKS_ENV, raw)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert C._mode_from_env() == mode

    def test_bad_environment_variable_warns_and_keeps_checks_on(self, monkeypatch):
        monkeypatch.setenv(C.CHECKS_ENV, "banana")
        with pytest.warns(RuntimeWarning, match="SDCA_CHECKS must be one of"):
            assert C._mode_from_env() == "on"


_CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@_CUDA
def test_cuda_eager_check_does_not_wait_and_fails_at_the_next_synchronisation():
    # A device-side assert leaves the CUDA context unusable: run it in a child process.
    code = (
        "import torch, sdca_geom as g\n"
        "s = g.bev_scale(torch.tensor([-5.0], device='cuda'), 0.5, 400.0, 192.0, 48)\n"
        "print('returned', flush=True)\n"
        "torch.cuda.synchronize()\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.stdout.startswith("returned") and run.returncode != 0
    assert "RuntimeError" in run.stderr


@_CUDA
def test_cuda_sync_mode_reads_on_the_host():
    with g.checks("sync"), pytest.raises(ValueError, match=r"height must be > 0, got \[-5.0\]"):
        g.bev_scale(torch.tensor([-5.0], device="cuda"), 0.5, 400.0, 192.0, 48)


def test_device_kinds_with_an_async_assert():
    assert C._has_async_assert("cuda") and not C._has_async_assert("cpu")
    assert not C._has_async_assert("xpu")  # read on the host instead


# --------------------------------------------------------------------------------------------------
# Every public function: a wrong shape is refused with the argument's name and what was expected.
# --------------------------------------------------------------------------------------------------

_H22 = torch.ones(2, 2) * 5  # a camera argument that is not (B,)
_PTS = torch.zeros(4, 2)  # points without a batch axis
_MAP = torch.zeros(1, 2, 4, 4)  # a map with two channels
_OK = torch.zeros(1, 1, 4, 4)
_MASK = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
_CAMERA = g.GroundCamera.create(*CAM)
_HEIGHT = r"height must be a scalar or a tensor of shape \(B,\)"
_POINTS = r"points must have shape \(B, N, 2\), got \(4, 2\)"
_MAPMSG = r"must have shape \(B, 1, H, W\), got \(1, 2, 4, 4\)"

WRONG_SHAPES = {
    "GroundCamera.create": (lambda: g.GroundCamera.create(_H22, *CAM[1:]), _HEIGHT),
    "GroundCamera.from_fov": (lambda: g.GroundCamera.from_fov(_H22, 0.5, (384, 512)), _HEIGHT),
    "image_from_world": (lambda: g.image_from_world(_H22, *CAM[1:]), _HEIGHT),
    "world_from_image": (lambda: g.world_from_image(_H22, *CAM[1:]), _HEIGHT),
    "bev_center": (lambda: g.bev_center(_H22, 0.5), _HEIGHT),
    "bev_scale": (lambda: g.bev_scale(_H22, *GROUND[1:], 48), _HEIGHT),
    "world_from_bev": (lambda: g.world_from_bev(_H22, *GROUND[1:], BEV), _HEIGHT),
    "bev_from_world": (lambda: g.bev_from_world(_H22, *GROUND[1:], BEV), _HEIGHT),
    "image_from_bev": (lambda: g.image_from_bev(_H22, *CAM[1:], BEV), _HEIGHT),
    "bev_from_image": (lambda: g.bev_from_image(_H22, *CAM[1:], BEV), _HEIGHT),
    "image_from_bev_jacobian": (lambda: g.image_from_bev_jacobian(_H22, *CAM[1:], BEV), _HEIGHT),
    "image_from_bev plane_height": (
        lambda: g.image_from_bev(*CAM, BEV, torch.zeros(1, 1, 1)),
        r"plane_height must be a scalar, \(M,\) or \(B, M\)",
    ),
    "world_to_image": (lambda: g.world_to_image(_PTS, *CAM), _POINTS),
    "image_to_world": (lambda: g.image_to_world(_PTS, *CAM), _POINTS),
    "world_to_bev": (lambda: g.world_to_bev(_PTS, *GROUND, BEV), _POINTS),
    "bev_to_world": (lambda: g.bev_to_world(_PTS, *GROUND, BEV), _POINTS),
    "bev_to_image": (lambda: g.bev_to_image(_PTS, *CAM, BEV), _POINTS),
    "image_to_bev": (lambda: g.image_to_bev(_PTS, *CAM, BEV), _POINTS),
    "image_to_bev plane_height": (
        lambda: g.image_to_bev(torch.zeros(1, 4, 2), *CAM, BEV, torch.zeros(4)),
        r"plane_height must be a scalar or one height per point, shape \(B, N\) = \(1, 4\)",
    ),
    "render_heatmap": (lambda: g.render_heatmap(_PTS, (8, 8)), _POINTS),
    "render_heatmap valid": (
        lambda: g.render_heatmap(torch.zeros(1, 4, 2), (8, 8), valid=torch.ones(1, 3, dtype=torch.bool)),
        r"valid as a mask must have shape \(B, N\) = \(1, 4\), got \(1, 3\)",
    ),
    "bev_points": (lambda: g.bev_points(_PTS, _CAMERA, BEV), "feet_" + _POINTS),
    "render_bev_map": (lambda: g.render_bev_map(_PTS, _CAMERA, BEV), "feet_" + _POINTS),
    "heatmap_peaks": (lambda: g.heatmap_peaks(_MAP), "heatmap " + _MAPMSG),
    "risk_map": (lambda: g.risk_map(_MAP, 0.1), "bev_map " + _MAPMSG),
    "risk_mask": (lambda: g.risk_mask(_MAP), "risk " + _MAPMSG),
    "global_risk": (lambda: g.global_risk(_MAP, _MASK, 0.1), "bev_map " + _MAPMSG),
    "global_risk mask": (
        lambda: g.global_risk(_OK, _MASK[..., :3], 0.1),
        r"mask must have shape \(B, 1, H, W\) = \(1, 1, 4, 4\), got \(1, 1, 4, 3\)",
    ),
    "individual_risk": (lambda: g.individual_risk(_MAP, [torch.zeros(0, 2)]), "risk " + _MAPMSG),
    "individual_risk points": (
        lambda: g.individual_risk(_OK, [torch.zeros(3)]),
        r"points\[0\] must have shape \(K, 2\), got \(3,\)",
    ),
    "violating_pairs": (
        lambda: g.violating_pairs(torch.zeros(3, 3)),
        r"world_points must have shape \(N, 2\), got \(3, 3\)",
    ),
    "chamfer_distance": (
        lambda: g.chamfer_distance(torch.zeros(2, 3), torch.zeros(2, 2)),
        r"pred must have shape \(K, 2\), got \(2, 3\)",
    ),
    "mask_iou": (lambda: g.mask_iou(_MASK, _MASK[:, :, :3]), "pred_mask and gt_mask must have one shape"),
    "evaluate_sdca": (lambda: g.evaluate_sdca(_MAP, _MAP, scale=0.1), "pred " + _MAPMSG),
    "evaluate_sdca target": (
        lambda: g.evaluate_sdca(_OK, torch.zeros(2, 1, 4, 4), scale=0.1),
        r"target must have shape \(B, 1, H, W\) = \(1, 1, 4, 4\), got \(2, 1, 4, 4\)",
    ),
    "evaluate_sdca gt_points": (
        lambda: g.evaluate_sdca(_OK, _OK, _CAMERA, gt_points=torch.zeros(1, 3)),
        r"gt_points must have shape \(B, N, 2\)",
    ),
}


@pytest.mark.parametrize("case", list(WRONG_SHAPES), ids=list(WRONG_SHAPES))
def test_wrong_shape_names_the_argument(case):
    call, message = WRONG_SHAPES[case]
    with pytest.raises(ValueError, match=message):
        call()


def test_every_public_function_is_covered():
    # A new public function of these modules needs a row above.
    modules = ("camera", "homography", "points", "heatmaps", "risk", "metrics")
    public = {n for m in modules for n in getattr(g, m).__all__ if callable(getattr(g, n, None))}
    public -= {"BEVPoints", "SDCAAccumulator", "focal_from_fov", "GroundCamera"}  # no tensor arguments
    covered = {k.split()[0] for k in WRONG_SHAPES}
    assert public <= covered, sorted(public - covered)
