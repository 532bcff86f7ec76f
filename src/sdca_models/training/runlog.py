"""The run's log files in ``out_dir``: ``log.jsonl`` (one JSON record per step and per epoch, appended and
flushed per record) and ``steps.csv`` / ``epochs.csv`` (rewritten atomically from the records)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

__all__ = ["RunLog"]


class RunLog:
    """``log.jsonl`` (appended, flushed per record) plus ``steps.csv`` / ``epochs.csv`` (rewritten).

    Args:
        out_dir: the run's folder.
        enabled: write files (rank 0); other ranks keep nothing.
    """

    def __init__(self, out_dir: Path, enabled: bool) -> None:
        self.path = out_dir / "log.jsonl"
        self.out_dir = out_dir
        self.enabled = enabled
        self.records: list[dict[str, Any]] = []

    def restore(self, epoch: int, step: int) -> None:
        """Keep the records of a resumed run up to its checkpoint (step records with ``step <= step``,
        epoch records of the ``epoch`` completed epochs — their ``epoch`` field counts from 1) and
        rewrite the file with them."""
        if not self.enabled:
            return
        kept = []
        if self.path.is_file():
            for line in self.path.read_text().splitlines():
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line torn by a crash
                if (r.get("kind") == "step" and r.get("step", 0) <= step) or (
                    r.get("kind") == "epoch" and r.get("epoch", 0) <= epoch
                ):
                    kept.append(r)
        self.records = kept
        tmp = self.path.with_name(".log.jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
        os.replace(tmp, self.path)

    def start_fresh(self) -> None:
        """Begin an empty ``log.jsonl``."""
        if self.enabled:
            self.records = []
            self.path.write_text("")

    def append(self, record: dict[str, Any]) -> None:
        """Add one record (written and flushed at once: a crash loses at most the line being written)."""
        if not self.enabled:
            return
        self.records.append(record)
        with self.path.open("a") as fh:
            fh.write(json.dumps(record) + "\n")
            fh.flush()

    def write_csv(self) -> None:
        """Rewrite ``steps.csv`` and ``epochs.csv`` (columns: every key in first-seen order)."""
        if not self.enabled:
            return
        import csv

        for kind, name in (("step", "steps.csv"), ("epoch", "epochs.csv")):
            rows = [r for r in self.records if r.get("kind") == kind]
            cols: list[str] = []
            for r in rows:
                cols += [k for k in r if k not in cols]
            tmp = self.out_dir / f".{name}.tmp"
            with tmp.open("w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=cols)
                w.writeheader()
                w.writerows(rows)
            os.replace(tmp, self.out_dir / name)
