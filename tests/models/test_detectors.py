"""The HOG people detector (sdca_models.app.detectors.hog): boxes on a synthetic scene, NMS, errors."""

from __future__ import annotations

import builtins
import math

import numpy as np
import pytest

from sdca_models.app.detectors import detect_people, nms
from sdca_models.app.detectors import hog as hog_module

try:
    import cv2  # noqa: F401

    HAVE_CV2 = True
except ImportError:
    HAVE_CV2 = False
needs_cv2 = pytest.mark.skipif(not HAVE_CV2, reason="OpenCV (the [detect] extra) is not installed")


def _iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Brute-force IoU of every box of ``a`` with every box of ``b`` (x1, y1, x2, y2), loops only."""
    out = np.zeros((len(a), len(b)))
    for i, p in enumerate(a):
        for j, q in enumerate(b):
            iw = max(0.0, min(p[2], q[2]) - max(p[0], q[0]))
            ih = max(0.0, min(p[3], q[3]) - max(p[1], q[1]))
            inter = iw * ih
            union = (p[2] - p[0]) * (p[3] - p[1]) + (q[2] - q[0]) * (q[3] - q[1]) - inter
            out[i, j] = inter / union if union > 0 else 0.0
    return out


@pytest.fixture(scope="module")
def near_render():
    """A synthetic 384×512 render from a low camera (2.6 m, 12°): a few people 45–175 px tall, with its
    camera and BEV points (the generator's own world → BEV projection)."""
    from sdca_models.data.synthetic import SynthConfig
    from sdca_models.data.synthetic.render import render_image
    from sdca_models.data.synthetic.scene import sample_scene

    cfg = SynthConfig(image_size=(384, 512), people_range=(3, 8), num_scenes=1, images_per_scene=1, seed=7)
    return render_image(cfg, sample_scene(cfg, 0), 0, pose=(2.6, math.radians(12)))


@pytest.fixture(scope="module")
def near_scene(near_render):
    """The render as an (H, W, 3) uint8 image and its people's boxes ``(K, 4)``."""
    image = np.ascontiguousarray(near_render.image.transpose(1, 2, 0))
    head, feet = np.asarray(near_render.head_uv, float), np.asarray(near_render.feet_uv, float)
    # true person boxes: from above the head centre (≈ 1/14 of the height) to the feet, aspect 0.4
    h = (feet[:, 1] - head[:, 1]) * 15 / 14
    truth = np.stack([feet[:, 0] - 0.2 * h, feet[:, 1] - h, feet[:, 0] + 0.2 * h, feet[:, 1]], -1)
    return image, truth


def _batch(im) -> dict:
    """A batch of one image, as the data layer gives it (ImageNet-normalised image, camera fields)."""
    import torch

    from sdca_models.data import IMAGENET_MEAN, IMAGENET_STD

    x = torch.from_numpy(im.image).float() / 255.0
    x = (x - torch.tensor(IMAGENET_MEAN).view(3, 1, 1)) / torch.tensor(IMAGENET_STD).view(3, 1, 1)
    H, W = im.image.shape[1:]
    return {
        "image": x[None],
        "bev_map": torch.zeros(1, 1, H, W),
        "camera_height": torch.tensor([im.height], dtype=torch.float32),
        "camera_angle": torch.tensor([im.pitch], dtype=torch.float32),
        "camera_fu": torch.tensor([im.fu], dtype=torch.float32),
        "camera_fv": torch.tensor([im.fv], dtype=torch.float32),
    }


@needs_cv2
class TestDetectPeople:
    @pytest.mark.slow  # the render: 3–7 s on 2 busy cores
    def test_finds_a_true_person_on_a_synthetic_scene(self, near_scene):
        image, truth = near_scene
        boxes = detect_people(image, upscale=1.0)
        assert boxes.dtype == np.float32 and boxes.ndim == 2 and boxes.shape[1] == 5
        assert len(boxes) >= 1
        # at least one detection is a true person: IoU >= 0.3 with an annotated person's box
        assert _iou_matrix(boxes[:, :4], truth).max() >= 0.3

    @pytest.mark.slow  # the render: 3–7 s on 2 busy cores
    def test_boxes_are_well_formed(self, near_scene):
        image, _ = near_scene
        H, W = image.shape[:2]
        boxes = detect_people(image, upscale=1.5, min_score=-0.5)
        assert len(boxes) >= 1
        x1, y1, x2, y2, s = boxes.T
        assert np.all(np.isfinite(boxes))
        assert np.all((x1 >= 0) & (y1 >= 0) & (x2 <= W) & (y2 <= H))
        assert np.all((x2 > x1) & (y2 > y1))
        assert np.all(s >= -0.5)
        assert np.all(np.diff(s) <= 0), "sorted by decreasing score"
        # after NMS no two boxes overlap above the threshold
        iou = _iou_matrix(boxes[:, :4], boxes[:, :4])
        np.fill_diagonal(iou, 0.0)
        assert iou.max() <= 0.45 + 1e-6

    @pytest.mark.slow  # the render: 3–7 s on 2 busy cores
    def test_tight_boxes_are_the_windows_without_the_inria_margin(self, near_scene):
        image, _ = near_scene
        raw = detect_people(image, tight=False)
        tight = detect_people(image, tight=True)
        assert len(raw) == len(tight) >= 1
        # each tight box is its window less a quarter of the width per side and an eighth of the height
        w, h = raw[:, 2] - raw[:, 0], raw[:, 3] - raw[:, 1]
        expect = np.stack([raw[:, 0] + w / 4, raw[:, 1] + h / 8, raw[:, 2] - w / 4, raw[:, 3] - h / 8], -1)
        # match by score order (both sorted by score; unclipped windows inside the image)
        H, W = image.shape[:2]
        inside = (raw[:, 0] > 0) & (raw[:, 1] > 0) & (raw[:, 2] < W) & (raw[:, 3] < H)
        np.testing.assert_allclose(tight[inside, :4], expect[inside], atol=1e-3)

    def test_a_blank_or_tiny_image_gives_no_boxes(self):
        assert detect_people(np.zeros((200, 120, 3), np.uint8)).shape == (0, 5)
        assert detect_people(np.full((60, 40, 3), 128, np.uint8)).shape == (0, 5)  # smaller than 64×128
        assert detect_people(np.full((60, 40, 3), 128, np.uint8), upscale=3.0).shape == (0, 5)

    @pytest.mark.parametrize(
        ("image", "opts", "word"),
        [
            (np.zeros((64, 64), np.uint8), {}, "image"),
            (np.zeros((64, 64, 3), np.float32), {}, "image"),
            (np.zeros((64, 64, 4), np.uint8), {}, "image"),
            (np.zeros((64, 64, 3), np.uint8), {"upscale": 0.0}, "upscale"),
            (np.zeros((64, 64, 3), np.uint8), {"upscale": math.nan}, "upscale"),
            (np.zeros((64, 64, 3), np.uint8), {"scale": 1.0}, "scale"),
            (np.zeros((64, 64, 3), np.uint8), {"win_stride": 0}, "win_stride"),
            (np.zeros((64, 64, 3), np.uint8), {"win_stride": 4.5}, "win_stride"),
            (np.zeros((64, 64, 3), np.uint8), {"nms_iou": 0.0}, "nms_iou"),
            (np.zeros((64, 64, 3), np.uint8), {"min_score": math.inf}, "min_score"),
        ],
    )
    def test_bad_arguments_are_named(self, image, opts, word):
        with pytest.raises(ValueError, match=word):
            detect_people(image, **opts)


class TestMissingExtra:
    def test_missing_opencv_is_one_line_naming_the_extra(self, monkeypatch):
        real_import = builtins.__import__

        def no_cv2(name, *args, **kwargs):
            if name == "cv2" or name.startswith("cv2."):
                raise ModuleNotFoundError("No module named 'cv2'")
            return real_import(name, *args, **kwargs)

        monkeypatch.setattr(builtins, "__import__", no_cv2)
        with pytest.raises(ImportError) as info:
            detect_people(np.zeros((128, 64, 3), np.uint8))
        msg = str(info.value)
        assert "\n" not in msg and "pip install 'sdca[detect]'" in msg


class TestNMS:
    def test_duplicates_are_removed_and_the_best_kept(self):
        # three near-copies of one person (IoU > 0.8 with each other), one other person apart
        boxes = np.array(
            [
                [10, 10, 40, 100, 0.7],
                [12, 11, 42, 101, 1.9],
                [11, 9, 41, 99, 0.3],
                [200, 50, 230, 140, 0.5],
            ],
            np.float32,
        )
        assert _iou_matrix(boxes[:3, :4], boxes[:3, :4]).min() > 0.8
        kept = nms(boxes, 0.45)
        np.testing.assert_array_equal(kept, boxes[[1, 3]])

    def test_overlap_at_or_below_the_threshold_is_kept(self):
        # two 10×10 boxes sharing a 5×10 strip: IoU = 50 / 150 = 1/3 exactly
        boxes = np.array([[0, 0, 10, 10, 2.0], [5, 0, 15, 10, 1.0]], np.float32)
        assert len(nms(boxes, 0.34)) == 2
        assert len(nms(boxes, 0.33)) == 1

    def test_matches_a_brute_force_greedy_reference(self):
        rng = np.random.default_rng(0)
        xy = rng.uniform(0, 100, (60, 2))
        wh = rng.uniform(5, 30, (60, 2))
        boxes = np.concatenate([xy, xy + wh, rng.uniform(0, 1, (60, 1))], 1)
        kept = nms(boxes, 0.3)
        # reference: repeatedly take the best remaining box and drop whatever overlaps it above 0.3
        rest = sorted(range(60), key=lambda i: -boxes[i, 4])
        ref = []
        while rest:
            i = rest.pop(0)
            ref.append(i)
            rest = [j for j in rest if _iou_matrix(boxes[[i], :4], boxes[[j], :4])[0, 0] <= 0.3]
        np.testing.assert_allclose(kept, boxes[ref].astype(np.float32))

    def test_empty_input(self):
        assert nms(np.zeros((0, 5)), 0.5).shape == (0, 5)


@needs_cv2
def test_the_detector_is_built_once():
    detect_people(np.zeros((128, 64, 3), np.uint8))
    first = hog_module._HOG
    detect_people(np.zeros((128, 64, 3), np.uint8))
    assert hog_module._HOG is first is not None


class TestDetHog:
    @pytest.mark.slow  # the render: 3–7 s on 2 busy cores
    def test_batch_images_come_back_as_the_uint8_image(self, near_render):
        from sdca_models.app.detectors.baseline import batch_images_uint8

        back = batch_images_uint8(_batch(near_render))
        assert back.shape == (1, 384, 512, 3) and back.dtype == np.uint8
        # normalise → de-normalise in float32 loses < 0.5 of a level: the rounding gives the original
        np.testing.assert_array_equal(back[0], near_render.image.transpose(1, 2, 0))

    @pytest.mark.slow  # the render: 3–7 s on 2 busy cores
    def test_a_box_at_a_persons_feet_lands_on_their_bev_point(self, near_render, monkeypatch):
        import sdca_models.app.detectors.hog as hog
        from sdca_models.app.detectors.baseline import det_hog_predictor

        j = int(np.argmax(near_render.feet_uv[:, 1] - near_render.head_uv[:, 1]))  # the tallest person
        fu, fv = near_render.feet_uv[j]
        seen = []

        def fake(image, **opts):
            seen.append((image.shape, image.dtype, opts["upscale"]))
            return np.array([[fu - 20, fv - 150, fu + 20, fv, 1.5]], np.float32)

        monkeypatch.setattr(hog, "detect_people", fake)
        bev = det_hog_predictor(sigma=5.0)(_batch(near_render))
        assert seen == [((384, 512, 3), np.uint8, 3.0)]
        assert bev.shape == (1, 1, 384, 512)
        # one person's mass (a Gaussian of σ = 5 px well inside the map sums to 1)
        assert float(bev.sum()) == pytest.approx(1.0, abs=0.02)
        # its peak at the generator's own world → BEV point of that person (to a pixel)
        peak = np.unravel_index(int(bev[0, 0].argmax()), bev.shape[-2:])
        np.testing.assert_allclose(peak[::-1], near_render.bev_uv[j], atol=1.0)

    @pytest.mark.slow  # the render: 3–7 s on 2 busy cores
    def test_scores_below_the_threshold_are_dropped(self, near_render, monkeypatch):
        import sdca_models.app.detectors.hog as hog
        from sdca_models.app.detectors.baseline import det_hog_predictor

        fu, fv = near_render.feet_uv[0]
        box = np.array([[fu - 20, fv - 150, fu + 20, fv, 0.3]], np.float32)
        monkeypatch.setattr(hog, "detect_people", lambda image, **opts: box)
        assert float(det_hog_predictor(score_threshold=0.5)(_batch(near_render)).sum()) == 0.0
        assert float(det_hog_predictor(score_threshold=0.2)(_batch(near_render)).sum()) > 0.9

    @needs_cv2
    @pytest.mark.slow  # the render: 3–7 s on 2 busy cores
    def test_the_real_detector_puts_people_in_the_bev(self, near_render):
        from sdca_models.app.detectors.baseline import det_hog_predictor

        bev = det_hog_predictor(upscale=1.0)(_batch(near_render))[0, 0].numpy()
        assert bev.sum() >= 0.5
        # the strongest BEV peak lies within 10 BEV px (σ = 5) of a true person
        peak = np.array(np.unravel_index(int(bev.argmax()), bev.shape)[::-1], float)
        assert np.linalg.norm(near_render.bev_uv - peak, axis=1).min() <= 10.0

    def test_missing_opencv_fails_at_the_call(self, monkeypatch):
        from sdca_models.app.detectors.baseline import det_hog_predictor

        real_import = builtins.__import__

        def no_cv2(name, *args, **kwargs):
            if name == "cv2":
                raise ModuleNotFoundError("No module named 'cv2'")
            return real_import(name, *args, **kwargs)

        monkeypatch.setattr(builtins, "__import__", no_cv2)
        with pytest.raises(ImportError, match=r"pip install 'sdca\[detect\]'"):
            det_hog_predictor()


class TestEvaluateCommand:
    """``sdca evaluate --baseline det-hog``: the row runs end to end; mistakes are one line, exit 2."""

    @needs_cv2
    def test_det_hog_row_runs(self, tiny_data, tmp_path, capsys):
        import json

        from sdca_models.app.cli import main

        out = tmp_path / "eval"
        argv = ["evaluate", "--data", str(tiny_data), "--baseline", "det-hog", "--max-images", "2"]
        assert main([*argv, "--out", str(out), "--quiet", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["baseline"] == "det-hog" and "HOG" in report["baseline_description"]
        assert (out / "metrics.json").is_file()

    def test_missing_opencv_is_one_line_and_writes_nothing(self, tiny_data, tmp_path, capsys, monkeypatch):
        from sdca_models.app.cli import main

        real_import = builtins.__import__

        def no_cv2(name, *args, **kwargs):
            if name == "cv2":
                raise ModuleNotFoundError("No module named 'cv2'")
            return real_import(name, *args, **kwargs)

        monkeypatch.setattr(builtins, "__import__", no_cv2)
        out = tmp_path / "eval"
        assert main(["evaluate", "--data", str(tiny_data), "--baseline", "det-hog", "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "pip install 'sdca[detect]'" in err and "--baseline det-hog" in err
        assert not out.exists()

    @pytest.mark.parametrize("value", ["0", "-1", "nan", "100"])
    def test_a_bad_upscale_is_named(self, tiny_data, tmp_path, capsys, value):
        from sdca_models.app.cli import main

        argv = ["evaluate", "--data", str(tiny_data), "--baseline", "det-hog", "--hog-upscale", value]
        assert main([*argv, "--out", str(tmp_path / "eval")]) == 2
        assert "--hog-upscale" in capsys.readouterr().err
