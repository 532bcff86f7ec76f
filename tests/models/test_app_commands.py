"""End-to-end checks of the analyst-facing commands: ``sdca demo`` and ``sdca analyze``."""

import csv
import json
import re

import h5py
import numpy as np
import pytest
import torch
from skimage import io

from sdca_models.app.cli import main
from sdca_models.network.bevnet import build_bevnet
from sdca_models.training.checkpoint import FORMAT, atomic_save


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    rc = main(
        [
            "demo",
            "--out",
            str(out),
            "--scenes",
            "1",
            "--images-per-scene",
            "2",
            "--image-height",
            "96",
            "--image-width",
            "128",
            "--pictures",
            "1",
            "--no-model",
            "--quiet",
        ]
    )
    assert rc == 0
    return out


def test_demo_outputs_agree_with_the_data(demo_run):
    out = demo_run
    summary = json.loads((out / "summary.json").read_text())
    images = json.loads((out / "images.json").read_text())
    assert summary["num_images"] == 2 == len(images)
    # Every annotated person whose BEV position lies inside the map is reported, at its world position.
    with h5py.File(out / "data" / "scene_000.h5") as f:
        for i, rep in enumerate(images):
            n = int(f["num_annotations"][i])
            bev = f["bev_coord"][i, :2, :n].T
            inside = (bev[:, 0] >= -0.5) & (bev[:, 0] < 127.5) & (bev[:, 1] >= -0.5) & (bev[:, 1] < 95.5)
            world = f["world_coord"][i, :2, :n].T[inside]
            got = np.array([[p["x_m"], p["y_m"]] for p in rep["people"]]).reshape(-1, 2)
            np.testing.assert_allclose(got, world, atol=1e-4)
            assert rep["num_people"] == int(inside.sum())
            d = np.linalg.norm(world[:, None] - world[None], axis=-1)
            close = (d < 1.5) & ~np.eye(len(world), dtype=bool)
            assert rep["num_in_violation"] == int(close.any(1).sum())
            assert len(rep["violating_pairs"]) == int(np.triu(close).sum())
    rows = list(csv.DictReader((out / "people.csv").open()))
    assert len(rows) == summary["num_people"]
    report = (out / "report.md").read_text()
    assert "cc-oracle" in report and "feet-oracle" in report
    assert len(list((out / "pictures").glob("*.png"))) == 1
    assert (out / "risk_histogram.png").stat().st_size > 5000


def test_demo_reuses_its_data(demo_run):
    before = (demo_run / "data" / "scene_000.h5").stat().st_mtime_ns
    assert main(["demo", "--out", str(demo_run), "--no-eval", "--pictures", "0", "--quiet"]) == 0
    assert (demo_run / "data" / "scene_000.h5").stat().st_mtime_ns == before


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    net = build_bevnet("bevnet-tiny")
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    atomic_save(
        {
            "format": FORMAT,
            "kind": "weights",
            "config": {},
            "model_config": net.config.to_dict(),
            "model": net.state_dict(),
            "progress": {},
        },
        path,
    )
    return path


