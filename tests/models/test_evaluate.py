"""Evaluation: the batched pipeline equals evaluate_sdca on single images, perfect and empty predictions
score as the protocol says, reports and the ``sdca evaluate`` command (baselines, checkpoints, pictures)."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import ClassVar

import pytest
import torch

import sdca_geom as g
from sdca_models.app.cli import main as cli_main
from sdca_models.evaluation.evaluate import (
    baseline_predictor,
    evaluate,
    markdown_table,
    model_predictor,
    write_report,
)
from sdca_models.training.config import EvalConfig, config_from_dict


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    from sdca_models.data.synthetic import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("tinydata")
    cfg = SynthConfig(
        image_size=(64, 96), num_scenes=2, images_per_scene=8, people_range=(1, 12), seed=3, compression=None
    )
    generate_dataset(root, cfg, workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def dataset(data):
    from sdca_models.data import CityUHKBEV

    return CityUHKBEV(data)  # all 16 images


class TestEvaluate:
    def test_batched_equals_single_image_calls(self, dataset):
        res = evaluate(baseline_predictor("cc-oracle-plain"), dataset, batch_size=5)
        assert len(res.rows) == len(dataset)
        from sdca_models.evaluation.baselines import warp_density

        for i, row in enumerate(res.rows):
            it = dataset[i]
            n = int(it["num_people"])
            H, W = it["image"].shape[-2:]
            cam = g.GroundCamera.create(
                it["camera_height"], it["camera_angle"], it["camera_fu"], it["camera_fv"], W / 2, H / 2
            )
            pred = warp_density(it["head_map"][None], cam, 1.75)
            ref = g.evaluate_sdca(
                pred,
                it["bev_map"][None],
                cam,
                gt_points=it["world_points"][None, :n],
                gt_valid=torch.tensor([n]),
            )
            stem, idx = dataset.entries[i]
            assert row["id"] == f"{stem}/{idx}"
            for k in ("bev_mse", "chamfer", "risk_iou", "global_risk_se", "num_pred", "num_gt"):
                assert row[k] == pytest.approx(float(ref[k][0]), rel=1e-9, abs=1e-15), (i, k)
        m = res.metrics
        assert m["chamfer"] == pytest.approx(sum(r["chamfer"] for r in res.rows) / len(res.rows))
        assert res.table1["Chamfer D (m)"] == pytest.approx(m["chamfer"])
        assert res.table1["Local risk IoU %"] == pytest.approx(100 * m["risk_iou"])

    def test_perfect_prediction(self, dataset):
        res = evaluate(baseline_predictor("gt-bev"), dataset, cfg=EvalConfig(gt_from="peaks"), batch_size=4)
        for r in res.rows:
            assert r["bev_mse"] == 0 and r["chamfer"] == 0 and r["risk_iou"] == 1 and r["global_risk_se"] == 0

    def test_empty_prediction(self, dataset):
        res = evaluate(lambda b: torch.zeros_like(b["bev_map"]), dataset, batch_size=8)
        for i, r in enumerate(res.rows):
            it = dataset[i]
            gt_mask = g.risk_mask(g.risk_map(it["bev_map"][None], it["bev_scale"].reshape(1), 1.5), 1.8)
            assert r["num_pred"] == 0
            assert r["chamfer"] == (10.0 if r["num_gt"] > 0 else 0.0)
            assert r["risk_iou"] == (0.0 if bool(gt_mask.any()) else 1.0)
            assert r["global_risk_se"] == pytest.approx(r["global_risk_gt"] ** 2)

    def test_bad_predictor_shape(self, dataset):
        with pytest.raises(ValueError, match="returned shape"):
            evaluate(lambda b: torch.zeros(1, 1, 8, 8), dataset)

    def test_report_files(self, dataset, tmp_path):
        res = evaluate(baseline_predictor("cc-oracle"), dataset, name="CC oracle", max_images=6)
        write_report(res, tmp_path, {"split": "all"})
        meta = json.loads((tmp_path / "metrics.json").read_text())
        assert meta["name"] == "CC oracle" and meta["split"] == "all" and meta["num_images"] == 6
        with (tmp_path / "per_image.csv").open() as fh:
            rows = list(csv.DictReader(fh))
        assert len(rows) == 6 and float(rows[2]["chamfer"]) == pytest.approx(res.rows[2]["chamfer"])
        table = (tmp_path / "table.md").read_text()
        row = [c.strip() for c in table.splitlines()[2].strip("|").split("|")]
        m = res.metrics
        assert row[0] == "CC oracle"
        expect = [
            m["bev_mse"] * 1e7,
            m["chamfer"],
            m["chamfer_n"] * 100,
            m["risk_iou"] * 100,
            m["global_risk_mse"] * 1e4,
        ]
        assert [float(c) for c in row[1:6]] == pytest.approx(expect, abs=0.006)
        assert markdown_table([res, meta]).count("CC oracle") == 2


@pytest.mark.slow
class TestCLI:
    @pytest.fixture(scope="class")
    @classmethod
    def checkpoint(cls, data, tmp_path_factory) -> Path:
        from sdca_models.training.trainer import Trainer

        out = tmp_path_factory.mktemp("run")
        cfg = config_from_dict(
            {
                "out_dir": str(out),
                "data": {"root": str(data), "batch_size": 2},
                "model": {"preset": "bevnet-tiny"},
                "stages": [{"name": "joint", "epochs": 1}],
                "log": {"progress": False, "plot": False},
                "runtime": {"device": "cpu", "max_steps": 2},
            }
        )
        Trainer(cfg).fit()
        return out / "last.pt"

    def test_baseline_with_pictures(self, data, tmp_path, capsys):
        rc = cli_main(
            [
                "evaluate",
                "--baseline",
                "cc-oracle",
                "--data",
                str(data),
                "--split",
                "test",
                "--out",
                str(tmp_path),
                "--pictures",
                "2",
                "--quiet",
            ]
        )
        assert rc == 0
        out = capsys.readouterr().out
        assert re.search(r"\| cc-oracle \| [\d.]+ \| [\d.]+ \|", out)
        pics = sorted((tmp_path / "pictures").glob("*.png"))
        assert len(pics) == 2 and pics[0].read_bytes()[:4] == b"\x89PNG"
        meta = json.loads((tmp_path / "metrics.json").read_text())
        assert meta["baseline"] == "cc-oracle" and meta["num_images"] == 3 and meta["split"] == "test"

    def test_checkpoint(self, data, checkpoint, tmp_path, capsys):
        rc = cli_main(
            [
                "evaluate",
                str(checkpoint),
                "--data",
                str(data),
                "--split",
                "val",
                "--out",
                str(tmp_path / "m"),
                "--json",
                "--quiet",
            ]
        )
        assert rc == 0
        meta = json.loads(capsys.readouterr().out)
        assert meta["checkpoint_progress"]["step"] == 2 and meta["num_images"] == 3
        assert meta["pose_height_mae_m"] >= 0 and 0 <= meta["metrics"]["risk_iou"] <= 1
        rc = cli_main(
            [
                "evaluate",
                str(checkpoint),
                "--baseline",
                "ivnet-feet",
                "--data",
                str(data),
                "--out",
                str(tmp_path / "iv"),
                "--quiet",
            ]
        )
        assert rc == 0 and (tmp_path / "iv" / "per_image.csv").is_file()

    def test_errors(self, data, tmp_path, capsys):
        assert cli_main(["evaluate", "--baseline", "ivnet-head", "--data", str(data)]) == 2
        assert "needs a CHECKPOINT" in capsys.readouterr().err
        bad = tmp_path / "bad.pt"
        bad.write_bytes(b"not a checkpoint at all")
        assert cli_main(["evaluate", str(bad), "--data", str(data)]) == 2
        assert "bad.pt: not a readable torch checkpoint" in capsys.readouterr().err
        assert cli_main(["evaluate", "--baseline", "cc-oracle", "--data", str(tmp_path / "none")]) == 2

    def test_teacher_forcing_changes_the_model_prediction(self, data, checkpoint):
        from sdca_models.data import CityUHKBEV, collate_sdca
        from sdca_models.training.loading import load_model

        model, _ = load_model(checkpoint)
        ds = CityUHKBEV(data, split="test")
        b = collate_sdca([ds[i] for i in range(3)])
        a = model_predictor(model)(b)
        t = model_predictor(model, teacher_forcing=True)(b)
        assert a.shape == t.shape == b["bev_map"].shape and not torch.allclose(a, t)


class TestCLIMistakes:
    """User mistakes: one stderr line naming the argument, exit 2, no traceback (an exception fails)."""

    @pytest.fixture(scope="class")
    def checkpoints(self, tmp_path_factory) -> dict[str, Path]:
        from sdca_models.network.bevnet import build_bevnet
        from sdca_models.training.checkpoint import FORMAT, atomic_save

        root = tmp_path_factory.mktemp("ckpts")
        torch.manual_seed(0)
        net = build_bevnet("bevnet-tiny")
        state = net.state_dict()
        key = next(k for k, v in state.items() if v.is_floating_point())
        state[key] = torch.full_like(state[key], float("nan"))
        payload = {"format": FORMAT, "kind": "weights", "config": {}, "model_config": net.config.to_dict()}
        atomic_save({**payload, "model": state, "progress": {}}, root / "nan.pt")
        (root / "garbage.pt").write_bytes(b"PK\x03\x04 certainly not a zip archive")
        (root / "a_file").write_text("mine")
        return {"nan": root / "nan.pt", "garbage": root / "garbage.pt", "file": root / "a_file"}

    CASES: ClassVar[dict[str, tuple[list[str], str]]] = {
        "batch size 0": (["--batch-size", "0"], "--batch-size"),
        "max images -1": (["--max-images", "-1"], "--max-images"),
        "pictures -1": (["--pictures", "-1"], "--pictures"),
        "device banana": (["--device", "banana"], "--device"),
        "device cuda:99": (["--device", "cuda:99"], "--device"),
        "NaN plane height": (["--plane-height", "nan"], "--plane-height"),
        "sigma 0": (["--sigma", "0"], "--sigma"),
        "recall above 1": (["--baseline", "det-pseudo", "--det-recall", "1.5"], "--det-recall"),
        "negative false positives": (
            ["--baseline", "det-pseudo", "--det-false-positives", "-1"],
            "--det-false",
        ),
        "NaN box noise": (["--baseline", "det-pseudo", "--det-noise", "nan"], "--det-noise"),
        "out is a file": (["--out", "{file}"], "--out"),
        "missing data": (["--data", "{missing}"], "--data"),
        "unknown split": (["--split", "banana"], "banana"),
        "model baseline without checkpoint": (["--baseline", "ivnet-head"], "CHECKPOINT"),
        "missing checkpoint": (["{missing}.pt"], "CHECKPOINT"),
        "garbage checkpoint": (["{garbage}"], "CHECKPOINT"),
        "NaN weights": (["{nan}"], "NaN"),
    }

    @pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
    def test_one_line_and_exit_2(self, case, data, checkpoints, tmp_path, capsys):
        extra, needle = self.CASES[case]
        where = {k: str(v) for k, v in checkpoints.items()} | {"missing": str(tmp_path / "none")}
        extra = [a.format(**where) for a in extra]
        argv = ["evaluate", "--data", str(data), "--out", str(tmp_path / "o"), "--quiet"]
        if not any(a.endswith(".pt") or a == "--baseline" for a in extra):
            argv += ["--baseline", "cc-oracle"]
        rc = cli_main(argv + extra)
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip()]
        assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
        assert lines[0].startswith("sdca evaluate: ") and needle in lines[0], err
        assert not (tmp_path / "o").exists()
        assert checkpoints["file"].read_text() == "mine"

    def test_max_images_is_checked_by_evaluate(self, dataset):
        with pytest.raises(ValueError, match="max_images must be >= 0"):
            evaluate(baseline_predictor("gt-bev"), dataset, max_images=-1)
