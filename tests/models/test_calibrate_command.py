"""``sdca calibrate``: the CSV readers, the calibration file, the pictures, the commands end to end."""

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from skimage import io

import sdca_geom as g
from sdca_models.app.calibration_file import load_calibration, read_ground_points_csv, read_pairs_csv
from sdca_models.app.cli import UsageError, main

SCENES = Path(__file__).resolve().parents[3] / "shared" / "data" / "cityuhk-x-bev-annotations"
SCENE = SCENES / "scene_040.csv"
KEYS = {
    "format", "method", "height_m", "pitch_deg", "height_sd_m", "pitch_sd_deg", "correlation", "fu", "fv",
    "uc", "vc", "image_size", "head_height_m", "n_pairs", "n_inliers", "rms_px", "warnings",
}  # fmt: skip


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def scene_subset(tmp_path_factory):
    """The first 6 images of a shared real scene, unchanged rows (a subset keeps the test fast)."""
    if not SCENE.exists():
        pytest.skip(f"{SCENE} is not available")
    with SCENE.open(newline="") as fh:
        rows = list(csv.reader(fh))
    keep, seen = [rows[0]], []
    for r in rows[1:]:
        if r[1] not in seen:
            seen.append(r[1])
        if len(seen) > 6:
            break
        keep.append(r)
    path = tmp_path_factory.mktemp("scene") / "scene_subset.csv"
    with path.open("w", newline="") as fh:
        csv.writer(fh).writerows(keep)
    return path, keep


# -- CSV readers --------------------------------------------------------------------------------


def test_reads_the_cityuhk_csv(scene_subset):
    path, rows = scene_subset
    body = rows[1:]
    valid = [r for r in body if r[4] == "Valid"]
    p = read_pairs_csv(path)
    assert p.kind == "cityuhk" and p.n == len(valid) and p.skipped == len(body) - len(valid)
    r0 = valid[0]
    row, col = (float(x) for x in r0[2].strip("()").split(","))
    assert p.head[0].tolist() == [col, row]  # "(row, col)" → (u, v)
    assert p.lines[0] == 2 + body.index(r0)
    assert len(p.images) == 6
    assert read_pairs_csv(path, all_types=True).n == len(body)


def test_reads_the_plain_csv(tmp_path):
    f = write(
        tmp_path / "p.csv",
        "image,head_u,head_v,feet_u,feet_v\na.png,10,20,11,80.5\nb.png,5,6,7,8\na.png,1,2,3,4\n",
    )
    p = read_pairs_csv(f)
    assert p.kind == "plain" and p.images == ["a.png", "b.png"]
    np.testing.assert_array_equal(p.head, [[10, 20], [5, 6], [1, 2]])
    np.testing.assert_array_equal(p.feet, [[11, 80.5], [7, 8], [3, 4]])
    np.testing.assert_array_equal(p.image, [0, 1, 0])


@pytest.mark.parametrize(
    "text, line, match",
    [
        (
            'url,source,head,feet,type\nx,a.jpg,"(1, 2)","(3, 4)",Valid\nx,a.jpg,"(1; 2)","(3, 4)",Valid\n',
            3,
            "'head'",
        ),
        ('url,source,head,feet,type\nx,a.jpg,"(1, 2)","(3, 4)",Maybe\n', 2, "'type'"),
        ('url,source,head,feet,type\nx,,"(1, 2)","(3, 4)",Valid\n', 2, "'source' is empty"),
        ('url,source,head,feet,type\nx,a.jpg,"(1, 2)"\n', 2, "fields"),
        ("image,head_u,head_v,feet_u,feet_v\na,1,2,3,4\na,1,x,3,4\n", 3, "'head_v'"),
        ("image,head_u,head_v,feet_u,feet_v\na,1,2,3,nan\n", 2, "'feet_v'"),
        ("name,hu,hv\na,1,2\n", 1, "expected the CityUHK-X-BEV columns"),
    ],
)
def test_bad_pairs_name_file_and_line(tmp_path, text, line, match):
    f = write(tmp_path / "bad.csv", text)
    with pytest.raises(UsageError, match=match) as e:
        read_pairs_csv(f)
    assert f"{f}, line {line}:" in str(e.value)


