"""BEV-Net: shapes through every branch, parameter counts of the paper configuration, the BEV-Transform
calls into sdca_geom, ablations, teacher forcing, gradients, one optimisation step, errors."""

from __future__ import annotations

import copy
import math
from pathlib import Path

import pytest
import torch

import sdca_geom
from sdca_models.network.bevnet import (
    ABLATIONS,
    BRANCHES,
    DEFAULT_HEAD_PLANES,
    PRESETS,
    BEVNet,
    BEVNetConfig,
    ConvDecoder,
    IVBranch,
    PlaneAttention,
    PoseBranch,
    attention_fuse,
    bevnet_config,
    build_bevnet,
    density,
    mean_fuse,
)
from sdca_models.network.losses import bevnet_loss

H, W = 64, 96  # image size of the fast tests; stride-8 features are 8 x 12
REPO = Path(__file__).resolve().parents[2]
PAPER_HEAD_PLANES = (1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8)  # §4.3


def nparams(m) -> int:
    return sum(p.numel() for p in m.parameters())


def make_camera(B: int, size=(H, W), seed: int = 0) -> sdca_geom.GroundCamera:
    g = torch.Generator().manual_seed(seed)
    height = 5.0 + 5.0 * torch.rand(B, generator=g)
    pitch = 0.3 + 0.6 * torch.rand(B, generator=g)
    return sdca_geom.GroundCamera.from_fov(height, pitch, size)


def make_batch(B: int = 2, size=(H, W), seed: int = 0) -> dict:
    """A batch with the data layer's keys (see notes/batch-contract.md), random but fixed."""
    g = torch.Generator().manual_seed(seed)
    cam = make_camera(B, size, seed)

    def blobs():
        m = (torch.rand(B, 1, *size, generator=g) > 0.995).float()
        m = torch.nn.functional.avg_pool2d(m, 5, stride=1, padding=2, count_include_pad=False)
        return m / 25.0

    return {
        "image": torch.randn(B, 3, *size, generator=g),
        "head_map": blobs(),
        "feet_map": blobs(),
        "bev_map": blobs(),
        "camera_height": cam.height,
        "camera_angle": cam.pitch,
        "camera_fu": cam.fu,
        "camera_fv": cam.fv,
    }


@pytest.fixture
def tiny() -> BEVNet:
    torch.manual_seed(0)
    return build_bevnet("bevnet-tiny")


@pytest.fixture
def warp_spy():
    """Record every BEV-Transform the model applies (sdca_geom's BEVTransform / GroupBEVTransform
    modules, its own or made for a call): planes, BEV size, feature shape and the camera's fields."""
    calls = []

    def hook(module, args, output):
        if isinstance(module, sdca_geom.GroupBEVTransform | sdca_geom.BEVTransform):
            features, cam = args
            planes = getattr(module, "plane_heights", None) or (module.plane_height,)
            size = module.bev_size or tuple(features.shape[-2:])
            fields = dict(zip(("height", "pitch", "fu", "fv", "uc", "vc"), cam.as_tuple(), strict=True))
            calls.append({"shape": tuple(features.shape), "planes": planes, "bev_size": size, **fields})

    handle = torch.nn.modules.module.register_module_forward_hook(hook)
    yield calls
    handle.remove()


