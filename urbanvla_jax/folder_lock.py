"""One live process per folder: a lock file in it holds the pid, host and start time of the
process that owns the folder (a training run's workdir, a drive recording).

A second process is refused, naming the holder; a lock whose process is gone (same host, pid not
alive) is stale and taken over; one held on another host cannot be judged from here and is
refused too. A lock file that cannot be read (cut while it was being written) is stale.
"""
from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def is_stale(holder: dict | None, host: str) -> bool:
    """A lock's holder (its JSON, None when unreadable) is gone: unreadable, or on ``host`` with a
    pid that is not alive."""
    if holder is None:
        return True
    pid = holder.get("pid")
    if not isinstance(pid, int) or pid <= 0:
        return True
    return holder.get("host") == host and not _alive(pid)


class FolderLock:
    """Exclusive ownership of a folder by this process while held (a context manager).

    folder: what is owned (made when missing); name: the lock file in it; what: how the user
    names the folder (an option or a setting), for errors."""

    def __init__(self, folder: str | Path, name: str, what: str):
        self.path = Path(folder) / name
        self.what = what
        self.held = False

    def acquire(self) -> None:
        """Takes the lock. ValueError naming the holder when another live process holds it, or
        naming the folder when it cannot be written (nothing is written then)."""
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            for _ in range(2):
                try:
                    fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
                except FileExistsError:
                    holder = self.holder()
                    if not is_stale(holder, me["host"]):
                        raise ValueError(
                            f"{self.what}: {self.path.parent} is in use by pid {holder.get('pid')} on host "
                            f"{holder.get('host')} since {holder.get('since')} (lock {self.path}); wait for it "
                            "to finish or stop it, or use another folder; delete the lock only if that process "
                            "is gone") from None
                    self.path.unlink(missing_ok=True)
                    continue
                with os.fdopen(fd, "w") as f:
                    json.dump(me, f)
                self.held = True
                return
        except OSError as e:
            raise ValueError(f"{self.what}: {self.path.parent} cannot be written ({e.strerror}); expected a "
                             "folder this process may create files in") from None
        raise ValueError(f"{self.what}: could not take the lock {self.path}: another process took it meanwhile")

    def holder(self) -> dict | None:
        """The lock file's JSON (pid, host, since), or None when it is missing or unreadable."""
        try:
            holder = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            return None
        return holder if isinstance(holder, dict) else None

    def release(self) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)
            self.held = False

    def __enter__(self) -> FolderLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
