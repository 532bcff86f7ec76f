"""Backbones of BEV-Net in plain PyTorch: the VGG-16-BN front end and the ResNet family.

* :class:`VGGFrontEnd` — the first four convolutional blocks of VGG-16 with batch norm (10 conv layers,
  3 max-pools: stride 8, 512 channels), the image-view encoder of the head and feet branches (supplement,
  "Network Architecture"; the same cut as CSRNet's front end).
* :class:`ResNet` — ResNet-18/34/50/101/152 (He et al. 2016, torchvision's "v1.5" with the stride on the
  3x3 conv of the bottleneck), with an optional width multiplier; without its ``fc`` it is the pose
  branch's feature extractor.

Both keep torchvision's module names, so a torchvision ImageNet checkpoint (a ``.pth`` state dict saved
by ``torchvision.models.vgg16_bn`` / ``resnet101`` ...) loads from a local file with
:func:`load_torchvision_weights` — key mapping, strict shape check and a clear error; torchvision itself
is never imported and nothing is downloaded.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

__all__ = [
    "RESNET_LAYERS",
    "VGG16_FRONTEND_CFG",
    "BasicBlock",
    "Bottleneck",
    "ResNet",
    "VGGFrontEnd",
    "WeightLoadError",
    "load_torchvision_weights",
    "resnet",
    "scaled_vgg_cfg",
]

#: torchvision's VGG-16 configuration "D" cut after conv4_3 (before the fourth max-pool): integers are
#: 3x3 conv widths, ``"M"`` a 2x2 max-pool of stride 2.
VGG16_FRONTEND_CFG: tuple[int | str, ...] = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M", 512, 512, 512)

#: Blocks per stage and block type of the standard ResNets.
RESNET_LAYERS: dict[str, tuple[str, tuple[int, int, int, int]]] = {
    "resnet18": ("basic", (2, 2, 2, 2)),
    "resnet34": ("basic", (3, 4, 6, 3)),
    "resnet50": ("bottleneck", (3, 4, 6, 3)),
    "resnet101": ("bottleneck", (3, 4, 23, 3)),
    "resnet152": ("bottleneck", (3, 8, 36, 3)),
}


class WeightLoadError(ValueError):
    """A weight file that cannot be loaded into a backbone (unreadable, missing keys, wrong shapes)."""


def scaled_vgg_cfg(width_mult: float = 1.0, cfg: Sequence[int | str] = VGG16_FRONTEND_CFG) -> list[int | str]:
    """``cfg`` with every conv width multiplied by ``width_mult`` (rounded, at least 1)."""
    if not (width_mult > 0):
        raise ValueError(f"width_mult must be positive, got {width_mult!r}")
    return [c if c == "M" else max(1, round(int(c) * width_mult)) for c in cfg]


# --------------------------------------------------------------------------------------------------
# VGG-16-BN front end
# --------------------------------------------------------------------------------------------------


class VGGFrontEnd(nn.Module):
    """Stacked 3x3 conv + BN + ReLU layers and 2x2 max-pools, named as torchvision's ``vgg16_bn.features``.

    With the default ``cfg`` it is conv1_1 … conv4_3 of VGG-16-BN: ``(B, 3, H, W) -> (B, 512, H/8, W/8)``
    (``H, W`` divisible by 8 give exact stride 8; otherwise floor division at each pool). Module indices
    follow torchvision (``features.0`` conv1_1, ``features.1`` its BN, ``features.2`` ReLU, ``features.6``
    the first pool, …, ``features.30`` conv4_3, ``features.31`` its BN, ``features.32`` ReLU), so the
    first 33 modules of a torchvision ``vgg16_bn`` checkpoint load with the same keys.

    Args:
        cfg: conv widths and ``"M"`` pools (see :data:`VGG16_FRONTEND_CFG`, :func:`scaled_vgg_cfg`).
        in_channels: input channels (3 for RGB).
    """

    #: torchvision keys a full ``vgg16_bn`` file holds beyond this module (dropped on load).
    torchvision_ignored_prefixes: tuple[str, ...] = ("classifier.",)

    def __init__(self, cfg: Sequence[int | str] = VGG16_FRONTEND_CFG, in_channels: int = 3) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for v in cfg:
            if v == "M":
                layers.append(nn.MaxPool2d(kernel_size=2, stride=2))
            else:
                layers += [nn.Conv2d(c, int(v), 3, padding=1), nn.BatchNorm2d(int(v)), nn.ReLU(inplace=True)]
                c = int(v)
        self.features = nn.Sequential(*layers)
        self.out_channels = c
        self.stride = 2 ** sum(1 for v in cfg if v == "M")
        self.cfg = tuple(cfg)
        n = len(layers)
        # Deeper torchvision features (the fourth/fifth pool and block 5) are in a full file and ignored.
        self._ignore_feature_index_from = n

    def torchvision_ignored(self, key: str) -> bool:
        """Whether ``key`` of a torchvision ``vgg16_bn`` state dict lies outside this front end."""
        if key.startswith(self.torchvision_ignored_prefixes):
            return True
        parts = key.split(".")
        return (
            parts[0] == "features"
            and len(parts) > 1
            and parts[1].isdigit()
            and (int(parts[1]) >= self._ignore_feature_index_from)
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.features(x)


# --------------------------------------------------------------------------------------------------
# ResNet
# --------------------------------------------------------------------------------------------------


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


def _conv1x1(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 1, stride=stride, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convs with BN and an identity (or 1x1-conv) shortcut; ResNet-18/34."""

    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = _conv3x3(cin, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(planes, planes)
        self.bn2 = nn.BatchNorm2d(planes)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class Bottleneck(nn.Module):
    """1x1 → 3x3 (strided) → 1x1 ×4 convs with BN and a shortcut; ResNet-50/101/152 (torchvision v1.5)."""

    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1, downsample: nn.Module | None = None) -> None:
        super().__init__()
        self.conv1 = _conv1x1(cin, planes)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = _conv1x1(planes, planes * self.expansion)
        self.bn3 = nn.BatchNorm2d(planes * self.expansion)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + identity)


