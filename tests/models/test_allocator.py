"""The sdca commands' memory policy (sdca_models.app.allocator): it must keep freed memory mapped.

Each behavioural check runs in a fresh interpreter: the policy is process-wide and cannot be undone.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

from sdca_models.app import allocator

# Sets process-wide native allocator settings: a crash fails one test, not the suite (tests/conftest.py).
pytestmark = pytest.mark.isolated

glibc = pytest.mark.skipif(allocator._mallopt() is None, reason="the policy acts on glibc only")

# Minor page faults of each of 24 allocate-fill-free rounds of a 64 MiB tensor (16384 pages of 4 KiB).
_PROBE = textwrap.dedent(
    """
    import resource, sys, torch
    from sdca_models.app import allocator
    if sys.argv[1] != "none":
        allocator.configure(sys.argv[1])
    faults = []
    for _ in range(24):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        t = torch.empty(16 << 20, dtype=torch.float32).fill_(1.0)
        del t
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    print(*faults)
    """
)


def _faults_per_round(policy: str) -> list[int]:
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", allocator.ENV)}
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, policy],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=True,
    )
    return [int(f) for f in out.stdout.split()]


@glibc
def test_retain_reuses_freed_pages_and_system_does_not():
    pages = (64 << 20) // 4096
    # glibc's default maps a 64 MiB request afresh each time: every round faults every page again.
    for policy in ("none", "system"):
        assert all(f > pages // 2 for f in _faults_per_round(policy)[4:]), policy
    # Retained: after a few rounds the tensor lands on pages already faulted in. (PyTorch's 64-byte
    # posix_memalign asks for a little more than a freed block of the same size holds, so glibc 2.36
    # takes fresh heap until freed neighbours coalesce: 9 or 14 rounds here, then none in 6 probes of 40.)
    assert sum(_faults_per_round("retain")[18:]) < pages // 20


@glibc
def test_describe_names_the_policy_in_a_fresh_process():
    code = (
        "from sdca_models.app import allocator; print(allocator.describe()); "
        "allocator.configure(); print(allocator.describe())"
    )
    env = {k: v for k, v in os.environ.items() if k != allocator.ENV}
    lines = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60, check=True
    ).stdout.splitlines()
    assert lines[0].startswith("system malloc")
    assert "retains freed memory" in lines[1] and "SDCA_MALLOC=retain" in lines[1]


def test_bad_policy_names_the_variable(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setenv(allocator.ENV, "jemalloc")
    with pytest.raises(ValueError, match="SDCA_MALLOC must be one of retain, system, got 'jemalloc'"):
        allocator.configure()
    with pytest.raises(ValueError, match="policy must be one of"):
        allocator.configure("fast")


def test_switching_policy_is_refused(monkeypatch):
    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setattr(allocator, "_active", False)
    assert allocator.configure("system").startswith("system malloc")
    assert allocator.current() == "system"
    assert allocator.configure("system").startswith("system malloc")  # idempotent
    with pytest.raises(RuntimeError, match="already 'system'"):
        allocator.configure("retain")


def test_sdca_command_rejects_a_bad_policy():
    env = dict(os.environ, **{allocator.ENV: "bogus"})
    out = subprocess.run(
        [sys.executable, "-m", "sdca_models.app.cli", "--version"],
        capture_output=True,
        text=True,
        env=env,
        timeout=60,
    )
    assert out.returncode == 2
    assert "SDCA_MALLOC must be one of" in out.stderr


@glibc
def test_sdca_command_applies_the_policy(monkeypatch):
    from sdca_models.app import cli

    seen = []
    monkeypatch.setattr(allocator, "configure", lambda policy=None: seen.append(policy) or "x")
    monkeypatch.setattr(cli, "main", lambda argv=None: 0)
    with pytest.raises(SystemExit) as exc:
        cli.entry()
    assert exc.value.code == 0 and seen == [None]


def test_benchmark_tables_name_the_policy():
    from tests.models.test_bench_warp import harness

    allocator_info = harness.allocator_info

    assert allocator_info().startswith(allocator.describe())
