"""End-to-end checks of the analyst-facing commands: ``sdca demo`` and ``sdca analyze``."""

import csv
import json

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
