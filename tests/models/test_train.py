"""The training layer: config loading and overrides, the staged plan of paper §5.1, and a tiny staged run
(frozen branches stay frozen, logs and plots, best checkpoint, budgets, data generation, the CLI)."""

from __future__ import annotations

import csv
import json
import math
import shlex
from pathlib import Path

import pytest
import torch

from sdca_models.app.cli import main as cli_main
from sdca_models.network.losses import LOSS_TERMS
from sdca_models.training.checkpoint import load_checkpoint
from sdca_models.training.config import (
    VAL_KEYS,
    ConfigError,
    TrainConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    load_config,
    parse_override,
)
from sdca_models.training.stages import plan_epoch
from sdca_models.training.trainer import Trainer, build_model, seed_everything

REPO = Path(__file__).resolve().parents[2]


# Trains, so oneDNN runs: a native crash fails one test, not the suite (see tests/conftest.py).
pytestmark = pytest.mark.isolated


def tiny_config(data: Path, out: Path) -> dict:
    return {
        "seed": 2,
        "out_dir": str(out),
        "data": {"root": str(data), "batch_size": 2, "hflip": 0.5},
        "model": {"preset": "bevnet-tiny"},
        "stages": [
            {"name": "pretrain", "epochs": 1, "train": ["head", "feet", "pose"], "loss": {"bev": 0.0}},
            {"name": "bev", "epochs": 1, "train": ["bev"], "teacher_forcing": True},
            {"name": "joint", "epochs": 1, "train": ["head", "feet", "pose", "bev"]},
        ],
        "checkpoint": {"snapshot_every_epochs": 1},
        "log": {"progress": False, "plot": True},
        "runtime": {"device": "cpu"},
    }


# --------------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------------


class TestConfig:
    def test_defaults_are_the_paper_recipe(self):
        cfg = TrainConfig()
        # Paper §5.1 and §4.4, written out by hand.
        assert (cfg.optim.lr, cfg.optim.gamma, cfg.data.batch_size) == (8e-4, 0.98, 8)
        assert [(s.name, s.epochs) for s in cfg.stages] == [("pretrain", 50), ("bev", 5), ("joint", 195)]
        w = cfg.loss
        assert (w.bev, w.head, w.feet, w.angle, w.height, w.alpha, w.magnification) == (
            8.0,
            1.0,
            1.0,
            2.0,
            0.02,
            1.25e-6,
            100.0,
        )

    def test_paper_config_file(self):
        cfg = load_config(REPO / "configs" / "bevnet.toml")
        assert cfg.model.preset == "bevnet"
        assert config_to_dict(cfg)["stages"] == config_to_dict(TrainConfig())["stages"]
        assert config_to_dict(cfg)["loss"] == config_to_dict(TrainConfig())["loss"]
        assert (cfg.optim.lr, cfg.optim.gamma, cfg.data.batch_size) == (8e-4, 0.98, 8)

    @pytest.mark.parametrize("name", ["bevnet-small.toml", "acceptance-small.toml", "bevnet-shipped.toml"])
    def test_shipped_configs_load(self, name):
        cfg = load_config(REPO / "configs" / name)
        assert cfg.model.preset == "bevnet-small"

    def test_toml_and_yaml_agree(self, tmp_path):
        yaml = pytest.importorskip("yaml")
        d = {
            "seed": 3,
            "optim": {"lr": 1e-3, "betas": [0.8, 0.9]},
            "stages": [{"name": "a", "epochs": 2, "train": ["bev"], "loss": {"head": 0.5}}],
        }
        (tmp_path / "c.yaml").write_text(yaml.safe_dump(d))
        (tmp_path / "c.toml").write_text(
            "seed = 3\n[optim]\nlr = 1e-3\nbetas = [0.8, 0.9]\n"
            '[[stages]]\nname = "a"\nepochs = 2\ntrain = ["bev"]\nloss = { head = 0.5 }\n'
        )
        a, b = load_config(tmp_path / "c.yaml"), load_config(tmp_path / "c.toml")
        assert config_to_dict(a) == config_to_dict(b)
        assert a.optim.betas == (0.8, 0.9) and a.stages[0].loss == {"head": 0.5}

    def test_round_trip(self):
        cfg = load_config(REPO / "configs" / "bevnet-small.toml")
        assert config_to_dict(config_from_dict(config_to_dict(cfg))) == config_to_dict(cfg)

    def test_overrides(self):
        cfg = load_config(
            None,
            [
                "optim.lr=4e-4",
                "data.hflip=0",
                "stages.1.epochs=3",
                "model.arch.use_feet=false",
                "out_dir=runs/x",
                "optim.betas=[0.5, 0.6]",
                'model.preset="bevnet-tiny"',
            ],
        )
        assert cfg.optim.lr == 4e-4 and isinstance(cfg.data.hflip, float) and cfg.data.hflip == 0.0
        assert cfg.stages[1].epochs == 3 and cfg.model.arch == {"use_feet": False}
        assert cfg.out_dir == "runs/x" and cfg.optim.betas == (0.5, 0.6) and cfg.model.preset == "bevnet-tiny"
        assert parse_override("a.b=1") == (["a", "b"], 1)
        assert apply_overrides({"x": {"y": 1}}, ["x.y=2"]) == {"x": {"y": 2}}

    @pytest.mark.parametrize(
        ("override", "message"),
        [
            ("optim.lrr=1", r"optim\.lrr"),
            ("data.batch_size=2.5", r"data\.batch_size: expected an integer"),
            ("data.hflip=true", r"data\.hflip: expected a number"),
            ("data.hflip=1.5", r"data\.hflip: expected a probability"),
            ("stages.9.epochs=1", r"stages\.9: expected an index"),
            ('stages.0.train=["head", "legs"]', r"stages\.0: unknown branch 'legs'"),
            ("stages.0.loss.beta=1", r"stages\.0\.loss: unknown loss weight"),
            ("model.arch.vgg_depth=3", r"model\.arch: unknown BEVNetConfig fields \['vgg_depth'\]"),
            ('model.preset="huge"', r"model\.preset: expected one of"),
            ('runtime.amp="fp8"', r"runtime\.amp"),
            ('checkpoint.best_metric="accuracy"', r"checkpoint\.best_metric"),
            ("optim.lr", r"expected KEY=VALUE"),
            ('out_dir=""', r"out_dir: expected a folder, got an empty string"),  # not the current folder
            ('data.root=" "', r"data\.root: expected a folder, got an empty string"),
        ],
    )
    def test_bad_settings_name_the_field(self, override, message):
        with pytest.raises(ConfigError, match=message):
            load_config(None, [override])

    @pytest.mark.parametrize(
        ("override", "message"),
        [
            ("synth.num_scene=3", r"unknown key\(s\) \['synth\.num_scene'\]"),  # a typo, named at load
            ('synth.sigma="wide"', r"synth\.sigma: expected a number"),
            ("synth.image_size=[64]", r"synth\.image_size: expected 2 values"),
            ("synth.image_size=[8, 8]", r"synth: image_size must be two integers >= 16"),
            ('synth.preset="huge"', r"synth: preset must be one of"),
            ("synth.workers=0", r"synth\.workers: expected >= 1"),
        ],
    )
    def test_synth_table_is_checked_like_every_table(self, override, message):
        with pytest.raises(ConfigError, match=message):
            load_config(None, [override])

    def test_synth_table_gives_the_generator_settings(self):
        from sdca_models.training.config import synth_settings

        cfg = load_config(None, ['synth.preset="small"', "synth.image_size=[64, 96]", "synth.workers=1"])
        scfg, workers = synth_settings(cfg.synth)
        # The small preset's scene counts (8 x 12, data.md) with the image size replaced.
        assert (scfg.image_size, scfg.num_scenes, scfg.images_per_scene, workers) == ((64, 96), 8, 12, 1)

    def test_missing_file(self, tmp_path):
        with pytest.raises(ConfigError, match="no such config file"):
            load_config(tmp_path / "none.toml")
        (tmp_path / "bad.toml").write_text("seed = [")
        with pytest.raises(ConfigError, match="not valid TOML"):
            load_config(tmp_path / "bad.toml")


