"""docs/results.md holds the committed Table 1 study as it is: its tables are the rendering of
``benchmarks/results/study.json`` (no number typed by hand), and the command, machine and time it
names are the JSON's."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from sdca_models.app.study import PROTOCOLS, study_tables

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "benchmarks" / "results" / "study.json"
DOC = ROOT / "docs" / "results.md"
BEGIN, END = "<!-- study-tables:begin -->", "<!-- study-tables:end -->"


@pytest.fixture(scope="module")
def study() -> dict:
    return json.loads(STUDY.read_text())


def test_the_tables_are_the_committed_json(study):
    doc = DOC.read_text()
    block = doc.split(BEGIN, 1)[1].split(END, 1)[0].strip()
    assert block == study_tables(study["rows"], study["comparisons"], heading="###").strip()


def test_the_run_is_above_the_acceptance_resolution_and_complete(study):
    names = {p: [r["name"] for r in study["rows"] if r["protocol"] == p] for p in PROTOCOLS}
    for p in PROTOCOLS:  # the paper's competitors and BEV-Net on both protocols
        assert {"bevnet", "cc-oracle", "det-pseudo-pred-pose", "ivnet-head", "ivnet-feet"} <= set(names[p])
    assert {"bevnet-feet-only", "bevnet-head-only", "bevnet-no-group-1.5675m"} <= set(names["mixed"])
    h, w = study["image_size"]
    assert h * w > 96 * 128 and h >= 96 and w >= 128
    m = re.search(r"--config (\S+)", study["command"])
    assert m and (ROOT / m.group(1)).is_file()  # the recipe it ran is in the repository
    doc = DOC.read_text()
    assert study["command"] in doc and study["machine"] in doc
    assert f"{study['minutes']:.0f} min" in doc


def test_the_doc_has_no_placeholder_left():
    assert "to be filled" not in DOC.read_text()
