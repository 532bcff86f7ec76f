"""The test harness of tests/conftest.py, run on a throw-away project: ``@pytest.mark.isolated`` turns a
native crash into one failure named by its node id (the rest of the suite still runs and pytest's summary
line still comes), and ``--device`` parametrizes the ``device`` fixture and skips absent devices."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import tests.conftest as harness

CONFTEST = Path(__file__).with_name("conftest.py")

CRASHING = """
import faulthandler
import os

import pytest

pytestmark = pytest.mark.isolated


def test_before():
    assert 1 + 1 == 2


def test_abort():
    print("last words before the abort")
    os.abort()


def test_segfault():
    faulthandler._sigsegv()


@pytest.mark.parametrize("x", [1, 2])
def test_after(x):
    assert x in (1, 2)


def test_fails():
    assert 1 == 2


def test_skipped():
    pytest.skip("skipped in the child")
"""

PLAIN = f"""
import os


def test_plain_runs_in_the_parent():
    assert not os.environ.get({harness.CHILD_ENV!r})


def test_device(device):
    assert device.type in ("cpu", "cuda")
"""


def _project(tmp_path: Path) -> Path:
    shutil.copy(CONFTEST, tmp_path / "conftest.py")
    (tmp_path / "pytest.ini").write_text(
        "[pytest]\naddopts = -ra --strict-markers\nmarkers =\n    isolated: run in a child pytest\n"
    )
    (tmp_path / "test_native.py").write_text(CRASHING)
    (tmp_path / "test_plain.py").write_text(PLAIN)
    return tmp_path


def _pytest(project: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != harness.CHILD_ENV}
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-rA", *args],
        cwd=project,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )


@pytest.mark.slow
def test_native_crash_fails_one_test_and_the_suite_goes_on(tmp_path):
    out = _pytest(_project(tmp_path), "--device", "all")
    text = out.stdout + out.stderr
    assert out.returncode == 1, text
    # Each crash fails exactly its own test, named by node id, with the signal and the child's output.
    failed = sorted(re.findall(r"^FAILED (\S+)", out.stdout, re.M))
    assert failed == [f"test_native.py::test_{n}" for n in ("abort", "fails", "segfault")], text
    for name, sig in (("abort", "SIGABRT"), ("segfault", "SIGSEGV")):
        why = f"died of signal {sig} while running test_native.py::test_{name}"
        assert f"crashed: the isolated child pytest {why}" in text, text
    assert "last words before the abort" in out.stdout  # the child's last output is in the report
    # The tests before and after the crashes ran (after each crash a fresh child takes the rest).
    passed = set(re.findall(r"^PASSED (\S+)", out.stdout, re.M))
    assert {
        "test_native.py::test_before",
        "test_native.py::test_after[1]",
        "test_native.py::test_after[2]",
        "test_plain.py::test_plain_runs_in_the_parent",
        "test_plain.py::test_device[cpu]",
    } <= passed, text
    assert re.search(r"^SKIPPED \[1\] test_native.py:\d+: skipped in the child", out.stdout, re.M), text
    cuda = "test_plain.py::test_device[cuda]"
    assert cuda in passed or re.search(r"^SKIPPED \[1\] .*CUDA is not available", out.stdout, re.M), text
    # pytest's own summary line, counting the crashed tests as failures.
    n_pass = 6 if cuda in passed else 5
    n_skip = 1 if cuda in passed else 2
    assert re.search(rf"=+ 3 failed, {n_pass} passed, {n_skip} skipped in ", out.stdout), text


def test_bad_device_option_is_a_usage_error(tmp_path):
    project = _project(tmp_path)
    (project / "test_native.py").unlink()
    out = _pytest(project, "--device", "banana")
    assert out.returncode == 4, out.stdout + out.stderr
    assert "--device: expected cpu, cuda, cuda:N, a comma-separated list or all, got 'banana'" in out.stderr