# --------------------------------------------------------------------------------------------------
# The staged plan
# --------------------------------------------------------------------------------------------------


class TestPlan:
    def test_paper_schedule(self):
        cfg = TrainConfig()
        expect = {
            0: ("head", "feet", "pose"),
            49: ("head", "feet", "pose"),
            50: ("bev",),
            54: ("bev",),
            55: ("bev",),
            56: ("pose", "bev"),
            57: ("feet", "pose", "bev"),
            58: ("head", "feet", "pose", "bev"),
            249: ("head", "feet", "pose", "bev"),
        }
        for e, trainable in expect.items():
            p = plan_epoch(cfg, e)
            assert p.trainable == trainable, e
            assert p.lr_epoch == e  # one exponential schedule over the whole run
        assert plan_epoch(cfg, 10).weights.bev == 0.0 and plan_epoch(cfg, 50).weights.bev == 8.0
        assert not plan_epoch(cfg, 10).track_best and plan_epoch(cfg, 50).track_best
        assert plan_epoch(cfg, 49).last_of_stage and not plan_epoch(cfg, 48).last_of_stage
        with pytest.raises(ValueError, match="outside"):
            plan_epoch(cfg, 250)

    def test_restart_lr(self):
        cfg = load_config(None, ["stages.2.restart_lr=true"])
        assert plan_epoch(cfg, 54).lr_epoch == 54 and plan_epoch(cfg, 55).lr_epoch == 0
        assert plan_epoch(cfg, 60).lr_epoch == 5

    def test_bev_trained_with_zero_weight_is_refused(self):
        cfg = load_config(None, ['stages.0.train=["bev"]'])
        with pytest.raises(ConfigError, match="BEV loss weight is 0"):
            plan_epoch(cfg, 0)


# --------------------------------------------------------------------------------------------------
# The recipe's choices where the paper is silent (issue 15): weight decay, the authors' unfreeze schedule
# as fractions, the learning-rate restart, the single plane of "no group transform"
# --------------------------------------------------------------------------------------------------


