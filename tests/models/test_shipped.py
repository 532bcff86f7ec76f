"""The shipped BEV-Net (sdca_models.app.shipped): its digest, its loading, its recipe, its claim, and the
commands that fall back to it (``sdca demo``, ``sdca analyze`` without ``--checkpoint``)."""

import csv
import hashlib
import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from skimage import io

from sdca_models.app import shipped
from sdca_models.app.cli import main, model_image_size
from sdca_models.network.bevnet import BEVNet

ROOT = Path(__file__).resolve().parents[2]


def _manifest() -> dict:
    return json.loads(shipped.MANIFEST.read_text())


def test_the_shipped_file_has_the_digest_written_in_the_code():
    digest = hashlib.sha256(shipped.WEIGHTS.read_bytes()).hexdigest()  # independent of sha256_of's chunks
    assert digest == shipped.SHA256 == _manifest()["sha256"]
    assert shipped.sha256_of(shipped.WEIGHTS) == digest
    assert _manifest()["bytes"] == shipped.WEIGHTS.stat().st_size < 20e6  # "a few MB"


def test_the_shipped_model_loads_only_with_weights_only(monkeypatch):
    seen = []
    real = torch.load

    def spy(*a, **kw):
        seen.append(kw.get("weights_only"))
        return real(*a, **kw)

    monkeypatch.setattr(torch, "load", spy)
    model, ckpt = shipped.load_shipped_model()
    assert seen and all(w is True for w in seen)
    assert isinstance(model, BEVNet) and not model.training
    assert ckpt["kind"] == "weights" and "optimizer" not in ckpt
    assert model_image_size(ckpt) == tuple(_manifest()["image_size"]) == (192, 256)
    assert sum(p.numel() for p in model.parameters()) == _manifest()["parameters"]
    out = model(torch.zeros(1, 3, 192, 256))
    assert out["bev_map"].shape == (1, 1, 192, 256) and bool(torch.isfinite(out["bev_map"]).all())