def test_estimation_only_file_says_how_to_include_them(tmp_path):
    f = write(tmp_path / "e.csv", 'url,source,head,feet,type\nx,a.jpg,"(1, 2)","(3, 4)",Estimation\n')
    with pytest.raises(UsageError, match="--all-types"):
        read_pairs_csv(f)


def test_ground_points_csv(tmp_path):
    f = write(tmp_path / "g.csv", "u,v,x_m,y_m\n1,2,3,4\n5,6,7.5,-8\n")
    gp = read_ground_points_csv(f)
    np.testing.assert_array_equal(gp.uv, [[1, 2], [5, 6]])
    np.testing.assert_array_equal(gp.xy, [[3, 4], [7.5, -8]])
    with pytest.raises(UsageError, match=r"line 3: column 'x_m'"):
        read_ground_points_csv(write(tmp_path / "h.csv", "u,v,x_m,y_m\n1,2,3,4\n5,6,inf,8\n"))
    with pytest.raises(UsageError, match="missing column"):
        read_ground_points_csv(write(tmp_path / "i.csv", "u,v,x\n1,2,3\n"))
    with pytest.raises(UsageError, match="cannot open"):
        read_ground_points_csv(tmp_path / "none.csv")


# -- the commands -------------------------------------------------------------------------------


