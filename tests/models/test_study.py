"""``sdca study``: the Table 1 study on tiny synthetic data — it completes, resumes without retraining,
writes exactly the JSON schema and one table row per (name, protocol), and refuses bad input (exit 2)."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import ClassVar

import pytest

from sdca_models.app.cli import main as cli_main
from sdca_models.app.detectors.baseline import APP_BASELINES
from sdca_models.app.study import (
    PROTOCOLS,
    RECIPES,
    StudyResult,
    authors_bev_stage,
    bevnet_rows,
    recipe_config,
    run_config,
    split_pretraining,
    study_json,
    study_markdown,
    study_plan,
)
from sdca_models.evaluation.baselines import BASELINES
from sdca_models.network.bevnet import ABLATIONS

ROW_KEYS = {"name", "protocol", "chamfer_m", "dn_pct", "risk_iou_pct", "bev_mse", "global_risk_mse", "images"}
#: Settings that keep the tiny runs tiny (bevnet-tiny, batches of 2, no loss-curve plots).
TINY = ["--preset", "bevnet-tiny", "--set", "data.batch_size=2", "--set", "data.val_max_images=2"]
TINY += ["--set", "log.plot=false", "--pictures", "2", "--quiet"]


def _table_rows(md: str, title_start: str) -> list[list[str]]:
    """The body rows (cells) of the table under the ``## `` heading that starts with ``title_start``."""
    section = md.split(f"## {title_start}", 1)[1].split("\n## ", 1)[0]
    lines = [ln for ln in section.splitlines() if ln.startswith("| ")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[1:]]  # without the header


class TestOutputs:
    def test_rows_are_bevnet_and_every_ablation(self):
        assert bevnet_rows() == ["bevnet"] + [f"bevnet-{a}" for a in ABLATIONS]
        assert bevnet_rows([]) == ["bevnet"]
        with pytest.raises(ValueError, match="unknown ablation"):
            bevnet_rows(["no-such"])

    def test_json_schema_and_markdown_rows(self):
        rows = [
            {
                "name": n,
                "protocol": p,
                "chamfer_m": 1.5,
                "dn_pct": 50.0,
                "risk_iou_pct": 60.0,
                "bev_mse": 2e-7,
                "global_risk_mse": 3e-4,
                "images": 7,
            }
            for p in PROTOCOLS
            for n in ("cc-oracle", "bevnet")
        ]
        result = StudyResult(rows=rows, train_minutes=1.25)
        data = study_json(result, "machine X", "sdca study ...")
        # The schema, plus the paired comparisons and the image size.
        assert set(data) == {"rows", "machine", "command", "minutes", "comparisons", "image_size"}
        assert data["minutes"] == 1.25 and data["image_size"] is None
        md = study_markdown(result, "machine X", "sdca study ...", 2.0)
        for title in ("Mixed", "Scene-disjoint"):
            body = _table_rows(md, title)
            assert [r[1] for r in body] == ["cc-oracle", "bevnet"]
            # ×1e-7, D / D_n, IoU, ×1e-4 written by hand from the row above
            assert body[1][2:] == ["2.00", "1.50 / 50.0", "60.00", "3.00", "7"]
        assert "1.25 / 41.7" in md  # the paper's BEV-Net row in the reference block


# --------------------------------------------------------------------------------------------------
# User errors: one line, exit 2 (no training)
# --------------------------------------------------------------------------------------------------


