"""Every shell command of the README runs, in the order shown, on a fresh folder — with tiny settings.

The commands are read from README.md's ``bash`` blocks (the quick start's two set-up commands are CI's own
job and are not repeated here; its ``sdca demo`` is). Each command runs as written, with the options of
``TINY`` for its subcommand appended so that the whole README takes a minute instead of hours; nothing
else is changed, so a command whose paths or options disagree with an earlier one fails here.
Inputs a reader brings along (their camera images, a checkpoint they copied) are made by ``_user_files``.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

_TRAIN = [
    "--set",
    'model.preset="bevnet-tiny"',
    "--set",
    "stages.0.epochs=1",
    "--set",
    "stages.1.epochs=1",
    "--set",
    "stages.2.epochs=1",
    "--quiet",
]
#: Options appended per subcommand (``sdca SUB`` or ``torchrun ... -m sdca_models SUB``).
TINY: dict[str, list[str]] = {
    "demo": ["--scenes", "1", "--images-per-scene", "2", "--pictures", "1", "--quiet"],
    # 4 scenes: the fewest that give the scene-disjoint protocol a test scene (sdca study scores it).
    "synth": ["--num-scenes", "4", "--images-per-scene", "3", "--image-size", "64", "96", "--quiet"],
    "train": _TRAIN,
    "evaluate": ["--max-images", "4"],
    "model-info": [],
    "analyze": ["--size", "64", "96", "--pictures", "1", "--quiet"],
    "calibrate": ["--image-size", "64", "96", "--quiet"],
    # bevnet alone (no ablation rows), a few steps per run: the study's whole path, every baseline included.
    "study": [
        *("--budget", "0.05", "--preset", "bevnet-tiny", "--ablations", "--pictures", "1", "--quiet"),
        *("--set", "data.batch_size=2", "--set", "data.val_max_images=2", "--set", "log.plot=false"),
    ],
}


def readme_commands() -> list[str]:
    readme = (ROOT / "README.md").read_text()
    quick = re.search(r"## Quick start.*?```bash\n(.*?)```", readme, re.S)
    lines = [q.split("&&")[-1].strip() for q in quick.group(1).strip().splitlines() if "sdca demo" in q]
    rest = readme[quick.end() :]
    for block in re.findall(r"```bash\n(.*?)```", rest, re.S):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            if line and not line.startswith("#"):
                lines.append(line)
    return lines


def _subcommand(argv: list[str]) -> str:
    if argv[0] == "sdca":
        return argv[1]
    if argv[0] == "torchrun":
        return argv[argv.index("sdca_models") + 1]
    raise AssertionError(f"README command {shlex.join(argv)!r}: neither sdca nor torchrun")


def test_every_readme_command_has_tiny_settings():
    subs = {_subcommand(shlex.split(c)) for c in readme_commands()}
    assert subs <= set(TINY), f"README commands without tiny settings in TINY: {sorted(subs - set(TINY))}"
    assert {"demo", "synth", "train", "evaluate", "analyze", "calibrate"} <= subs


def _user_files(cwd: Path) -> None:
    """What a reader brings: camera images (synthetic scene images), the head/feet points of their people
    (``heads_feet.csv``), their own feet detections (``people.csv``), a checkpoint copied as best.pt."""
    from PIL import Image

    from sdca_models.data import CityUHKBEV

    data = CityUHKBEV(cwd / "data/synth-small")
    heads_feet, people = ["image,head_u,head_v,feet_u,feet_v"], ["image,u,v"]
    for k in range(6):
        item = data[k]
        pairs = zip(item["head_points"].tolist(), item["feet_points"].tolist(), strict=True)
        for (hu, hv), (fu, fv) in pairs:
            heads_feet.append(f"img{k},{hu},{hv},{fu},{fv}")
            people.append(f"img{k},{fu},{fv}")
    (cwd / "heads_feet.csv").write_text("\n".join(heads_feet) + "\n")
    (cwd / "people.csv").write_text("\n".join(people) + "\n")
    for k, name in enumerate(("cam1.jpg", "cam2.jpg")):
        image = data[k]["image"]
        rgb = (image - image.amin()) / (image.amax() - image.amin() + 1e-12)
        Image.fromarray((rgb.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(cwd / name)
    if (cwd / "runs/bevnet-small/best.pt").exists():
        shutil.copy(cwd / "runs/bevnet-small/best.pt", cwd / "best.pt")


@pytest.mark.slow
@pytest.mark.isolated
def test_readme_commands_run_in_order(tmp_path):
    shutil.copytree(ROOT / "configs", tmp_path / "configs")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    bin_dir = Path(sys.executable).parent
    made_inputs = False
    for command in readme_commands():
        argv = shlex.split(command)
        # A reader's own files (not one an earlier command wrote, like the demo's CSVs) are made once.
        brought = [a for a in argv if a.endswith((".jpg", ".csv")) and not (tmp_path / a).exists()]
        if not made_inputs and brought:
            _user_files(tmp_path)
            made_inputs = True
        argv = argv + TINY[_subcommand(argv)]
        exe = shutil.which(argv[0], path=f"{bin_dir}{os.pathsep}{env.get('PATH', '')}")
        assert exe, f"{argv[0]} is not installed"
        run = subprocess.run(
            [exe, *argv[1:]], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600
        )
        assert run.returncode == 0, f"README command failed: {command}\n{run.stderr[-3000:]}"
