"""Shared test setup: the hypothesis profile, the ``dtype`` / ``device`` fixtures and the ``--device``
option, the ``tiny_data`` synthetic data set, and the ``isolated`` marker.

``@pytest.mark.isolated`` (module, class or test) runs the marked tests of each module in a child
``python -m pytest`` process instead of this one. A native crash there (a segfault or a glibc abort inside
oneDNN, an allocator policy gone wrong) then fails exactly the test that was running, named by its node id
and with the child's last output, and the rest of the suite still runs: a fresh child picks up the
module's remaining tests. The child re-imports torch and re-collects the module (a second or two per
module), so the mark goes on the modules that train or change process-wide native settings.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, settings

# Two cores in CI: keep torch from oversubscribing when pytest runs in one process.
torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))

settings.register_profile(
    "ci",
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


# --------------------------------------------------------------------------------------------------
# Options and fixtures
# --------------------------------------------------------------------------------------------------


def pytest_addoption(parser):
    parser.addoption(
        "--device",
        default="cpu",
        help="device(s) for the tests that take the `device` fixture: cpu, cuda, cuda:N, a comma-separated "
        "list, or all (= cpu,cuda); a device this machine lacks skips those tests (default: cpu)",
    )


def _devices(config) -> list[str]:
    value = config.getoption("--device")
    names = ["cpu", "cuda"] if value.strip() == "all" else [v.strip() for v in value.split(",") if v.strip()]
    for name in names:
        try:
            torch.device(name)
        except RuntimeError:
            raise pytest.UsageError(
                f"--device: expected cpu, cuda, cuda:N, a comma-separated list or all, got {value!r}"
            ) from None
    if not names:
        raise pytest.UsageError(f"--device: expected at least one device, got {value!r}")
    return names


def pytest_configure(config):
    _devices(config)  # a bad --device is a usage error before anything is collected


def pytest_generate_tests(metafunc):
    if "device" in metafunc.fixturenames:
        metafunc.parametrize("device", _devices(metafunc.config), indirect=True)


@pytest.fixture
def device(request) -> torch.device:
    """The ``torch.device`` of this run of the test (one per ``--device`` entry); skips if it is absent."""
    dev = torch.device(request.param)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            pytest.skip("--device cuda: CUDA is not available on this machine")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            pytest.skip(f"--device {dev}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        pytest.skip("--device mps: MPS is not available on this machine")
    elif dev.type not in ("cpu", "cuda", "mps"):
        pytest.skip(f"--device {dev}: no test support for device type {dev.type!r}")
    return dev


@pytest.fixture(params=[torch.float32, torch.float64], ids=["f32", "f64"])
def dtype(request):
    return request.param


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """A tiny synthetic data set (2 scenes × 8 images of 64 × 96, 1–12 people), made once per process."""
    from sdca_models.data.synthetic import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("tinydata")
    cfg = SynthConfig(
        image_size=(64, 96), num_scenes=2, images_per_scene=8, people_range=(1, 12), seed=3, compression=None
    )
    generate_dataset(root, cfg, workers=1, progress=False)
    return root


# --------------------------------------------------------------------------------------------------
# @pytest.mark.isolated: run in a child pytest process
# --------------------------------------------------------------------------------------------------

#: Set in the child's environment: the child runs isolated tests itself (the guard against recursion).
CHILD_ENV = "SDCA_PYTEST_ISOLATED_CHILD"
#: In the child: the JSON-lines file it writes each test's start and reports to.
_REPORTS_ENV = "SDCA_PYTEST_ISOLATED_REPORTS"
#: Seconds a child may run before its running test is failed as hung (default 1800).
TIMEOUT_ENV = "SDCA_PYTEST_ISOLATED_TIMEOUT"
_TAIL_CHARS = 6000
_results_key = pytest.StashKey[dict]()


def _isolated(item) -> bool:
    return item.get_closest_marker("isolated") is not None and not os.environ.get(CHILD_ENV)


# --- in the child: write every test's start and reports, flushed at once (a crash loses nothing) ---

_child_records = None  # the open records file and the session's config, in a child only
_child_config = None


def _child_write(record: dict) -> None:
    if _child_records is not None:
        _child_records.write(json.dumps(record) + "\n")
        _child_records.flush()


def pytest_sessionstart(session):
    global _child_records, _child_config
    path = os.environ.get(_REPORTS_ENV)
    if os.environ.get(CHILD_ENV) and path:
        _child_records = open(path, "a", encoding="utf-8")  # open for the whole session
        _child_config = session.config


def pytest_runtest_logstart(nodeid, location):
    _child_write({"event": "start", "nodeid": nodeid})


def pytest_runtest_logreport(report):
    if _child_records is not None:
        data = _child_config.hook.pytest_report_to_serializable(config=_child_config, report=report)
        _child_write({"event": "report", "report": data})


# --- in the parent: run each module's isolated tests in a child, replay its reports here ----------


def _crash_report(item, when: str, text: str):
    return pytest.TestReport(
        nodeid=item.nodeid,
        location=item.location,
        keywords={k: 1 for k in item.keywords},
        outcome="failed",
        longrepr=text,
        when=when,
        sections=[],
        duration=0.0,
        start=time.time(),
        stop=time.time(),
        user_properties=[],
    )


def _describe_exit(rc: int | None) -> str:
    if rc is None:
        return "was killed after the time limit"
    if rc < 0:
        try:
            return f"died of signal {signal.Signals(-rc).name}"
        except ValueError:
            return f"died of signal {-rc}"
    return f"exited with status {rc}"


def _child_args(config, nodeids: list[str], basetemp: str) -> list[str]:
    args = [sys.executable, "-m", "pytest", *nodeids, "-p", "no:cacheprovider", "-q", "--capture=tee-sys"]
    args += ["--rootdir", str(config.rootpath), f"--basetemp={basetemp}"]
    if config.inipath is not None:
        args += ["-c", str(config.inipath)]
    args += ["--device", config.getoption("--device")]
    for w in config.known_args_namespace.pythonwarnings or []:
        args += ["-W", w]
    return args


def _run_children(config, items) -> dict[str, list]:
    """Run ``items`` (one module's isolated tests) in as many children as crashes need; their reports."""
    results: dict[str, list] = {}
    pending = list(items)
    timeout = float(os.environ.get(TIMEOUT_ENV, "1800"))
    while pending:
        by_id = {it.nodeid: it for it in pending}
        workdir = tempfile.mkdtemp(prefix="sdca-isolated-")
        try:
            records, log = Path(workdir) / "reports.jsonl", Path(workdir) / "output.txt"
            env = dict(os.environ, **{CHILD_ENV: "1", _REPORTS_ENV: str(records), "LIBC_FATAL_STDERR_": "1"})
            args = _child_args(config, list(by_id), str(Path(workdir) / "tmp"))
            with open(log, "wb") as out:
                proc = subprocess.Popen(
                    args, cwd=config.rootpath, env=env, stdout=out, stderr=subprocess.STDOUT
                )
                try:
                    rc = proc.wait(timeout=timeout)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                    rc = None
            started, finished = [], set()
            lines = records.read_text(encoding="utf-8").splitlines() if records.exists() else []
            for line in lines:
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:  # the child died in the middle of writing this line
                    continue
                if rec["event"] == "start":
                    started.append(rec["nodeid"])
                else:
                    data = rec["report"]
                    if isinstance(data.get("longrepr"), list):  # a skip's (path, line, reason) tuple
                        data["longrepr"] = tuple(data["longrepr"])
                    rep = config.hook.pytest_report_from_serializable(config=config, data=data)
                    results.setdefault(rep.nodeid, []).append(rep)
                    if rep.when == "teardown":
                        finished.add(rep.nodeid)
            tail = log.read_bytes()[-_TAIL_CHARS:].decode("utf-8", "replace")
        finally:
            shutil.rmtree(workdir, ignore_errors=True)
        broken = [n for n in started if n not in finished and n in by_id]
        if broken:  # the child died (or hung) inside this test: it alone fails, the rest run in a new child
            nodeid = broken[-1]
            whens = {r.when for r in results.get(nodeid, [])}
            when = "teardown" if "call" in whens else "call"
            results.setdefault(nodeid, []).append(
                _crash_report(
                    by_id[nodeid],
                    when,
                    f"crashed: the isolated child pytest {_describe_exit(rc)} while running {nodeid}\n"
                    f"--- the child's last output ---\n{tail}",
                )
            )
            done = set(started)
            pending = [it for it in pending if it.nodeid not in done]
            continue
        for it in pending:  # the child ended without running these (collection or usage error)
            if it.nodeid not in results:
                results[it.nodeid] = [
                    _crash_report(
                        it,
                        "call",
                        f"not run: the isolated child pytest {_describe_exit(rc)} before {it.nodeid} ran\n"
                        f"--- the child's last output ---\n{tail}",
                    )
                ]
        pending = []
    return results


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    config = item.config
    if not _isolated(item):
        return None  # not marked, or in the child: run it here, normally
    results = config.stash.setdefault(_results_key, {})
    if item.nodeid not in results:
        group = [it for it in item.session.items if _isolated(it) and it.path == item.path]
        group = group[group.index(item) :]
        results.update(_run_children(config, group))
    item.ihook.pytest_runtest_logstart(nodeid=item.nodeid, location=item.location)
    for rep in results.pop(item.nodeid, []):
        item.ihook.pytest_runtest_logreport(report=rep)
    item.ihook.pytest_runtest_logfinish(nodeid=item.nodeid, location=item.location)
    # Tear down what earlier, non-isolated tests set up and the next test does not need.
    item.session._setupstate.teardown_exact(nextitem)
    return True