def _authors_stage(epochs: int) -> dict:
    return {
        "name": "bev",
        "epochs": epochs,
        "train": ["bev"],
        "teacher_forcing_until": 0.025,
        "unfreeze": [["head", "feet"], ["pose_decoder"], ["pose_encoder"]],
        "unfreeze_at": [0.25, 0.5, 0.75],
        "restart_lr": True,
    }


def _expected_authors_plan(bounds: tuple[int, int, int, int], epochs: int) -> list[tuple]:
    """(trainable, teacher forcing) per epoch of the stage, from the phase boundaries written by hand."""
    gt_end, hf, dec, enc = bounds
    plan = []
    for e in range(epochs):
        if e < hf:
            trainable = ("bev",)
        elif e < dec:
            trainable = ("head", "feet", "bev")
        elif e < enc:
            trainable = ("head", "feet", "pose_decoder", "bev")
        else:
            trainable = ("head", "feet", "pose", "bev")
        plan.append((trainable, e < gt_end))
    return plan


class TestRecipe:
    @pytest.mark.parametrize(
        ("epochs", "bounds"),
        [
            (200, (5, 50, 100, 150)),  # the authors' run: routines end at epochs 5, 50, 100, 150 of 200
            (43, (2, 11, 22, 33)),  # 0.025·43 = 1.075, 0.25·43 = 10.75, 21.5, 32.25, rounded up
            (4, (1, 1, 2, 3)),  # 0.1, 1, 2, 3
        ],
    )
    def test_authors_schedule_follows_the_fractions(self, epochs, bounds):
        pre = {"name": "pretrain", "epochs": 3, "train": ["head", "feet", "pose"], "loss": {"bev": 0.0}}
        cfg = config_from_dict({"stages": [pre, _authors_stage(epochs)]})
        got = [
            (plan_epoch(cfg, 3 + e).trainable, plan_epoch(cfg, 3 + e).teacher_forcing) for e in range(epochs)
        ]
        assert got == _expected_authors_plan(bounds, epochs)
        # The schedule restarts at the BEV stage's first epoch.
        assert [plan_epoch(cfg, e).lr_epoch for e in (0, 2, 3, 4)] == [0, 2, 0, 1]
        assert not plan_epoch(cfg, 0).teacher_forcing

    def test_authors_config_file(self):
        cfg = load_config(REPO / "configs" / "bevnet-small-authors.toml")
        small = load_config(REPO / "configs" / "bevnet-small.toml")
        assert cfg.optim.weight_decay == 1e-5 and small.optim.weight_decay == 0.01
        assert [(s.name, s.epochs) for s in cfg.stages] == [("pretrain", 10), ("bev", 43)]
        assert cfg.total_epochs == small.total_epochs  # the same number of epochs as ours
        bev = cfg.stages[1]
        assert bev.unfreeze_at == [0.25, 0.5, 0.75]
        assert (bev.teacher_forcing_until, bev.restart_lr) == (0.025, True)
        assert plan_epoch(cfg, 10).lr_epoch == 0 and plan_epoch(cfg, 10).teacher_forcing

    def test_no_group_plane_heights(self):
        for name, height in (("no-group-1.5675m", 1.5675), ("no-group-1.75m", 1.75)):
            cfg = load_config(REPO / "configs" / "ablations" / f"{name}.toml")
            model = build_model(cfg)
            assert tuple(model.head_planes) == (height,)

    @pytest.mark.parametrize(
        ("override", "match"),
        [
            ("stages.2.unfreeze_at=[0.5]", "one fraction per unfreeze group"),
            ("stages.2.unfreeze_at=[0.1, 0.2, 1.0]", r"in \[0, 1\)"),
            ("stages.2.unfreeze_at=[0.5, 0.2, 0.7]", "non-decreasing"),
            ("stages.2.teacher_forcing_until=1.5", "fraction in"),
            ('stages.2.unfreeze=[["pose_middle"], ["feet"], ["head"]]', "unknown branch 'pose_middle'"),
        ],
    )
    def test_bad_recipe_keys_name_the_field(self, override, match):
        with pytest.raises(ConfigError, match=match):
            load_config(None, [override])
        with pytest.raises(ConfigError, match=r"stages\.1\.teacher_forcing_until"):
            load_config(None, ["stages.1.teacher_forcing=true", "stages.1.teacher_forcing_until=0.5"])

    def test_model_parts_split_the_pose_branch(self):
        from sdca_models.training.trainer import model_parts

        model = build_model(load_config(None, ["model.preset=bevnet-tiny"]))
        parts = model_parts(model)
        assert sorted(parts) == ["bev", "feet", "head", "pose_decoder", "pose_encoder"]
        ids = [id(p) for m in parts.values() for p in m.parameters()]
        assert len(ids) == len(set(ids)) and set(ids) == {id(p) for p in model.parameters()}
        assert parts["pose_encoder"] is model.pose.backbone and parts["pose_decoder"] is model.pose.head

    def test_optimiser_gets_the_weight_decay(self, tiny_data, tmp_path):
        for wd in (1e-5, 0.01):
            d = tiny_config(tiny_data, tmp_path / f"wd{wd}")
            d["optim"] = {"weight_decay": wd}
            trainer = Trainer(config_from_dict(d))
            trainer._setup()
            assert [g["weight_decay"] for g in trainer.optimizer.param_groups] == [wd]

    @pytest.mark.slow
    @pytest.mark.parametrize("restart", [True, False])
    def test_learning_rate_restarts_at_the_bev_stage(self, tiny_data, tmp_path, restart):
        d = tiny_config(tiny_data, tmp_path / "lr")
        d["optim"] = {"lr": 1e-3, "gamma": 0.5}
        d["stages"] = [d["stages"][0], {"name": "bev", "epochs": 2, "train": ["bev"], "restart_lr": restart}]
        d["data"]["val_max_images"] = 2
        d["log"]["plot"] = False
        trainer = Trainer(config_from_dict(d))
        seen = []
        step = trainer._step

        def spy(net, batch, plan):
            seen.append((plan.epoch, trainer.optimizer.param_groups[0]["lr"]))
            return step(net, batch, plan)

        trainer._step = spy
        trainer.fit()
        lrs = {e: lr for e, lr in seen}
        assert len({lr for e, lr in seen if e == 1}) == 1
        assert lrs == ({0: 1e-3, 1: 1e-3, 2: 5e-4} if restart else {0: 1e-3, 1: 5e-4, 2: 2.5e-4})

    @pytest.mark.slow
    def test_trainer_follows_the_authors_schedule(self, tiny_data, tmp_path):
        d = tiny_config(tiny_data, tmp_path / "authors")
        d["stages"] = [_authors_stage(4)]
        d["stages"][0]["teacher_forcing_until"] = 0.25
        d["data"]["val_max_images"] = 2
        d["log"]["plot"] = False
        trainer = Trainer(config_from_dict(d))
        seen: dict[int, tuple] = {}
        forward = trainer._forward

        def spy(net, batch, teacher):
            m = trainer.model
            grads = tuple(
                all(p.requires_grad for p in mod.parameters())
                for mod in (m.head, m.feet, m.pose.head, m.pose.backbone, m.bev_decoder)
            )
            if m.training:  # a training step, not validation
                seen.setdefault(trainer.state["epoch"], (teacher, grads, m.pose.backbone.training))
            return forward(net, batch, teacher)

        trainer._forward = spy
        trainer.fit()
        # (teacher forcing, requires_grad of head, feet, pose decoder, pose encoder, BEV decoder, pose
        # encoder in training mode), epoch by epoch: the plan of (4, (1, 1, 2, 3)) above, by hand.
        assert seen == {
            0: (True, (False, False, False, False, True), False),
            1: (False, (True, True, False, False, True), False),
            2: (False, (True, True, True, False, True), False),
            3: (False, (True, True, True, True, True), True),
        }


