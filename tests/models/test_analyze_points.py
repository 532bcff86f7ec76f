"""``sdca analyze --points`` end to end, the people CSV, ``pairs.csv``'s uncertainty, and their refusals.

Inputs are made by projecting known world points with a known camera in plain numpy (the pinhole model of
docs/geometry.md written out independently of ``sdca_geom``); the reported metres, pairs, distance sd and
``p_closer`` are checked against that world truth, a numpy back-projection and Monte Carlo over the pose.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import sdca_geom as g
from sdca_models.app import analytics as A
from sdca_models.app import points_analysis as PA
from sdca_models.app.cli import main
from tests.models import test_app_commands as _commands

tiny_checkpoint = _commands.tiny_checkpoint  # the untrained bevnet-tiny checkpoint fixture
demo_run = _commands.demo_run  # a small sdca demo run (the synthetic scenes' true poses)

F64 = torch.float64
SIZE = (480, 640)
FOV = (57.7, 44.6)


def _intrinsics(size=SIZE, fov=FOV):
    H, W = size
    fu = W / (2 * math.tan(math.radians(fov[0]) / 2))
    fv = H / (2 * math.tan(math.radians(fov[1]) / 2))
    return fu, fv, W / 2, H / 2


def _project(xy, h, pitch, K, z=0.0):
    """World ``(x forward, y left, z up)`` → pixels; camera at ``(0, 0, h)`` pitched ``pitch`` rad down."""
    fu, fv, uc, vc = K
    x, y = np.asarray(xy, dtype=np.float64).T
    z = np.broadcast_to(np.asarray(z, dtype=np.float64), x.shape)
    s, c = math.sin(pitch), math.cos(pitch)
    X = -y  # optical right = world -y
    Y = -x * s - (z - h) * c  # optical down
    Z = x * c - (z - h) * s  # optical forward
    return np.stack([uc + fu * X / Z, vc + fv * Y / Z], -1)


def _backproject(uv, h, pitch, K):
    """Pixels → ground points, vectorised over poses: ``h``, ``pitch`` broadcast against the points."""
    fu, fv, uc, vc = K
    uv = np.asarray(uv, dtype=np.float64)
    a = (uv[..., 0] - uc) / fu
    b = (uv[..., 1] - vc) / fv
    s, c = np.sin(pitch), np.cos(pitch)
    t = h / (s + b * c)
    return np.stack([t * (c - b * s), -t * a], -1)


def _write_csv(path: Path, header, rows) -> Path:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        w.writerows(rows)
    return path


def _read_csv(path: Path) -> list[dict]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _usage_error(capsys, argv, *needles):
    rc = main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("sdca analyze: "), err
    for n in needles:
        assert n in lines[0], err
    return lines[0]


# A scene: a close pair (1.0 m), a pair just inside d0 (1.4 m), someone alone, someone far beyond the BEV
# map (still below the horizon: reported, with the map-free local risk).
WORLD_A = np.array([[8.0, 0.5], [8.0, -0.5], [11.0, 2.0], [11.0, 3.4], [10.0, -4.0], [60.0, 1.0]])
WORLD_B = np.array([[6.0, 0.0], [7.3, 0.9]])  # 1.58 m apart


def _truth_pairs(world, d0=1.5):
    out = {}
    for i in range(len(world)):
        for j in range(i + 1, len(world)):
            d = float(np.linalg.norm(world[i] - world[j]))
            if d < d0:
                out[(i, j)] = d
    return out


class TestFeetPoints:
    @pytest.mark.slow
    def test_known_pose_reports_the_world_truth(self, tmp_path):
        h, pitch = 6.0, math.radians(30.0)
        K = _intrinsics()
        rows = [("a.png", *uv) for uv in _project(WORLD_A, h, pitch, K)]
        rows += [("b.png", *uv) for uv in _project(WORLD_B, h, pitch, K)]
        src = _write_csv(tmp_path / "people.csv", ["image", "u", "v"], rows)
        out = tmp_path / "out"
        argv = [
            "analyze",
            "--points",
            str(src),
            "--height",
            "6",
            "--pitch",
            "30",
            "--image-size",
            "480",
            "640",
        ]
        assert main([*argv, "--out", str(out), "--quiet", "--pictures", "1"]) == 0

        people = _read_csv(out / "people.csv")
        for name, world in (("a.png", WORLD_A), ("b.png", WORLD_B)):
            mine = [p for p in people if p["image"] == name]
            assert [int(p["id"]) for p in mine] == list(range(len(world)))  # every person, in file order
            got = np.array([[float(p["x_m"]), float(p["y_m"])] for p in mine])
            np.testing.assert_allclose(got, world, atol=1e-4)  # rounded to 0.1 mm
        assert [int(p["source_line"]) for p in people] == list(range(2, 2 + len(rows)))

        pairs = _read_csv(out / "pairs.csv")
        assert list(pairs[0]) == ["image", "i", "j", "distance_m", "distance_sd_m", "p_closer"]
        got = {(r["image"], int(r["i"]), int(r["j"])): r for r in pairs}
        want = {("a.png", *k): d for k, d in _truth_pairs(WORLD_A).items()}
        want |= {("b.png", *k): d for k, d in _truth_pairs(WORLD_B).items()}
        assert set(got) == set(want) == {("a.png", 0, 1), ("a.png", 2, 3)}
        for k, d in want.items():
            assert float(got[k]["distance_m"]) == pytest.approx(d, abs=1e-4)
            # a known pose: no uncertainty, and a pair closer than d0 is closer for sure
            assert float(got[k]["distance_sd_m"]) == 0.0 and float(got[k]["p_closer"]) == 1.0

        images = {r["image"]: r for r in json.loads((out / "images.json").read_text())}
        a = images["a.png"]
        assert a["num_people"] == 6 and a["num_in_violation"] == 4 and a["num_violating_pairs"] == 2
        assert [p["neighbours"] for p in a["people"]] == [1, 1, 1, 1, 0, 0]
        # the far person lies outside the BEV map: their local risk is the map-free one, ≈ 1 (alone)
        assert a["people"][5]["v_bev"] < -0.5
        assert a["people"][5]["risk"] == pytest.approx(1.0, abs=0.02)
        assert (out / "pictures" / "000_a.png").is_file()  # on a blank canvas
        assert not (out / "pictures" / "001_b.png").exists()  # --pictures 1
        assert (out / "report.md").is_file() and (out / "summary.json").is_file()
        assert not list(tmp_path.glob(".out.partial-*"))  # the staging folder is gone

    def test_images_given_set_the_size_and_are_drawn_on(self, tmp_path):
        from skimage import io

        h, pitch = 5.0, math.radians(40.0)
        size = (96, 128)
        K = _intrinsics(size)
        world = np.array([[5.0, 0.3], [5.0, -0.3]])
        src = _write_csv(
            tmp_path / "p.csv", ["image", "u", "v"], [("cam.png", *uv) for uv in _project(world, h, pitch, K)]
        )
        png = tmp_path / "cam.png"
        io.imsave(png, np.full((*size, 3), 90, np.uint8), check_contrast=False)
        empty = tmp_path / "empty.png"  # an image nobody is in: a report with no people
        io.imsave(empty, np.full((*size, 3), 90, np.uint8), check_contrast=False)
        out = tmp_path / "o"
        argv = ["analyze", str(png), str(empty), "--points", str(src), "--height", "5", "--pitch", "40"]
        assert main([*argv, "--out", str(out), "--quiet"]) == 0
        reps = json.loads((out / "images.json").read_text())
        assert [r["image"] for r in reps] == ["cam.png", "empty.png"]
        assert reps[1]["num_people"] == 0
        assert reps[0]["violating_pairs"][0]["distance_m"] == pytest.approx(0.6, abs=1e-9)

    def test_map_free_risk_matches_the_map_inside_it(self):
        # exact_local_risk is the continuous version of the map's reading: compare where both exist.
        cam = g.GroundCamera.from_fov(6.0, 0.8, (384, 512))
        xc = float(cam.bev_center()[0, 0])
        world = torch.tensor([[xc, 0.0], [xc + 1.0, 0.0], [xc - 3.0, 2.5], [xc + 0.5, 1.2]], dtype=F64)
        (rep,), _ = A.analyze_world_points([world], cam, (384, 512))
        sigma_m = 5.0 * rep.metres_per_bev_px
        exact = A.exact_local_risk(world, torch.arange(4), sigma_m, 1.5)
        np.testing.assert_allclose(exact.numpy(), [p.risk for p in rep.people], rtol=0.02)
        # a person alone: their own Gaussian's mass within d0, 1 - exp(-d0² / 2σ²)
        alone = A.exact_local_risk(torch.tensor([[0.0, 0.0]]), torch.tensor([0]), 1.0, 1.5)
        assert float(alone[0]) == pytest.approx(1 - math.exp(-1.125), rel=1e-9)

    def test_feet_above_the_horizon_are_left_out_with_a_warning(self, tmp_path, capsys):
        src = _write_csv(
            tmp_path / "p.csv", ["image", "u", "v"], [("a", 320, 400), ("a", 320, 5), ("a", 330, 400)]
        )
        # pitch 5° puts the horizon at v = 240 - fv tan 5° ≈ 190: the second person has no ground point
        argv = [
            "analyze",
            "--points",
            str(src),
            "--height",
            "3",
            "--pitch",
            "5",
            "--image-size",
            "480",
            "640",
        ]
        assert main([*argv, "--out", str(tmp_path / "o"), "--quiet", "--pictures", "0"]) == 0
        err = capsys.readouterr().err
        assert "warning" in err and "horizon" in err and "line(s) 3" in err
        people = _read_csv(tmp_path / "o" / "people.csv")
        assert [int(p["source_line"]) for p in people] == [2, 4]


class TestSelfCalibration:
    def _boxes(self, rng, n, h, pitch, K, stature=PA.STATURE_M):
        world = np.stack([rng.uniform(6, 16, n), rng.uniform(-4, 4, n)], -1)
        feet = _project(world, h, pitch, K)
        top = _project(world, h, pitch, K, z=stature)
        half = 0.2 * (feet[:, 1] - top[:, 1])
        rows = [
            (f"f{k % 3}.png", f[0] - w, t[1], f[0] + w, f[1], 0.9)
            for k, (f, t, w) in enumerate(zip(feet, top, half, strict=True))
        ]
        return world, rows

    @pytest.mark.slow
    def test_boxes_recover_the_camera_and_the_distances(self, tmp_path, capsys):
        rng = np.random.default_rng(3)
        h, pitch = 7.5, math.radians(25.0)
        K = _intrinsics()
        world, rows = self._boxes(rng, 30, h, pitch, K)
        world[1] = world[0] + [0.0, 1.2]  # a pair at 1.2 m
        rows[1] = ("f0.png", *rows[1][1:])
        feet1 = _project(world[1:2], h, pitch, K)[0]
        top1 = _project(world[1:2], h, pitch, K, z=PA.STATURE_M)[0]
        rows[1] = (rows[0][0], feet1[0] - 10, top1[1], feet1[0] + 10, feet1[1], 0.8)
        src = _write_csv(tmp_path / "boxes.csv", ["image", "x1", "y1", "x2", "y2", "score"], rows)
        out = tmp_path / "o"
        argv = ["analyze", "--points", str(src), "--self-calibrate", "--image-size", "480", "640"]
        assert main([*argv, "--out", str(out), "--quiet", "--pictures", "0"]) == 0
        cal = json.loads((out / "calibration.json").read_text())
        assert cal["height_m"] == pytest.approx(h, rel=1e-3)
        assert cal["pitch_deg"] == pytest.approx(25.0, abs=0.02)
        assert cal["head_height_m"] == PA.STATURE_M and cal["n_pairs"] == 30
        people = _read_csv(out / "people.csv")
        got = {(p["image"], int(p["id"])): (float(p["x_m"]), float(p["y_m"])) for p in people}
        # rows of one image keep their order: the k-th row of image f{k % 3} is its (k // 3)-th person
        for k in range(30):
            name = rows[k][0]
            idx = [m for m in range(30) if rows[m][0] == name].index(k)
            np.testing.assert_allclose(got[(name, idx)], world[k], rtol=2e-3, atol=2e-3)
        pairs = _read_csv(out / "pairs.csv")
        close = [r for r in pairs if r["image"] == "f0.png" and (int(r["i"]), int(r["j"])) == (0, 1)]
        assert len(close) == 1 and float(close[0]["distance_m"]) == pytest.approx(1.2, rel=2e-3)
        assert float(close[0]["distance_sd_m"]) >= 0.0

    def test_head_feet_points_use_the_head_centre_prior_and_few_people_warn(self, tmp_path, capsys):
        rng = np.random.default_rng(5)
        h, pitch = 4.0, math.radians(35.0)
        K = _intrinsics()
        world = np.stack([rng.uniform(5, 10, 6), rng.uniform(-2, 2, 6)], -1)
        feet = _project(world, h, pitch, K)
        head = _project(world, h, pitch, K, z=PA.HEAD_CENTRE_HEIGHT_M)
        rows = [("x.png", *hd, *ft) for hd, ft in zip(head, feet, strict=True)]
        src = _write_csv(tmp_path / "hf.csv", ["image", "head_u", "head_v", "feet_u", "feet_v"], rows)
        out = tmp_path / "o"
        argv = ["analyze", "--points", str(src), "--self-calibrate", "--image-size", "480", "640"]
        assert main([*argv, "--out", str(out), "--quiet"]) == 0
        err = capsys.readouterr().err
        assert "warning" in err and "only 6" in err
        cal = json.loads((out / "calibration.json").read_text())
        assert cal["head_height_m"] == PA.HEAD_CENTRE_HEIGHT_M
        assert cal["height_m"] == pytest.approx(h, rel=1e-3)

    def test_the_help_states_the_priors(self, capsys):
        with pytest.raises(SystemExit):
            main(["analyze", "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert f"{PA.STATURE_M:g} for the tops of boxes" in text
        assert f"{PA.HEAD_CENTRE_HEIGHT_M:g} for head centres" in text
        assert "sdca analyze --points" in text  # an example


def _calibration_file(path: Path, h, pitch, cov, size=SIZE, fov=FOV) -> Path:
    fu, fv, uc, vc = _intrinsics(size, fov)
    cal = g.Calibration(
        height=h,
        pitch=pitch,
        covariance=torch.tensor(cov, dtype=F64),
        fu=fu,
        fv=fv,
        uc=uc,
        vc=vc,
        image_size=size,
        method="ground-points",
        n_pairs=8,
        inliers=torch.ones(8, dtype=torch.bool),
    )
    path.write_text(json.dumps(cal.to_dict()))
    return path


class TestPairsUncertainty:
    def test_sd_and_p_closer_against_monte_carlo_over_the_pose(self, tmp_path):
        h, pitch = 6.0, math.radians(30.0)
        sd_h, sd_t, rho = 0.15, math.radians(1.0), 0.4
        cov = [[sd_h**2, rho * sd_h * sd_t], [rho * sd_h * sd_t, sd_t**2]]
        calib = _calibration_file(tmp_path / "calib.json", h, pitch, cov)
        K = _intrinsics()
        world = np.array([[9.0, 0.0], [9.0, 1.47], [14.0, -2.0], [15.1, -2.6]])  # 1.47 m and 1.25 m apart
        uv = _project(world, h, pitch, K)
        src = _write_csv(tmp_path / "p.csv", ["image", "u", "v"], [("a", *p) for p in uv])
        out = tmp_path / "o"
        assert (
            main(
                [
                    "analyze",
                    "--points",
                    str(src),
                    "--calibration",
                    str(calib),
                    "--out",
                    str(out),
                    "--quiet",
                    "--pictures",
                    "0",
                ]
            )
            == 0
        )
        pairs = {(int(r["i"]), int(r["j"])): r for r in _read_csv(out / "pairs.csv")}
        assert set(pairs) == {(0, 1), (2, 3)}
        # Monte Carlo: poses drawn from the covariance, the two pixels back-projected under each
        rng = np.random.default_rng(0)
        draws = rng.multivariate_normal([h, pitch], cov, size=400_000)
        hs, ts = draws[:, :1], draws[:, 1:]
        for (i, j), r in pairs.items():
            a = _backproject(uv[i], hs[:, 0], ts[:, 0], K)
            b = _backproject(uv[j], hs[:, 0], ts[:, 0], K)
            d = np.linalg.norm(a - b, axis=-1)
            assert float(r["distance_m"]) == pytest.approx(np.linalg.norm(world[i] - world[j]), abs=1e-4)
            assert float(r["distance_sd_m"]) == pytest.approx(d.std(), rel=0.03)
            assert float(r["p_closer"]) == pytest.approx((d < 1.5).mean(), abs=0.01)
        assert 0.2 < float(pairs[(0, 1)]["p_closer"]) < 0.95  # the case is not trivial

    def test_a_hand_computed_case(self, tmp_path):
        # Straight down (pitch 90°) with pitch known exactly: ground = h (pixel offset) / f, so the
        # distance of two pixels Δ apart on a row is h Δ / fu and its sd is sd_h Δ / fu.
        fu, fv = 400.0, 400.0
        calib = tmp_path / "c.json"
        cal = g.Calibration(
            height=5.0, pitch=math.pi / 2, covariance=torch.tensor([[0.1**2, 0.0], [0.0, 0.0]], dtype=F64),
            fu=fu, fv=fv, uc=320.0, vc=240.0, image_size=SIZE, method="ground-points",
        )  # fmt: skip
        calib.write_text(json.dumps(cal.to_dict()))
        src = _write_csv(tmp_path / "p.csv", ["image", "u", "v"], [("a", 300, 240), ("a", 400, 240)])
        out = tmp_path / "o"
        assert (
            main(
                [
                    "analyze",
                    "--points",
                    str(src),
                    "--calibration",
                    str(calib),
                    "--out",
                    str(out),
                    "--quiet",
                    "--pictures",
                    "0",
                ]
            )
            == 0
        )
        (r,) = _read_csv(out / "pairs.csv")
        assert float(r["distance_m"]) == pytest.approx(5.0 * 100 / 400, abs=1e-4)  # 1.25 m
        assert float(r["distance_sd_m"]) == pytest.approx(0.1 * 100 / 400, abs=1e-4)  # 0.025 m
        z = (1.5 - 1.25) / 0.025
        assert float(r["p_closer"]) == pytest.approx(0.5 * (1 + math.erf(z / math.sqrt(2))), abs=1e-4)


class TestRefusals:
    @pytest.fixture
    def good(self, tmp_path):
        return _write_csv(
            tmp_path / "good.csv", ["image", "u", "v"], [("a.png", 300, 400), ("a.png", 330, 400)]
        )

    def _argv(self, src, tmp_path, *extra):
        pose = ["--height", "6", "--pitch", "30", "--image-size", "480", "640"]
        out = ["--out", str(tmp_path / "o"), "--quiet", "--pictures", "0"]
        return ["analyze", "--points", str(src), *pose, *out, *extra]

    @pytest.mark.parametrize(
        ("header", "rows", "needles"),
        [
            (["image", "u"], [("a", 1)], ["line 1", "image,u,v"]),
            (["image", "u", "v"], [("a", 1, 2), ("a", "x", 2)], ["line 3", "'u'", "finite number"]),
            (["image", "u", "v"], [("a", 1, 2), ("a", 3)], ["line 3", "fields"]),
            (["image", "u", "v"], [("a", 1, "nan")], ["line 2", "'v'"]),
            (["image", "u", "v"], [("", 1, 2)], ["line 2", "'image' is empty"]),
            (
                ["image", "x1", "y1", "x2", "y2"],
                [("a", 10, 10, 20, 40), ("a", 30, 10, 20, 40)],
                ["line 3", "x1 <= x2"],
            ),
            (["image", "x1", "y1", "x2", "y2"], [("a", 10, 50, 20, 40)], ["line 2", "y1 <= y2"]),
            (
                ["image", "head_u", "head_v", "feet_u", "feet_v"],
                [("a", 1, 90, 1, 80)],
                ["line 2", "above the feet"],
            ),
            (["image", "u", "v"], [], ["no people"]),
            (["image", "u", "v"], [("a", 100000, 2)], ["line 2", "far outside"]),
        ],
    )
    def test_bad_people_files(self, tmp_path, capsys, header, rows, needles):
        src = _write_csv(tmp_path / "bad.csv", header, rows)
        _usage_error(capsys, self._argv(src, tmp_path), "bad.csv", *needles)
        assert not (tmp_path / "o").exists()

    def test_an_image_named_in_the_csv_must_be_given(self, tmp_path, capsys, good):
        from skimage import io

        other = tmp_path / "other.png"
        io.imsave(other, np.zeros((480, 640, 3), np.uint8), check_contrast=False)
        _usage_error(capsys, [*self._argv(good, tmp_path), str(other)], "'a.png'", "not given")
        assert not (tmp_path / "o").exists()

    def test_calibration_of_another_format_version(self, tmp_path, capsys, good):
        calib = _calibration_file(tmp_path / "c.json", 6.0, 0.5, [[0.01, 0], [0, 1e-4]])
        d = json.loads(calib.read_text())
        d["format"] = "sdca-calibration/2"
        calib.write_text(json.dumps(d))
        argv = ["analyze", "--points", str(good), "--calibration", str(calib), "--out", str(tmp_path / "o")]
        _usage_error(capsys, argv, "--calibration", "format", "sdca-calibration/1")
        assert not (tmp_path / "o").exists()

    def test_argument_mistakes(self, tmp_path, capsys, good):
        base = ["analyze", "--points", str(good), "--out", str(tmp_path / "o"), "--quiet"]
        _usage_error(capsys, base, "--points", "--calibration", "--self-calibrate")  # no camera
        _usage_error(capsys, [*base, "--self-calibrate", "--image-size", "480", "640"], "feet points only")
        _usage_error(capsys, [*base, "--height", "6", "--pitch", "30"], "--image-size")
        _usage_error(capsys, [*base, "--height", "6", "--pitch", "30", "--self-calibrate"], "one source")
        known = ["--height", "6", "--pitch", "30"]
        _usage_error(capsys, [*base, *known, "--head-height", "1.7"], "--head-height")
        _usage_error(
            capsys, [*base, "--height", "6", "--pitch", "30", "--checkpoint", "x.pt"], "--checkpoint"
        )
        calib = _calibration_file(tmp_path / "c.json", 6.0, 0.5, [[0.01, 0], [0, 1e-4]])
        _usage_error(capsys, [*base, "--calibration", str(calib), "--fov", "60", "45"], "--fov")
        _usage_error(
            capsys, [*base, "--calibration", str(calib), "--image-size", "480", "400"], "another shape"
        )
        none = str(tmp_path / "none.csv")
        argv = ["analyze", "--points", none, "--height", "6", "--pitch", "30"]
        _usage_error(capsys, argv, "--points", "no such file")
        assert not (tmp_path / "o").exists()

    def test_a_failure_while_writing_leaves_the_folder_as_it_was(self, tmp_path, monkeypatch, good):
        out = tmp_path / "o"
        assert main(self._argv(good, tmp_path)) == 0
        before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}

        def boom(*a, **k):
            raise RuntimeError("disk full")

        monkeypatch.setattr(A, "save_risk_histogram", boom)
        src = _write_csv(tmp_path / "g2.csv", ["image", "u", "v"], [("b.png", 300, 400)])
        with pytest.raises(RuntimeError):
            main(self._argv(src, tmp_path))
        assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
        assert not list(tmp_path.glob(".o.partial-*"))


def _tight_boxes(world, h, pitch, K, stature=PA.STATURE_M):
    """Axis-aligned boxes whose bottom centre is the feet and whose top is the top of the head's row."""
    feet = _project(world, h, pitch, K)
    top = _project(world, h, pitch, K, z=stature)
    half = 0.2 * (feet[:, 1] - top[:, 1])
    return np.stack(
        [feet[:, 0] - half, top[:, 1], feet[:, 0] + half, feet[:, 1], np.full(len(feet), 0.9)], -1
    )


