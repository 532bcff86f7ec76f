"""Frames of a video file (sdca_models.app.video.read_frames): count, timestamps, content, errors."""

from __future__ import annotations

import builtins
import math

import numpy as np
import pytest

from sdca_models.app.video import read_frames

try:
    import av

    HAVE_AV = True
except ImportError:
    HAVE_AV = False
needs_av = pytest.mark.skipif(not HAVE_AV, reason="PyAV (the [video] extra) is not installed")

FPS = 10
N_FRAMES = 30  # 3 s
H, W = 96, 128


def _colour(i: int) -> np.ndarray:
    """Frame ``i``'s solid colour: red climbs and green falls by 8 per frame, blue fixed."""
    return np.array([(8 * i) % 256, 255 - (8 * i) % 256, 128], np.uint8)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """A 3 s, 10 fps H.264 clip of solid-colour frames whose colour encodes the frame index."""
    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=FPS)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for i in range(N_FRAMES):
            frame = av.VideoFrame.from_ndarray(np.broadcast_to(_colour(i), (H, W, 3)).copy(), format="rgb24")
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return path


@needs_av
class TestReadFrames:
    @pytest.mark.parametrize(("every", "expect"), [(0.5, [0, 5, 10, 15, 20, 25]), (1.0, [0, 10, 20])])
    def test_count_times_and_content(self, clip, every, expect):
        got = list(read_frames(clip, every))
        times = [t for t, _ in got]
        # frame k·every is frame index k·every·FPS, at k·every seconds (to the frame period)
        assert len(got) == len(expect)
        np.testing.assert_allclose(times, [i / FPS for i in expect], atol=0.5 / FPS)
        for (_, frame), i in zip(got, expect, strict=True):
            assert frame.shape == (H, W, 3) and frame.dtype == np.uint8
            # lossy YUV 4:2:0 coding: the mean colour within a few levels of the encoded one
            np.testing.assert_allclose(frame.reshape(-1, 3).mean(0), _colour(i), atol=6)

    def test_a_step_below_the_frame_period_gives_every_frame_once(self, clip):
        times = [t for t, _ in read_frames(clip, 0.01)]
        assert len(times) == N_FRAMES
        np.testing.assert_allclose(times, np.arange(N_FRAMES) / FPS, atol=1e-6)

    def test_a_step_longer_than_the_clip_gives_the_first_frame(self, clip):
        got = list(read_frames(clip, 100.0))
        assert [t for t, _ in got] == [0.0]

    def test_a_step_that_is_not_a_multiple_of_the_period(self, clip):
        # targets 0, 0.35, 0.7, ...: the first frame at or after each (0.4, 0.7, 1.1, 1.4, ...)
        times = [t for t, _ in read_frames(clip, 0.35)]
        expect = [math.ceil(round(k * 0.35 * FPS, 6)) / FPS for k in range(9)]
        np.testing.assert_allclose(times, expect, atol=1e-6)

    def test_a_file_that_is_not_a_video_is_one_line_naming_it(self, tmp_path):
        junk = tmp_path / "junk.mp4"
        junk.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
        with pytest.raises(ValueError, match="junk.mp4: not a readable video") as info:
            read_frames(junk, 1.0)
        assert "\n" not in str(info.value)

    def test_a_file_without_a_video_stream(self, tmp_path):
        # a WAV file: audio only
        path = tmp_path / "tone.wav"
        with av.open(str(path), "w") as out:
            stream = out.add_stream("pcm_s16le", rate=8000)
            frame = av.AudioFrame.from_ndarray(np.zeros((1, 800), np.int16), format="s16", layout="mono")
            frame.sample_rate = 8000
            for packet in stream.encode(frame):
                out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)
        with pytest.raises(ValueError, match="tone.wav: holds no video stream"):
            read_frames(path, 1.0)


class TestArguments:
    def test_a_missing_file_is_named(self, tmp_path):
        with pytest.raises(ValueError, match="nope.mp4: no such video file"):
            read_frames(tmp_path / "nope.mp4", 1.0)

    @pytest.mark.parametrize("every", [0, -1.0, math.nan, math.inf, True, "1"])
    def test_a_bad_step_is_named_with_the_file(self, tmp_path, every):
        with pytest.raises(ValueError, match=r"clip.mp4: the step between frames"):
            read_frames(tmp_path / "clip.mp4", every)

    def test_missing_pyav_is_one_line_naming_the_extra(self, tmp_path, monkeypatch):
        path = tmp_path / "clip.mp4"
        path.write_bytes(b"\0" * 16)
        real_import = builtins.__import__

        def no_av(name, *args, **kwargs):
            if name == "av" or name.startswith("av."):
                raise ModuleNotFoundError("No module named 'av'")
            return real_import(name, *args, **kwargs)

        monkeypatch.setattr(builtins, "__import__", no_av)
        with pytest.raises(ImportError) as info:
            read_frames(path, 1.0)
        assert "\n" not in str(info.value) and "pip install 'sdca[video]'" in str(info.value)