@pytest.mark.parametrize("damage", ["one flipped byte", "truncated", "missing"])
def test_a_damaged_shipped_file_is_refused_in_one_line(tmp_path, monkeypatch, damage):
    bad = tmp_path / "bevnet-shipped.pt"
    if damage != "missing":
        data = bytearray(shipped.WEIGHTS.read_bytes())
        if damage == "one flipped byte":
            data[len(data) // 2] ^= 0x01
        else:
            data = data[: len(data) // 3]
        bad.write_bytes(bytes(data))
    monkeypatch.setattr(shipped, "WEIGHTS", bad)
    with pytest.raises(shipped.ShippedModelError) as exc:
        shipped.load_shipped_model()
    msg = str(exc.value)
    assert str(bad) in msg and "\n" not in msg
    assert ("missing" in msg) if damage == "missing" else ("SHA-256" in msg)


def test_analyze_with_a_damaged_shipped_file_exits_2_and_writes_nothing(tmp_path, monkeypatch, capsys):
    bad = tmp_path / "bevnet-shipped.pt"
    data = bytearray(shipped.WEIGHTS.read_bytes())
    data[100] ^= 0xFF
    bad.write_bytes(bytes(data))
    monkeypatch.setattr(shipped, "WEIGHTS", bad)
    png = tmp_path / "cam.png"
    io.imsave(png, np.full((48, 64, 3), 128, np.uint8), check_contrast=False)
    out = tmp_path / "out"
    assert main(["analyze", str(png), "--out", str(out), "--quiet"]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and str(bad) in err[0] and "Traceback" not in err[0]
    assert not out.exists()


def test_the_recipe_in_the_repository_is_the_shipped_run():
    """``sdca train configs/bevnet-shipped.toml`` reproduces the shipped model: the checkpoint's resolved
    config is the file's, setting for setting."""
    from sdca_models.training.config import config_from_dict, config_to_dict, read_config_file

    want = config_to_dict(config_from_dict(read_config_file(ROOT / "configs" / "bevnet-shipped.toml")))
    _, ckpt = shipped.load_shipped_model()

    def resolved(d: dict) -> dict:  # settings added since the run take their defaults
        return config_to_dict(config_from_dict(d))

    # Every setting the run recorded is the file's, and the file's resolved config is the run's.
    assert all(ckpt["config"][k] == want[k] for k in ckpt["config"] if k != "model")
    assert all(v == want["model"][k] for k, v in ckpt["config"]["model"].items())
    assert resolved(ckpt["config"]) == want
    m = _manifest()["training"]
    assert resolved(m["config"]) == want and m["data_seed"] == want["synth"]["seed"]
    assert m["command"] == "sdca train configs/bevnet-shipped.toml"
    model_md = (ROOT / "docs" / "model.md").read_text()
    assert m["command"] in model_md and m["data_command"] in model_md


def test_the_shipped_model_beats_the_papers_cc_oracle_on_its_test_split():
    """The recorded test-split scores (tools/ship_model.py, docs/model.md): BEV-Net with its own predicted
    pose against the paper's CC oracle (GT head map and GT pose, count renormalised in the ROI)."""
    test = _manifest()["test"]
    s = test["scores"]
    assert test["images"] >= 400
    net, cc = s["bevnet-shipped"], s["cc-oracle"]
    assert net["Chamfer D (m)"] < cc["Chamfer D (m)"]
    assert net["Local risk IoU %"] > cc["Local risk IoU %"]
    doc = (ROOT / "docs" / "model.md").read_text()
    assert f"{net['Chamfer D (m)']:.2f}" in doc and f"{cc['Chamfer D (m)']:.2f}" in doc
    # the paired per-image differences behind the means: the IoU gain is clear of zero; the Chamfer gain
    # is a mean below zero whose interval the docs report as including zero
    paired = test["paired"]["cc-oracle"]
    assert paired["risk_iou_pct"]["ci95"][0] > 0
    lo, hi = paired["chamfer_m"]["ci95"]
    assert paired["chamfer_m"]["mean_difference"] < 0 and lo < 0
    assert ("not significant" in doc) == (hi > 0)


# ---------------------------------------------------------------------------------------------------------
# The commands that use it.
# ---------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def shipped_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("shipped-demo")
    argv = ["demo", "--out", str(out), "--scenes", "1", "--images-per-scene", "2", "--pictures", "1"]
    assert main([*argv, "--quiet"]) == 0
    return out


def test_the_demo_runs_the_shipped_model_beside_the_truth(shipped_demo):
    out = shipped_demo
    with h5py.File(out / "data" / "scene_000.h5") as f:
        assert f["image"].shape[-2:] == (192, 256)  # the model's resolution
        truth = json.loads((out / "truth" / "images.json").read_text())
        for i, rep in enumerate(truth):  # the truth is the annotated people, at their world positions
            n = int(f["num_annotations"][i])
            bev = f["bev_coord"][i, :2, :n].T
            inside = (bev[:, 0] >= -0.5) & (bev[:, 0] < 255.5) & (bev[:, 1] >= -0.5) & (bev[:, 1] < 191.5)
            got = np.array([[p["x_m"], p["y_m"]] for p in rep["people"]]).reshape(-1, 2)
            np.testing.assert_allclose(got, f["world_coord"][i, :2, :n].T[inside], atol=1e-4)
    model = json.loads((out / "images.json").read_text())
    assert [r["image"] for r in model] == [r["image"] for r in truth]
    report = (out / "report.md").read_text()
    assert "analysed by BEV-Net (shipped)" in report and "seed 1" in report
    assert "## Per image: ground truth / model" in report
    for r, t in zip(model, truth, strict=True):  # each row: true / predicted counts
        assert f"| {t['num_people']} / {r['num_people']} |" in report
    rows = {line.split("|")[1].strip() for line in report.splitlines() if line.startswith("| ")}
    assert {"BEV-Net (shipped)", "BEV-Net (shipped), true pose", "cc-oracle", "det-pseudo"} <= rows
    pictures = sorted(p.name for p in (out / "pictures").glob("*.png"))
    assert len(pictures) == 2 and any(p.endswith("_vs_truth.png") for p in pictures)
    assert "Warning" not in report


def test_the_demo_warns_when_its_scenes_are_the_training_scenes(tmp_path, capsys):
    argv = ["demo", "--out", str(tmp_path / "d"), "--scenes", "1", "--images-per-scene", "1", "--seed", "0"]
    assert main([*argv, "--pictures", "0", "--no-eval", "--quiet"]) == 0
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "training data" in err[0]
    assert "training data" in (tmp_path / "d" / "report.md").read_text()


def test_analyze_without_a_checkpoint_uses_the_shipped_model_and_says_so_once(tmp_path, shipped_demo, capsys):
    with h5py.File(shipped_demo / "data" / "scene_000.h5") as f:
        img = np.transpose(f["image"][0], (1, 2, 0))
    for k in range(2):
        io.imsave(tmp_path / f"cam{k}.png", img)
    out = tmp_path / "a"
    assert main(["analyze", str(tmp_path / "cam0.png"), str(tmp_path / "cam1.png"), "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert err.count("synthetic scenes only") == 1
    report = (out / "report.md").read_text()
    assert "the shipped BEV-Net" in report and "synthetic scenes only" in report and "192x256" in report
    reps = json.loads((out / "images.json").read_text())
    assert len(reps) == 2 and reps[0]["num_people"] == reps[1]["num_people"]  # same image, same answer
    # the model predicts the pose: a plausible camera of the synthetic range, not the initial guess
    assert 2.0 < reps[0]["camera_height_m"] < 17.0


@pytest.mark.slow
def test_the_wheel_carries_the_shipped_model(tmp_path):
    """An installed copy finds the model without the repository: the wheel holds the file, byte for byte."""
    import subprocess
    import sys
    import zipfile

    pytest.importorskip("setuptools")  # the build backend, offline (no build isolation)
    cmd = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation"]
    subprocess.run([*cmd, "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True, timeout=300)
    (wheel,) = tmp_path.glob("sdca-*.whl")
    with zipfile.ZipFile(wheel) as z:
        data = z.read("sdca_models/app/weights/bevnet-shipped.pt")
        manifest = json.loads(z.read("sdca_models/app/weights/bevnet-shipped.json"))
    assert hashlib.sha256(data).hexdigest() == shipped.SHA256 == manifest["sha256"]


def test_a_video_is_analysed_by_the_model_with_one_pose_for_all_frames(tmp_path, shipped_demo):
    """``sdca analyze clip.mp4 --every 1`` (no detector): the model's per-frame pose predictions pooled by
    their median into one camera, every frame analysed with it, and a time series."""
    av = pytest.importorskip("av")
    from sdca_models.app.commands.analyze import _normalise
    from sdca_models.app.video import read_frames
    from sdca_models.data import IMAGENET_MEAN, IMAGENET_STD

    with h5py.File(shipped_demo / "data" / "scene_000.h5") as f:
        shots = [np.ascontiguousarray(np.transpose(f["image"][i], (1, 2, 0))) for i in range(2)]
    path = tmp_path / "clip.mp4"
    codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=2)
        stream.width, stream.height, stream.pix_fmt = 256, 192, "yuv420p"
        for i in range(6):  # 3 s: shot 0, 1, 0
            frame = av.VideoFrame.from_ndarray(shots[(i // 2) % 2], format="rgb24")
            for packet in stream.encode(frame):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    out = tmp_path / "o"
    assert main(["analyze", str(path), "--every", "1", "--pictures", "1", "--out", str(out), "--quiet"]) == 0
    ts = list(csv.DictReader((out / "timeseries.csv").open()))
    assert [float(r["time_s"]) for r in ts] == pytest.approx([0.0, 1.0, 2.0], abs=0.01)
    assert (out / "timeseries.png").is_file()
    # the pose: the median of the model's own predictions on the decoded frames, for every frame
    model, _ = shipped.load_shipped_model()
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    with torch.no_grad():
        frames = [f for _, f in read_frames(path, 1)]
        poses = torch.stack([torch.cat(model.pose(_normalise(f, mean, std))) for f in frames])
    h, p = poses.median(0).values.tolist()
    reps = json.loads((out / "images.json").read_text())
    assert len(reps) == 3
    for r in reps:
        assert r["camera_height_m"] == pytest.approx(h, abs=1e-3)
        assert r["camera_pitch_deg"] == pytest.approx(math.degrees(p), abs=1e-2)
    assert reps[0]["num_people"] == reps[2]["num_people"]  # the same shot, the same answer
    assert "median" in (out / "report.md").read_text()