# --------------------------------------------------------------------------------------------------
# A tiny staged run
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_run(tiny_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    cfg = config_from_dict(tiny_config(tiny_data, out))
    summary = Trainer(cfg).fit()
    seed_everything(cfg.seed)
    init = build_model(cfg).state_dict()
    return out, cfg, summary, init


def _branch_keys(state: dict, branch: str) -> list[str]:
    prefixes = {
        "bev": ("attention.", "bev_decoder."),
        "head": ("head.",),
        "feet": ("feet.",),
        "pose": ("pose.",),
    }
    return [k for k in state if k.startswith(prefixes[branch])]


@pytest.mark.slow
class TestTinyRun:
    def test_summary(self, tiny_run):
        out, _, summary, _ = tiny_run
        assert summary["status"] == "finished" and summary["epoch"] == 3
        assert summary["step"] == 3 * 5  # 10 training images, batch 2
        assert load_checkpoint(out / "last.pt")["progress"]["finished"]

    def test_frozen_branches_do_not_change(self, tiny_run):
        out, _, _, init = tiny_run
        e1 = load_checkpoint(out / "epoch_0001.pt")["model"]  # after pretraining
        e2 = load_checkpoint(out / "epoch_0002.pt")["model"]  # after the BEV stage
        e3 = load_checkpoint(out / "epoch_0003.pt")["model"]  # after the joint stage
        for k in _branch_keys(init, "bev"):  # frozen (and in eval mode: running stats too) in pretraining
            assert torch.equal(e1[k], init[k]), k
        for b in ("head", "feet", "pose"):
            assert any(not torch.equal(e1[k], init[k]) for k in _branch_keys(init, b)), b
            for k in _branch_keys(init, b):  # frozen in the BEV stage
                assert torch.equal(e2[k], e1[k]), k
            assert any(not torch.equal(e3[k], e2[k]) for k in _branch_keys(init, b)), b
        assert any(not torch.equal(e2[k], e1[k]) for k in _branch_keys(init, "bev"))

    def test_logs(self, tiny_run):
        out, cfg, _, _ = tiny_run
        rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
        steps = [r for r in rows if r["kind"] == "step"]
        epochs = [r for r in rows if r["kind"] == "epoch"]
        assert [r["step"] for r in steps] == list(range(1, 16))
        assert all(set(LOSS_TERMS) <= set(r) and math.isfinite(r["loss"]) for r in steps)
        assert [r["stage"] for r in epochs] == ["pretrain", "bev", "joint"]
        for e, r in enumerate(epochs):
            assert r["lr"] == pytest.approx(8e-4 * 0.98**e)
            for k in (
                "train/loss",
                "val/loss",
                "val/bev",
                "val/chamfer",
                "val/risk_iou",
                "val/sdca_bev_mse",
                "val/height_abs",
            ):
                assert math.isfinite(r[k]), k
        # Each logged step loss is the weighted sum of its terms (pretraining: no BEV term).
        w = cfg.loss
        for r in steps:
            bev_w = 0.0 if r["stage"] == "pretrain" else w.bev
            total = bev_w * r["bev"] + w.head * r["head"] + w.feet * r["feet"] + w.pose * r["pose"]
            assert r["loss"] == pytest.approx(total, rel=1e-5)
        # checkpoint.best_metric may name exactly the keys validation logs (config.VAL_KEYS): a metric
        # renamed in the trainer but not in the config must fail here.
        for r in epochs:
            assert {k[4:] for k in r if k.startswith("val/")} == set(VAL_KEYS)
        with (out / "steps.csv").open() as fh:
            assert len(list(csv.DictReader(fh))) == 15
        with (out / "epochs.csv").open() as fh:
            assert [r["stage"] for r in csv.DictReader(fh)] == ["pretrain", "bev", "joint"]
        assert (out / "loss_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert json.loads((out / "summary.json").read_text())["status"] == "finished"

    def test_best_checkpoint_only_when_bev_is_trained(self, tiny_run):
        out, _, summary, _ = tiny_run
        best = load_checkpoint(out / "best.pt")
        assert summary["best"]["epoch"] in (2, 3) and summary["best"]["metric"] == "chamfer"
        rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
        chamfer = {r["epoch"]: r["val/chamfer"] for r in rows if r["kind"] == "epoch"}
        assert summary["best"]["value"] == pytest.approx(min(chamfer[2], chamfer[3]))
        assert best["progress"]["epoch"] == summary["best"]["epoch"]

    def test_reproducible(self, tiny_run, tiny_data, tmp_path):
        out, _, _, _ = tiny_run
        d = tiny_config(tiny_data, tmp_path / "again")
        d["runtime"]["max_steps"] = 5
        Trainer(config_from_dict(d)).fit()
        a = load_checkpoint(out / "epoch_0001.pt")["model"]
        b = load_checkpoint(tmp_path / "again" / "last.pt")["model"]
        assert all(torch.equal(a[k], b[k]) for k in a)


class TestMissingData:
    """A config whose data is missing fails in one line that gives the ``sdca synth`` command making it."""

    @pytest.mark.parametrize(
        ("name", "command"),
        [
            ("bevnet-small.toml", "sdca synth data/synth-small --preset small"),
            ("bevnet.toml", "sdca synth data/synth --preset default"),
            (
                "acceptance-small.toml",  # from its [synth] table
                "sdca synth data/synth-acceptance --preset small --num-scenes 40 --images-per-scene 75 "
                "--sigma 2.5 --seed 0",
            ),
        ],
    )
    def test_synth_command_of_the_shipped_configs(self, name, command):
        from sdca_models.training.datasets import synth_command

        assert synth_command(load_config(REPO / "configs" / name)) == command

    def test_cli_names_the_command(self, tmp_path, capsys):
        # The README's researcher block ran `sdca train configs/bevnet-small.toml` without its data.
        missing = tmp_path / "no data here"
        rc = cli_main(["train", str(REPO / "configs/bevnet-small.toml"), "--data", str(missing), "--quiet"])
        err = capsys.readouterr().err
        assert rc == 2 and len(err.strip().splitlines()) == 1
        assert f"data.root: {missing} does not exist" in err
        assert f"`sdca synth '{missing}' --preset small`" in err

    @pytest.mark.slow
    def test_the_command_makes_the_data(self, tmp_path):
        from sdca_models.training.datasets import build_datasets

        root = tmp_path / "gen"
        root.mkdir()  # an empty folder: no scene file yet
        synth = {"preset": "small", "image_size": [64, 96], "num_scenes": 2, "images_per_scene": 5, "seed": 1}
        synth.update(workers=1, compression=None)  # a few seconds: no process pool, no gzip
        out = tmp_path / "out"
        cfg = config_from_dict({"out_dir": str(out), "data": {"root": str(root)}, "synth": synth})
        with pytest.raises(ConfigError, match="holds no scene_NNN.h5 files; make the data with `") as info:
            build_datasets(cfg)
        argv = shlex.split(str(info.value).split("`")[1])
        assert argv[:2] == ["sdca", "synth"]
        assert cli_main([*argv[1:], "--quiet"]) == 0
        train, val = build_datasets(cfg)  # the config's data now exists
        parts = json.loads((root / "splits.json").read_text())["protocols"]["mixed"]
        assert (len(train), len(val)) == (len(parts["train"]), len(parts["val"])) and len(train) > 0
        assert len(list(root.glob("scene_*.h5"))) == 2
        assert not out.exists()  # nothing was written for the run


def _one_line_exit_2(argv: list[str], capsys) -> str:
    """Run ``sdca ARGV``; it must exit 2 with one line on stderr (no traceback). Returns the line."""
    rc = cli_main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("sdca train: ")
    return err


class TestUserErrors:
    """Mistakes in the files ``sdca train`` is given: one line naming the file or key, exit 2."""

    def test_binary_config(self, tmp_path, capsys):
        path = tmp_path / "c.toml"
        path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe\x00")  # a picture saved under a config's name
        err = _one_line_exit_2(["train", str(path)], capsys)
        assert f"{path}: not a text file" in err

    def test_garbled_yaml_is_one_line(self, tmp_path, capsys):
        pytest.importorskip("yaml")
        path = tmp_path / "c.yaml"
        path.write_text("seed: [1, 2\ndata: {root: x\n")
        assert f"{path}: not valid YAML" in _one_line_exit_2(["train", str(path)], capsys)

    def test_unreadable_split_file(self, tmp_path, capsys):
        root = tmp_path / "data"
        root.mkdir()
        (root / "scene_000.h5").write_bytes(b"")  # scene files, but no splits.json
        err = _one_line_exit_2(
            ["train", str(REPO / "configs/bevnet-small.toml"), "--data", str(root)], capsys
        )
        assert "splits.json" in err

    @pytest.mark.slow
    @pytest.mark.parametrize("content", [None, b"not a state dict"])
    def test_weight_files(self, tiny_data, tmp_path, capsys, content):
        weights = tmp_path / "vgg16_bn.pth"
        if content is not None:
            weights.write_bytes(content)
        cfg = tmp_path / "c.toml"
        cfg.write_text(
            f'out_dir = "{tmp_path / "out"}"\n[data]\nroot = "{tiny_data}"\nbatch_size = 2\n'
            f'[model]\npreset = "bevnet-tiny"\nvgg_weights = "{weights}"\n[[stages]]\nname = "joint"\n'
        )
        err = _one_line_exit_2(["train", str(cfg), "--quiet", "--device", "cpu"], capsys)
        assert "model.vgg_weights" in err and str(weights) in err


class TestExistingRun:
    """``sdca train`` into a folder that holds a run: refused without ``--resume`` or ``--force``."""

    @staticmethod
    def _old_run(out: Path) -> dict[str, bytes]:
        out.mkdir()
        files = {"last.pt": b"old checkpoint", "log.jsonl": b'{"kind": "step"}\n', "notes.txt": b"mine"}
        for name, data in files.items():
            (out / name).write_bytes(data)
        return files

    def test_refused_and_untouched(self, tmp_path, capsys):
        out = tmp_path / "run"
        files = self._old_run(out)
        argv = ["train", str(REPO / "configs/bevnet-small.toml"), "--out", str(out), "--data", str(tmp_path)]
        err = _one_line_exit_2(argv, capsys)
        assert f"out_dir: {out} already holds a run" in err and "--resume" in err and "--force" in err
        assert {p.name: p.read_bytes() for p in out.iterdir()} == files
        assert "give one of them" in _one_line_exit_2([*argv, "--resume", "--force"], capsys)

    @pytest.mark.slow
    def test_force_starts_over(self, tiny_data, tmp_path, capsys):
        out = tmp_path / "run"
        self._old_run(out)
        (out / "epoch_0007.pt").write_bytes(b"a snapshot of the old run")
        cfg = tmp_path / "c.toml"
        cfg.write_text(
            f'out_dir = "{out}"\n[data]\nroot = "{tiny_data}"\nbatch_size = 2\n'
            '[model]\npreset = "bevnet-tiny"\n[[stages]]\nname = "joint"\nepochs = 1\n'
            "[log]\nplot = false\n"
        )
        assert cli_main(["train", str(cfg), "--force", "--max-steps", "1", "--quiet", "--device", "cpu"]) == 0
        assert json.loads(capsys.readouterr().out)["step"] == 1
        # The old run's files are gone (no stale snapshot beside the new run); the user's own file stays.
        assert not (out / "epoch_0007.pt").exists() and (out / "notes.txt").read_bytes() == b"mine"
        assert load_checkpoint(out / "last.pt")["progress"]["step"] == 1
        assert [json.loads(x)["step"] for x in (out / "log.jsonl").read_text().splitlines()] == [1]


@pytest.mark.slow
class TestBudgetsAndErrors:
    def test_time_budget_stops_with_checkpoint(self, tiny_data, tmp_path):
        d = tiny_config(tiny_data, tmp_path / "t")
        d["runtime"]["max_minutes"] = 1e-6
        s = Trainer(config_from_dict(d)).fit()
        assert s["status"] == "stopped" and s["step"] == 1
        assert load_checkpoint(tmp_path / "t" / "last.pt")["progress"]["step"] == 1

    def test_cpu_ignores_amp_and_runs_channels_last(self, tiny_data, tmp_path):
        # Channels-last, except where oneDNN takes its AVX2 path (its channels-last 1x1 weight gradient
        # corrupts the heap, docs/upstream-issues.md): read from /proc/cpuinfo and oneDNN's ISA cap.
        import os

        cpuinfo = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
        flags = set(next((ln for ln in cpuinfo.splitlines() if ln.startswith("flags")), "").split())
        cap = (os.environ.get("ONEDNN_MAX_CPU_ISA") or os.environ.get("DNNL_MAX_CPU_ISA") or "").upper()
        avx512 = {"avx512f", "avx512bw", "avx512vl", "avx512dq"} <= flags
        avx2_path = "avx2" in flags and cap not in ("AVX", "SSE41") and (cap.startswith("AVX2") or not avx512)
        d = tiny_config(tiny_data, tmp_path / "amp")
        d["runtime"].update(amp="bf16", channels_last=True, max_steps=2)
        with pytest.warns(UserWarning) as caught:
            trainer = Trainer(config_from_dict(d))
            s = trainer.fit()
        messages = [str(w.message) for w in caught]
        assert any("CPU training stays float32" in m for m in messages)
        assert sum("runtime.channels_last = true ignored" in m for m in messages) == int(avx2_path)
        assert s["status"] == "stopped" and s["step"] == 2
        w = trainer.model.head.encoder.features[0].weight
        assert w.dtype == torch.float32
        assert w.is_contiguous(memory_format=torch.channels_last) != avx2_path
        assert w.is_contiguous() == avx2_path
        assert load_checkpoint(tmp_path / "amp" / "last.pt")["scaler"] == {}

    def test_non_finite_loss_raises(self, tiny_data, tmp_path, monkeypatch):
        import sdca_models.training.trainer as tr

        real = tr.bevnet_loss

        def nan_loss(*a, **k):
            out = real(*a, **k)
            out["loss"] = out["loss"] * float("nan")
            return out

        monkeypatch.setattr(tr, "bevnet_loss", nan_loss)
        with pytest.raises(FloatingPointError, match=r"non-finite loss at step 1 .*last checkpoint"):
            Trainer(config_from_dict(tiny_config(tiny_data, tmp_path / "n"))).fit()

    def test_batch_larger_than_data(self, tiny_data, tmp_path):
        d = tiny_config(tiny_data, tmp_path / "b")
        d["data"]["batch_size"] = 64
        with pytest.raises(ConfigError, match="larger than the 10 training images"):
            Trainer(config_from_dict(d)).fit()

    def test_generates_missing_data_and_cli(self, tmp_path, capsys):
        cfg = tmp_path / "c.toml"
        cfg.write_text(
            f'out_dir = "{tmp_path / "out"}"\n[data]\nroot = "{tmp_path / "gen"}"\nbatch_size = 2\n'
            '[model]\npreset = "bevnet-tiny"\n[[stages]]\nname = "joint"\nepochs = 1\n'
            '[synth]\npreset = "small"\nimage_size = [64, 96]\nnum_scenes = 2\nimages_per_scene = 6\n'
            "people_range = [1, 6]\nworkers = 1\n"
        )
        assert cli_main(["train", str(cfg), "--max-steps", "2", "--quiet", "--device", "cpu"]) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["status"] == "stopped" and summary["step"] == 2
        assert len(list((tmp_path / "gen").glob("scene_*.h5"))) == 2
        assert cli_main(["train", str(cfg), "--set", "optim.lr=-1"]) == 2
        assert "optim.lr: expected > 0" in capsys.readouterr().err
        assert cli_main(["train", str(cfg), "--resume", "--out", str(tmp_path / "nothing")]) == 2
        assert "no such checkpoint" in capsys.readouterr().err


# --------------------------------------------------------------------------------------------------
# The room's public names
# --------------------------------------------------------------------------------------------------


def test_every_public_name_of_the_training_room_is_used():
    """A name in a training module's ``__all__`` is used somewhere in src/, tests/ or benchmarks/ besides
    its definition and its ``__all__`` entry: dead code fails here. (Name no such function in this file:
    the mention would count as a use.)"""
    import importlib
    import pkgutil
    import re
    from collections import Counter

    import sdca_models.training as room

    words = Counter(
        w
        for d in ("src", "tests", "benchmarks")
        for p in (REPO / d).rglob("*.py")
        for w in re.findall(r"\w+", p.read_text())
    )
    unused = []
    for info in pkgutil.iter_modules(room.__path__):
        module = importlib.import_module(f"sdca_models.training.{info.name}")
        for name in getattr(module, "__all__", ()):
            if words[name] <= 2:  # the definition and the __all__ entry
                unused.append(f"{info.name}.{name}")
    assert unused == []


# --------------------------------------------------------------------------------------------------
# A kill between the checkpoint writes of an epoch
# --------------------------------------------------------------------------------------------------


class _Killed(BaseException):
    """The process dies (not an Exception: nothing may catch it)."""


@pytest.mark.slow
def test_kill_between_best_and_last_keeps_best_consistent(tiny_data, tmp_path, monkeypatch):
    import sdca_models.training.trainer as tr

    out = tmp_path / "k"
    d = tiny_config(tiny_data, out)
    d["data"].update(batch_size=4, hflip=0.0, val_max_images=2)  # 2 steps per epoch, 2 validation images
    d["stages"] = [{"name": "joint", "epochs": 3}]
    d["log"]["plot"] = False
    cfg = config_from_dict(d)
    scores = {1: 1.0, 2: 0.5, 3: 2.0}  # chamfer by epoch: epoch 2 is the best, epoch 3 does not improve
    real_validate, real_save = tr.Trainer.validate, tr.atomic_save

    def validate(self, plan):
        return {**real_validate(self, plan), "chamfer": scores[plan.epoch + 1]}

    writes = []

    def dying_save(state, path):
        if Path(path).name in ("last.pt", "best.pt") and state["progress"]["epoch"] == 2:
            writes.append(Path(path).name)
            if len(writes) == 2:
                raise _Killed("killed between the two checkpoint writes of epoch 2")
        return real_save(state, path)

    monkeypatch.setattr(tr.Trainer, "validate", validate)
    monkeypatch.setattr(tr, "atomic_save", dying_save)
    with pytest.raises(_Killed):
        Trainer(cfg).fit()
    assert sorted(writes) == ["best.pt", "last.pt"]  # epoch 2 improved: both were due
    monkeypatch.setattr(tr, "atomic_save", real_save)
    summary = Trainer(cfg, resume=True).fit()

    # best.pt, summary.json and the log describe one model: epoch 2's, the best of the scores above.
    expected = {"metric": "chamfer", "value": 0.5, "epoch": 2}
    assert summary["best"] == expected == json.loads((out / "summary.json").read_text())["best"]
    best = load_checkpoint(out / "best.pt")
    assert best["progress"]["epoch"] == 2 and best["progress"]["best"] == expected
    snapshot = load_checkpoint(out / "epoch_0002.pt")["model"]
    assert all(torch.equal(v, snapshot[k]) for k, v in best["model"].items())
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    flags = [(r["epoch"], r["best"]) for r in rows if r["kind"] == "epoch"]
    assert flags == [(1, True), (2, True), (3, False)]  # as an uninterrupted run logs them


# --------------------------------------------------------------------------------------------------
# model.init_from: a fresh run starting from another run's weights (sdca study's shared pretraining)
# --------------------------------------------------------------------------------------------------


class TestInitFrom:
    @pytest.mark.parametrize("arch", [{}, {"group_transform": False, "single_head_plane": 1.75}])
    def test_copies_the_weights_that_fit_and_keeps_the_rest(self, tiny_run, tiny_data, tmp_path, arch):
        out, _, _, _ = tiny_run
        src = load_checkpoint(out / "last.pt")["model"]
        d = tiny_config(tiny_data, tmp_path / "init")
        d["model"] = {"preset": "bevnet-tiny", "arch": arch, "init_from": str(out / "last.pt")}
        cfg = config_from_dict(d)
        seed_everything(cfg.seed)
        fresh = build_model(cfg).state_dict()  # what the run would start from without init_from
        trainer = Trainer(cfg)
        trainer._setup()
        got = trainer.model.state_dict()
        fits = [k for k in got if k in src and src[k].shape == got[k].shape]
        kept = [k for k in got if k not in fits]
        assert fits and all(torch.equal(got[k], src[k]) for k in fits)
        assert all(torch.equal(got[k], fresh[k]) for k in kept)
        assert trainer.init_report == {"copied": len(fits), "kept": len(kept)}
        if arch:  # one head plane: the source's plane attention has no place in this network
            assert any(k.startswith("attention.") for k in set(src) - set(got))
        assert not kept  # bevnet-tiny's own weights are all in the source (an ablation only removes)

    def test_weights_the_source_lacks_keep_their_seeded_init(self, tiny_run, tiny_data, tmp_path):
        from sdca_models.training.checkpoint import atomic_save

        out, _, _, _ = tiny_run
        ck = load_checkpoint(out / "last.pt")
        part = {k: v for k, v in ck["model"].items() if not k.startswith("bev_decoder.")}
        atomic_save({**ck, "model": part}, tmp_path / "part.pt")
        d = tiny_config(tiny_data, tmp_path / "init")
        d["model"] = {"preset": "bevnet-tiny", "init_from": str(tmp_path / "part.pt")}
        cfg = config_from_dict(d)
        seed_everything(cfg.seed)
        fresh = build_model(cfg).state_dict()
        trainer = Trainer(cfg)
        trainer._setup()
        got = trainer.model.state_dict()
        dec = [k for k in got if k.startswith("bev_decoder.")]
        assert dec and all(torch.equal(got[k], fresh[k]) for k in dec)
        assert not all(torch.equal(got[k], ck["model"][k]) for k in dec if got[k].is_floating_point())
        assert all(torch.equal(got[k], part[k]) for k in part)
        assert trainer.init_report == {"copied": len(part), "kept": len(dec)}

    def test_refuses_a_missing_file_and_a_foreign_network(self, tiny_data, tmp_path):
        d = tiny_config(tiny_data, tmp_path / "init")
        d["model"] = {"preset": "bevnet-tiny", "init_from": str(tmp_path / "nope.pt")}
        with pytest.raises(ConfigError, match=r"model\.init_from: no such checkpoint"):
            Trainer(config_from_dict(d))._setup()
        from sdca_models.training.checkpoint import FORMAT, atomic_save

        foreign = tmp_path / "foreign.pt"
        blob = {"format": FORMAT, "kind": "weights", "config": {}, "model_config": {}, "progress": {}}
        atomic_save({**blob, "model": {"w": torch.zeros(3)}}, foreign)
        d["model"]["init_from"] = str(foreign)
        with pytest.raises(ConfigError, match="not one weight fits"):
            Trainer(config_from_dict(d))._setup()
