"""A run directory belongs to one run: its marker, its lock, and what may change on resume.

* ``check_workdir``: a new run refuses a folder that holds anything but a run of this project
  (a ``run.json`` marker, or the ``checkpoints/`` of an older run), before anything is written.
* ``RunLock``: ``<workdir>/run.lock`` holds the pid, host and start time of the live trainer
  (``folder_lock.FolderLock``); a second trainer on the same workdir is refused, naming the
  holder; a lock whose process is gone (same host, pid not alive) is stale and taken over.
* ``config_changes``: resuming compares the stored config with the new one; only the keys of
  ``RESUMABLE`` (how long to train, how often to log and checkpoint, the skipped steps tolerated,
  the evaluation, the input workers) may differ, anything else is refused with each difference named.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from urbanvla_jax.folder_lock import FolderLock

MARKER = "run.json"
LOCK = "run.lock"
PROJECT = "urbanvla_jax"
# Dotted config keys (or prefixes ending in ".") that a resumed run may change.
RESUMABLE = ("steps", "log_every", "checkpoint_every", "keep_checkpoints", "max_consecutive_skipped", "eval.",
             "data.read_threads", "data.prefetch_buffer")


def is_run(workdir: Path) -> bool:
    """A run's marker, its lock (a run being started) or an older run's checkpoints are there."""
    return (workdir / MARKER).is_file() or (workdir / LOCK).is_file() or (workdir / "checkpoints").is_dir()


def check_workdir(workdir: Path) -> None:
    """``ValueError`` when ``workdir`` exists, is not empty and is not a run of this project."""
    if workdir.exists() and not workdir.is_dir():
        raise ValueError(f"workdir: {workdir} is a file, not a directory")
    if workdir.is_dir() and any(workdir.iterdir()) and not is_run(workdir):
        found = sorted(p.name for p in workdir.iterdir())[:5]
        raise ValueError(f"workdir: {workdir} is not empty and holds no run of this project (found {found}); "
                         "choose a new or empty directory")


def mark(workdir: Path) -> None:
    """Writes the marker that makes ``workdir`` a run of this project (once)."""
    path = workdir / MARKER
    if not path.exists():
        path.write_text(json.dumps({"project": PROJECT, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}))


class RunLock(FolderLock):
    """Exclusive ownership of a workdir by this process (a context manager): ``<workdir>/run.lock``."""

    def __init__(self, workdir: Path):
        super().__init__(workdir, LOCK, "workdir")


def _flat(tree, prefix: str = "") -> dict:
    if isinstance(tree, dict):
        out = {}
        for key, value in tree.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: tree}


def config_changes(stored: dict, new: dict) -> list[str]:
    """'key: stored A, now B' for every config value that differs and may not change on resume."""
    a, b = _flat(stored), _flat(new)
    changes = []
    for key in sorted(set(a) | set(b)):
        if key in a and key in b and a[key] == b[key]:
            continue
        if any(key == r or (r.endswith(".") and key.startswith(r)) for r in RESUMABLE):
            continue
        changes.append(f"{key}: stored {a.get(key, '<absent>')!r}, now {b.get(key, '<absent>')!r}")
    return changes
