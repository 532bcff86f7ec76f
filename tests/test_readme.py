"""The README's Python examples run, and its quick start matches what CI runs."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_python_examples_run():
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    assert blocks
    namespace: dict = {}
    exec(compile("\n".join(blocks), "README.md", "exec"), namespace)
    assert tuple(namespace["bev"].shape) == (2, 9, 512, 48, 64)


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    quick = re.search(r"## Quick start.*?```bash\n(.*?)```", readme, re.S).group(1).strip().splitlines()
    assert len(quick) == 2 and "sdca demo" in quick[0]
    assert quick[1] in (ROOT / ".ci" / "run").read_text().splitlines()
