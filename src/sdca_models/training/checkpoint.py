r"""Checkpoints that survive crashes, and the random-number-generator states for bit-for-bit resume.

* :func:`atomic_save` writes ``torch.save`` output to a temporary file in the destination folder,
  flushes and ``fsync``\ s it, ``os.replace``\ s it over the destination and ``fsync``\ s the folder: a
  crash at any moment leaves either the previous file or the new one, never a torn file.
  A hard kill leaves its temporary file behind; the next save of the same file removes such leftovers.
* :func:`load_checkpoint` checks the zip archive's CRCs (``torch.load`` does not: flipped bytes in a
  weight would load silently), reads with ``torch.load(weights_only=True)`` (no arbitrary pickles),
  refuses non-finite model weights, and turns every failure — a missing file, a truncated, damaged or
  foreign file, a file that holds code, a missing key — into a one-line :class:`CheckpointError` naming
  the file and what is wrong.
* :func:`rng_state` / :func:`set_rng_state` capture the torch (CPU and CUDA), numpy and Python
  ``random`` generators as tensors and primitive containers only, as ``weights_only`` loading requires.

A checkpoint is a dict with ``format`` = :data:`FORMAT`, ``kind`` (``"full"``: everything to resume;
``"weights"``: a snapshot for evaluation), ``config`` (the run's config as a dict), ``model_config``
(the :class:`sdca_models.network.bevnet.BEVNetConfig` as a dict), ``model`` (the state dict) and ``progress``;
full checkpoints add ``optimizer``, ``scheduler``, ``scaler`` and ``rng``.
"""

from __future__ import annotations

import os
import pickle
import random
import re
import tempfile
import time
import uuid
import zipfile
import zlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "FORMAT",
    "CheckpointError",
    "atomic_save",
    "average_weights",
    "load_checkpoint",
    "rng_state",
    "set_rng_state",
]