class ResNet(nn.Module):
    """ResNet with torchvision's module names; ``num_classes=None`` gives the pooled feature extractor.

    ``(B, 3, H, W) -> (B, out_channels)`` after global average pooling (and ``(B, num_classes)`` with the
    ``fc`` layer). ``out_channels = 8 · width · expansion`` (2048 for ResNet-50/101/152 at ``width=64``).

    Args:
        block: ``"basic"`` or ``"bottleneck"``.
        layers: blocks in each of the four stages.
        width: channels of the stem and the first stage (64 in the standard nets); stage ``i`` has
            ``width · 2^i`` planes. Pretrained torchvision weights fit only ``width=64``.
        num_classes: size of the final ``fc`` layer, or ``None`` for no classifier.
        in_channels: input channels.
    """

    torchvision_ignored_prefixes: tuple[str, ...] = ()

    def __init__(
        self,
        block: str,
        layers: Sequence[int],
        width: int = 64,
        num_classes: int | None = None,
        in_channels: int = 3,
    ) -> None:
        super().__init__()
        blocks = {"basic": BasicBlock, "bottleneck": Bottleneck}
        if block not in blocks:
            raise ValueError(f"block must be 'basic' or 'bottleneck', got {block!r}")
        if len(layers) != 4 or any(int(n) < 1 for n in layers):
            raise ValueError(f"layers must be four positive block counts, got {tuple(layers)!r}")
        if width < 1:
            raise ValueError(f"width must be a positive integer, got {width!r}")
        cls = blocks[block]
        self.block = block
        self.layers = tuple(int(n) for n in layers)
        self.width = int(width)
        self.conv1 = nn.Conv2d(in_channels, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self._cin = width
        self.layer1 = self._make_layer(cls, width, layers[0], 1)
        self.layer2 = self._make_layer(cls, width * 2, layers[1], 2)
        self.layer3 = self._make_layer(cls, width * 4, layers[2], 2)
        self.layer4 = self._make_layer(cls, width * 8, layers[3], 2)
        self.avgpool = nn.AdaptiveAvgPool2d((1, 1))
        self.out_channels = width * 8 * cls.expansion
        self.fc = nn.Linear(self.out_channels, num_classes) if num_classes is not None else None
        if num_classes is None:
            # A full torchvision file carries the ImageNet classifier; the feature extractor drops it.
            self.torchvision_ignored_prefixes = ("fc.",)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _make_layer(self, cls: type, planes: int, n: int, stride: int) -> nn.Sequential:
        downsample = None
        if stride != 1 or self._cin != planes * cls.expansion:
            downsample = nn.Sequential(
                _conv1x1(self._cin, planes * cls.expansion, stride), nn.BatchNorm2d(planes * cls.expansion)
            )
        blocks = [cls(self._cin, planes, stride, downsample)]
        self._cin = planes * cls.expansion
        blocks += [cls(self._cin, planes) for _ in range(1, n)]
        return nn.Sequential(*blocks)

    def torchvision_ignored(self, key: str) -> bool:
        return (
            key.startswith(self.torchvision_ignored_prefixes) if self.torchvision_ignored_prefixes else False
        )

    def feature_map(self, x: Tensor) -> Tensor:
        """The stage-4 map ``(B, out_channels, H/32, W/32)`` before pooling."""
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    def forward(self, x: Tensor) -> Tensor:
        x = torch.flatten(self.avgpool(self.feature_map(x)), 1)
        return x if self.fc is None else self.fc(x)


def resnet(name: str, width: int = 64, num_classes: int | None = None) -> ResNet:
    """A standard ResNet by name (``"resnet18"`` … ``"resnet152"``), optionally narrowed by ``width``."""
    if name not in RESNET_LAYERS:
        raise ValueError(f"unknown ResNet {name!r}; expected one of {sorted(RESNET_LAYERS)}")
    block, layers = RESNET_LAYERS[name]
    return ResNet(block, layers, width=width, num_classes=num_classes)


# --------------------------------------------------------------------------------------------------
# torchvision-format weights from a local file
# --------------------------------------------------------------------------------------------------


def _read_state_dict(path: str | os.PathLike) -> dict[str, Tensor]:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"weight file {path!r} does not exist")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle, zip and weights_only errors all mean "not a state dict file"
        raise WeightLoadError(
            f"cannot read {path!r} as a PyTorch state dict (torch.load weights_only=True failed: "
            f"{type(err).__name__}: {err})"
        ) from err
    # Checkpoints sometimes wrap the state dict; torchvision's own files are the bare dict.
    for wrapper in ("state_dict", "model"):
        if isinstance(obj, Mapping) and wrapper in obj and isinstance(obj[wrapper], Mapping):
            obj = obj[wrapper]
    if not isinstance(obj, Mapping) or not all(isinstance(k, str) for k in obj):
        raise WeightLoadError(f"{path!r} holds a {type(obj).__name__}, expected a dict of str -> Tensor")
    bad = [k for k, v in obj.items() if not isinstance(v, Tensor)]
    if bad:
        raise WeightLoadError(f"{path!r}: entries {bad[:5]} are not tensors; expected a state dict")
    return dict(obj)


