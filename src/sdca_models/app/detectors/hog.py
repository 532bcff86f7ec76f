r"""OpenCV's HOG people detector: multi-scale, with an upscale for small people and non-maximum suppression.

The detector is the histogram-of-oriented-gradients descriptor with the linear SVM that OpenCV ships
(``cv2.HOGDescriptor_getDefaultPeopleDetector``, trained on INRIA Person; Dalal & Triggs, CVPR 2005). It
slides a 64×128 window over an image pyramid that only ever *shrinks* the image (step ``scale``), so a
person shorter than the window's person (≈ 96 px, the INRIA windows keep ≈ 16 px of margin on every side)
is never found at ``upscale=1``: ``upscale`` resizes the image up first (bilinear), so people down to
≈ 96 / ``upscale`` pixels tall can be seen, at ``upscale²`` the cost. Boxes come back in pixels of the
given image.

OpenCV's own grouping (``groupThreshold``) is switched off: every window above ``min_score`` is kept and
:func:`nms` (greedy, by score, IoU above ``nms_iou`` suppressed) keeps one box per person, with the SVM
margin of its best window as its score.

With ``tight=True`` (the default) each window is shrunk by the INRIA margin (a quarter of its width on
each side, an eighth of its height at the top and bottom), so the box spans the person and its bottom
centre is the feet, as the DET pipeline of the paper (§5.2) reads a box.

Needs the ``[detect]`` extra: ``opencv-python-headless`` below version 5 (OpenCV 5 removed HOG).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["DETECT_EXTRA", "detect_people", "nms"]

#: What to install when OpenCV is missing.
DETECT_EXTRA = "pip install 'sdca[detect]'"

#: The default people detector's window (width, height) in pixels.
_WINDOW = (64, 128)


def _cv2() -> Any:
    """OpenCV, imported on first use, or one line naming the extra."""
    try:
        import cv2
    except ImportError:
        raise ImportError(f"the HOG people detector needs OpenCV below version 5: {DETECT_EXTRA}") from None
    if not hasattr(cv2, "HOGDescriptor"):
        raise ImportError(
            f"OpenCV {getattr(cv2, '__version__', '?')} has no HOG people detector (removed in 5.x): "
            f"{DETECT_EXTRA}"
        )
    return cv2


_HOG: Any = None


def _hog(cv2: Any) -> Any:
    """One HOG descriptor with the default people SVM, built once per process."""
    global _HOG
    if _HOG is None:
        hog = cv2.HOGDescriptor()
        default = getattr(cv2, "HOGDescriptor_getDefaultPeopleDetector", None)
        hog.setSVMDetector(default() if default else cv2.HOGDescriptor.getDefaultPeopleDetector())
        _HOG = hog
    return _HOG


def _box_iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one box ``(4,)`` with boxes ``(K, 4)``, ``x1, y1, x2, y2``."""
    w = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0.0, None)
    h = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0.0, None)
    inter = w * h
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    union = area + areas - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def nms(boxes: np.ndarray, iou: float = 0.45) -> np.ndarray:
    """Greedy non-maximum suppression: the rows of ``boxes`` that survive, best score first.

    The highest-scoring box is kept and every box whose intersection-over-union with it exceeds ``iou`` is
    dropped; then the next remaining box, and so on. Ties in score keep the earlier row first.

    Args:
        boxes: ``(N, 5)`` ``x1, y1, x2, y2, score`` (any float dtype).
        iou: the overlap above which a lower-scoring box is a duplicate, in ``(0, 1]``.

    Returns:
        ``(M, 5)`` float32, ``M <= N``, sorted by decreasing score.
    """
    if not (isinstance(iou, (int, float)) and 0.0 < iou <= 1.0):
        raise ValueError(f"nms_iou must lie in (0, 1], got {iou!r}")
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    order = np.argsort(-b[:, 4], kind="stable")
    b = b[order]
    keep: list[int] = []
    alive = np.ones(len(b), dtype=bool)
    for i in range(len(b)):
        if not alive[i]:
            continue
        keep.append(i)
        rest = np.nonzero(alive)[0]
        rest = rest[rest > i]
        if len(rest):
            alive[rest[_box_iou(b[i, :4], b[rest, :4]) > iou]] = False
    return b[keep].astype(np.float32).reshape(-1, 5)


