"""Frames of a video file, one every ``every_s`` seconds, as uint8 RGB arrays (PyAV, the ``[video]`` extra).

:func:`read_frames` opens the file and checks it at the call (a missing or unreadable file, a file without
a video stream and a non-positive step are one-line :class:`ValueError`\\ s naming the file), then yields
``(time_s, frame)`` pairs lazily. Times are seconds from the stream's first frame; the frame for target
time ``k · every_s`` is the first decoded frame at or after it (to 1 % of a frame period, for rounded
timestamps), and no frame is yielded twice. Every frame is decoded in order (no seeking), so a
long video costs its full decoding time whatever the step; the frames in between are dropped at once.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["VIDEO_EXTRA", "read_frames"]

#: What to install when PyAV is missing.
VIDEO_EXTRA = "pip install 'sdca[video]'"


def _av() -> Any:
    """PyAV, imported on first use, or one line naming the extra."""
    try:
        import av
    except ImportError:
        raise ImportError(f"reading video needs PyAV: {VIDEO_EXTRA}") from None
    return av


def _open(av: Any, path: Path) -> tuple[Any, Any]:
    """The open container and its first video stream, or a one-line ValueError naming the file."""
    try:
        container = av.open(str(path), mode="r")
    except (av.error.FFmpegError, OSError, UnicodeDecodeError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable video file ({_reason(exc)})") from None
    if not container.streams.video:
        container.close()
        raise ValueError(f"{path}: holds no video stream")
    return container, container.streams.video[0]


def _reason(exc: BaseException) -> str:
    """The first line of an exception's message (FFmpeg's can span several)."""
    text = getattr(exc, "strerror", None) or str(exc)
    return text.splitlines()[0] if text.strip() else type(exc).__name__


def read_frames(path: str | os.PathLike, every_s: float) -> Iterator[tuple[float, np.ndarray]]:
    """Frames of the first video stream of ``path``, one every ``every_s`` seconds.

    Args:
        path: a video file FFmpeg reads (mp4, mkv, avi, webm, ...).
        every_s: the step between frames, seconds, ``> 0``; a step below the frame period yields every
            frame.

    Returns:
        an iterator of ``(time_s, frame)``: ``time_s`` float seconds from the first frame (the first is
        ``0.0``), ``frame`` ``(H, W, 3)`` uint8 RGB. The file is closed when the iterator is exhausted or
        closed.

    Raises:
        ValueError: at the call: ``every_s`` not a finite number ``> 0``, the file missing, unreadable or
            without a video stream; while iterating: a frame that cannot be decoded. Each names the file.
        ImportError: PyAV missing (one line: ``pip install 'sdca[video]'``).
    """
    p = Path(path)
    if isinstance(every_s, bool) or not (
        isinstance(every_s, (int, float)) and math.isfinite(every_s) and every_s > 0
    ):
        raise ValueError(f"{p}: the step between frames must be finite seconds > 0, got {every_s!r}")
    if not p.is_file():
        raise ValueError(f"{p}: no such video file")
    av = _av()
    container, _ = _open(av, p)
    container.close()
    return _frames(av, p, float(every_s))


def _frames(av: Any, path: Path, every_s: float) -> Iterator[tuple[float, np.ndarray]]:
    container, stream = _open(av, path)
    try:
        stream.thread_type = "AUTO"
        rate = float(stream.average_rate) if stream.average_rate else 0.0
        tol = 0.01 / rate if rate > 0 else 1e-6  # timestamps rounded to the time base
        start: float | None = None
        target = 0.0
        index = 0
        try:
            for frame in container.decode(stream):
                if frame.time is not None:
                    t = float(frame.time)
                elif rate > 0:
                    t = index / rate
                else:
                    raise ValueError(f"{path}: frame {index} has no timestamp and the stream no frame rate")
                index += 1
                if start is None:
                    start = t
                t -= start
                if t + tol < target:
                    continue
                yield t, frame.to_ndarray(format="rgb24")
                # the next target after this frame (every_s below the frame period: the next frame)
                target = (math.floor((t + tol) / every_s) + 1) * every_s
        except av.error.FFmpegError as exc:
            raise ValueError(f"{path}: cannot decode frame {index} ({_reason(exc)})") from None
    finally:
        container.close()