@pytest.mark.slow
def test_head_feet_on_a_real_scene(tmp_path, scene_subset, capsys):
    path, _ = scene_subset
    out = tmp_path / "calib.json"
    rc = main(
        [
            "calibrate",
            "head-feet",
            str(path),
            "--image-size",
            "1536",
            "2048",
            "--per-image",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    d = json.loads(out.read_text())
    assert KEYS <= d.keys()
    assert d["format"] == "sdca-calibration/1" and d["method"] == "head-feet"
    assert d["image_size"] == [1536, 2048] and d["head_height_m"] == 1.60  # head centres by default
    assert d["fu"] == pytest.approx(g.focal_from_fov(2048, 57.7)) and d["uc"] == 1024
    assert d["n_pairs"] == read_pairs_csv(path).n and 0 < d["n_inliers"] <= d["n_pairs"]
    assert 0.5 < d["height_m"] < 100 and 0 < d["pitch_deg"] < 90
    assert 0 < d["height_sd_m"] < 1 and 0 < d["pitch_sd_deg"] < 5
    assert len(d["per_image"]) == 6 and d["per_image_spread"]["n_images"] == 6
    assert d["covariance"].startswith("cluster-robust (6 images)")  # the file's images are the clusters
    # The heads the file's calibration predicts from the feet lie near the annotated heads.
    pairs = read_pairs_csv(path)
    cal = load_calibration(out)
    pred = g.predict_heads(cal, torch.from_numpy(pairs.feet)).numpy()
    rel = np.linalg.norm(pred - pairs.head, axis=1) / np.linalg.norm(pairs.feet - pairs.head, axis=1)
    assert np.median(rel) < 0.1
    png = out.with_suffix(".png")
    assert png.exists() and io.imread(png).ndim == 3
    assert "height" in capsys.readouterr().out


@pytest.mark.slow
def test_calibrate_and_analyze_self_calibrate_agree_by_default(tmp_path, capsys):
    # One head-height prior for head/feet points (head centres, 1.60 m): sdca calibrate head-feet and
    # sdca analyze --points --self-calibrate fit the same camera from the same plain CSV by default (they
    # used to assume 1.75 m and 1.60 m: heights in the ratio 1.75 / 1.60).
    rng = np.random.default_rng(14)
    H, W = 384, 512
    fu, fv = W / (2 * math.tan(math.radians(57.7) / 2)), H / (2 * math.tan(math.radians(44.6) / 2))
    h, th = 6.0, math.radians(30.0)
    s, c = math.sin(th), math.cos(th)

    def project(x, y, z):  # the pinhole model of docs/geometry.md, in numpy
        X, Y, Z = -y, -x * s + (h - z) * c, x * c + (h - z) * s
        return np.stack([fu * X / Z + W / 2, fv * Y / Z + H / 2], -1)

    n = 36
    x, y = rng.uniform(7.0, 20.0, n), rng.uniform(-3.0, 3.0, n)
    head = project(x, y, 1.60 + 0.07 * rng.standard_normal(n)) + 0.5 * rng.standard_normal((n, 2))
    feet = project(x, y, 0.0) + 0.5 * rng.standard_normal((n, 2))
    lines = ["image,head_u,head_v,feet_u,feet_v"]
    rows = np.concatenate([head, feet], 1)
    lines += [f"f{k % 6}.png," + ",".join(f"{q:.4f}" for q in r) for k, r in enumerate(rows)]
    src = write(tmp_path / "hf.csv", "\n".join(lines) + "\n")
    size = ["--image-size", str(H), str(W)]
    assert main(["calibrate", "head-feet", str(src), *size, "--out", str(tmp_path / "c.json")]) == 0
    out = tmp_path / "analysis"
    argv = ["analyze", "--points", str(src), "--self-calibrate", *size, "--pictures", "0", "--quiet"]
    assert main([*argv, "--out", str(out)]) == 0
    capsys.readouterr()
    a = json.loads((tmp_path / "c.json").read_text())
    b = json.loads((out / "calibration.json").read_text())
    assert a["head_height_m"] == b["head_height_m"] == 1.60
    for key in ("height_m", "pitch_deg", "height_sd_m", "pitch_sd_deg", "correlation", "rms_px", "fu", "fv"):
        assert a[key] == pytest.approx(b[key], rel=1e-9, abs=1e-12), key
    assert (a["n_pairs"], a["n_inliers"]) == (b["n_pairs"], b["n_inliers"]) and a["n_pairs"] == n
    assert a["height_m"] == pytest.approx(h, rel=0.05) and a["pitch_deg"] == pytest.approx(30.0, abs=1.0)
    with pytest.raises(SystemExit):
        main(["calibrate", "head-feet", "--help"])
    assert "default 1.60: head centres" in " ".join(capsys.readouterr().out.split())


def test_head_feet_bad_input_exits_2(tmp_path, scene_subset, capsys):
    path, _ = scene_subset
    out = tmp_path / "c.json"
    assert main(["calibrate", "head-feet", str(path), "--image-size", "384", "512", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{path}, line" in err and "far outside" in err and not out.exists()
    bad = write(tmp_path / "bad.csv", "image,head_u,head_v,feet_u,feet_v\na,1,2,3,4\na,1,x,3,4\n")
    assert main(["calibrate", "head-feet", str(bad), "--image-size", "384", "512", "--out", str(out)]) == 2
    assert f"{bad}, line 3" in capsys.readouterr().err
    argv = ["calibrate", "head-feet", str(path), "--image-size", "1536", "2048", "--out", str(out)]
    assert main([*argv, "--head-height", "-1"]) == 2
    assert "--head-height" in capsys.readouterr().err
    assert main([*argv, "--fov", "0", "40"]) == 2
    assert "--fov" in capsys.readouterr().err
    assert main([*argv, "--focal", "-5", "100"]) == 2
    assert "--focal" in capsys.readouterr().err
    same = ["calibrate", "head-feet", str(bad), "--image-size", "384", "512", "--out", str(bad)]
    assert main(same) == 2
    assert "is an input file" in capsys.readouterr().err
    assert bad.read_text().startswith("image,head_u")  # the user's file is untouched
    model = ["calibrate", "model", str(path), "--checkpoint", str(tmp_path / "none.pt"), "--out", str(out)]
    assert main(model) == 2
    assert "--checkpoint" in capsys.readouterr().err


def test_ground_points_command_on_an_image(tmp_path):
    h, th = 5.5, math.radians(28.0)
    cam = g.GroundCamera.create(h, th, 300.0, 310.0, 150.0, 130.0)  # not the default intrinsics
    world = torch.tensor(
        [[[6.0, 2.0], [9.0, -3.0], [15.0, 4.0], [12.0, 0.0], [7.0, -1.0]]], dtype=torch.float64
    )
    uv, _ = cam.to(torch.float64).world_to_image(world)
    # a floor plan: rotated by 30° and shifted
    c, s = math.cos(0.5236), math.sin(0.5236)
    plan = world[0] @ torch.tensor([[c, s], [-s, c]], dtype=torch.float64) + torch.tensor(
        [3.0, 40.0], dtype=torch.float64
    )
    rows = "\n".join(f"{u},{v},{x},{y}" for (u, v), (x, y) in zip(uv[0].tolist(), plan.tolist(), strict=True))
    pts = write(tmp_path / "points.csv", "u,v,x_m,y_m\n" + rows + "\n")
    img = tmp_path / "frame.png"
    io.imsave(img, np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8))
    out = tmp_path / "gp.json"
    argv = [
        "calibrate",
        "ground-points",
        str(pts),
        "--image-size",
        "240",
        "320",
        "--image",
        str(img),
        "--focal",
        "300",
        "310",
        "--principal",
        "150",
        "130",
        "--out",
        str(out),
        "--quiet",
    ]
    assert main(argv) == 0
    d = json.loads(out.read_text())
    assert d["method"] == "ground-points" and d["n_pairs"] == 5
    assert (d["fu"], d["fv"], d["uc"], d["vc"]) == (300, 310, 150, 130)
    assert d["height_m"] == pytest.approx(h, rel=1e-6) and d["pitch_deg"] == pytest.approx(28.0, abs=1e-5)
    assert io.imread(out.with_suffix(".png")).ndim == 3


@pytest.mark.slow
def test_model_command(tmp_path):
    from sdca_models.network.bevnet import build_bevnet
    from sdca_models.training.checkpoint import FORMAT, atomic_save

    torch.manual_seed(0)
    net = build_bevnet("bevnet-tiny")
    ckpt = tmp_path / "tiny.pt"
    atomic_save(
        {
            "format": FORMAT,
            "kind": "weights",
            "config": {},
            "model_config": net.config.to_dict(),
            "model": net.state_dict(),
            "progress": {},
        },
        ckpt,
    )
    frames = []
    for i in range(3):
        f = tmp_path / f"f{i}.png"
        io.imsave(f, np.random.default_rng(i).integers(0, 255, (64, 96, 3), dtype=np.uint8))
        frames.append(str(f))
    out = tmp_path / "m.json"
    assert (
        main(
            [
                "calibrate",
                "model",
                *frames,
                "--checkpoint",
                str(ckpt),
                "--size",
                "64",
                "96",
                "--out",
                str(out),
                "--quiet",
            ]
        )
        == 0
    )
    d = json.loads(out.read_text())
    assert d["method"] == "model" and d["n_pairs"] == 3 and d["image_size"] == [64, 96]
    net.eval()
    with torch.no_grad():
        from sdca_models.data import IMAGENET_MEAN, IMAGENET_STD

        mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
        std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
        hs = []
        for f in frames:
            x = ((torch.from_numpy(io.imread(f)).permute(2, 0, 1).float() / 255 - mean) / std)[None]
            hs.append(float(net.pose(x)[0][0]))
    assert d["height_m"] == pytest.approx(float(np.median(hs)), rel=1e-5)
    assert out.with_suffix(".png").exists()


# -- the calibration file -----------------------------------------------------------------------


def test_load_calibration_errors_name_the_file_and_key(tmp_path):
    good = g.Calibration(
        height=6.0, pitch=0.5, covariance=torch.eye(2, dtype=torch.float64) * 1e-4, fu=400.0, fv=410.0,
        uc=256.0, vc=192.0, image_size=(384, 512),
    ).to_dict()  # fmt: skip
    f = write(tmp_path / "c.json", json.dumps(good))
    cal = load_calibration(f)
    assert cal.height == 6.0 and cal.camera((192, 256)).fu.item() == pytest.approx(200.0)
    with pytest.raises(UsageError, match=r"c2.json, line 1: not valid JSON"):
        load_calibration(write(tmp_path / "c2.json", "{"))
    with pytest.raises(UsageError, match=r"c3.json: pitch_deg"):
        load_calibration(write(tmp_path / "c3.json", json.dumps({**good, "pitch_deg": -3})))
    with pytest.raises(UsageError, match="cannot read"):
        load_calibration(tmp_path / "none.json")