#: The ``format`` tag of every checkpoint this module writes.
FORMAT = "sdca-checkpoint-1"
_REQUIRED = {
    "full": ("config", "model_config", "model", "optimizer", "progress", "rng"),
    "weights": ("config", "model_config", "model", "progress"),
}


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be read or is not an sdca checkpoint; the message names the file."""


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. platforms without directory file descriptors
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# Temporary files are named ``.<name>.<pid>-<token>.<random>.tmp``: the writer's process id and a token
# drawn once per process tell a leftover of a killed writer from the file of a save still in progress.
_TOKEN = uuid.uuid4().hex[:8]
_STALE_AFTER_S = 24 * 3600.0


def _pid_alive(pid: int) -> bool:
    if os.name != "posix":  # os.kill(pid, 0) would send CTRL_C_EVENT on Windows: rely on age there
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # e.g. PermissionError: it exists, as another user
        return True
    return True


def _remove_stale_temp_files(path: Path) -> list[Path]:
    """Remove the temporary files that killed saves of ``path`` left in its folder; returns them.

    A temporary file of ``path`` is stale when its writer's process is gone, when its process id is this
    process's but the token is not (a previous process whose id was reused, as in a restarted
    container), when it carries no writer id (older versions), or when it is older than a day. A save
    still running in another live process, or in this one, keeps its file.
    """
    prefix, removed = f".{path.name}.", []
    # mkstemp's random part is 8 characters of [a-z0-9_]; older versions wrote no "<pid>-<token>."
    pattern = re.compile(rf"{re.escape(prefix)}(?:(\d+)-([0-9a-f]{{8}})\.)?[a-z0-9_]{{8}}\.tmp")
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return removed
    now = time.time()
    for entry in entries:
        m = pattern.fullmatch(entry.name)
        if m is None or not entry.is_file(follow_symlinks=False):
            continue
        pid, token = (int(m.group(1)), m.group(2)) if m.group(1) else (None, None)
        try:
            old = now - entry.stat(follow_symlinks=False).st_mtime > _STALE_AFTER_S
        except OSError:
            continue
        if pid is None or old:
            stale = True
        elif pid == os.getpid():
            stale = token != _TOKEN
        else:
            stale = not _pid_alive(pid)
        if stale:
            try:
                os.unlink(entry.path)
                removed.append(Path(entry.path))
            except OSError:
                pass
    return removed


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically: temp file + flush + fsync + ``os.replace``.

    The temporary file lives in the destination folder (``os.replace`` is atomic only within one file
    system) and is removed when writing fails, so an interrupted save leaves the previous ``path``
    untouched and no stray file behind. A hard kill (``SIGKILL``, power loss) cannot clean up: its
    ``.<name>.*.tmp`` file is removed by the next save of the same ``path`` (see
    ``_remove_stale_temp_files``), so leftovers never accumulate.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temp_files(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}-{_TOKEN}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            torch.save(obj, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(path.parent)
    return path


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read and check a checkpoint written by :func:`atomic_save` with the sdca layout.

    Raises:
        CheckpointError: no such file; not a torch file (truncated, empty, foreign bytes); damaged data
            (an archive entry whose CRC does not match); a file that holds code or other pickled objects
            ``weights_only`` refuses; not an sdca checkpoint (``format``); a missing key for its
            ``kind``; a model weight or buffer with NaN or infinite values.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: empty file (an interrupted copy?), not a checkpoint")
    if not zipfile.is_zipfile(path):
        # torch.save writes a zip archive whose directory sits at the end: a truncated file has none.
        raise CheckpointError(
            f"{path}: not a readable torch checkpoint (truncated or corrupt?): no zip archive directory"
        )
    # torch.load does not check the CRCs: bytes flipped inside a tensor would load as other numbers.
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except (zipfile.BadZipFile, zlib.error, OSError, EOFError, ValueError, RuntimeError) as exc:
        raise CheckpointError(
            f"{path}: not a readable torch checkpoint (truncated or corrupt?): {type(exc).__name__}: "
            f"{_first_line(exc)}"
        ) from None
    if bad is not None:
        raise CheckpointError(
            f"{path}: corrupt checkpoint: archive entry {bad!r} does not match its CRC (a damaged copy or "
            "disk?); not loaded"
        )
    try:
        data = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's message spans lines and advises weights_only=False, i.e. running the code: name only
        # what was refused.
        found = re.search(r"GLOBAL ([\w.]+)", str(exc))
        what = f" (it asks for {found.group(1)})" if found else ""
        raise CheckpointError(
            f"{path}: holds pickled code or objects{what} that torch.load(weights_only=True) refuses, so "
            "it was not loaded: sdca checkpoints hold only tensors and plain containers"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, KeyError) as exc:
        raise CheckpointError(
            f"{path}: not a readable torch checkpoint (truncated or corrupt?): {type(exc).__name__}: "
            f"{_first_line(exc)}"
        ) from None
    if not isinstance(data, Mapping) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, Mapping) else type(data).__name__
        raise CheckpointError(f"{path}: not an sdca checkpoint (expected format {FORMAT!r}, got {got!r})")
    kind = data.get("kind")
    if kind not in _REQUIRED:
        raise CheckpointError(
            f"{path}: unknown checkpoint kind {kind!r}; expected one of {sorted(_REQUIRED)}"
        )
    missing = [k for k in _REQUIRED[kind] if k not in data]
    if missing:
        raise CheckpointError(f"{path}: {kind} checkpoint lacks key(s) {missing}")
    model = data["model"]
    if not isinstance(model, Mapping) or not all(isinstance(v, torch.Tensor) for v in model.values()):
        raise CheckpointError(f"{path}: 'model' is not a state dict (a mapping of names to tensors)")
    for key, value in model.items():
        if value.is_floating_point() or value.is_complex():
            finite = torch.isfinite(value)
            if not bool(finite.all()):
                n = int((~finite).sum())
                raise CheckpointError(
                    f"{path}: model entry {key!r} holds {n} non-finite value(s) (NaN or inf) of "
                    f"{value.numel()}; not loaded (a diverged run or damaged data)"
                )
    return dict(data)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


def average_weights(paths: Sequence[str | os.PathLike]) -> dict[str, Any]:
    """A ``"weights"`` checkpoint whose model is the mean of the models of ``paths`` (weight averaging).

    The average of the snapshots at the end of a training run (stochastic weight averaging without the
    extra epochs, Izmailov et al. 2018) evens out the epoch-to-epoch noise of a learning rate that has not
    decayed yet. Floating-point tensors, batch-norm running statistics included, are averaged in float64
    and cast back; integer buffers (``num_batches_tracked``) and ``config``, ``model_config`` and
    ``progress`` come from the last path, so order the paths by time. Every checkpoint must hold the same
    model (same keys and shapes).

    Raises:
        CheckpointError: an unreadable checkpoint (see :func:`load_checkpoint`), no paths, or models
            that differ in keys, shapes or dtypes; the message names the file.
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise CheckpointError("average_weights: paths is empty; expected one or more checkpoints")
    checkpoints = [load_checkpoint(p) for p in paths]
    last = checkpoints[-1]
    ref = last["model"]
    for path, c in zip(paths, checkpoints, strict=True):
        m = c["model"]
        if set(m) != set(ref):
            diff = sorted(set(m) ^ set(ref))[:3]
            raise CheckpointError(f"{path}: holds another model than {paths[-1]} (keys differ: {diff})")
        for k, v in m.items():
            if v.shape != ref[k].shape or v.dtype != ref[k].dtype:
                raise CheckpointError(
                    f"{path}: {k} is {tuple(v.shape)} {v.dtype}, {paths[-1]} has "
                    f"{tuple(ref[k].shape)} {ref[k].dtype}"
                )
    model = {}
    for k, v in ref.items():
        if v.is_floating_point():
            total = sum(c["model"][k].double() for c in checkpoints)
            model[k] = (total / len(checkpoints)).to(v.dtype)
        else:
            model[k] = v.clone()
    out = {k: last[k] for k in _REQUIRED["weights"]}
    out.update(format=FORMAT, kind="weights", model=model)
    out["averaged_from"] = [str(p) for p in paths]
    return out


# --------------------------------------------------------------------------------------------------
# Random number generators as tensors and primitives.
# --------------------------------------------------------------------------------------------------


def rng_state() -> dict[str, Any]:
    """The states of torch's CPU (and every CUDA device's), numpy's global and Python's ``random``
    generators, as tensors and primitive containers (``weights_only``-loadable)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002 (capture the global one)
    version, internal, gauss_next = random.getstate()
    out = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {
            "version": int(version),
            "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss_next": gauss_next,
        },
        "cuda": [],
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = [s.clone() for s in torch.cuda.get_rng_state_all()]
    return out


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore the generators captured by :func:`rng_state`."""
    torch.set_rng_state(state["torch"].to(torch.uint8).cpu())
    n = state["numpy"]
    np.random.set_state(  # noqa: NPY002 (restore the global one)
        (
            n["kind"],
            n["keys"].numpy().astype(np.uint32),
            int(n["pos"]),
            int(n["has_gauss"]),
            float(n["cached_gaussian"]),
        )
    )
    p = state["python"]
    random.setstate((int(p["version"]), tuple(int(v) for v in p["internal"].tolist()), p["gauss_next"]))
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.to(torch.uint8).cpu() for s in cuda])
