"""The ``sdca`` command asks PyTorch for transparent huge pages before torch is imported (Linux)."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="THP is a Linux setting")

# Touch a 64 MiB tensor and read, from /proc/self/smaps, how much of its mapping is huge pages.
PROBE = textwrap.dedent(
    """
    import os, sys
    from sdca_models import cli
    on = cli.prefer_huge_pages()
    import torch
    t = torch.empty(2**24).fill_(1.0)
    a, inside, huge = t.data_ptr(), False, 0
    for line in open("/proc/self/smaps"):
        parts = line.split()
        if "-" in parts[0] and len(parts) >= 5:
            lo, hi = (int(x, 16) for x in parts[0].split("-"))
            inside = lo <= a < hi
        elif inside and parts[0] == "AnonHugePages:":
            huge = int(parts[1])
    print(on, os.environ.get("THP_MEM_ALLOC_ENABLE"), huge)
    """
)


def _probe(env_value: str | None) -> tuple[str, str, int]:
    env = {k: v for k, v in os.environ.items() if k not in ("THP_MEM_ALLOC_ENABLE", "GLIBC_TUNABLES")}
    if env_value is not None:
        env["THP_MEM_ALLOC_ENABLE"] = env_value
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, capture_output=True, text=True, check=True)
    on, value, huge = out.stdout.split()
    return on, value, int(huge)


def _thp_mode() -> str:
    try:
        with open("/sys/kernel/mm/transparent_hugepage/enabled") as fh:
            return fh.read().split("[", 1)[1].split("]", 1)[0]
    except (OSError, IndexError):
        return "unknown"


def test_cli_turns_huge_pages_on_and_torch_uses_them():
    on, value, huge = _probe(None)
    assert (on, value) == ("True", "1")
    if _thp_mode() in ("madvise", "always"):
        assert huge >= 32 * 1024  # kB: at least half of the 64 MiB tensor sits on 2 MiB pages


def test_a_users_setting_is_kept():
    on, value, huge = _probe("0")
    assert (on, value) == ("False", "0")
    if _thp_mode() == "madvise":
        assert huge == 0  # and torch then uses 4 KiB pages