class TestDetector:
    def test_boxes_of_the_detector_go_through_the_points_path(self, tmp_path, monkeypatch):
        from skimage import io

        import sdca_models.app.detectors.hog as hog

        h, pitch = 6.0, math.radians(30.0)
        K = _intrinsics()
        png = tmp_path / "cam.png"
        io.imsave(png, np.full((*SIZE, 3), 120, np.uint8), check_contrast=False)
        seen = []

        def fake(image, **options):
            seen.append(image.shape)
            return _tight_boxes(WORLD_A[:5], h, pitch, K).astype(np.float32)

        monkeypatch.setattr(hog, "detect_people", fake)
        out = tmp_path / "o"
        argv = ["analyze", str(png), "--detector", "hog", "--height", "6", "--pitch", "30", "--pictures", "0"]
        assert main([*argv, "--out", str(out), "--quiet"]) == 0
        assert seen == [(*SIZE, 3)]  # the image at its own size
        pairs = {(int(r["i"]), int(r["j"])): float(r["distance_m"]) for r in _read_csv(out / "pairs.csv")}
        assert pairs == pytest.approx({k: d for k, d in _truth_pairs(WORLD_A[:5]).items()}, abs=1e-4)
        boxes = _read_csv(out / "boxes.csv")  # the detections, a people file of their own
        assert len(boxes) == 5 and list(boxes[0]) == ["image", "x1", "y1", "x2", "y2", "score"]
        assert [int(p["source_line"]) for p in _read_csv(out / "people.csv")] == [2, 3, 4, 5, 6]

    def test_the_real_hog_detector_runs(self, tmp_path):
        pytest.importorskip("cv2")
        from skimage import io

        png = tmp_path / "blank.png"
        io.imsave(png, np.full((256, 192, 3), 200, np.uint8), check_contrast=False)
        out = tmp_path / "o"
        argv = ["analyze", str(png), "--detector", "hog", "--height", "4", "--pitch", "20", "--pictures", "0"]
        assert main([*argv, "--out", str(out), "--quiet"]) == 0
        (rep,) = json.loads((out / "images.json").read_text())
        assert rep["num_people"] == 0  # nobody in a blank image

    def test_refusals(self, tmp_path, capsys, monkeypatch):
        from skimage import io

        png = tmp_path / "cam.png"
        io.imsave(png, np.full((*SIZE, 3), 120, np.uint8), check_contrast=False)
        good = _write_csv(tmp_path / "p.csv", ["image", "u", "v"], [("cam.png", 1, 2)])
        base = ["analyze", str(png), "--detector", "hog", "--out", str(tmp_path / "o")]
        _usage_error(capsys, [*base, "--points", str(good)], "--points and --detector")
        _usage_error(capsys, [*base, "--checkpoint", "x.pt"], "--checkpoint")
        _usage_error(capsys, ["analyze", "--detector", "hog"], "--detector", "images")
        clip = tmp_path / "clip.mp4"
        clip.write_bytes(b"not a video")
        _usage_error(capsys, ["analyze", str(clip), "--detector", "hog"], "clip.mp4", "--every")
        _usage_error(
            capsys, ["analyze", str(clip), "--every", "1", "--points", str(good)], "--every", "--points"
        )
        _usage_error(capsys, ["analyze", str(clip), "--every", "1"], "clip.mp4", "not a readable video")
        _usage_error(capsys, ["analyze", str(clip), "--every", "0", "--detector", "hog"], "--every")
        _usage_error(
            capsys, ["analyze", str(clip), str(png), "--every", "1", "--detector", "hog"], "one video"
        )
        _usage_error(capsys, ["analyze", str(clip), "--every", "1", "--detector", "hog"], "clip.mp4")
        import builtins

        real_import = builtins.__import__

        def no_cv2(name, *a, **k):
            if name == "cv2":
                raise ImportError("No module named 'cv2'")
            return real_import(name, *a, **k)

        monkeypatch.setattr(builtins, "__import__", no_cv2)
        _usage_error(
            capsys, [*base, "--height", "6", "--pitch", "30", "--quiet"], "--detector hog", "sdca[detect]"
        )
        assert not (tmp_path / "o").exists()


