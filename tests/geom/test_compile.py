"""``torch.compile(fullgraph=True)`` of representative public functions of the geometry core.

``fullgraph=True`` fails on any graph break, so these tests prove that the checks (and the functions) trace
without reading a tensor back to the host. The ``aot_eager`` backend traces the forward and the backward
through AOTAutograd without generating code (quick); one test runs Inductor to show that the value checks
survive code generation. ``evaluate_sdca`` is not compiled: its peak extraction returns a data-dependent
number of people per image (``nonzero``, Python lists), which no single graph can hold.
"""

import pytest
import torch

import sdca_geom as g

pytestmark = pytest.mark.slow

F64 = torch.float64
BEV = (24, 32)


@pytest.fixture(autouse=True)
def _checks_on():
    previous = g.set_checks("on")
    yield
    g.set_checks(previous)


def _compile(fn, backend="aot_eager"):
    return torch.compile(fn, fullgraph=True, backend=backend, dynamic=False)


def _pose():
    h = torch.tensor([5.0, 6.0], dtype=F64, requires_grad=True)
    th = torch.tensor([0.5, 0.6], dtype=F64, requires_grad=True)
    return h, th


def _assert_same(got, ref):
    for a, b in zip(got, ref, strict=True):
        if a.dtype == torch.bool:
            assert torch.equal(a, b)
        else:
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_camera_homographies_forward_and_backward():
    def fn(h, th):
        cam = g.GroundCamera.create(h, th, 400.0, 400.0, 256.0, 192.0)
        return (
            cam.image_from_bev(BEV, [0.0, 1.5]),
            cam.bev_from_image(BEV),
            cam.image_from_world(),
            cam.world_from_bev(BEV),
            cam.bev_scale(BEV[0]),
            cam.bev_center(),
            *cam.image_from_bev_jacobian(BEV),
        )

    h, th = _pose()
    got, ref = _compile(fn)(h, th), fn(h, th)
    _assert_same(got, ref)
    grads = torch.autograd.grad(sum(o.sum() for o in got), (h, th))
    grads_ref = torch.autograd.grad(sum(o.sum() for o in ref), (h, th))
    _assert_same(grads, grads_ref)


def test_point_maps():
    def fn(pts, h, th):
        uvb, front = g.image_to_bev(pts, h, th, 400.0, 400.0, 256.0, 192.0, BEV)
        xy = g.bev_to_world(uvb, h, th, 400.0, 192.0, BEV)
        uv, front_w = g.world_to_image(xy, h, th, 400.0, 400.0, 256.0, 192.0, torch.ones(2, 5, dtype=F64))
        return uvb, front, xy, uv, front_w

    pts = torch.rand(2, 5, 2, dtype=F64) * torch.tensor([512.0, 150.0], dtype=F64) + torch.tensor(
        [0.0, 230.0]
    )
    h, th = _pose()
    _assert_same(_compile(fn)(pts, h, th), fn(pts, h, th))


def test_render_bev_map():
    cam = g.GroundCamera.create(torch.tensor([5.0, 6.0], dtype=F64), 0.5, 400.0, 400.0, 256.0, 192.0)
    feet = torch.rand(2, 6, 2, dtype=F64) * torch.tensor([512.0, 120.0], dtype=F64) + torch.tensor(
        [0.0, 260.0]
    )
    valid = torch.tensor([6, 3])

    def fn(feet, valid):
        return (g.render_bev_map(feet, cam, BEV, sigma=2.0, valid=valid),)

    _assert_same(_compile(fn)(feet, valid), fn(feet, valid))


def test_risk_and_metrics():
    def fn(pred, gt, s, a, b):
        r_p, r_g = g.risk_map(pred, s), g.risk_map(gt, s)
        m_p, m_g = g.risk_mask(r_p), g.risk_mask(r_g)
        return r_p, m_p, g.global_risk(pred, m_p, s), g.mask_iou(m_p, m_g), g.chamfer_distance(a, b)

    pred, gt = torch.rand(2, 1, 16, 20, dtype=F64), torch.rand(2, 1, 16, 20, dtype=F64)
    s = torch.tensor([0.1, 0.3], dtype=F64)
    a, b = torch.rand(3, 2, dtype=F64), torch.rand(4, 2, dtype=F64)
    _assert_same(_compile(fn)(pred, gt, s, a, b), fn(pred, gt, s, a, b))


def test_value_checks_stay_in_the_graph_and_obey_the_switch():
    def fn(h):
        return g.bev_scale(h, 0.5, 400.0, 192.0, 48)

    compiled = _compile(fn)
    good = torch.tensor([5.0], dtype=F64)
    torch.testing.assert_close(compiled(good), fn(good))
    # Compiled, a failing check is torch._assert_async: RuntimeError with the sentence, no values.
    with pytest.raises(RuntimeError, match="height must be > 0"):
        compiled(-good)
    with g.checks(False):  # Dynamo guards on the mode: this recompiles without the assert
        assert float(compiled(-good)) < 0


@pytest.mark.xfail(
    torch.backends.cpu.get_cpu_capability() == "AVX2",
    reason="upstream: Inductor's AVX2 float64 code returns NaN for risk_map once the in-graph assert is "
    "there (checks off: exact); docs/upstream-issues.md",
    strict=False,
)
def test_inductor_keeps_the_value_checks():
    def fn(bev_map, s):
        return g.risk_map(bev_map, s)

    compiled = _compile(fn, backend="inductor")
    x = torch.rand(1, 1, 8, 8, dtype=F64)
    s = torch.tensor([0.2], dtype=F64)
    torch.testing.assert_close(compiled(x, s), fn(x, s))
    with pytest.raises(RuntimeError, match="scale must be positive and finite"):
        compiled(x, -s)