def reference_bev_map(net, image, camera, teacher, bev_size):
    """BEV-Net's BEV map computed by hand from its submodules: pose, IV encoders, ``sdca_geom.bev_warp``
    with the stride-8 intrinsics written out (CityUHK-X FoV 57.7° x 44.6° without a camera), the
    attention (or the mean) over the paper's planes 1.1 ... 1.8 m, or the single plane, the BEV decoder."""
    Hi, Wi = image.shape[-2:]
    height, pitch = net.pose(image)
    if camera is None:
        fu = Wi / (2.0 * math.tan(math.radians(57.7) / 2.0))
        fv = Hi / (2.0 * math.tan(math.radians(44.6) / 2.0))
        intr = [height.new_full(height.shape, v / 8) for v in (fu, fv, Wi / 2.0, Hi / 2.0)]
    else:
        intr = [t / 8 for t in (camera.fu, camera.fv, camera.uc, camera.vc)]
    h, p = (camera.height, camera.pitch) if teacher else (height, pitch)
    size = (bev_size[0] // 8, bev_size[1] // 8)
    parts = []
    if net.head is not None:
        cfg = net.config
        planes = PAPER_HEAD_PLANES if cfg.group_transform else (cfg.single_head_plane,)
        warped = sdca_geom.bev_warp(net.head(image)[0], h, p, *intr, plane_heights=planes, bev_size=size)
        if len(planes) == 1:
            parts.append(warped[:, 0])
        elif cfg.plane_fusion == "mean":
            parts.append(sum(warped[:, i] for i in range(len(planes))) / len(planes))
        else:
            parts.append(net.attention(warped)[0])
    if net.feet is not None:
        feet = net.feet(image)[0]
        parts.append(sdca_geom.bev_warp(feet, h, p, *intr, plane_heights=(0.0,), bev_size=size)[:, 0])
    return net.bev_decoder(torch.cat(parts, dim=1))


# ------------------------------------------------------------------------------------------------
# Parameter counts of the paper configuration (independent layer-shape formulas)
# ------------------------------------------------------------------------------------------------


def conv_bn(cin, cout, k=3):  # conv without bias + BN (gamma, beta)
    return cin * cout * k * k + 2 * cout


def decoder_count(cin, stem, up):
    n = 0
    for w in stem:
        n, cin = n + conv_bn(cin, w), w
    for w in up:
        n += cin * w * 16 + 2 * w  # 4x4 deconv + BN
        n += conv_bn(w, w)
        cin = w
    return n + cin * 16 + 1  # final 4x4 deconv to one map, with bias


class TestPaperParameterCounts:
    @pytest.mark.slow
    def test_branches(self):
        net = BEVNet(PRESETS["bevnet"])
        vgg = 7_635_264 + 2 * 2688  # VGG-16 conv1_1..conv4_3 + BN
        iv = vgg + decoder_count(512, (512, 256), (128, 64))
        pose = 42_500_160 + (2048 * 512 + 512) + (512 * 2 + 2)  # ResNet-101 without fc + 2 FC layers
        att = conv_bn(512, 128) + conv_bn(128, 64) + 64 * 9 + 1
        bev = att + decoder_count(1024, (512, 256), (128, 64))
        counts = {k: sum(p.numel() for p in ps) for k, ps in net.parameter_groups().items()}
        assert nparams(net.head.encoder) == vgg
        assert nparams(net.pose.backbone) == 42_500_160
        assert counts == {"head": iv, "feet": iv, "pose": pose, "bev": bev}
        assert nparams(net) == 2 * iv + pose + bev


# ------------------------------------------------------------------------------------------------
# Shapes through every branch
# ------------------------------------------------------------------------------------------------


class TestShapes:
    def test_forward(self, tiny):
        out = tiny(torch.randn(2, 3, H, W), make_camera(2), return_attention=True)
        assert set(out) == {"head_map", "feet_map", "bev_map", "height", "pitch", "attention"}
        assert out["head_map"].shape == out["feet_map"].shape == (2, 1, H, W)
        assert out["bev_map"].shape == (2, 1, H, W)
        assert out["height"].shape == out["pitch"].shape == (2,)
        assert out["attention"].shape == (2, len(DEFAULT_HEAD_PLANES), H // 8, W // 8)
        torch.testing.assert_close(out["attention"].sum(1), torch.ones(2, H // 8, W // 8))

    def test_branch_modules(self, tiny):
        x = torch.randn(2, 3, H, W)
        feats, heat = tiny.head(x)
        c = tiny.head.out_channels
        assert feats.shape == (2, c, H // 8, W // 8) and heat.shape == (2, 1, H, W)
        h, p = tiny.pose(x)
        assert h.shape == p.shape == (2,)
        planes = torch.randn(2, 8, c, 5, 7)
        fused, w = tiny.attention(planes)
        assert fused.shape == (2, c, 5, 7) and w.shape == (2, 8, 5, 7)
        assert tiny.bev_decoder(torch.randn(2, 2 * c, 5, 7)).shape == (2, 1, 40, 56)

    def test_bev_size(self, tiny, warp_spy):
        out = tiny(torch.randn(1, 3, H, W), bev_size=(48, 80))
        assert out["bev_map"].shape == (1, 1, 48, 80)
        assert all(c["bev_size"] == (6, 10) for c in warp_spy)

    def test_presets_build(self):
        for name in ("bevnet-small", "bevnet-tiny"):
            out = build_bevnet(name).eval()(torch.randn(1, 3, H, W))
            assert out["bev_map"].shape == (1, 1, H, W)

    def test_pose_range_and_init(self, tiny):
        cfg = tiny.config
        h, p = tiny.pose(torch.randn(3, 3, H, W) * 10)
        assert torch.all(h > cfg.min_height)
        assert torch.all((p >= sdca_geom.PITCH_MIN) & (p <= math.pi / 2))
        # The untrained branch predicts the configured initial pose, whatever the image.
        torch.testing.assert_close(h, torch.full((3,), cfg.init_height), atol=0.05, rtol=0)
        torch.testing.assert_close(p, torch.full((3,), cfg.init_pitch), atol=0.05, rtol=0)
        # Extreme logits stay inside the geometry's domain.
        with torch.no_grad():
            tiny.pose.head[-1].bias.copy_(torch.tensor([-200.0, 200.0]))
        h, p = tiny.pose(torch.randn(2, 3, H, W))
        assert torch.all(h >= cfg.min_height) and torch.all(p <= sdca_geom.PITCH_MAX + 1e-6)


class TestAttention:
    def test_fuse_against_loop(self):
        g = torch.Generator().manual_seed(1)
        planes = torch.randn(2, 3, 4, 2, 5, generator=g, dtype=torch.float64)
        logits = torch.randn(2, 3, 2, 5, generator=g, dtype=torch.float64)
        fused, w = attention_fuse(planes, logits)
        ref = torch.zeros(2, 4, 2, 5, dtype=torch.float64)
        for b in range(2):
            for y in range(2):
                for x in range(5):
                    e = [math.exp(logits[b, i, y, x].item()) for i in range(3)]
                    for i in range(3):
                        ref[b, :, y, x] += planes[b, i, :, y, x] * e[i] / sum(e)
                        assert abs(w[b, i, y, x].item() - e[i] / sum(e)) < 1e-12
        torch.testing.assert_close(fused, ref)

    def test_fuse_gradcheck(self):
        planes = torch.randn(1, 3, 2, 2, 3, dtype=torch.float64, requires_grad=True)
        logits = torch.randn(1, 3, 2, 3, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda a, b: attention_fuse(a, b)[0], (planes, logits))

    def test_mean_fuse(self):
        # The "no attention" fusion: the plain average of the planes, weights 1/M; the same as the
        # attention's fusion with equal logits.
        g = torch.Generator().manual_seed(2)
        planes = torch.randn(2, 3, 4, 2, 5, generator=g, dtype=torch.float64)
        fused, w = mean_fuse(planes)
        torch.testing.assert_close(fused, (planes[:, 0] + planes[:, 1] + planes[:, 2]) / 3)
        assert w.shape == (2, 3, 2, 5) and torch.all(w == 1 / 3)
        fused_att, w_att = attention_fuse(planes, torch.zeros(2, 3, 2, 5, dtype=torch.float64))
        torch.testing.assert_close(fused, fused_att)
        torch.testing.assert_close(w, w_att)

    def test_shared_vs_per_plane(self):
        shared = PlaneAttention(8, (4, 4), 5, shared=True)
        per = PlaneAttention(8, (4, 4), 5, shared=False)
        assert len(shared.nets) == 1 and len(per.nets) == 5
        assert nparams(per) == 5 * nparams(shared)
        planes = torch.randn(2, 5, 8, 3, 4)
        assert per(planes)[0].shape == shared(planes)[0].shape == (2, 8, 3, 4)
        # Shared scorer is plane-equivariant: permuting the planes permutes the weights.
        shared.eval()
        perm = torch.tensor([4, 2, 0, 1, 3])
        _, w = shared(planes)
        _, wp = shared(planes[:, perm])
        torch.testing.assert_close(wp, w[:, perm])
        with pytest.raises(ValueError, match="5 planes"):
            shared(torch.randn(1, 4, 8, 3, 4))


# ------------------------------------------------------------------------------------------------
# The BEV-Transform calls into sdca_geom
# ------------------------------------------------------------------------------------------------


class TestBEVTransform:
    def test_planes_intrinsics_pose(self, tiny, warp_spy):
        cam = make_camera(2)
        out = tiny(torch.randn(2, 3, H, W), cam)
        head, feet = warp_spy
        assert head["planes"] == DEFAULT_HEAD_PLANES and feet["planes"] == (0.0,)
        for c in warp_spy:
            assert c["shape"][-2:] == (H // 8, W // 8) and c["bev_size"] == (H // 8, W // 8)
            for k in ("fu", "fv", "uc", "vc"):  # intrinsics of the stride-8 map (paper §4.2)
                torch.testing.assert_close(c[k], getattr(cam, k) / 8)
            assert torch.equal(c["height"], out["height"]) and torch.equal(c["pitch"], out["pitch"])

    def test_teacher_forcing(self, tiny, warp_spy):
        cam = make_camera(2)
        out = tiny(torch.randn(2, 3, H, W), cam, teacher_forcing=True)
        for c in warp_spy:
            torch.testing.assert_close(c["height"], cam.height)
            torch.testing.assert_close(c["pitch"], cam.pitch)
        # The BEV map then carries no gradient to the pose branch.
        out["bev_map"].square().mean().backward()
        assert all(p.grad is None for p in tiny.pose.parameters())
        cfg_tf = build_bevnet("bevnet-tiny", teacher_forcing=True)
        warp_spy.clear()
        cfg_tf(torch.randn(2, 3, H, W), cam)
        torch.testing.assert_close(warp_spy[0]["height"], cam.height)

    def test_default_intrinsics_from_fov(self, tiny, warp_spy):
        tiny(torch.randn(1, 3, H, W))
        c = warp_spy[0]
        fu = W / (2 * math.tan(math.radians(57.7) / 2))
        fv = H / (2 * math.tan(math.radians(44.6) / 2))
        for k, v in {"fu": fu, "fv": fv, "uc": W / 2, "vc": H / 2}.items():
            assert abs(c[k].item() - v / 8) < 1e-4, k

    def test_uses_sdca_geoms_transforms_and_planes(self, tiny):
        # One definition of the head planes (sdca_geom's, the paper's 1.1 ... 1.8 m of §4.3) and the
        # package's own transform modules; they add no parameter or buffer to the state dict.
        assert DEFAULT_HEAD_PLANES is sdca_geom.HEAD_PLANE_HEIGHTS
        assert DEFAULT_HEAD_PLANES == (1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7, 1.8)
        assert isinstance(tiny.head_transform, sdca_geom.GroupBEVTransform)
        assert tiny.head_transform.plane_heights == DEFAULT_HEAD_PLANES
        assert isinstance(tiny.feet_transform, sdca_geom.BEVTransform)
        assert tiny.feet_transform.plane_height == 0.0
        for t in (tiny.head_transform, tiny.feet_transform):
            assert not list(t.parameters()) and not list(t.buffers())
        assert not any(k.startswith(("head_transform", "feet_transform")) for k in tiny.state_dict())

    @pytest.mark.parametrize(
        ("overrides", "with_camera", "teacher", "bev_size"),
        [
            ({}, False, False, None),
            ({}, True, False, None),
            ({}, True, True, None),
            ({}, False, False, (48, 80)),
            ({"use_head": False}, True, False, None),
            ({"use_feet": False}, False, False, None),
            ({"group_transform": False}, True, False, None),
            ({"group_transform": False, "single_head_plane": 1.5675}, False, False, None),
        ],
        ids=["fov", "camera", "teacher", "bev-size", "feet-only", "head-only", "no-group", "1.5675"],
    )
    def test_forward_equals_the_hand_written_warp(self, overrides, with_camera, teacher, bev_size):
        # The forward through sdca_geom's GroundCamera.from_fov / GroupBEVTransform / BEVTransform
        # equals, bit for bit, the BEV branch written out by hand as it was before the model used them:
        # intrinsics from the field of view by the formula, scaled by 1/8, one bev_warp call per branch.
        torch.manual_seed(0)
        net = build_bevnet("bevnet-tiny", **overrides).eval()
        image = torch.randn(2, 3, H, W, generator=torch.Generator().manual_seed(1))
        cam = make_camera(2) if with_camera else None
        with torch.no_grad():
            out = net(image, cam, teacher_forcing=teacher, bev_size=bev_size)
            ref = reference_bev_map(net, image, cam, teacher, bev_size or (H, W))
        assert torch.equal(out["bev_map"], ref)

    def test_feature_bev_is_stride_8_of_full_bev(self):
        # A BEV feature pixel covers 8x8 pixels of the full-resolution BEV map: s_feat = 8 s_full.
        cam = make_camera(3, size=(384, 512))
        s_full = cam.bev_scale(384)
        s_feat = cam.scaled(1 / 8).bev_scale(48)
        torch.testing.assert_close(s_feat, 8 * s_full)

    def test_bev_loss_reaches_pose(self, tiny):
        out = tiny(torch.randn(2, 3, H, W), make_camera(2))
        out["bev_map"].square().mean().backward()
        last = tiny.pose.head[-1].weight.grad
        assert last is not None and last.abs().sum() > 0


# ------------------------------------------------------------------------------------------------
# Ablations (Table 1) and parameter groups
# ------------------------------------------------------------------------------------------------


class TestAblations:
    def test_feet_only(self, warp_spy):
        net = build_bevnet("bevnet-tiny", use_head=False)
        out = net(torch.randn(1, 3, H, W), return_attention=True)
        assert "head_map" not in out and "attention" not in out and "feet_map" in out
        assert net.head is None and net.attention is None
        assert [c["planes"] for c in warp_spy] == [(0.0,)]
        assert sorted(net.branches()) == ["bev", "feet", "pose"]
        assert net.bev_decoder.body[0].in_channels == net.feet.out_channels

    def test_head_only(self, warp_spy):
        net = build_bevnet("bevnet-tiny", use_feet=False)
        out = net(torch.randn(1, 3, H, W))
        assert "feet_map" not in out and "head_map" in out
        assert [c["planes"] for c in warp_spy] == [DEFAULT_HEAD_PLANES]
        assert net.bev_decoder.body[0].in_channels == net.head.out_channels

    def test_no_group_transform(self, warp_spy):
        net = build_bevnet("bevnet-tiny", group_transform=False)
        out = net(torch.randn(1, 3, H, W), return_attention=True)
        assert net.attention is None and "attention" not in out
        assert [c["planes"] for c in warp_spy] == [(1.75,), (0.0,)]

    def test_config_errors(self):
        with pytest.raises(ValueError, match="both be False"):
            bevnet_config("bevnet", use_head=False, use_feet=False)
        with pytest.raises(ValueError, match="unknown BEV-Net preset"):
            bevnet_config("bevnet-huge")
        with pytest.raises(ValueError, match="unknown BEVNetConfig fields"):
            bevnet_config("bevnet", vgg_depth=3)
        with pytest.raises(ValueError, match="two up widths"):
            BEVNetConfig(iv_decoder=((8,), (8, 4, 4)))
        with pytest.raises(ValueError, match="init_pitch"):
            BEVNetConfig(init_pitch=2.0)
        with pytest.raises(ValueError, match="plane_fusion must be one of"):
            BEVNetConfig(plane_fusion="max")

    def test_config_roundtrip(self):
        cfg = bevnet_config("bevnet-small", use_feet=False)
        d = cfg.to_dict()
        # JSON/YAML turn tuples into lists.
        d_lists = {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
        assert BEVNetConfig.from_dict(d_lists) == cfg
        with pytest.raises(ValueError, match="unknown"):
            BEVNetConfig.from_dict({"nope": 1})


def _ablation_file(name: str) -> Path:
    return REPO / "configs" / "ablations" / f"{name}.toml"


class TestAblationConfigs:
    """``configs/ablations/*.toml``: bevnet-small with one :data:`ABLATIONS` entry each; every one builds,
    does what its name says, and trains one step."""

    def test_files_are_bevnet_small_with_the_ablation(self):
        from sdca_models.training.config import read_config_file

        base = read_config_file(REPO / "configs" / "bevnet-small.toml")
        files = sorted((REPO / "configs" / "ablations").glob("*.toml"))
        assert sorted(f.stem for f in files) == sorted(ABLATIONS)
        for f in files:
            data = read_config_file(f)
            assert data["model"].pop("arch") == ABLATIONS[f.stem], f.name
            assert data.pop("out_dir") == f"runs/bevnet-small-{f.stem}", f.name
            expected = copy.deepcopy(base)
            del expected["out_dir"]
            assert data == expected, f"{f.name}: differs from configs/bevnet-small.toml beyond model.arch"

    def test_the_ablations(self):
        # What each name promises, written out independently of ABLATIONS.
        assert ABLATIONS == {
            "feet-only": {"use_head": False},
            "head-only": {"use_feet": False},
            "no-group-1.5675m": {"group_transform": False, "single_head_plane": 1.5675},
            "no-group-1.75m": {"group_transform": False, "single_head_plane": 1.75},
            "no-attention": {"plane_fusion": "mean"},
        }

    @pytest.mark.slow
    @pytest.mark.parametrize("name", sorted(ABLATIONS))
    def test_builds_and_trains_one_step(self, name, warp_spy):
        from sdca_models.training.config import load_config

        cfg = load_config(_ablation_file(name))
        assert cfg.model.preset == "bevnet-small"
        torch.manual_seed(0)
        net = build_bevnet(cfg.model.preset, pose_dropout=0.0, **cfg.model.arch).train()
        batch, cam = make_batch(2, seed=4), make_camera(2, seed=4)
        groups = {k: sum(p.numel() for p in ps) for k, ps in net.parameter_groups().items()}
        out = net(batch["image"], cam, return_attention=True)
        c = (net.head or net.feet).out_channels

        # The ablated part is gone (no parameters, no output) and what is left is as named.
        if name == "feet-only":
            assert net.head is None and net.head_transform is None and net.attention is None
            assert "head" not in groups and not any(k.startswith("head.") for k in net.state_dict())
            assert "head_map" not in out and "attention" not in out
            assert [call["planes"] for call in warp_spy] == [(0.0,)]
            assert net.bev_decoder.body[0].in_channels == c
        elif name == "head-only":
            assert net.feet is None and net.feet_transform is None
            assert "feet" not in groups and not any(k.startswith("feet.") for k in net.state_dict())
            assert "feet_map" not in out
            assert [call["planes"] for call in warp_spy] == [PAPER_HEAD_PLANES]
            assert net.bev_decoder.body[0].in_channels == c
        elif name.startswith("no-group-"):
            plane = float(name.removeprefix("no-group-").removesuffix("m"))
            assert net.attention is None and "attention" not in out
            assert [call["planes"] for call in warp_spy] == [(plane,), (0.0,)]  # head, then feet
            assert groups["bev"] == nparams(net.bev_decoder)
        else:  # no-attention: the eight planes, uniform weights, no attention parameters
            assert name == "no-attention" and net.attention is None
            assert [call["planes"] for call in warp_spy] == [PAPER_HEAD_PLANES, (0.0,)]
            assert torch.equal(out["attention"], torch.full((2, 8, H // 8, W // 8), 1 / 8))
            assert groups["bev"] == nparams(net.bev_decoder)
        with torch.no_grad():  # the BEV map is the hand-written one (eval: BatchNorm statistics fixed)
            net.eval()
            ref = reference_bev_map(net, batch["image"], cam, False, (H, W))
            torch.testing.assert_close(net(batch["image"], cam)["bev_map"], ref, rtol=1e-5, atol=1e-5)
            net.train()

        # Forward + backward + one optimiser step: finite gradients for every parameter, every parameter
        # moves, the loss on the batch goes down.
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3)
        before = [p.detach().clone() for p in net.parameters()]
        loss0 = bevnet_loss(net(batch["image"], cam), batch)["loss"]
        opt.zero_grad()
        loss0.backward()
        for pname, p in net.named_parameters():
            assert p.grad is not None and torch.isfinite(p.grad).all(), pname
        opt.step()
        assert all(not torch.equal(a, b) for a, b in zip(before, net.parameters(), strict=True))
        with torch.no_grad():
            loss1 = bevnet_loss(net(batch["image"], cam), batch)["loss"]
        assert torch.isfinite(loss1) and loss1 < loss0


class TestParameterGroups:
    def test_partition(self, tiny):
        groups = tiny.parameter_groups()
        assert tuple(groups) == BRANCHES
        ids = [id(p) for ps in groups.values() for p in ps]
        assert len(ids) == len(set(ids)) == len(list(tiny.parameters()))

    def test_set_trainable(self, tiny):
        tiny.set_trainable(["head", "feet", "pose"], False)
        groups = tiny.parameter_groups()
        assert not any(p.requires_grad for k in ("head", "feet", "pose") for p in groups[k])
        assert all(p.requires_grad for p in groups["bev"])
        tiny.set_trainable("pose")
        assert all(p.requires_grad for p in groups["pose"])
        with pytest.raises(ValueError, match="unknown branch"):
            tiny.set_trainable("decoder", False)
        build_bevnet("bevnet-tiny", use_head=False).set_trainable("head", False)  # absent: ignored


# ------------------------------------------------------------------------------------------------
# Gradients and optimisation
# ------------------------------------------------------------------------------------------------


def _conv_biases_before_bn(net) -> set[int]:
    """The VGG convs' biases, each followed by a BatchNorm: in training mode the batch mean removes
    them exactly, so their gradient is zero up to rounding (true of torchvision's vgg16_bn as well)."""
    ids = set()
    for branch in (net.head, net.feet):
        if branch is not None:
            for m in branch.encoder.features:
                if isinstance(m, torch.nn.Conv2d):
                    ids.add(id(m.bias))
    return ids


class TestGradients:
    @pytest.mark.parametrize("mode", ["train", "eval"])
    def test_every_parameter(self, mode):
        torch.manual_seed(0)
        net = build_bevnet("bevnet-tiny", pose_dropout=0.0)
        net.train(mode == "train")
        batch = make_batch(2)
        cam = make_camera(2)
        out = net(batch["image"], cam)
        bevnet_loss(out, batch)["loss"].backward()
        exempt = _conv_biases_before_bn(net) if mode == "train" else set()
        for name, p in net.named_parameters():
            assert p.grad is not None, name
            assert torch.isfinite(p.grad).all(), name
            if id(p) not in exempt:
                assert p.grad.abs().sum() > 0, name

    def test_one_step_reduces_loss(self):
        torch.manual_seed(0)
        net = build_bevnet("bevnet-tiny", pose_dropout=0.0).train()
        batch = make_batch(2, seed=3)
        cam = make_camera(2, seed=3)
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3)

        def loss():
            return bevnet_loss(net(batch["image"], cam), batch)["loss"]

        l0 = loss()
        opt.zero_grad()
        l0.backward()
        opt.step()
        with torch.no_grad():
            l1 = loss()
        assert l1.item() < l0.item()


# ------------------------------------------------------------------------------------------------
# torch.compile
# ------------------------------------------------------------------------------------------------


def _compile_inputs():
    image = torch.randn(2, 3, H, W, generator=torch.Generator().manual_seed(5))
    return [(image,), (image, make_camera(2))]


class TestCompile:
    @pytest.mark.slow
    def test_forward_compiles_fullgraph(self):
        # One graph for the whole forward, the warp of sdca_geom included, with a camera from the field
        # of view and with a given camera (aot_eager: dynamo's capture and AOT autograd's trace, no C++
        # toolchain needed); the compiled outputs are the eager ones.
        torch.manual_seed(0)
        net = build_bevnet("bevnet-tiny").eval()
        torch._dynamo.reset()
        compiled = torch.compile(net, fullgraph=True, backend="aot_eager")
        try:
            with torch.no_grad():
                for args in _compile_inputs():
                    got, want = compiled(*args), net(*args)
                    assert set(got) == set(want)
                    for k in want:
                        torch.testing.assert_close(got[k], want[k])
        finally:
            torch._dynamo.reset()


# ------------------------------------------------------------------------------------------------
# Errors and helpers
# ------------------------------------------------------------------------------------------------


class TestErrors:
    def test_image(self, tiny):
        with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
            tiny(torch.randn(3, H, W))
        with pytest.raises(ValueError, match="multiples of 8"):
            tiny(torch.randn(1, 3, H + 4, W))
        with pytest.raises(TypeError, match="floating-point"):
            tiny(torch.zeros(1, 3, H, W, dtype=torch.uint8))

    def test_camera(self, tiny):
        with pytest.raises(ValueError, match="batch size 3"):
            tiny(torch.randn(2, 3, H, W), make_camera(3))
        with pytest.raises(TypeError, match="GroundCamera"):
            tiny(torch.randn(2, 3, H, W), {"height": 1})
        with pytest.raises(ValueError, match="teacher forcing needs"):
            tiny(torch.randn(2, 3, H, W), teacher_forcing=True)
        with pytest.raises(ValueError, match="bev_size"):
            tiny(torch.randn(1, 3, H, W), bev_size=(50, 64))


def test_decoder_upscale_and_density():
    d = ConvDecoder(6, (4,), (4, 2))
    assert d.upscale == 8 and d(torch.randn(1, 6, 3, 5)).shape == (1, 1, 24, 40)
    m = torch.tensor([[-50.0, 0.0, 250.0]])
    torch.testing.assert_close(density(m), torch.tensor([[0.0, 0.0, 2.5]]))


def test_standalone_branches():
    cfg = bevnet_config("bevnet-tiny")
    assert isinstance(IVBranch(cfg).encoder.features, torch.nn.Sequential)
    assert PoseBranch(cfg).backbone.out_channels == 8 * cfg.pose_width


def test_imagenet_weights_into_branches(tmp_path):
    from .test_backbones import torchvision_resnet_state_dict, torchvision_vgg16_bn_state_dict

    vgg, res = torchvision_vgg16_bn_state_dict(), torchvision_resnet_state_dict("resnet18")
    torch.save(vgg, tmp_path / "vgg.pth")
    torch.save(res, tmp_path / "res.pth")
    net = build_bevnet(
        "bevnet-tiny",
        vgg_width=1.0,
        pose_width=64,
        vgg_weights=tmp_path / "vgg.pth",
        resnet_weights=tmp_path / "res.pth",
    )
    for branch in (net.head, net.feet):
        assert torch.equal(branch.encoder.features[0].weight, vgg["features.0.weight"])
    assert torch.equal(net.pose.backbone.layer3[0].conv1.weight, res["layer3.0.conv1.weight"])
    with pytest.raises(ValueError, match="shape mismatches"):  # the narrow tiny encoders do not fit
        build_bevnet("bevnet-tiny", vgg_weights=tmp_path / "vgg.pth")


def test_model_info_command(capsys):
    import json

    from sdca_models.app.cli import main

    assert main(["model-info", "--preset", "bevnet-tiny", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    net = build_bevnet("bevnet-tiny")
    groups = {k: sum(p.numel() for p in ps) for k, ps in net.parameter_groups().items()}
    assert {k: info["parameters"][k] for k in groups} == groups
    assert info["parameters"]["total"] == nparams(net)
    assert info["parameters"]["head.encoder"] + info["parameters"]["head.decoder"] == groups["head"]
    assert main(["model-info", "--preset", "bevnet-tiny", "--no-group"]) == 0
    assert "bev.attention" not in capsys.readouterr().out
    assert main(["model-info", "--preset", "nope"]) == 2
    # A named ablation: its fields in the printed config, its part absent from the counts.
    assert main(["model-info", "--preset", "bevnet-tiny", "--ablation", "no-attention", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["config"]["plane_fusion"] == "mean" and "bev.attention" not in info["parameters"]
    assert main(["model-info", "--preset", "bevnet-tiny", "--ablation", "no-group-1.5675m", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["config"]["single_head_plane"] == 1.5675 and info["config"]["group_transform"] is False
    capsys.readouterr()
    assert main(["model-info", "--ablation", "no-heads"]) == 2
    assert "--ablation: expected one of feet-only" in capsys.readouterr().err


def test_with_the_data_layer_batch():
    # The batch contract: the data layer's camera_from_batch feeds the model, its maps feed the loss.
    from sdca_models.data import camera_from_batch

    batch = make_batch(2)
    cam = camera_from_batch(batch)
    torch.testing.assert_close(cam.fu, make_camera(2).fu)
    net = build_bevnet("bevnet-tiny")
    terms = bevnet_loss(net(batch["image"], cam, teacher_forcing=True), batch)
    assert torch.isfinite(terms["loss"]) and terms["loss"] > 0