@pytest.mark.slow
class TestVideo:
    def test_one_calibration_for_all_frames_and_a_time_series(self, tmp_path, monkeypatch):
        av = pytest.importorskip("av")
        import sdca_models.app.detectors.hog as hog

        h, pitch = 5.0, math.radians(35.0)
        size = (240, 320)
        K = _intrinsics(size)
        rng = np.random.default_rng(11)
        # frame k's crowd: 8 people apart, then a pair closing in to 1.0 m at frame 2
        base = np.stack([rng.uniform(5, 12, 8), rng.uniform(-3, 3, 8)], -1)
        crowds = []
        for k in range(3):
            w = base.copy()
            w[0] = [8.0, -4.0]
            w[1] = [8.0, -4.0 + (3.0, 2.0, 1.0)[k]]
            crowds.append(w)
        path = tmp_path / "clip.mp4"
        codec = "libx264" if "libx264" in av.codecs_available else "mpeg4"
        fps = 4
        with av.open(str(path), "w") as out:
            stream = out.add_stream(codec, rate=fps)
            stream.width, stream.height, stream.pix_fmt = size[1], size[0], "yuv420p"
            for i in range(3 * fps):
                img = np.full((*size, 3), 40 * (i // fps) + 20, np.uint8)  # the second encodes the crowd
                for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                    out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)

        def fake(image, **options):
            k = round((float(image.mean()) - 20) / 40)
            return _tight_boxes(crowds[k], h, pitch, K).astype(np.float32)

        monkeypatch.setattr(hog, "detect_people", fake)
        out = tmp_path / "o"
        argv = ["analyze", str(path), "--every", "1", "--detector", "hog", "--pictures", "1"]
        assert main([*argv, "--out", str(out), "--quiet"]) == 0
        cal = json.loads((out / "calibration.json").read_text())
        assert cal["n_pairs"] == 24  # every frame's people, pooled
        assert cal["height_m"] == pytest.approx(h, rel=2e-3) and cal["pitch_deg"] == pytest.approx(
            35.0, abs=0.05
        )
        ts = _read_csv(out / "timeseries.csv")
        assert [float(r["time_s"]) for r in ts] == pytest.approx([0.0, 1.0, 2.0], abs=0.01)
        assert [int(r["num_people"]) for r in ts] == [8, 8, 8]
        for r, w in zip(ts, crowds, strict=True):
            assert int(r["num_in_violation"]) == len({i for p in _truth_pairs(w) for i in p})
        pairs = _read_csv(out / "pairs.csv")
        last = [p for p in pairs if p["image"] == ts[2]["image"] and (int(p["i"]), int(p["j"])) == (0, 1)]
        assert len(last) == 1 and float(last[0]["distance_m"]) == pytest.approx(1.0, rel=3e-3)
        assert (out / "timeseries.png").is_file()


class TestModelWithCalibration:
    @pytest.mark.slow
    def test_the_model_takes_the_calibrated_pose(self, tmp_path, tiny_checkpoint, capsys):
        from skimage import io

        calib = _calibration_file(
            tmp_path / "c.json", 5.5, math.radians(33.0), [[0.01, 0], [0, 1e-4]], (96, 128)
        )
        png = tmp_path / "cam.png"  # the camera's image at twice the calibration's resolution
        io.imsave(png, np.random.default_rng(0).integers(0, 255, (192, 256, 3), dtype=np.uint8))
        out = tmp_path / "o"
        argv = ["analyze", str(png), "--checkpoint", str(tiny_checkpoint), "--calibration", str(calib)]
        assert main([*argv, "--size", "96", "128", "--out", str(out), "--quiet", "--pictures", "0"]) == 0
        (rep,) = json.loads((out / "images.json").read_text())
        assert rep["camera_height_m"] == pytest.approx(5.5) and rep["camera_pitch_deg"] == pytest.approx(33.0)
        assert "c.json" in (out / "report.md").read_text()
        header = (out / "pairs.csv").read_text().splitlines()[0]
        assert header == "image,i,j,distance_m,distance_sd_m,p_closer"
        other = tmp_path / "square.png"
        io.imsave(other, np.zeros((128, 128, 3), np.uint8), check_contrast=False)
        argv[1] = str(other)
        _usage_error(
            capsys, [*argv, "--size", "96", "128", "--out", str(tmp_path / "o2"), "--quiet"], "another shape"
        )
        assert not (tmp_path / "o2").exists()


class TestPairsCsvOfEveryAnalysis:
    def test_the_demo_with_the_true_pose_writes_sd_0_and_p_1(self, demo_run):
        reps = json.loads((demo_run / "images.json").read_text())
        rows = _read_csv(demo_run / "pairs.csv")
        assert list(rows[0]) == ["image", "i", "j", "distance_m", "distance_sd_m", "p_closer"]
        want = {(r["image"], p["i"], p["j"]): p["distance_m"] for r in reps for p in r["violating_pairs"]}
        assert len(rows) == sum(r["num_violating_pairs"] for r in reps) > 0
        for row in rows:
            assert float(row["distance_m"]) == pytest.approx(
                want[(row["image"], int(row["i"]), int(row["j"]))], abs=1e-4
            )
            assert float(row["distance_sd_m"]) == 0.0 and float(row["p_closer"]) == 1.0

    def test_a_pose_of_unknown_uncertainty_leaves_the_columns_empty(self):
        from sdca_models.app.pairs import UNKNOWN, PairUncertainty, pair_uncertainty

        cam = g.GroundCamera.from_fov(6.0, 0.8, (384, 512))
        xc = float(cam.bev_center()[0, 0])
        world = torch.tensor([[xc, 0.0], [xc + 1.0, 0.0]], dtype=F64)
        (rep,), _ = A.analyze_world_points([world], cam, (384, 512), names=["x"])
        u = pair_uncertainty(rep, cam, UNKNOWN)
        assert u == PairUncertainty(None, None)
        assert A.pairs_csv([rep], [u]).splitlines()[1] == "x,0,1,1.0,,"
        assert A.pairs_csv([rep]).splitlines()[1] == "x,0,1,1.0,0.0,1.0"  # default: a known pose

    def test_the_demo_with_a_predicted_pose_leaves_the_columns_empty(
        self, tmp_path, tiny_checkpoint, monkeypatch
    ):
        def two_close_people(bev, cam, names=None, **kw):  # the untrained model finds nobody
            c = cam.to(F64)
            xc = float(c.bev_center()[0, 0])
            world = torch.tensor([[xc, 0.0], [xc + 1.0, 0.0]], dtype=F64)
            return A.analyze_world_points([world], c, tuple(bev.shape[-2:]), names=names)[0]

        monkeypatch.setattr(A, "analyze_bev_maps", two_close_people)
        out = tmp_path / "d"
        argv = ["demo", "--out", str(out), "--scenes", "1", "--images-per-scene", "1", "--image-height", "96"]
        argv += ["--image-width", "128", "--pictures", "0", "--no-eval", "--quiet", "--checkpoint"]
        assert main([*argv, str(tiny_checkpoint), "--predicted-pose"]) == 0
        rows = _read_csv(out / "pairs.csv")
        assert len(rows) == 1
        assert all(r["distance_sd_m"] == "" and r["p_closer"] == "" for r in rows)


def test_a_pair_outside_the_bev_map_does_not_stretch_the_picture(tmp_path):
    from skimage import io

    cam = g.GroundCamera.from_fov(6.0, 0.5, (96, 128)).to(F64)
    xc = float(cam.bev_center()[0, 0])
    inside = [[xc, 0.0], [xc + 1.0, 0.0]]
    shapes = []
    for k, world in enumerate((inside, [*inside, [60.0, 1.0], [60.0, 2.0]])):  # + a pair far beyond the map
        (rep,), maps = A.analyze_world_points(
            [torch.tensor(world, dtype=F64)], cam, (96, 128), keep_outside=True
        )
        assert rep.num_violating_pairs == k + 1
        img = np.full((96, 128, 3), 255, np.uint8)
        shapes.append(io.imread(A.save_analysis_picture(img, cam, maps, rep, tmp_path / f"{k}.png")).shape)
    assert shapes[0] == shapes[1]


def test_the_cityuhk_annotation_csv_is_a_people_file(tmp_path):
    # The data set's own CSV ("(row, col)" tuples): every person is analysed, Valid pairs calibrate.
    rng = np.random.default_rng(2)
    h, pitch = 6.5, math.radians(28.0)
    K = _intrinsics()
    world = np.stack([rng.uniform(6, 14, 24), rng.uniform(-3, 3, 24)], -1)
    feet = _project(world, h, pitch, K)
    head = _project(world, h, pitch, K, z=PA.HEAD_CENTRE_HEIGHT_M)
    kinds = ["Valid"] * 20 + ["Estimation"] * 4
    head[20:] += [[0.0, 25.0]] * 4  # estimated feet are off: they must not enter the fit
    rows = [
        ("http://x", f"img{k % 6}.jpg", f"({hd[1]:.4f}, {hd[0]:.4f})", f"({ft[1]:.4f}, {ft[0]:.4f})", t)
        for k, (hd, ft, t) in enumerate(zip(head, feet, kinds, strict=True))
    ]
    src = _write_csv(tmp_path / "scene.csv", ["url", "source", "head", "feet", "type"], rows)
    out = tmp_path / "o"
    argv = [
        "analyze",
        "--points",
        str(src),
        "--self-calibrate",
        "--image-size",
        "480",
        "640",
        "--pictures",
        "0",
    ]
    assert main([*argv, "--out", str(out), "--quiet"]) == 0
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["n_pairs"] == 20
    assert cal["covariance"].startswith("cluster-robust (6 images")  # the images are the clusters
    assert cal["height_m"] == pytest.approx(h, rel=1e-3) and cal["pitch_deg"] == pytest.approx(28.0, abs=0.01)
    people = _read_csv(out / "people.csv")
    assert len(people) == 24  # the estimated ones are people too
    got = {int(p["source_line"]): (float(p["x_m"]), float(p["y_m"])) for p in people}
    np.testing.assert_allclose([got[k + 2] for k in range(24)], world, rtol=2e-3, atol=2e-3)


#: A known camera for the min-score tests: 6 m, 30 degrees, images of 480x640.
KNOWN_POSE_480x640 = ["--height", "6", "--pitch", "30", "--image-size", "480", "640"]


class TestMinScore:
    def test_boxes_below_the_score_are_dropped_and_the_rest_keep_their_lines(self, tmp_path):
        h, pitch = 6.0, math.radians(30.0)
        K = _intrinsics()
        boxes = _tight_boxes(WORLD_A[:4], h, pitch, K)
        boxes[:, 4] = [0.9, 0.2, 0.8, 0.5]
        path = _write_csv(
            tmp_path / "boxes.csv", ["image", "x1", "y1", "x2", "y2", "score"], [("a.png", *b) for b in boxes]
        )
        out = tmp_path / "o"
        argv = ["analyze", "--points", str(path), *KNOWN_POSE_480x640]
        assert main([*argv, "--min-score", "0.6", "--out", str(out), "--quiet"]) == 0
        (rep,) = json.loads((out / "images.json").read_text())
        got = np.array([[p["x_m"], p["y_m"]] for p in rep["people"]])
        np.testing.assert_allclose(got, WORLD_A[[0, 2]], atol=1e-6)  # the 0.9 and 0.8 boxes, in order
        rows = _read_csv(out / "people.csv")
        assert [r["source_line"] for r in rows] == ["2", "4"]  # the CSV lines of the kept boxes
        assert rep["num_violating_pairs"] == 0  # the close partners (0.2, 0.5) were dropped

    def test_min_score_needs_scored_boxes(self, tmp_path, capsys):
        path = _write_csv(tmp_path / "feet.csv", ["image", "u", "v"], [("a.png", 300.0, 400.0)])
        argv = ["analyze", "--points", str(path), *KNOWN_POSE_480x640]
        _usage_error(
            capsys, [*argv, "--min-score", "0.5", "--out", str(tmp_path / "o")], "--min-score", "score"
        )
        assert not (tmp_path / "o").exists()
        _usage_error(capsys, ["analyze", "x.png", "--min-score", "0.5"], "--min-score")
        _usage_error(capsys, [*argv, "--min-score", "nan"], "--min-score")