class TestRecipeAndPretraining:
    """The shared pretraining (``split_pretraining``) and the recipe rows (``recipe_config``), checked
    against the one-run schedule and the authors' config written out by hand."""

    BASE: ClassVar[dict] = {
        "optim": {"lr": 1e-3, "gamma": 0.9},
        "stages": [
            {"name": "pretrain", "epochs": 3, "train": ["head", "feet", "pose"], "loss": {"bev": 0.0}},
            {"name": "bev", "epochs": 1, "train": ["bev"], "teacher_forcing": True},
            {"name": "joint", "epochs": 5, "train": ["bev"], "unfreeze": [["pose"], ["feet"], ["head"]]},
        ],
    }

    def test_rows_continue_the_pretraining_schedule(self):
        pre, rest = split_pretraining(self.BASE)
        assert [st["name"] for st in pre] == ["pretrain"]
        assert [st["name"] for st in rest["stages"]] == ["bev", "joint"]
        # One run would be at lr · gamma^3 when its BEV stage starts (epoch 3); a row starts there.
        cfg = run_config(rest, "bevnet", "mixed", "d", "o", 1.0)
        assert cfg.optim.lr == pytest.approx(1e-3 * 0.9**3, rel=1e-12)
        assert cfg.optim.weight_decay == 0.01 and cfg.model.arch == {}

    def test_no_pretraining_when_the_first_stage_trains_bev(self):
        base = {"stages": self.BASE["stages"][1:]}
        assert split_pretraining(base) == ([], base)
        unfrozen = {"stages": [{"train": ["head"], "unfreeze": [["bev"]], "epochs": 2}]}
        assert split_pretraining(unfrozen)[0] == []

    def test_recipe_rows(self):
        _, rest = split_pretraining(self.BASE)
        wd = run_config(recipe_config(rest, "recipe-wd1e-5"), "recipe-wd1e-5", "mixed", "d", "o", 1.0)
        assert wd.optim.weight_decay == 1e-5 and [s.name for s in wd.stages] == ["bev", "joint"]
        assert wd.optim.lr == pytest.approx(1e-3 * 0.9**3, rel=1e-12)
        for name, decay in (("recipe-authors-schedule", 0.01), ("recipe-authors", 1e-5)):
            cfg = run_config(recipe_config(rest, name), name, "mixed", "d", "o", 1.0)
            (st,) = cfg.stages  # configs/bevnet-small-authors.toml's BEV stage, on the same 6 epochs
            assert (st.epochs, st.train, st.restart_lr, st.teacher_forcing_until) == (6, ["bev"], True, 0.025)
            assert st.unfreeze == [["head", "feet"], ["pose_decoder"], ["pose_encoder"]]
            assert st.unfreeze_at == [0.25, 0.5, 0.75]
            assert cfg.optim.lr == 1e-3 and cfg.optim.weight_decay == decay  # restarted at the base rate
        assert authors_bev_stage(6) == recipe_config(rest, "recipe-authors")["stages"][0]

    def test_plan(self):
        plan = study_plan(self.BASE, ["feet-only"], scene_ablations=False, recipes=True)
        assert plan == {"mixed": ["bevnet", "bevnet-feet-only", *RECIPES], "scene": ["bevnet"]}
        assert study_plan(self.BASE, ["feet-only"]) == {p: ["bevnet", "bevnet-feet-only"] for p in PROTOCOLS}


def test_the_long_run_is_the_committed_studys_bevnet_row_longer():
    """configs/study-144-bevnet-long.toml (docs/results.md, past the budget) is the config sdca study
    gives the bevnet row of configs/study-144.toml, but for its joint epochs, snapshots and budget."""
    from sdca_models.training.config import config_from_dict, config_to_dict, read_config_file

    root = Path(__file__).resolve().parents[2] / "configs"
    base = read_config_file(root / "study-144.toml")
    _, rest = split_pretraining(base)
    rest = {**rest, "model": {**rest.get("model", {}), "init_from": "runs/study/runs/mixed/pretrain/last.pt"}}
    row = config_to_dict(run_config(rest, "bevnet", "mixed", "data/synth-144", "runs/study", 15.0))
    long = config_to_dict(config_from_dict(read_config_file(root / "study-144-bevnet-long.toml")))
    assert long["stages"][1]["epochs"] == 15 and row["stages"][1]["epochs"] == 5
    assert long["optim"]["lr"] == pytest.approx(row["optim"]["lr"], rel=1e-9)
    for d in (row, long):
        d["stages"][1]["epochs"] = d["optim"]["lr"] = None
        for key in ("out_dir", "checkpoint", "log", "runtime"):
            d.pop(key)
    assert long == row


class TestUserErrors:
    @pytest.mark.parametrize("budget", ["0", "-1", "nan"])
    def test_budget_must_be_positive(self, tiny_data, tmp_path, capsys, budget):
        rc = cli_main(["study", "--data", str(tiny_data), "--budget", budget, "--out", str(tmp_path / "s")])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "--budget" in err
        assert not (tmp_path / "s").exists()

    def test_missing_data_dir(self, tmp_path, capsys):
        args = ["study", "--data", str(tmp_path / "nope"), "--budget", "1", "--out", str(tmp_path / "s")]
        rc = cli_main(args)
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "--data" in err and "does not exist" in err
        assert not (tmp_path / "s").exists()

    def test_resolution_must_match_the_data(self, tiny_data, tmp_path, capsys):
        args = ["study", "--data", str(tiny_data), "--budget", "1", "--out", str(tmp_path / "s")]
        rc = cli_main([*args, "--resolution", "96", "128"])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "64x96" in err

    def test_unknown_ablation_and_bad_setting(self, tiny_data, tmp_path, capsys):
        args = ["study", "--data", str(tiny_data), "--budget", "1", "--out", str(tmp_path / "s")]
        assert cli_main([*args, "--ablations", "no-such"]) == 2
        assert "--ablations" in capsys.readouterr().err
        assert cli_main([*args, "--set", "optim.lr=-1"]) == 2
        assert "optim.lr" in capsys.readouterr().err

    def test_a_protocol_without_test_images_is_refused_before_training(self, tiny_data, tmp_path, capsys):
        splits = json.loads((tiny_data / "splits.json").read_text())["protocols"]
        assert not splits["scene"]["test"]  # 2 scenes: none left for a scene-disjoint test part
        args = ["study", "--data", str(tiny_data), "--budget", "1", "--out", str(tmp_path / "s")]
        rc = cli_main(args)
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "--data" in err and "'scene' protocol" in err
        assert not (tmp_path / "s").exists()


