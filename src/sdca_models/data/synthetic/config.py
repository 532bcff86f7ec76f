"""The generator's configuration: :class:`SynthConfig`, the named :data:`PRESETS` and CLI overrides."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, replace

import sdca_geom as g
from sdca_models.data.synthetic.camera import bev_width

__all__ = ["PRESETS", "SynthConfig", "with_overrides"]

#: Named configurations: ``default`` is CityUHK-X-BEV's 384×512; ``small`` is for fast CPU runs.
PRESETS: dict[str, dict[str, object]] = {
    "default": {"image_size": (384, 512), "num_scenes": 20, "images_per_scene": 50},
    "small": {"image_size": (96, 128), "num_scenes": 8, "images_per_scene": 12},
}


@dataclass(frozen=True)
class SynthConfig:
    """Parameters of the generator. Use :meth:`preset` for the named sizes.

    Attributes:
        image_size: ``(H, W)`` of the images; intrinsics follow from ``fov_deg`` at that size.
        bev_size: ``(H_B, W_B)``; ``None`` = the image size (the data set's choice).
        num_scenes, images_per_scene: data set size.
        people_range: ``(min, max)`` people per image (CityUHK-X: 1 to 121).
        pitch_range_deg, height_range: base camera poses (CityUHK-X: 10°–65°, 2.2–16 m).
        pose_jitter_deg, height_jitter: per-image variation of a scene's pose (± uniform; height relative).
        min_bev_width_m: poses whose BEV map spans fewer metres across are redrawn (a 2.2 m camera pitched
            65° sees one paving slab: no crowd scene). A width that no pose of the ranges reaches raises
            ``ValueError`` here; one that only a sliver of them reaches raises it when a scene is drawn.
        sigma: Gaussian σ of the maps in pixels (paper: 5).
        in_bev_fraction: share of group centres drawn inside the BEV region (the rest anywhere visible).
        child_fraction: share of children (1.1–1.45 m; adults N(1.70, 0.075) m clipped to 1.5–1.95 m).
        group_size_probs: probabilities of group sizes 1..6.
        close_share: share of in-group spacings drawn below 1.5 m (0.55–1.5 m; the others 1.5–2.6 m).
        min_spacing: smallest centre distance of two people, metres (bodies do not interpenetrate).
        visible_threshold: feet are visible when at least this share of the drawn shoe pixels stays
            unoccluded.
        seed: master seed.
        compression: HDF5 compression of the scene files (``"gzip"``, ``"lzf"`` or None).

    Raises:
        ValueError: a field out of its range, naming the field and the value.
    """

    image_size: tuple[int, int] = (384, 512)
    bev_size: tuple[int, int] | None = None
    num_scenes: int = 20
    images_per_scene: int = 50
    people_range: tuple[int, int] = (1, 120)
    pitch_range_deg: tuple[float, float] = (10.0, 65.0)
    height_range: tuple[float, float] = (2.2, 16.0)
    fov_deg: tuple[float, float] = g.CITYUHK_FOV_DEG
    pose_jitter_deg: float = 1.5
    height_jitter: float = 0.04
    min_bev_width_m: float = 6.0
    sigma: float = 5.0
    in_bev_fraction: float = 0.85
    child_fraction: float = 0.12
    group_size_probs: tuple[float, ...] = (0.6, 0.2, 0.1, 0.05, 0.03, 0.02)
    close_share: float = 0.5
    min_spacing: float = 0.5
    visible_threshold: float = 0.75
    seed: int = 0
    compression: str | None = "gzip"
    extra: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        H, W = self.image_size
        if not (isinstance(H, int) and isinstance(W, int) and H >= 16 and W >= 16):
            raise ValueError(f"image_size must be two integers >= 16, got {self.image_size!r}")
        lo, hi = self.people_range
        if not (1 <= lo <= hi):
            raise ValueError(f"people_range must satisfy 1 <= min <= max, got {self.people_range!r}")
        p0, p1 = self.pitch_range_deg
        if not (0.1 <= p0 <= p1 <= 89.0):
            raise ValueError(f"pitch_range_deg must lie in [0.1, 89] degrees, got {self.pitch_range_deg!r}")
        h0, h1 = self.height_range
        if not (2.0 < h0 <= h1):
            raise ValueError(
                f"height_range must be above the tallest person (2 m), got {self.height_range!r}"
            )
        for name in ("num_scenes", "images_per_scene"):
            v = getattr(self, name)
            if not (isinstance(v, numbers.Integral) and not isinstance(v, bool) and v >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if len(self.group_size_probs) != 6 or abs(sum(self.group_size_probs) - 1) > 1e-6:
            raise ValueError("group_size_probs must be 6 probabilities (sizes 1..6) summing to 1")
        if self.bev_size is not None:
            hb, wb = self.bev_size
            if not (isinstance(hb, int) and isinstance(wb, int) and hb >= 16 and wb >= 16):
                raise ValueError(f"bev_size must be None or two integers >= 16, got {self.bev_size!r}")
        f0, f1 = self.fov_deg
        if not (0 < f0 < 180 and 0 < f1 < 180):
            raise ValueError(f"fov_deg must be two angles in (0, 180) degrees, got {self.fov_deg!r}")
        for name in ("in_bev_fraction", "child_fraction", "close_share", "visible_threshold"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a share in [0, 1], got {v!r}")
        for name in ("pose_jitter_deg", "height_jitter", "min_spacing"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not (math.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"sigma must be a finite number of pixels > 0, got {self.sigma!r}")
        seed_ok = isinstance(self.seed, numbers.Integral) and not isinstance(self.seed, bool)
        if not (seed_ok and self.seed >= 0):
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        if self.compression not in ("gzip", "lzf", None):
            raise ValueError(f"compression must be 'gzip', 'lzf' or None, got {self.compression!r}")
        if not (math.isfinite(self.min_bev_width_m) and self.min_bev_width_m >= 0):
            raise ValueError(f"min_bev_width_m must be a finite number >= 0, got {self.min_bev_width_m!r}")
        # The widest BEV of the pose ranges: at the greatest height and an end pitch (camera.bev_width).
        widest = max(
            bev_width(h1, math.radians(p), self.image_size, self.bev, self.fov_deg) for p in (p0, p1)
        )
        if widest < self.min_bev_width_m:
            raise ValueError(
                f"min_bev_width_m = {self.min_bev_width_m:g} m is wider than any BEV map of pitch_range_deg "
                f"{self.pitch_range_deg} and height_range {self.height_range} (widest {widest:.1f} m)"
            )

    @property
    def bev(self) -> tuple[int, int]:
        return tuple(self.bev_size or self.image_size)

    @staticmethod
    def preset(name: str = "default", **overrides) -> SynthConfig:
        """A named preset (``"default"`` 384×512 or ``"small"`` 96×128) with overrides."""
        if name not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {name!r}")
        return SynthConfig(**{**PRESETS[name], **overrides})


def with_overrides(cfg: SynthConfig, **kw) -> SynthConfig:
    """``dataclasses.replace`` that ignores ``None`` values (CLI options left out)."""
    return replace(cfg, **{k: v for k, v in kw.items() if v is not None})
