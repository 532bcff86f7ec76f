"""The BEV-Net that ships inside the package: its file, its SHA-256, what it was trained on (docs/model.md).

``weights/bevnet-shipped.pt`` is a weights-only checkpoint of ``configs/bevnet-shipped.toml`` (bevnet-small,
192×256, the synthetic benchmark); ``weights/bevnet-shipped.json`` records how it was trained and what it
scored on its own test split. :func:`load_shipped_model` checks the file's SHA-256 against
:data:`SHA256` — written here in the code, not beside the file, so that a file swapped together with its
manifest is still refused — before ``torch.load(weights_only=True)`` reads it (through
:func:`sdca_models.training.loading.load_model`).

The model never saw a real camera: :data:`SYNTHETIC_NOTE` says what that means, and ``sdca analyze`` prints it
once when it falls back to this model.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

from sdca_models.training.checkpoint import CheckpointError

__all__ = [
    "MANIFEST",
    "SHA256",
    "SYNTHETIC_NOTE",
    "WEIGHTS",
    "ShippedModelError",
    "load_shipped_model",
    "sha256_of",
    "shipped_manifest",
    "verify_sha256",
]

_HERE = Path(__file__).resolve().parent / "weights"
#: The shipped checkpoint (package data).
WEIGHTS = _HERE / "bevnet-shipped.pt"
#: How it was trained and what it scored (package data, JSON).
MANIFEST = _HERE / "bevnet-shipped.json"
#: SHA-256 of :data:`WEIGHTS`; a file with any other digest is refused.
SHA256 = "c76cea86eb6be2f6ef497b311bb3c08269cb937a8790b7b509c7c1a7a8b817c8"

#: What a user of a real camera must know about the shipped model (printed once by ``sdca analyze``).
SYNTHETIC_NOTE = (
    "using the shipped BEV-Net (docs/model.md): it was trained on synthetic scenes only (rendered people on "
    "textured ground, 192x256 images, cameras 2.2-16 m high pitched 10-65 deg down); on a real camera its "
    "people and risk are a rough guide, not a measurement — give your own detections (--points), a detector "
    "(--detector hog) or a model trained on your cameras (--checkpoint) for numbers you can trust"
)


class ShippedModelError(CheckpointError):
    """The shipped model's file is missing or is not the file that was shipped."""


def sha256_of(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """The SHA-256 hex digest of a file, read in chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def verify_sha256(path: str | os.PathLike, expected: str) -> None:
    """Raise :class:`ShippedModelError` (one line naming the file) unless ``path`` exists and its SHA-256 is
    ``expected``."""
    p = Path(path)
    if not p.is_file():
        raise ShippedModelError(f"{p}: the shipped model's file is missing; reinstall sdca")
    got = sha256_of(p)
    if got != expected:
        raise ShippedModelError(
            f"{p}: SHA-256 {got[:16]}... is not the shipped model's {expected[:16]}...; the file is damaged "
            "or was replaced: reinstall sdca"
        )


def shipped_manifest() -> dict[str, Any]:
    """The manifest: training command, data seed, config, time, machine, and test-split scores."""
    try:
        return json.loads(MANIFEST.read_text())
    except (OSError, ValueError) as exc:
        raise ShippedModelError(f"{MANIFEST}: the shipped model's manifest is unreadable ({exc})") from None


def load_shipped_model(device: str = "cpu") -> tuple[Any, dict[str, Any]]:
    """The shipped BEV-Net in eval mode and its checkpoint, after the SHA-256 check.

    Returns:
        ``(model, checkpoint)`` as :func:`sdca_models.training.loading.load_model`.

    Raises:
        ShippedModelError: the file is missing or its digest is not :data:`SHA256`.
        CheckpointError: the (verified) file does not load.
    """
    from sdca_models.training.loading import load_model

    verify_sha256(WEIGHTS, SHA256)
    return load_model(WEIGHTS, device=device)
