import math

import pytest
import torch

import sdca_geom as g

F64 = torch.float64


def test_from_fov_matches_cityuhk_intrinsics():
    cam = g.GroundCamera.from_fov(
        torch.tensor([6.0, 10.0], dtype=F64), torch.tensor([0.4, 0.7], dtype=F64), (384, 512)
    )
    assert cam.batch_size == 2 and cam.dtype == F64
    assert cam.fu[0].item() == pytest.approx(512 / (2 * math.tan(math.radians(57.7) / 2)))
    assert cam.fv[0].item() == pytest.approx(384 / (2 * math.tan(math.radians(44.6) / 2)))
    assert cam.uc.tolist() == [256.0, 256.0] and cam.vc.tolist() == [192.0, 192.0]


def test_scaled_keeps_the_ground_region():
    # A stride-8 map sees the same ground: BEV corners land on the same world points, s scales by 8.
    cam = g.GroundCamera.from_fov(torch.tensor([7.0], dtype=F64), torch.tensor([0.5], dtype=F64), (384, 512))
    small = cam.scaled(1 / 8)
    assert small.fu.item() == pytest.approx(cam.fu.item() / 8)
    assert small.bev_scale(48).item() == pytest.approx(8 * cam.bev_scale(384).item())
    full_c = cam.bev_to_world(torch.tensor([[[0.0, 0.0], [512.0, 384.0]]], dtype=F64), (384, 512))
    small_c = small.bev_to_world(torch.tensor([[[0.0, 0.0], [64.0, 48.0]]], dtype=F64), (48, 64))
    torch.testing.assert_close(full_c, small_c)
    # and the image points of a world point scale with the map
    w = torch.tensor([[[12.0, 1.0]]], dtype=F64)
    torch.testing.assert_close(small.world_to_image(w)[0] * 8, cam.world_to_image(w)[0])


def test_methods_delegate_to_functions():
    cam = g.GroundCamera.create(
        torch.tensor([5.0, 8.0]), torch.tensor([0.3, 0.9]), 400.0, 410.0, 256.0, 192.0
    )
    torch.testing.assert_close(
        cam.image_from_bev((48, 64), [0.0, 1.5]), g.image_from_bev(*cam.as_tuple(), (48, 64), [0.0, 1.5])
    )
    torch.testing.assert_close(
        cam.bev_from_world((48, 64)), g.bev_from_world(cam.height, cam.pitch, cam.fv, cam.vc, (48, 64))
    )
    assert cam.image_from_world().shape == (2, 3, 3)


def test_indexing_to_and_with_pose():
    cam = g.GroundCamera.create([5.0, 8.0, 9.0], [0.3, 0.9, 1.0], 400.0, 410.0, 256.0, 192.0)
    assert cam[1].batch_size == 1 and cam[1].height.item() == 8.0
    assert cam[-1].height.item() == 9.0
    assert cam[1:].batch_size == 2
    assert cam.to(F64).dtype == F64
    moved = cam.with_pose(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.5, 0.5, 0.5]))
    assert moved.height.tolist() == [1.0, 2.0, 3.0] and torch.equal(moved.fu, cam.fu)


def test_create_checks_domain():
    with pytest.raises(ValueError, match="pitch must lie in"):
        g.GroundCamera.create(5.0, 2.0, 400.0, 400.0, 256.0, 192.0)
    with pytest.raises(ValueError, match="factor must be a positive finite number"):
        g.GroundCamera.create(5.0, 0.5, 400.0, 400.0, 256.0, 192.0).scaled(0)


def test_help_reads_well():
    doc = g.image_from_bev.__doc__
    for needed in ("(B, 3, 3)", "(B, M, 3, 3)", "eq. 5", "metres", "radians", "pixels"):
        assert needed in doc


class TestIssue17:
    """Defects found by review (issue 17), each failing before its fix."""

    def test_equality_of_batches_is_an_exact_bool(self):
        # The dataclass's generated __eq__ compared (B,) tensors with == and raised for B > 1.
        a = g.GroundCamera.create([5.0, 8.0], [0.3, 0.9], 400.0, 410.0, 256.0, 192.0)
        b = g.GroundCamera.create([5.0, 8.0], [0.3, 0.9], 400.0, 410.0, 256.0, 192.0)
        assert (a == b) is True and (a != b) is False
        assert (a == a.with_pose(torch.tensor([5.0, 8.5]), a.pitch)) is False  # one value differs
        assert (a == a.to(F64)) is False  # another dtype
        assert (a == a[0]) is False  # another batch size
        assert (a == "camera") is False
        with pytest.raises(TypeError, match="unhashable"):
            hash(a)

    @pytest.mark.parametrize("index", [2, 5, -3])
    def test_integer_index_out_of_range(self, index):
        cam = g.GroundCamera.create([5.0, 8.0], [0.3, 0.9], 400.0, 410.0, 256.0, 192.0)
        with pytest.raises(IndexError, match=f"camera index {index} is out of range for a batch of 2"):
            cam[index]
        assert cam[-2].height.tolist() == [5.0] and cam[1].height.tolist() == [8.0]

    @pytest.mark.parametrize("fov", [(0, 0), (57.7, 0.0), (180.0, 44.6), (-10.0, 44.6), (math.nan, 44.6)])
    def test_field_of_view_outside_0_180_is_refused(self, fov):
        with pytest.raises(ValueError, match=r"^fov_deg must be two angles .* in \(0, 180\) degrees"):
            g.GroundCamera.from_fov(5.0, 0.5, (384, 512), fov)
        with pytest.raises(ValueError, match=r"fov_deg must be an angle in \(0, 180\) degrees"):
            g.focal_from_fov(512, fov[1] if fov[0] == 57.7 else fov[0])

    def test_field_of_view_shape_and_size(self):
        with pytest.raises(ValueError, match="fov_deg must be two angles"):
            g.GroundCamera.from_fov(5.0, 0.5, (384, 512), (57.7,))
        with pytest.raises(ValueError, match=r"image_size must be two positive integers \(H, W\)"):
            g.GroundCamera.from_fov(5.0, 0.5, (0, 512))
        with pytest.raises(ValueError, match="size must be a positive number of pixels"):
            g.focal_from_fov(0, 50.0)
        # the reference value: a 90° field of view is twice the focal length across
        assert g.focal_from_fov(512, 90.0) == pytest.approx(256.0, rel=1e-15)