# --------------------------------------------------------------------------------------------------
# The whole study on tiny data (trains: isolated, slow)
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def study_data(tmp_path_factory) -> Path:
    """4 scenes × 5 images of 64 × 96: every protocol's test part holds an image."""
    from sdca_models.data.synthetic import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("studydata")
    cfg = SynthConfig(
        image_size=(64, 96), num_scenes=4, images_per_scene=5, people_range=(1, 10), seed=5, compression=None
    )
    generate_dataset(root, cfg, workers=1, progress=False)
    return root


@pytest.mark.slow
@pytest.mark.isolated
class TestStudy:
    def test_completes_resumes_and_writes_the_schema(self, study_data, tmp_path, capsys):
        from sdca_models.training.checkpoint import load_checkpoint

        out = tmp_path / "study"
        args = ["study", "--data", str(study_data), "--budget", "0.02", "--out", str(out), *TINY]
        args += ["--ablations", "feet-only"]
        assert cli_main(args) == 0
        capsys.readouterr()
        data = json.loads((out / "study.json").read_text())
        assert set(data) == {"rows", "machine", "command", "minutes", "comparisons", "image_size"}
        assert data["image_size"] == [64, 96]
        assert data["command"].startswith("sdca study --data ") and "--budget 0.02" in data["command"]
        assert isinstance(data["machine"], str) and data["minutes"] > 0
        names = [*BASELINES, *APP_BASELINES, "bevnet", "bevnet-feet-only"]  # det-hog: the real detector
        splits = json.loads((study_data / "splits.json").read_text())
        for p in PROTOCOLS:
            rows = [r for r in data["rows"] if r["protocol"] == p]
            assert [r["name"] for r in rows] == names  # one row per (name, protocol)
            for r in rows:
                assert set(r) == ROW_KEYS
                assert r["images"] == len(splits["protocols"][p]["test"])  # every test image, from the file
                for k in ROW_KEYS - {"name", "protocol", "images"}:
                    assert r[k] is None or math.isfinite(r[k])
            gt = next(r for r in rows if r["name"] == "gt-bev")  # the GT map against itself
            assert gt["bev_mse"] == 0.0 and gt["risk_iou_pct"] == 100.0 and gt["global_risk_mse"] == 0.0
        md = (out / "study.md").read_text()
        for title in ("Mixed", "Scene-disjoint"):
            assert [r[1] for r in _table_rows(md, title)] == names
        assert (out / "study_maps.png").stat().st_size > 0
        assert (out / "study_curves.png").stat().st_size > 0
        runs = sorted(out.glob("runs/*/*/last.pt"))
        assert len(runs) == 3 * len(PROTOCOLS)  # the shared pretraining, bevnet, bevnet-feet-only
        for p in PROTOCOLS:  # every row starts from its own protocol's pretraining
            for n in ("bevnet", "bevnet-feet-only"):
                cfg = load_checkpoint(out / "runs" / p / n / "last.pt")["config"]
                assert cfg["model"]["init_from"] == str(out / "runs" / p / "pretrain" / "last.pt")
        compared = {(c["protocol"], c["b"]) for c in data["comparisons"]}
        assert {(p, "cc-oracle") for p in PROTOCOLS} | {
            (p, "bevnet-feet-only") for p in PROTOCOLS
        } <= compared
        for c in data["comparisons"]:
            assert c["a"] == "bevnet" and c["chamfer_m"]["images"] == len(
                splits["protocols"][c["protocol"]]["test"]
            )
            lo, hi = c["risk_iou_pct"]["ci95"]
            assert lo <= c["risk_iou_pct"]["mean_difference"] <= hi
        stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/**/*") if p.is_file()}

        # A rerun trains nothing (no file of any run changes) and reports the same rows.
        assert cli_main(args) == 0
        assert {p: p.stat().st_mtime_ns for p in out.glob("runs/**/*") if p.is_file()} == stamps
        assert json.loads((out / "study.json").read_text())["rows"] == data["rows"]

        # A larger budget continues every run from its checkpoint (a step budget keeps it short).
        steps = {p: load_checkpoint(p)["progress"]["step"] for p in runs}
        more = [a if a != "0.02" else "20" for a in args]
        assert cli_main([*more, "--set", f"runtime.max_steps={max(steps.values()) + 1}"]) == 0
        for p in runs:
            assert load_checkpoint(p)["progress"]["step"] > steps[p]
        assert re.search(r"--budget 20 ", json.loads((out / "study.json").read_text())["command"])
