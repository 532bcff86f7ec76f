"""Backbones: parameter counts against the architectures' known sizes, shapes, torchvision-format weights.

Expected counts come from the layer-shape formulas below (and from the published torchvision figures),
never from the modules under test. The torchvision-format state dicts are generated here from
torchvision's key naming scheme, without torchvision.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from sdca_models.network.backbones import (
    RESNET_LAYERS,
    VGG16_FRONTEND_CFG,
    ResNet,
    VGGFrontEnd,
    WeightLoadError,
    load_torchvision_weights,
    resnet,
    scaled_vgg_cfg,
)


def nparams(m: torch.nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


# ------------------------------------------------------------------------------------------------
# Independent formulas
# ------------------------------------------------------------------------------------------------


def conv(cin: int, cout: int, k: int, bias: bool) -> int:
    return cin * cout * k * k + (cout if bias else 0)


def bn(c: int) -> int:
    return 2 * c


def vgg_count(cfg, cin=3, with_bn=True) -> int:
    n = 0
    for v in cfg:
        if v == "M":
            continue
        n += conv(cin, v, 3, True) + (bn(v) if with_bn else 0)
        cin = v
    return n


def resnet_count(block: str, layers, width=64, num_classes=None) -> int:
    exp = 1 if block == "basic" else 4
    n = conv(3, width, 7, False) + bn(width)
    cin = width
    for i, nb in enumerate(layers):
        planes = width * 2**i
        for b in range(nb):
            stride = 2 if (b == 0 and i > 0) else 1
            if block == "basic":
                n += conv(cin, planes, 3, False) + bn(planes) + conv(planes, planes, 3, False) + bn(planes)
            else:
                n += conv(cin, planes, 1, False) + bn(planes) + conv(planes, planes, 3, False) + bn(planes)
                n += conv(planes, planes * 4, 1, False) + bn(planes * 4)
            if b == 0 and (stride != 1 or cin != planes * exp):
                n += conv(cin, planes * exp, 1, False) + bn(planes * exp)
            cin = planes * exp
    if num_classes:
        n += cin * num_classes + num_classes
    return n


class TestParameterCounts:
    def test_vgg16_conv1_1_to_conv4_3_known_size(self):
        # VGG-16 conv1_1 … conv4_3 weights + biases: 7,635,264 (Simonyan & Zisserman, layer table).
        assert vgg_count(VGG16_FRONTEND_CFG, with_bn=False) == 7_635_264
        channels = sum(v for v in VGG16_FRONTEND_CFG if v != "M")
        assert channels == 2688
        m = VGGFrontEnd()
        assert nparams(m) == 7_635_264 + 2 * channels
        assert nparams(m) == vgg_count(VGG16_FRONTEND_CFG)

    def test_formula_matches_published_resnet_sizes(self):
        published = {  # torchvision model cards, with the 1000-way fc
            "resnet18": 11_689_512,
            "resnet34": 21_797_672,
            "resnet50": 25_557_032,
            "resnet101": 44_549_160,
            "resnet152": 60_192_808,
        }
        for name, n in published.items():
            block, layers = RESNET_LAYERS[name]
            assert resnet_count(block, layers, num_classes=1000) == n, name
        assert resnet_count("bottleneck", (3, 4, 23, 3)) == 42_500_160

    @pytest.mark.parametrize("name", ["resnet18", "resnet34", "resnet50", "resnet101"])
    def test_resnet_modules(self, name):
        block, layers = RESNET_LAYERS[name]
        assert nparams(resnet(name)) == resnet_count(block, layers)
        assert nparams(resnet(name, num_classes=1000)) == resnet_count(block, layers, num_classes=1000)

    def test_resnet101_feature_extractor_known_size(self):
        assert nparams(resnet("resnet101")) == 42_500_160

    @pytest.mark.parametrize("width", [4, 16, 32])
    def test_narrow(self, width):
        assert nparams(resnet("resnet18", width=width)) == resnet_count("basic", (2, 2, 2, 2), width)
        assert nparams(resnet("resnet50", width=width)) == resnet_count("bottleneck", (3, 4, 6, 3), width)
        cfg = scaled_vgg_cfg(width / 64)
        assert cfg[0] == width and cfg[-1] == 8 * width
        assert nparams(VGGFrontEnd(cfg)) == vgg_count(cfg)


class TestShapes:
    def test_vgg_stride_8(self):
        m = VGGFrontEnd(scaled_vgg_cfg(1 / 16))
        y = m(torch.randn(2, 3, 64, 96))
        assert y.shape == (2, 32, 8, 12)
        assert m.stride == 8 and m.out_channels == 32
        assert VGGFrontEnd().out_channels == 512

    @pytest.mark.parametrize(("name", "c"), [("resnet18", 64), ("resnet50", 256)])
    def test_resnet_features(self, name, c):
        m = resnet(name, width=8)
        assert m.out_channels == c
        assert m(torch.randn(2, 3, 64, 96)).shape == (2, c)
        assert m.feature_map(torch.randn(1, 3, 64, 96)).shape == (1, c, 2, 3)
        assert resnet(name, width=8, num_classes=7)(torch.randn(2, 3, 64, 64)).shape == (2, 7)

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="unknown ResNet"):
            resnet("resnet19")
        with pytest.raises(ValueError, match="block"):
            ResNet("wide", (1, 1, 1, 1))
        with pytest.raises(ValueError, match="layers"):
            ResNet("basic", (1, 1, 1))
        with pytest.raises(ValueError, match="width_mult"):
            scaled_vgg_cfg(0.0)


# ------------------------------------------------------------------------------------------------
# torchvision-format state dicts, generated from torchvision's naming scheme
# ------------------------------------------------------------------------------------------------

VGG16_D = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512, "M", 512, 512, 512, "M")


def _bn_entries(prefix: str, c: int, g: torch.Generator) -> dict:
    return {
        f"{prefix}.weight": torch.rand(c, generator=g) + 0.5,
        f"{prefix}.bias": torch.randn(c, generator=g) * 0.1,
        f"{prefix}.running_mean": torch.randn(c, generator=g) * 0.1,
        f"{prefix}.running_var": torch.rand(c, generator=g) + 0.5,
        f"{prefix}.num_batches_tracked": torch.tensor(1000),
    }


def torchvision_vgg16_bn_state_dict(seed: int = 0, width_div: int = 1) -> dict:
    """A full ``torchvision.models.vgg16_bn()`` state dict: ``features.{i}`` with torchvision's indices
    (conv, BN, ReLU per layer, one index per pool) and the classifier (with small stand-in shapes: the
    loader must drop it whatever its shape, and the real 4096x25088 matrix would cost 400 MB here)."""
    g = torch.Generator().manual_seed(seed)
    sd, i, cin = {}, 0, 3
    for v in VGG16_D:
        if v == "M":
            i += 1
            continue
        v = v // width_div
        sd[f"features.{i}.weight"] = torch.randn(v, cin, 3, 3, generator=g) * (2.0 / (9 * cin)) ** 0.5
        sd[f"features.{i}.bias"] = torch.randn(v, generator=g) * 0.01
        sd.update(_bn_entries(f"features.{i + 1}", v, g))
        i, cin = i + 3, v
    for j, (o, n) in {0: (16, 8), 3: (16, 16), 6: (10, 16)}.items():
        sd[f"classifier.{j}.weight"] = torch.randn(o, n, generator=g)
        sd[f"classifier.{j}.bias"] = torch.randn(o, generator=g)
    return sd


def torchvision_resnet_state_dict(name: str, seed: int = 0, width: int = 64, fc: int = 1000) -> dict:
    block, layers = RESNET_LAYERS[name]
    exp = 1 if block == "basic" else 4
    g = torch.Generator().manual_seed(seed)

    def w(o, i, k):
        return torch.randn(o, i, k, k, generator=g) * (2.0 / (k * k * i)) ** 0.5

    sd = {"conv1.weight": w(width, 3, 7), **_bn_entries("bn1", width, g)}
    cin = width
    for li, nb in enumerate(layers):
        planes = width * 2**li
        for b in range(nb):
            p = f"layer{li + 1}.{b}"
            if block == "basic":
                sd[f"{p}.conv1.weight"] = w(planes, cin, 3)
                sd.update(_bn_entries(f"{p}.bn1", planes, g))
                sd[f"{p}.conv2.weight"] = w(planes, planes, 3)
                sd.update(_bn_entries(f"{p}.bn2", planes, g))
            else:
                sd[f"{p}.conv1.weight"] = w(planes, cin, 1)
                sd.update(_bn_entries(f"{p}.bn1", planes, g))
                sd[f"{p}.conv2.weight"] = w(planes, planes, 3)
                sd.update(_bn_entries(f"{p}.bn2", planes, g))
                sd[f"{p}.conv3.weight"] = w(planes * 4, planes, 1)
                sd.update(_bn_entries(f"{p}.bn3", planes * 4, g))
            if b == 0 and (li > 0 or cin != planes * exp):
                sd[f"{p}.downsample.0.weight"] = w(planes * exp, cin, 1)
                sd.update(_bn_entries(f"{p}.downsample.1", planes * exp, g))
            cin = planes * exp
    sd["fc.weight"] = torch.randn(fc, cin, generator=g) * 0.01
    sd["fc.bias"] = torch.zeros(fc)
    return sd


# Functional reference forwards written from the published architectures (eval-mode BN).
def _bn(x, sd, p):
    return F.batch_norm(
        x, sd[f"{p}.running_mean"], sd[f"{p}.running_var"], sd[f"{p}.weight"], sd[f"{p}.bias"]
    )


def reference_vgg_frontend(x, sd):
    i = 0
    for v in VGG16_FRONTEND_CFG:
        if v == "M":
            x = F.max_pool2d(x, 2, 2)
            i += 1
        else:
            x = F.conv2d(x, sd[f"features.{i}.weight"], sd[f"features.{i}.bias"], padding=1)
            x = F.relu(_bn(x, sd, f"features.{i + 1}"))
            i += 3
    return x


def reference_resnet(x, sd, name):
    block, layers = RESNET_LAYERS[name]
    x = F.relu(_bn(F.conv2d(x, sd["conv1.weight"], stride=2, padding=3), sd, "bn1"))
    x = F.max_pool2d(x, 3, 2, 1)
    for li, nb in enumerate(layers):
        for b in range(nb):
            p = f"layer{li + 1}.{b}"
            s = 2 if (b == 0 and li > 0) else 1
            idt = x
            if f"{p}.downsample.0.weight" in sd:
                idt = _bn(F.conv2d(x, sd[f"{p}.downsample.0.weight"], stride=s), sd, f"{p}.downsample.1")
            if block == "basic":
                y = F.relu(_bn(F.conv2d(x, sd[f"{p}.conv1.weight"], stride=s, padding=1), sd, f"{p}.bn1"))
                y = _bn(F.conv2d(y, sd[f"{p}.conv2.weight"], padding=1), sd, f"{p}.bn2")
            else:  # torchvision v1.5: the stride sits on the 3x3 conv
                y = F.relu(_bn(F.conv2d(x, sd[f"{p}.conv1.weight"]), sd, f"{p}.bn1"))
                y = F.relu(_bn(F.conv2d(y, sd[f"{p}.conv2.weight"], stride=s, padding=1), sd, f"{p}.bn2"))
                y = _bn(F.conv2d(y, sd[f"{p}.conv3.weight"]), sd, f"{p}.bn3")
            x = F.relu(y + idt)
    return x.mean(dim=(2, 3))


class TestTorchvisionWeights:
    def test_vgg16_bn_from_file(self, tmp_path):
        sd = torchvision_vgg16_bn_state_dict()
        path = tmp_path / "vgg16_bn.pth"
        torch.save(sd, path)
        m = VGGFrontEnd()
        dropped = load_torchvision_weights(m, path)
        # Block 5 (features.33-43) and the classifier are not part of the front end.
        assert sorted(dropped) == sorted(
            k for k in sd if k.startswith("classifier.") or int(k.split(".")[1]) >= 33
        )
        assert torch.equal(m.features[30].weight, sd["features.30.weight"])
        assert torch.equal(m.features[31].running_var, sd["features.31.running_var"])
        x = torch.randn(1, 3, 32, 48)
        with torch.no_grad():
            torch.testing.assert_close(m.eval()(x), reference_vgg_frontend(x, sd), rtol=1e-4, atol=1e-4)

    @pytest.mark.parametrize("name", ["resnet18", pytest.param("resnet50", marks=pytest.mark.slow)])
    def test_resnet_from_file(self, tmp_path, name):
        sd = torchvision_resnet_state_dict(name)
        path = tmp_path / f"{name}.pth"
        torch.save(sd, path)
        m = resnet(name)
        assert sorted(load_torchvision_weights(m, path)) == ["fc.bias", "fc.weight"]
        x = torch.randn(1, 3, 64, 64)
        with torch.no_grad():
            torch.testing.assert_close(m.eval()(x), reference_resnet(x, sd, name), rtol=1e-4, atol=1e-4)
        with_fc = resnet(name, num_classes=1000)
        assert load_torchvision_weights(with_fc, path) == []
        assert torch.equal(with_fc.fc.weight, sd["fc.weight"])

    def test_key_mapping(self, tmp_path):
        sd = torchvision_resnet_state_dict("resnet18", width=8, fc=3)
        # DDP prefix, a checkpoint wrapper, and a pre-0.4.1 file without num_batches_tracked.
        wrapped = {"state_dict": {f"module.{k}": v for k, v in sd.items() if "num_batches" not in k}}
        path = tmp_path / "w.pth"
        torch.save(wrapped, path)
        m = resnet("resnet18", width=8)
        load_torchvision_weights(m, path)
        assert torch.equal(m.layer4[1].conv2.weight, sd["layer4.1.conv2.weight"])
        # A state dict can also be passed directly.
        m2 = resnet("resnet18", width=8)
        load_torchvision_weights(m2, sd)
        assert torch.equal(m2.conv1.weight, sd["conv1.weight"])


class TestWeightErrors:
    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="nope.pth"):
            load_torchvision_weights(VGGFrontEnd(), tmp_path / "nope.pth")

    def test_not_a_pytorch_file(self, tmp_path):
        path = tmp_path / "garbage.pth"
        path.write_bytes(b"this is not a checkpoint")
        with pytest.raises(WeightLoadError, match="garbage.pth"):
            load_torchvision_weights(VGGFrontEnd(), path)

    def test_not_a_state_dict(self, tmp_path):
        path = tmp_path / "list.pth"
        torch.save([torch.zeros(3)], path)
        with pytest.raises(WeightLoadError, match="expected a dict"):
            load_torchvision_weights(VGGFrontEnd(), path)

    def test_missing_key(self):
        sd = torchvision_vgg16_bn_state_dict()
        del sd["features.27.weight"]
        with pytest.raises(WeightLoadError, match=r"missing keys \(features\.27\.weight\)"):
            load_torchvision_weights(VGGFrontEnd(), sd)

    def test_unexpected_key(self):
        sd = torchvision_resnet_state_dict("resnet18", width=8, fc=3)
        sd["layer5.0.conv1.weight"] = torch.zeros(1)
        with pytest.raises(WeightLoadError, match="unexpected keys.*layer5"):
            load_torchvision_weights(resnet("resnet18", width=8), sd)

    def test_narrow_model_shape_mismatch(self):
        sd = torchvision_vgg16_bn_state_dict(width_div=1)
        with pytest.raises(
            WeightLoadError, match=r"shape mismatches \(features\.0\.weight: file \(64, 3, 3, 3\)"
        ):
            load_torchvision_weights(VGGFrontEnd(scaled_vgg_cfg(0.5)), sd)

    def test_wrong_architecture(self):
        # A ResNet file offered to the VGG front end: every key is wrong, the message says so.
        sd = torchvision_resnet_state_dict("resnet18", width=8, fc=3)
        with pytest.raises(WeightLoadError, match="does not fit this VGGFrontEnd"):
            load_torchvision_weights(VGGFrontEnd(), sd)

    def test_failed_load_leaves_module_unchanged(self):
        m = VGGFrontEnd(scaled_vgg_cfg(0.5))
        before = {k: v.clone() for k, v in m.state_dict().items()}
        with pytest.raises(WeightLoadError):
            load_torchvision_weights(m, torchvision_vgg16_bn_state_dict())
        assert all(torch.equal(before[k], v) for k, v in m.state_dict().items())