def test_analyze_images(tmp_path, tiny_checkpoint, demo_run):
    with h5py.File(demo_run / "data" / "scene_000.h5") as f:
        img = np.transpose(f["image"][0], (1, 2, 0))
    png = tmp_path / "camera.png"
    io.imsave(png, img)
    out = tmp_path / "a"
    assert (
        main(
            [
                "analyze",
                str(png),
                "--checkpoint",
                str(tiny_checkpoint),
                "--size",
                "96",
                "128",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    rep = json.loads((out / "images.json").read_text())[0]
    assert rep["image"] == "camera.png"
    # the untrained pose branch predicts its initial pose (8 m, 0.6 rad)
    assert rep["camera_height_m"] == pytest.approx(8.0, abs=0.05)
    assert (out / "pictures" / "000_camera.png").exists()
    # a known pose is used as given, and images of another size are resized
    io.imsave(png, np.repeat(np.repeat(img, 2, 0), 2, 1))
    out2 = tmp_path / "b"
    assert (
        main(
            [
                "analyze",
                str(png),
                "--checkpoint",
                str(tiny_checkpoint),
                "--size",
                "96",
                "128",
                "--height",
                "5.5",
                "--pitch",
                "30",
                "--out",
                str(out2),
                "--quiet",
            ]
        )
        == 0
    )
    rep = json.loads((out2 / "images.json").read_text())[0]
    assert rep["camera_height_m"] == pytest.approx(5.5) and rep["camera_pitch_deg"] == pytest.approx(30.0)


def test_analyze_bad_input(tmp_path, tiny_checkpoint, capsys):
    assert main(["analyze", str(tmp_path / "x.png"), "--checkpoint", str(tmp_path / "none.pt")]) == 2
    assert "no such checkpoint file" in capsys.readouterr().err
    assert main(["analyze", "x.png", "--checkpoint", str(tiny_checkpoint), "--height", "3"]) == 2
    assert "give both --height and --pitch" in capsys.readouterr().err
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"not an image")
    assert (
        main(["analyze", str(bad), "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "o")]) == 2
    )
    assert "cannot read" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------
# Images of other pixel types, and user mistakes: one line on stderr, exit 2, no traceback.
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def grey_image(demo_run) -> np.ndarray:
    with h5py.File(demo_run / "data" / "scene_000.h5") as f:
        rgb = np.transpose(f["image"][0], (1, 2, 0)).astype(np.float64)
    return np.round(rgb.mean(-1)).astype(np.uint8)  # (96, 128) uint8


def test_sixteen_bit_images_are_rescaled(tmp_path, grey_image, tiny_checkpoint):
    from sdca_models.app.commands.analyze import _load_image

    png8, png16 = tmp_path / "grey8.png", tmp_path / "grey16.png"
    io.imsave(png8, grey_image, check_contrast=False)
    io.imsave(png16, grey_image.astype(np.uint16) * 257, check_contrast=False)  # 257 = 65535 / 255
    assert io.imread(png16).dtype == np.uint16 and int(io.imread(png16).max()) > 255
    want = np.repeat(grey_image[..., None], 3, axis=-1)
    np.testing.assert_array_equal(_load_image(png16, (96, 128)), want)
    np.testing.assert_array_equal(_load_image(png8, (96, 128)), want)
    # The whole analysis of the 16-bit file is the 8-bit file's.
    reps = []
    for png in (png8, png16):
        out = tmp_path / png.stem
        argv = ["analyze", str(png), "--checkpoint", str(tiny_checkpoint), "--size", "96", "128"]
        argv += ["--height", "6", "--pitch", "30", "--pictures", "0", "--out", str(out), "--quiet"]
        assert main(argv) == 0
        (rep,) = json.loads((out / "images.json").read_text())
        reps.append({k: v for k, v in rep.items() if k != "image"})
    assert reps[0] == reps[1]


@pytest.mark.parametrize(
    ("raw", "want"),
    [
        (np.array([[0.0, 0.5], [1.0, 0.25]]), [[0, 128], [255, 64]]),  # floats in [0, 1] times 255
        (np.array([[0, 65535], [257, 32896]], dtype=np.uint16), [[0, 255], [1, 128]]),
        (np.array([[False, True], [True, False]]), [[0, 255], [255, 0]]),
    ],
)
def test_pixel_types_scale_by_their_range(tmp_path, monkeypatch, raw, want):
    import skimage.io

    from sdca_models.app.commands.analyze import _load_image

    monkeypatch.setattr(skimage.io, "imread", lambda path: raw)
    got = _load_image(tmp_path / "x.tif", (2, 2))
    np.testing.assert_array_equal(got, np.repeat(np.asarray(want, dtype=np.uint8)[..., None], 3, -1))


@pytest.mark.parametrize(
    ("raw", "needle"),
    [
        (np.array([[0.0, 2.0]]), "values in [0, 1]"),
        (np.array([[-0.5, 0.5]]), "values in [0, 1]"),
        (np.array([[np.nan, 0.5]]), "values in [0, 1]"),
        (np.array([[0, 300]], dtype=np.int32), "int32"),
        (np.zeros((2, 2, 5), dtype=np.uint8), "grey, RGB or RGBA"),
    ],
)
def test_pixel_types_of_unknown_range_are_refused(tmp_path, monkeypatch, raw, needle):
    import skimage.io

    from sdca_models.app.cli import UsageError
    from sdca_models.app.commands.analyze import _load_image

    monkeypatch.setattr(skimage.io, "imread", lambda path: raw)
    with pytest.raises(UsageError, match=re.escape(needle)) as info:
        _load_image(tmp_path / "x.tif", (2, 2))
    assert "x.tif" in str(info.value)


def _one_line_usage_error(capsys, argv, *needles):
    """``main(argv)`` returns 2 with one stderr line naming ``needles`` (an exception fails the test)."""
    rc = main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"sdca {argv[0]}: "), err
    for needle in needles:
        assert needle in lines[0], err


ANALYZE_MISTAKES = {
    "negative height": (["--height", "-5", "--pitch", "30"], "--height"),
    "pitch above 90": (["--height", "5", "--pitch", "95"], "--pitch"),
    "zero pitch": (["--height", "5", "--pitch", "0"], "--pitch"),
    "NaN height": (["--height", "nan", "--pitch", "30"], "--height"),
    "inf pitch": (["--height", "5", "--pitch", "inf"], "--pitch"),
    "height alone": (["--height", "5"], "--pitch"),
    "size not a multiple of 8": (["--size", "100", "128"], "--size"),
    "zero size": (["--size", "0", "0"], "--size"),
    "size below the network's 32": (["--size", "16", "16"], "--size"),
    "zero fov": (["--fov", "0", "44"], "--fov"),
    "NaN fov": (["--fov", "57", "nan"], "--fov"),
    "fov 180": (["--fov", "180", "44"], "--fov"),
    "negative safe distance": (["--safe-distance", "-1"], "--safe-distance"),
    "NaN risk threshold": (["--risk-threshold", "nan"], "--risk-threshold"),
    "negative pictures": (["--pictures", "-1"], "--pictures"),
}


@pytest.mark.parametrize("case", list(ANALYZE_MISTAKES), ids=list(ANALYZE_MISTAKES))
def test_analyze_argument_mistakes(case, tmp_path, tiny_checkpoint, grey_image, capsys):
    extra, flag = ANALYZE_MISTAKES[case]
    png = tmp_path / "x.png"
    io.imsave(png, grey_image, check_contrast=False)
    argv = [
        "analyze",
        str(png),
        "--checkpoint",
        str(tiny_checkpoint),
        "--out",
        str(tmp_path / "o"),
        "--quiet",
    ]
    _one_line_usage_error(capsys, argv + extra, flag)
    assert not (tmp_path / "o").exists()


def test_analyze_file_mistakes(tmp_path, tiny_checkpoint, grey_image, capsys, monkeypatch):
    png = tmp_path / "x.png"
    io.imsave(png, grey_image, check_contrast=False)
    ckpt = str(tiny_checkpoint)
    base = ["--size", "96", "128", "--quiet"]
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    _one_line_usage_error(
        capsys, ["analyze", str(png), "--checkpoint", ckpt, "--out", str(a_file), *base], "--out"
    )
    assert a_file.read_text() == "mine"
    under = str(a_file / "sub")
    _one_line_usage_error(capsys, ["analyze", str(png), "--checkpoint", ckpt, "--out", under, *base], "--out")
    out = str(tmp_path / "o")
    missing = str(tmp_path / "none.pt")
    _one_line_usage_error(
        capsys, ["analyze", str(png), "--checkpoint", missing, "--out", out, *base], "--checkpoint"
    )
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"PK\x03\x04 not a zip")
    _one_line_usage_error(
        capsys, ["analyze", str(png), "--checkpoint", str(corrupt), "--out", out, *base], "--checkpoint"
    )
    for bad in (tmp_path / "nothing.png", tmp_path):
        _one_line_usage_error(
            capsys, ["analyze", str(png), str(bad), "--checkpoint", ckpt, "--out", out, *base], str(bad)
        )
    broken = tmp_path / "broken.png"
    broken.write_bytes(png.read_bytes()[:200])  # a truncated PNG
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    for bad in (broken, empty):
        # the good image first: nothing is written when a later image cannot be read
        _one_line_usage_error(
            capsys, ["analyze", str(png), str(bad), "--checkpoint", ckpt, "--out", out, *base], bad.name
        )
        assert not (tmp_path / "o").exists()
    from PIL import Image

    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # 96 x 128 is then a "decompression bomb"
    _one_line_usage_error(
        capsys, ["analyze", str(png), "--checkpoint", ckpt, "--out", out, *base], "x.png", "large"
    )
    assert not (tmp_path / "o").exists()


DEMO_MISTAKES = {
    "no scenes": (["--scenes", "0"], "--scenes"),
    "negative images per scene": (["--images-per-scene", "-1"], "--images-per-scene"),
    "negative seed": (["--seed", "-1"], "--seed"),
    "height not a multiple of 8": (["--image-height", "100"], "--image-height"),
    "width below 32": (["--image-width", "16"], "--image-width"),
    "negative camera height": (["--height", "-2"], "--height"),
    "NaN pitch": (["--pitch", "nan"], "--pitch"),
    "pitch above 90": (["--pitch", "120"], "--pitch"),
    "negative pictures": (["--pictures", "-1"], "--pictures"),
    "predicted pose without a model": (["--predicted-pose", "--no-model"], "--predicted-pose"),
    "no model and a checkpoint": (["--no-model", "--checkpoint", "{tmp}/none.pt"], "--no-model"),
    "missing checkpoint": (["--checkpoint", "{tmp}/none.pt"], "--checkpoint"),
    "garbage checkpoint": (["--checkpoint", "{tmp}/garbage.pt"], "--checkpoint"),
    "out is a file": (["--out", "{tmp}/a_file"], "--out"),
}


@pytest.mark.parametrize("case", list(DEMO_MISTAKES), ids=list(DEMO_MISTAKES))
def test_demo_argument_mistakes(case, tmp_path, capsys):
    extra, flag = DEMO_MISTAKES[case]
    (tmp_path / "a_file").write_text("mine")
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    argv = ["demo", "--out", str(tmp_path / "o"), "--scenes", "1", "--images-per-scene", "1"]
    argv += ["--image-height", "64", "--image-width", "64", "--no-eval", "--pictures", "0", "--quiet"]
    _one_line_usage_error(capsys, argv + [a.format(tmp=tmp_path) for a in extra], flag)
    assert not (tmp_path / "o").exists() and (tmp_path / "a_file").read_text() == "mine"


def test_demo_with_unreadable_data(tmp_path, capsys):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "splits.json").write_text("{}")  # data the demo did not write, without scenes
    argv = ["demo", "--out", str(tmp_path), "--no-eval", "--pictures", "0", "--quiet"]
    _one_line_usage_error(capsys, argv, "--out", "--regenerate")


@pytest.mark.parametrize(
    ("extra", "flag"),
    [(["--preset", "nope"], "--preset"), (["--feet-only", "--head-only"], "--feet-only")],
)
def test_model_info_mistakes(extra, flag, capsys):
    _one_line_usage_error(capsys, ["model-info", *extra], flag)
    assert capsys.readouterr().out == ""