def _strip_prefix(sd: dict[str, Tensor], prefix: str) -> dict[str, Tensor]:
    if sd and all(k.startswith(prefix) for k in sd):
        return {k[len(prefix) :]: v for k, v in sd.items()}
    return sd


def _list(keys: Sequence[str], limit: int = 8) -> str:
    keys = sorted(keys)
    more = f" … (+{len(keys) - limit} more)" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def load_torchvision_weights(
    module: VGGFrontEnd | ResNet, source: str | os.PathLike | Mapping[str, Tensor]
) -> list[str]:
    """Load a torchvision-format ImageNet state dict into ``module`` (strict; nothing is downloaded).

    Key mapping: a ``module.`` prefix (DataParallel/DDP) is stripped; wrappers ``{"state_dict": …}`` and
    ``{"model": …}`` are unwrapped; keys that belong to parts of the torchvision network this module does
    not have (``classifier.*`` and ``features.33+`` of ``vgg16_bn``, ``fc.*`` of a ResNet feature
    extractor) are dropped; a missing BN ``num_batches_tracked`` (files saved before PyTorch 0.4.1) is
    set to 0. Everything else must match exactly: every parameter and buffer of ``module`` present with
    its shape, no other keys. A narrowed backbone (``width_mult``/``width`` ≠ the standard) therefore
    raises a shape error rather than loading a slice.

    Args:
        module: a :class:`VGGFrontEnd` or :class:`ResNet`.
        source: path of a ``.pth`` file (read with ``torch.load(weights_only=True)``) or a state dict.

    Returns:
        The keys of the file that were dropped as belonging to the unused part of the network.

    Raises:
        FileNotFoundError: ``source`` is a path that does not exist.
        WeightLoadError: unreadable file, not a state dict, missing or unexpected keys, or shape mismatch.
    """
    where = repr(os.fspath(source)) if isinstance(source, str | os.PathLike) else "the state dict"
    sd = _read_state_dict(source) if isinstance(source, str | os.PathLike) else dict(source)
    sd = _strip_prefix(sd, "module.")
    own = module.state_dict()
    dropped = [k for k in sd if k not in own and module.torchvision_ignored(k)]
    sd = {k: v for k, v in sd.items() if k not in dropped}
    for k in own:
        if k.endswith("num_batches_tracked") and k not in sd:
            sd[k] = torch.zeros((), dtype=torch.long)
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    shapes = [
        f"{k}: file {tuple(sd[k].shape)} vs model {tuple(own[k].shape)}"
        for k in own
        if k in sd and sd[k].shape != own[k].shape
    ]
    problems = []
    if missing:
        problems.append(f"{len(missing)} missing keys ({_list(missing)})")
    if unexpected:
        problems.append(f"{len(unexpected)} unexpected keys ({_list(unexpected)})")
    if shapes:
        problems.append(f"{len(shapes)} shape mismatches ({'; '.join(shapes[:4])})")
    if problems:
        kind = type(module).__name__
        raise WeightLoadError(
            f"{where} does not fit this {kind}: "
            + "; ".join(problems)
            + ". Expected a torchvision vgg16_bn / resnet state dict of the standard width."
        )
    floats = {k: v.to(own[k].dtype) if v.is_floating_point() else v for k, v in sd.items()}
    module.load_state_dict(floats, strict=True)
    return dropped
