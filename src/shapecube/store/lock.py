"""One writer at a time: an exclusive ``flock`` on ``<store>.lock`` beside the store, held for a
whole run (docs/store.md#one-writer-at-a-time)."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
import uuid
from pathlib import Path

from shapecube.errors import StoreError

__all__ = ["WriterLock", "check_unlocked", "describe_holder", "lock_holder", "lock_path", "pid_alive"]


def lock_path(path: Path) -> Path:
    """The lock file of a store: ``<store>.lock`` beside it (it must exist before the store)."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


def lock_holder(path: Path) -> dict | None:
    """What the lock file says of its holder (None if there is no lock file or it is empty)."""
    try:
        text = lock_path(path).read_text()
    except OSError:
        return None
    try:
        return json.loads(text) if text.strip() else None
    except ValueError:
        return None


def describe_holder(holder: dict | None) -> str:
    if not holder:
        return "nobody"
    return (f"pid {holder.get('pid')} on host {holder.get('host')}, started {holder.get('started')}"
            f" ({holder.get('command', '')})")


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class WriterLock:
    """An exclusive writer lock on a store (``flock`` on ``<store>.lock``), held for a whole run.

    The kernel releases it when the holding process dies (also on NFS, where Linux maps flock to
    POSIX locks held by the server), so a stale lock is simply acquired by the next run; the
    file's content names the live holder for the refusal message. Set SHAPECUBE_NO_LOCK=1 to
    skip it on a filesystem without locks (then you guarantee one writer yourself)."""

    def __init__(self, path):
        self.path = Path(path)
        self.token = uuid.uuid4().hex
        self._fd = None

    def acquire(self):
        if os.environ.get("SHAPECUBE_NO_LOCK") == "1":
            self.token = None
            return self
        lp = lock_path(self.path)
        for _ in range(100):
            try:
                fd = os.open(lp, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                raise StoreError(f"cannot create the lock file {lp}: {err.strerror or err}") from err
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise StoreError(f"{self.path} is being written by another shapecube run: "
                                 f"{describe_holder(lock_holder(self.path))}. Wait for it to finish or stop it; "
                                 "a run that died releases the lock by itself") from None
            except OSError as err:
                os.close(fd)
                raise StoreError(f"cannot lock {lp}: {err.strerror or err} (a filesystem without locks? see "
                                 "docs/store.md: SHAPECUBE_NO_LOCK=1 skips the lock)") from err
            try:  # the file we locked must still be the one at the path (a releasing run unlinks it)
                if os.fstat(fd).st_ino == os.stat(lp).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        else:  # pragma: no cover - only under a storm of competing runs
            raise StoreError(f"cannot lock {lp}: it keeps being replaced by other runs")
        info = {"host": socket.gethostname(), "pid": os.getpid(),
                "started": time.strftime("%Y-%m-%d %H:%M:%S %Z", time.localtime()),
                "command": " ".join(sys.argv)[:200], "token": self.token}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        os.fsync(fd)
        self._fd = fd
        return self

    def release(self):
        if self._fd is not None:
            with contextlib.suppress(OSError):  # unlinked while still locked: see acquire()
                os.unlink(lock_path(self.path))
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def check_unlocked(path: Path):
    """Refuse now (before starting any worker) if another live run holds the store's lock."""
    with WriterLock(path):
        pass
