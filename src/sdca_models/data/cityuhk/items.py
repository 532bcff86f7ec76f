"""Items and batches of the batch contract: the exact horizontal flip, collation, the cameras of a batch.

Keys, shapes and meanings: ``docs/data.md``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

import sdca_geom as g

__all__ = ["PERSON_KEYS", "camera_from_batch", "collate_sdca", "hflip_item"]

#: Per-person keys of an item, ``(K, ...)``; :func:`collate_sdca` pads them to the batch's largest K.
PERSON_KEYS = ("head_points", "feet_points", "world_points", "bev_points", "feet_visible")


def _mirror_columns(x: Tensor, fill: str) -> Tensor:
    """Mirror the last axis about ``u = W/2``: ``out[..., u] = x[..., W - u]`` for ``u >= 1``.

    Column 0 would read column ``W``, outside the map: ``fill="edge"`` repeats column 1, ``"zero"`` is 0.
    """
    out = torch.empty_like(x)
    out[..., 1:] = x[..., 1:].flip(-1)
    out[..., 0] = out[..., 1] if fill == "edge" else 0
    return out


def hflip_item(item: Mapping[str, Tensor]) -> dict[str, Tensor]:
    r"""Mirror an item left-right about the principal point, consistently for every key.

    With the principal point at ``u_c = W/2`` the mirror world ``y -> -y`` moves a pixel from ``u`` to
    ``2 u_c - u = W - u`` (not ``W - 1 - u``, the plain array flip, which would correspond to
    ``u_c = W/2 - 1``). So the camera stays exactly the same (``u_c = W/2``, same pose and focal lengths)
    and: images, maps and the ROI are mirrored about ``u = W/2`` by an array flip plus a one-column shift
    (no interpolation; column 0, which would come from column ``W`` outside the map, repeats column 1 for
    the image and the ROI and is 0 for the heatmaps); points get ``u -> W - u`` (head, feet),
    ``y -> -y`` (world) and ``u^B -> W_B - u^B`` (BEV, since ``u^B = W_B/2 - y/s``). Padded rows
    (beyond ``num_people``) stay zero. Applying it twice gives back the item except column 0.
    """
    out = dict(item)
    n = int(item["num_people"])
    W = item["image"].shape[-1]
    W_B = item["bev_map"].shape[-1]
    out["image"] = _mirror_columns(item["image"], "edge")
    for k in ("head_map", "feet_map", "bev_map"):
        out[k] = _mirror_columns(item[k], "zero")
    out["roi_mask"] = _mirror_columns(item["roi_mask"], "edge")
    for key, width, sign in (
        ("head_points", W, 1),
        ("feet_points", W, 1),
        ("bev_points", W_B, 1),
        ("world_points", 0, -1),
    ):
        p = item[key].clone()
        if sign > 0:
            p[:n, 0] = width - p[:n, 0]
        else:
            p[:n, 1] = -p[:n, 1]
        out[key] = p
    return out


def collate_sdca(items: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
    """Stack items into a batch; per-person keys are zero-padded to ``K = max(1, max num_people)``.

    Raises:
        ValueError: items with different keys or different image/map sizes (naming the key).
    """
    if not items:
        raise ValueError("collate_sdca needs at least one item")
    keys = list(items[0].keys())
    for j, it in enumerate(items):
        if set(it.keys()) != set(keys):
            raise ValueError(f"item {j} has keys {sorted(it.keys())}, item 0 has {sorted(keys)}")
    K = max(1, max(int(it["num_people"]) for it in items))
    out: dict[str, Tensor] = {}
    for key in keys:
        vals = [it[key] for it in items]
        if key in PERSON_KEYS:
            padded = []
            for v in vals:
                pad = torch.zeros((K, *v.shape[1:]), dtype=v.dtype)
                pad[: v.shape[0]] = v[:K]
                padded.append(pad)
            vals = padded
        shapes = {tuple(v.shape) for v in vals}
        if len(shapes) != 1:
            raise ValueError(
                f"key {key!r}: items have different shapes {sorted(shapes)}; "
                "batch images of one size (resize first)"
            )
        out[key] = torch.stack(vals)
    return out


def camera_from_batch(batch: Mapping[str, Tensor], dtype: torch.dtype | None = None) -> g.GroundCamera:
    """The batch's cameras: stored pose and focal lengths, principal point ``(W/2, H/2)`` of the image.

    Works for a batch (``(B,)`` fields) and for a single item (0-d fields, giving ``B = 1``). ``dtype``
    defaults to the dtype of ``camera_height`` (float32 from the Dataset); on its device.
    """
    H, W = batch["image"].shape[-2:]
    dt = dtype or batch["camera_height"].dtype

    def f(k: str) -> Tensor:
        return batch[k].reshape(-1).to(dt)

    return g.GroundCamera.create(
        f("camera_height"), f("camera_angle"), f("camera_fu"), f("camera_fv"), W / 2.0, H / 2.0
    )