def _check_image(image: Any) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8:
        raise ValueError(
            f"image: expected an (H, W, 3) uint8 RGB array, got shape {arr.shape} dtype {arr.dtype}"
        )
    return arr


def detect_people(
    image: np.ndarray,
    *,
    upscale: float = 1.0,
    win_stride: int = 8,
    scale: float = 1.05,
    min_score: float = 0.0,
    nms_iou: float = 0.45,
    tight: bool = True,
) -> np.ndarray:
    """Person boxes in one RGB image with OpenCV's HOG people detector.

    Args:
        image: ``(H, W, 3)`` uint8 RGB (the channel order does not matter to HOG: it takes the strongest
            gradient over the channels).
        upscale: resize the image by this factor before detecting (bilinear), ``>= 1`` to find people
            shorter than ≈ 96 px (≈ 96 / ``upscale`` px become findable); values below 1 shrink it.
        win_stride: the window's step in pixels of the resized image (smaller: more windows, slower).
        scale: the pyramid's step, ``> 1`` (smaller: more scales, slower).
        min_score: the lowest SVM margin kept (OpenCV's ``hitThreshold``; 0 is the SVM's own boundary).
        nms_iou: boxes overlapping a better one by more than this IoU are dropped (:func:`nms`).
        tight: shrink each 64×128 window to the person inside it (the INRIA margin), so the bottom centre is
            the feet; ``False`` returns OpenCV's windows as they are.

    Returns:
        ``(N, 5)`` float32 ``x1, y1, x2, y2, score`` in pixels of ``image`` (clipped to it), sorted by
        decreasing score; ``(0, 5)`` when nobody is found or the resized image is smaller than the window.

    Raises:
        ValueError: a wrong image or option, naming it.
        ImportError: OpenCV missing (one line: ``pip install 'sdca[detect]'``).
    """
    img = _check_image(image)
    for name, value, low in (("upscale", upscale, 0.0), ("scale", scale, 1.0)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > low):
            raise ValueError(f"{name} must be a finite number > {low:g}, got {value!r}")
    if isinstance(win_stride, bool) or not isinstance(win_stride, (int, np.integer)) or win_stride < 1:
        raise ValueError(f"win_stride must be a whole number of pixels >= 1, got {win_stride!r}")
    if not (isinstance(min_score, (int, float)) and math.isfinite(min_score)):
        raise ValueError(f"min_score must be a finite number, got {min_score!r}")
    if not (isinstance(nms_iou, (int, float)) and 0.0 < nms_iou <= 1.0):
        raise ValueError(f"nms_iou must lie in (0, 1], got {nms_iou!r}")
    cv2 = _cv2()
    H, W = img.shape[:2]
    h, w = round(H * upscale), round(W * upscale)
    if h < _WINDOW[1] or w < _WINDOW[0]:
        return np.zeros((0, 5), dtype=np.float32)
    work = np.ascontiguousarray(img)
    if (h, w) != (H, W):
        interp = cv2.INTER_LINEAR if upscale >= 1 else cv2.INTER_AREA
        work = cv2.resize(work, (w, h), interpolation=interp)
    rects, weights = _hog(cv2).detectMultiScale(
        work,
        hitThreshold=float(min_score),
        winStride=(int(win_stride), int(win_stride)),
        padding=(8, 8),
        scale=float(scale),
        groupThreshold=0,
        useMeanshiftGrouping=False,
    )
    if len(rects) == 0:
        return np.zeros((0, 5), dtype=np.float32)
    r = np.asarray(rects, dtype=np.float64).reshape(-1, 4)
    s = np.asarray(weights, dtype=np.float64).reshape(-1)
    x1, y1, bw, bh = r[:, 0], r[:, 1], r[:, 2], r[:, 3]
    if tight:
        # the INRIA windows hold a ≈ 32×96 person with 16 px of margin on each side (of 64×128)
        x1, y1, bw, bh = x1 + bw / 4, y1 + bh / 8, bw / 2, bh * 0.75
    sx, sy = w / W, h / H
    boxes = np.stack(
        [
            np.clip(x1 / sx, 0, W),
            np.clip(y1 / sy, 0, H),
            np.clip((x1 + bw) / sx, 0, W),
            np.clip((y1 + bh) / sy, 0, H),
            s,
        ],
        -1,
    )
    boxes = boxes[(boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1]) & (s >= min_score)]
    return nms(boxes, nms_iou)
