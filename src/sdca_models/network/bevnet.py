r"""BEV-Net (paper §4 and supplement C, "Network Architecture") in plain PyTorch.

Branches (``docs/model.md`` has the figure-free description and every design decision):

* **head** and **feet** image-view (IV) branches — :class:`IVBranch`: the VGG-16-BN front end (stride 8,
  512 channels) and a fully convolutional decoder (stride-1 convs, three stride-2 deconvs) to a
  full-resolution IV heatmap.
* **pose** — :class:`PoseBranch`: a ResNet-101 feature extractor and fully connected layers regressing
  the camera height ``h = h_min + softplus(z_h)`` (metres, > ``h_min``) and pitch
  ``θ = θ_min + (π/2 − θ_min)·sigmoid(z_θ)`` (radians, in ``[θ_min, π/2]``, ``θ_min = sdca_geom.PITCH_MIN``).
* **bev** — the BEV-Transform (eqs. 9-10) of the feet features at plane 0
  (:class:`sdca_geom.BEVTransform`) and the group BEV-Transform of the head features at planes 1.1,
  1.2, …, 1.8 m (:class:`sdca_geom.GroupBEVTransform`, :data:`sdca_geom.HEAD_PLANE_HEIGHTS`), both with
  the camera of :class:`sdca_geom.GroundCamera` scaled to the stride-8 feature map (§4.2); the spatial
  self-attention fusion of the head planes (:class:`PlaneAttention`, softmax across planes, §4.3); and
  the BEV decoder on the concatenated head + feet BEV features.

The ablations of Table 1, and "no attention" (the mean over the head planes), are :class:`BEVNetConfig`
fields, named in :data:`ABLATIONS`.

All heatmaps the network outputs are *magnified*: ``M̂ ≈ m·M`` with ``m =``
:data:`~sdca_models.network.losses.MAGNIFICATION` as in the loss (11); divide by ``m`` (:func:`density`)
to get people per pixel.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields, replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

import sdca_geom
from sdca_models.network.backbones import (
    ResNet,
    VGGFrontEnd,
    load_torchvision_weights,
    resnet,
    scaled_vgg_cfg,
)
from sdca_models.network.losses import MAGNIFICATION

__all__ = [
    "ABLATIONS",
    "BRANCHES",
    "DEFAULT_HEAD_PLANES",
    "PLANE_FUSIONS",
    "PRESETS",
    "BEVNet",
    "BEVNetConfig",
    "ConvDecoder",
    "IVBranch",
    "PlaneAttention",
    "PoseBranch",
    "attention_fuse",
    "bevnet_config",
    "build_bevnet",
    "density",
    "mean_fuse",
]

#: Head plane heights of the group BEV-Transform (paper §4.3), metres: sdca_geom's, defined there once.
DEFAULT_HEAD_PLANES: tuple[float, ...] = sdca_geom.HEAD_PLANE_HEIGHTS
#: The branches (parameter groups) of the staged training recipe, in this order everywhere: the keys
#: of :meth:`BEVNet.branches` and the names a training stage may list.
BRANCHES: tuple[str, ...] = ("head", "feet", "pose", "bev")
#: Fusions of the head planes: ``attention`` (§4.3) or ``mean`` (the "no attention" ablation).
PLANE_FUSIONS: tuple[str, ...] = ("attention", "mean")
#: Stride of the IV encoder; the BEV feature map has the same stride relative to the BEV heatmap.
STRIDE = 8


@dataclass(frozen=True)
class BEVNetConfig:
    """Every architectural choice of BEV-Net; presets in :data:`PRESETS`.

    Attributes:
        vgg_width: multiplier on the VGG-16 front-end widths (1.0 = the paper's 64 … 512).
        iv_decoder: ``(stem, up)`` widths of the IV decoder: 3x3 convs at stride 8, then one
            (4x4 deconv stride 2 + 3x3 conv) per ``up`` width — two of them (stride 8 → 2) — and a final
            4x4 deconv of stride 2 to the one-channel full-resolution map.
        bev_decoder: the same for the BEV decoder (its input: head + feet BEV features).
        pose_backbone: ``"resnet18"`` … ``"resnet152"`` (paper: ResNet-101).
        pose_width: ResNet base width (64 standard; smaller for CPU presets, no pretrained weights then).
        pose_hidden: hidden widths of the fully connected layers after global average pooling.
        pose_dropout: dropout before each hidden FC layer's successor.
        pose_input_scale: the pose branch sees the image resized by this factor (1.0 = the paper).
        attention: hidden widths of the three-conv attention net (3x3 convs, last → 1 logit map).
        attention_shared: one attention net for every plane (True) or one per plane (False).
        use_head, use_feet: keep the head / feet branch (Table 1 "Feet only" / "Head only" ablations).
        group_transform: head features at ``head_planes`` (True) or at the single
            ``single_head_plane`` (Table 1 "No group transf."; no fusion then).
        head_planes: plane heights (m) of the group BEV-Transform.
        single_head_plane: the head plane height (m) without the group transform.
        plane_fusion: how the head planes are fused: ``"attention"`` (§4.3, learned per-pixel softmax
            weights) or ``"mean"`` (the "no attention" ablation: uniform weights ``1/M``, no parameters).
        teacher_forcing: warp with the ground-truth pose of the camera passed to ``forward`` instead
            of the predicted one (can be overridden per call).
        min_height: lower bound (m) of the predicted camera height (above the highest head plane).
        init_height, init_pitch: the pose the untrained pose branch predicts (m, rad).
        output_activation: ``"none"`` (linear heatmaps) or ``"relu"`` on the three heatmaps.
        in_channels: image channels.
    """

    vgg_width: float = 1.0
    iv_decoder: tuple[tuple[int, ...], tuple[int, ...]] = ((512, 256), (128, 64))
    bev_decoder: tuple[tuple[int, ...], tuple[int, ...]] = ((512, 256), (128, 64))
    pose_backbone: str = "resnet101"
    pose_width: int = 64
    pose_hidden: tuple[int, ...] = (512,)
    pose_dropout: float = 0.2
    pose_input_scale: float = 1.0
    attention: tuple[int, int] = (128, 64)
    attention_shared: bool = True
    use_head: bool = True
    use_feet: bool = True
    group_transform: bool = True
    head_planes: tuple[float, ...] = DEFAULT_HEAD_PLANES
    single_head_plane: float = 1.75
    plane_fusion: str = "attention"
    teacher_forcing: bool = False
    min_height: float = 2.0
    init_height: float = 8.0
    init_pitch: float = 0.6
    output_activation: str = "none"
    in_channels: int = 3

    def __post_init__(self) -> None:
        if not (self.use_head or self.use_feet):
            raise ValueError("BEVNetConfig: use_head and use_feet cannot both be False")
        for name in ("iv_decoder", "bev_decoder"):
            stem, up = getattr(self, name)
            if len(up) != 2 or any(int(w) < 1 for w in (*stem, *up)):
                raise ValueError(
                    f"BEVNetConfig.{name} must be (stem widths, two up widths) of positive integers, "
                    f"got {getattr(self, name)!r}"
                )
        if len(self.attention) != 2 or min(self.attention) < 1:
            raise ValueError(f"BEVNetConfig.attention must be two positive widths, got {self.attention!r}")
        if not self.head_planes:
            raise ValueError("BEVNetConfig.head_planes must hold at least one plane height")
        if not (0.0 < self.pose_input_scale <= 1.0):
            raise ValueError(f"BEVNetConfig.pose_input_scale must lie in (0, 1], got {self.pose_input_scale}")
        if not (0.0 <= self.pose_dropout < 1.0):
            raise ValueError(f"BEVNetConfig.pose_dropout must lie in [0, 1), got {self.pose_dropout}")
        if not (self.min_height >= 0.0 and self.init_height > self.min_height):
            raise ValueError(
                f"BEVNetConfig: need 0 <= min_height < init_height, got {self.min_height}, {self.init_height}"
            )
        if not (sdca_geom.PITCH_MIN < self.init_pitch < sdca_geom.PITCH_MAX):
            raise ValueError(f"BEVNetConfig.init_pitch must lie in (PITCH_MIN, pi/2), got {self.init_pitch}")
        if self.plane_fusion not in PLANE_FUSIONS:
            raise ValueError(
                f"BEVNetConfig.plane_fusion must be one of {PLANE_FUSIONS}, got {self.plane_fusion!r}"
            )
        if self.output_activation not in ("none", "relu"):
            raise ValueError(
                f"BEVNetConfig.output_activation must be 'none' or 'relu', got {self.output_activation!r}"
            )

    @property
    def planes(self) -> tuple[float, ...]:
        """The head plane heights actually used."""
        return tuple(self.head_planes) if self.group_transform else (float(self.single_head_plane),)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> BEVNetConfig:
        """Inverse of :meth:`to_dict` (lists from JSON/YAML become tuples)."""
        names = {f.name for f in fields(BEVNetConfig)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown BEVNetConfig fields {unknown}; known: {sorted(names)}")

        def tup(v):
            return tuple(tup(x) for x in v) if isinstance(v, list | tuple) else v

        return BEVNetConfig(**{k: tup(v) for k, v in d.items()})


#: ``bevnet`` = the paper's configuration; ``bevnet-small`` is practical on a 2-core CPU (384×512 input);
#: ``bevnet-tiny`` is for unit tests.
PRESETS: dict[str, BEVNetConfig] = {
    "bevnet": BEVNetConfig(),
    "bevnet-small": BEVNetConfig(
        vgg_width=0.125,
        iv_decoder=((32,), (16, 8)),
        bev_decoder=((64, 32), (32, 16)),
        pose_backbone="resnet18",
        pose_width=16,
        pose_hidden=(64,),
        pose_input_scale=0.5,
        attention=(16, 16),
    ),
    "bevnet-tiny": BEVNetConfig(
        vgg_width=1 / 16,
        iv_decoder=((8,), (8, 4)),
        bev_decoder=((8,), (8, 4)),
        pose_backbone="resnet18",
        pose_width=4,
        pose_hidden=(8,),
        pose_input_scale=0.5,
        attention=(4, 4),
    ),
}


#: The ablations as :class:`BEVNetConfig` overrides on any preset: Table 1's "Feet only", "Head only"
#: and "No group transf." (one head plane; at 1.5675 m as in the authors' code, and at 1.75 m), and
#: "no attention" (the head planes' mean). ``configs/ablations/NAME.toml`` is
#: ``configs/bevnet-small.toml`` with ``ABLATIONS[NAME]`` as its ``[model.arch]``.
ABLATIONS: dict[str, dict[str, object]] = {
    "feet-only": {"use_head": False},
    "head-only": {"use_feet": False},
    "no-group-1.5675m": {"group_transform": False, "single_head_plane": 1.5675},
    "no-group-1.75m": {"group_transform": False, "single_head_plane": 1.75},
    "no-attention": {"plane_fusion": "mean"},
}


def bevnet_config(preset: str = "bevnet", **overrides) -> BEVNetConfig:
    """The configuration of ``preset`` with fields replaced by ``overrides``.

    Example:
        >>> bevnet_config("bevnet", use_head=False).use_head  # Table 1 "Feet only"
        False
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown BEV-Net preset {preset!r}; expected one of {sorted(PRESETS)}")
    names = {f.name for f in fields(BEVNetConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown BEVNetConfig fields {unknown}; known: {sorted(names)}")
    return replace(PRESETS[preset], **overrides)


# --------------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------------


def _conv_bn_relu(cin: int, cout: int, k: int = 3) -> list[nn.Module]:
    return [nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class ConvDecoder(nn.Module):
    """Fully convolutional decoder: stride-8 features ``(B, C, h, w)`` → heatmap ``(B, 1, 8h, 8w)``.

    3x3 conv + BN + ReLU layers (stride 1) at the input resolution, then per up width a 4x4 transposed
    conv of stride 2 (exactly doubles the size) + BN + ReLU and a 3x3 conv + BN + ReLU, and a last 4x4
    transposed conv of stride 2 straight to one channel (supplement: conv stride 1, deconv stride 2;
    three deconvs undo the encoder's stride 8). No conv runs at full resolution, where a conv + BN stage
    would cost the most (``docs/model.md``, decision 3).
    """

    def __init__(self, in_channels: int, stem: Sequence[int], up: Sequence[int], activation: str = "none"):
        super().__init__()
        layers: list[nn.Module] = []
        c = in_channels
        for w in stem:
            layers += _conv_bn_relu(c, int(w))
            c = int(w)
        for w in up:
            layers += [
                nn.ConvTranspose2d(c, int(w), 4, stride=2, padding=1, bias=False),
                nn.BatchNorm2d(int(w)),
                nn.ReLU(inplace=True),
            ]
            layers += _conv_bn_relu(int(w), int(w))
            c = int(w)
        self.body = nn.Sequential(*layers)
        self.out = nn.ConvTranspose2d(c, 1, 4, stride=2, padding=1)
        nn.init.zeros_(self.out.bias)
        self.activation = activation
        self.upscale = 2 ** (len(up) + 1)

    def forward(self, x: Tensor) -> Tensor:
        y = self.out(self.body(x))
        return F.relu(y) if self.activation == "relu" else y


class IVBranch(nn.Module):
    """Head or feet image-view branch: VGG front end → features ``(B, C, H/8, W/8)`` → IV heatmap."""

    def __init__(self, cfg: BEVNetConfig) -> None:
        super().__init__()
        self.encoder = VGGFrontEnd(scaled_vgg_cfg(cfg.vgg_width), in_channels=cfg.in_channels)
        self.decoder = ConvDecoder(
            self.encoder.out_channels, *cfg.iv_decoder, activation=cfg.output_activation
        )
        self.out_channels = self.encoder.out_channels

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """Returns ``(features (B, C, H/8, W/8), magnified heatmap (B, 1, H, W))``."""
        feats = self.encoder(image)
        return feats, self.decoder(feats)


class PoseBranch(nn.Module):
    """ResNet feature extractor + fully connected layers → camera height (m) and pitch (rad), each ``(B,)``.

    ``height = min_height + softplus(z_h)`` is > ``min_height``; ``pitch = PITCH_MIN + (π/2 − PITCH_MIN) ·
    sigmoid(z_θ)`` lies in the geometry's domain ``[PITCH_MIN, π/2]``. The last FC layer starts with
    small weights (std 1e-3) and a bias that makes the untrained branch predict ``(init_height,
    init_pitch)`` for any image, so the first BEV-Transforms see a plausible camera.
    """

    def __init__(self, cfg: BEVNetConfig) -> None:
        super().__init__()
        self.backbone: ResNet = resnet(cfg.pose_backbone, width=cfg.pose_width)
        layers: list[nn.Module] = []
        c = self.backbone.out_channels
        for w in cfg.pose_hidden:
            layers += [nn.Linear(c, int(w)), nn.ReLU(inplace=True)]
            if cfg.pose_dropout > 0:
                layers.append(nn.Dropout(cfg.pose_dropout))
            c = int(w)
        last = nn.Linear(c, 2)
        nn.init.normal_(last.weight, std=1e-3)
        span = sdca_geom.PITCH_MAX - sdca_geom.PITCH_MIN
        p = (cfg.init_pitch - sdca_geom.PITCH_MIN) / span
        with torch.no_grad():
            last.bias[0] = math.log(math.expm1(cfg.init_height - cfg.min_height))  # softplus^-1
            last.bias[1] = math.log(p / (1.0 - p))  # logit
        self.head = nn.Sequential(*layers, last)
        self.min_height = float(cfg.min_height)
        self.input_scale = float(cfg.pose_input_scale)

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        x = image
        if self.input_scale != 1.0:
            x = F.interpolate(
                x, scale_factor=self.input_scale, mode="bilinear", align_corners=False, antialias=True
            )
        z = self.head(self.backbone(x))
        height = self.min_height + F.softplus(z[:, 0])
        span = sdca_geom.PITCH_MAX - sdca_geom.PITCH_MIN
        pitch = sdca_geom.PITCH_MIN + span * torch.sigmoid(z[:, 1])
        return height, pitch


def attention_fuse(planes: Tensor, logits: Tensor) -> tuple[Tensor, Tensor]:
    r"""Spatial attention across planes (paper §4.3): :math:`F = \sum_i F_i \tilde W_i`, softmax over ``i``.

    Args:
        planes: BEV features per plane ``(B, M, C, H, W)``.
        logits: one weight map per plane ``(B, M, H, W)`` (or ``(B, M, 1, H, W)``).

    Returns:
        ``(fused (B, C, H, W), weights (B, M, H, W))`` with the weights summing to 1 over ``M`` per pixel.
    """
    if logits.dim() == 4:
        logits = logits.unsqueeze(2)
    w = torch.softmax(logits, dim=1)
    return (planes * w).sum(dim=1), w.squeeze(2)


def mean_fuse(planes: Tensor) -> tuple[Tensor, Tensor]:
    """The planes' mean, the "no attention" ablation: :func:`attention_fuse` with uniform weights.

    Args:
        planes: BEV features per plane ``(B, M, C, H, W)``.

    Returns:
        ``(fused (B, C, H, W), weights (B, M, H, W))``, every weight ``1 / M``.
    """
    B, M, _, H, W = planes.shape
    return planes.mean(dim=1), planes.new_full((B, M, H, W), 1.0 / M)


class PlaneAttention(nn.Module):
    """Three 3x3 conv layers per plane → one logit map per plane → :func:`attention_fuse`.

    With ``shared=True`` (default) the same three layers score every plane (a plane-equivariant
    scorer: the planes differ only by the geometry that produced their features); with ``shared=False``
    each plane has its own layers (can learn a per-plane prior).
    """

    def __init__(self, in_channels: int, widths: Sequence[int], num_planes: int, shared: bool = True):
        super().__init__()
        self.shared = shared
        self.num_planes = num_planes

        def net() -> nn.Sequential:
            c1, c2 = (int(w) for w in widths)
            return nn.Sequential(
                *_conv_bn_relu(in_channels, c1), *_conv_bn_relu(c1, c2), nn.Conv2d(c2, 1, 3, padding=1)
            )

        self.nets = nn.ModuleList([net()] if shared else [net() for _ in range(num_planes)])

    def forward(self, planes: Tensor) -> tuple[Tensor, Tensor]:
        """``(B, M, C, H, W)`` → ``(fused (B, C, H, W), weights (B, M, H, W))``."""
        B, M, C, H, W = planes.shape
        if M != self.num_planes:
            raise ValueError(
                f"planes must have {self.num_planes} planes on dim 1, got shape {tuple(planes.shape)}"
            )
        if self.shared:
            logits = self.nets[0](planes.reshape(B * M, C, H, W)).reshape(B, M, H, W)
        else:
            logits = torch.cat([net(planes[:, i]) for i, net in enumerate(self.nets)], dim=1)
        return attention_fuse(planes, logits)


def density(heatmap: Tensor, magnification: float = MAGNIFICATION) -> Tensor:
    """People per pixel from a magnified network heatmap: ``clamp(M̂ / m, min=0)``."""
    return (heatmap / magnification).clamp(min=0.0)


# --------------------------------------------------------------------------------------------------
# BEV-Net
# --------------------------------------------------------------------------------------------------


class BEVNet(nn.Module):
    """The multi-branch BEV-Net (paper Fig. 2, §4).

    Submodules: ``head``, ``feet`` (:class:`IVBranch`, absent in the "Feet only" / "Head only"
    ablations), ``pose`` (:class:`PoseBranch`), ``head_transform``
    (:class:`sdca_geom.GroupBEVTransform` onto the head planes) and ``feet_transform``
    (:class:`sdca_geom.BEVTransform` onto the ground), each with its IV branch; ``attention``
    (:class:`PlaneAttention`, only with the head branch, more than one head plane and
    ``plane_fusion="attention"``) and ``bev_decoder`` (:class:`ConvDecoder`). The transforms hold no
    parameters or buffers: the state dict is that of the branches.

    Example:
        >>> net = build_bevnet("bevnet-tiny")
        >>> out = net(torch.randn(2, 3, 64, 96))
        >>> out["bev_map"].shape, out["height"].shape
        (torch.Size([2, 1, 64, 96]), torch.Size([2]))
    """

    def __init__(self, config: BEVNetConfig | None = None) -> None:
        super().__init__()
        cfg = config or BEVNetConfig()
        self.config = cfg
        self.head = IVBranch(cfg) if cfg.use_head else None
        self.feet = IVBranch(cfg) if cfg.use_feet else None
        self.pose = PoseBranch(cfg)
        c = (self.head or self.feet).out_channels
        self.head_planes = cfg.planes
        # BEV size None: the transforms' BEV feature map has the feature map's size (forward's default).
        self.head_transform = sdca_geom.GroupBEVTransform(self.head_planes) if cfg.use_head else None
        self.feet_transform = sdca_geom.BEVTransform(0.0) if cfg.use_feet else None
        self.attention = (
            PlaneAttention(c, cfg.attention, len(self.head_planes), cfg.attention_shared)
            if cfg.use_head and len(self.head_planes) > 1 and cfg.plane_fusion == "attention"
            else None
        )
        bev_in = c * (int(cfg.use_head) + int(cfg.use_feet))
        self.bev_decoder = ConvDecoder(bev_in, *cfg.bev_decoder, activation=cfg.output_activation)

    # -- staged training support ---------------------------------------------------------------
    def branches(self) -> dict[str, nn.Module]:
        """The modules of each present branch: ``head``, ``feet``, ``pose``, ``bev`` (attention + decoder).

        Use them to put frozen branches in ``eval()`` mode (their BatchNorm statistics then stay fixed).
        """
        out: dict[str, nn.Module] = {}
        if self.head is not None:
            out["head"] = self.head
        if self.feet is not None:
            out["feet"] = self.feet
        out["pose"] = self.pose
        bev = nn.ModuleList([m for m in (self.attention, self.bev_decoder) if m is not None])
        out["bev"] = bev
        return out

    def parameter_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters per branch (see :meth:`branches`); together they are every parameter exactly once."""
        return {k: list(m.parameters()) for k, m in self.branches().items()}

    def set_trainable(self, names: str | Iterable[str], trainable: bool = True) -> None:
        """Set ``requires_grad`` of the named branches (``"head"``, ``"feet"``, ``"pose"``, ``"bev"``).

        Names of branches removed by an ablation are accepted and ignored; unknown names raise.
        """
        names = [names] if isinstance(names, str) else list(names)
        bad = [n for n in names if n not in BRANCHES]
        if bad:
            raise ValueError(f"unknown branch names {bad}; expected a subset of {BRANCHES}")
        groups = self.parameter_groups()
        for n in names:
            for p in groups.get(n, []):
                p.requires_grad_(trainable)

    def load_imagenet_weights(self, vgg: object = None, resnet: object = None) -> None:
        """Load torchvision ImageNet weights from local files: ``vgg16_bn`` into both IV encoders,
        a ResNet of the pose backbone's depth into the pose branch (see
        :func:`sdca_models.network.backbones.load_torchvision_weights`)."""
        if vgg is not None:
            for branch in (self.head, self.feet):
                if branch is not None:
                    load_torchvision_weights(branch.encoder, vgg)
        if resnet is not None:
            load_torchvision_weights(self.pose.backbone, resnet)

    # -- forward -------------------------------------------------------------------------------
    def _check(self, image: Tensor, camera, teacher: bool, bev_size) -> tuple[int, int]:
        if not isinstance(image, Tensor) or image.dim() != 4 or image.shape[1] != self.config.in_channels:
            shape = tuple(image.shape) if isinstance(image, Tensor) else type(image).__name__
            raise ValueError(f"image must be (B, {self.config.in_channels}, H, W), got {shape}")
        if not image.is_floating_point():
            raise TypeError(f"image must be a floating-point tensor, got dtype {image.dtype}")
        H, W = image.shape[-2:]
        if H % STRIDE or W % STRIDE or H < 4 * STRIDE or W < 4 * STRIDE:
            raise ValueError(f"image H and W must be multiples of {STRIDE} and >= {4 * STRIDE}, got {(H, W)}")
        if camera is not None:
            if not isinstance(camera, sdca_geom.GroundCamera):
                raise TypeError(f"camera must be a sdca_geom.GroundCamera, got {type(camera).__name__}")
            if camera.batch_size != image.shape[0]:
                raise ValueError(f"camera has batch size {camera.batch_size} but image has {image.shape[0]}")
        elif teacher:
            raise ValueError("teacher forcing needs the ground-truth camera: pass camera=GroundCamera(...)")
        if bev_size is None:
            return int(H), int(W)
        bev_size = tuple(int(v) for v in bev_size)
        if len(bev_size) != 2 or any(v % STRIDE or v < STRIDE for v in bev_size):
            raise ValueError(f"bev_size must be two positive multiples of {STRIDE}, got {bev_size!r}")
        return bev_size  # type: ignore[return-value]

    def forward(
        self,
        image: Tensor,
        camera: sdca_geom.GroundCamera | None = None,
        *,
        teacher_forcing: bool | None = None,
        bev_size: tuple[int, int] | None = None,
        return_attention: bool = False,
    ) -> dict[str, Tensor]:
        """Run every branch.

        Args:
            image: ``(B, 3, H, W)`` normalised RGB, ``H, W`` multiples of 8.
            camera: the cameras of the batch, intrinsics in pixels of ``image``; its height and pitch
                are the ground truth used with teacher forcing. ``None``: intrinsics from the CityUHK-X
                field of view (57.7° × 44.6°) at ``(H, W)``, principal point at the centre.
            teacher_forcing: warp with ``camera``'s pose instead of the predicted one; ``None`` takes
                ``config.teacher_forcing``.
            bev_size: ``(H_B, W_B)`` of the output BEV map, multiples of 8; default ``(H, W)``. The BEV
                feature map is ``(H_B/8, W_B/8)``.
            return_attention: add the attention weights to the output.

        Returns:
            dict with ``head_map``, ``feet_map`` ``(B, 1, H, W)`` (only the present branches), ``bev_map``
            ``(B, 1, H_B, W_B)`` — all magnified (≈ m × people per pixel) — the predicted ``height``
            (m) and ``pitch`` (rad) ``(B,)``, and with ``return_attention`` ``attention`` ``(B, M, H_B/8,
            W_B/8)`` (the weights over the ``M`` head planes, summing to 1 at each pixel: the attention's
            softmax, or ``1/M`` with ``plane_fusion="mean"``; absent with a single plane).
        """
        teacher = self.config.teacher_forcing if teacher_forcing is None else bool(teacher_forcing)
        H_B, W_B = self._check(image, camera, teacher, bev_size)
        H, W = image.shape[-2:]
        out: dict[str, Tensor] = {}
        height, pitch = self.pose(image)
        out["height"], out["pitch"] = height, pitch

        feats: dict[str, Tensor] = {}
        for name in ("head", "feet"):
            branch = getattr(self, name)
            if branch is not None:
                feats[name], out[f"{name}_map"] = branch(image)

        cam = self._warp_camera(image, camera, height, pitch, teacher)
        head_transform, feet_transform = self._transforms((H_B // STRIDE, W_B // STRIDE), (H, W))
        bev_parts = []
        if head_transform is not None:
            planes = head_transform(feats["head"], cam)  # (B, M, C, H_B/8, W_B/8)
            if len(self.head_planes) == 1:
                head_bev = planes[:, 0]
            else:
                fuse = self.attention if self.attention is not None else mean_fuse
                head_bev, weights = fuse(planes)
                if return_attention:
                    out["attention"] = weights
            bev_parts.append(head_bev)
        if feet_transform is not None:
            bev_parts.append(feet_transform(feats["feet"], cam))
        out["bev_map"] = self.bev_decoder(torch.cat(bev_parts, dim=1))
        return out

    def _warp_camera(
        self,
        image: Tensor,
        camera: sdca_geom.GroundCamera | None,
        height: Tensor,
        pitch: Tensor,
        teacher: bool,
    ) -> sdca_geom.GroundCamera:
        """The cameras of the BEV-Transform: intrinsics of the stride-8 feature map (§4.2), the
        ground-truth pose with teacher forcing, else the predicted one."""
        if camera is None:  # CityUHK-X's field of view at the image size
            cam = sdca_geom.GroundCamera.from_fov(height, pitch, tuple(image.shape[-2:]))
        else:
            cam = camera.to(device=image.device, dtype=image.dtype)
            if not teacher:
                cam = cam.with_pose(height, pitch)
        return cam.scaled(1.0 / STRIDE)

    def _transforms(
        self, bev_feat_size: tuple[int, int], image_size: tuple[int, int]
    ) -> tuple[nn.Module | None, nn.Module | None]:
        """The head and feet transforms for a BEV feature map of ``bev_feat_size``: the model's own
        when it is the feature map's size, else transforms of the same planes at that size."""
        if bev_feat_size == (image_size[0] // STRIDE, image_size[1] // STRIDE):
            return self.head_transform, self.feet_transform
        head = (
            None
            if self.head_transform is None
            else sdca_geom.GroupBEVTransform(self.head_planes, bev_feat_size)
        )
        feet = None if self.feet_transform is None else sdca_geom.BEVTransform(0.0, bev_feat_size)
        return head, feet


def build_bevnet(
    preset: str = "bevnet", *, vgg_weights: object = None, resnet_weights: object = None, **overrides
) -> BEVNet:
    """A :class:`BEVNet` of ``preset`` (see :data:`PRESETS`) with config ``overrides``, optionally
    initialised from local torchvision ImageNet weight files.

    Example:
        >>> net = build_bevnet("bevnet-small", use_feet=False)  # Table 1 "Head only"
        >>> sorted(net.branches())
        ['bev', 'head', 'pose']
    """
    net = BEVNet(bevnet_config(preset, **overrides))
    net.load_imagenet_weights(vgg=vgg_weights, resnet=resnet_weights)
    return net
