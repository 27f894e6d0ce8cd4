"""An exclusive lock on a dataset root while one process writes or repairs it.

The lock is ``fcntl.flock`` on ``<parent>/.<name>.lock``, beside the root (not inside it: a commit
swaps the root with its staging directory). The kernel drops it when the holder exits, however it
exits (SIGKILL included), so a lock file left behind never blocks anyone. While held, the file
holds the holder's pid, start time and command line, which a refused second writer names.
"""

import fcntl
import json
import os
import sys
import time
from pathlib import Path


class DatasetLockedError(RuntimeError):
    """Another process holds the dataset root's lock."""


def lock_path(root: str | Path) -> Path:
    """The lock file of the dataset at ``root``."""
    root = Path(root)
    return root.parent / f".{root.name}.lock"


class DatasetLock:
    """``flock`` held on ``lock_path(root)`` from construction to ``release()`` (or the end of a
    ``with`` block); ``DatasetLockedError`` naming the holder if another process has it."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.path = lock_path(self.root)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(self._fd)
            os.close(self._fd)
            self._fd = None
            raise DatasetLockedError(
                f"{self.root} is being written by another process ({holder}); nothing was changed. Wait for it "
                "to finish, or write to another root.") from None
        os.ftruncate(self._fd, 0)
        os.write(self._fd, json.dumps(dict(pid=os.getpid(), started=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                           command=" ".join(sys.argv))).encode())
        os.fsync(self._fd)

    def release(self) -> None:
        """Empty the lock file and drop the lock (idempotent)."""
        if self._fd is None:
            return
        os.ftruncate(self._fd, 0)
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "DatasetLock":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.release()


def _holder(fd: int) -> str:
    """'pid P, started T: COMMAND' from a held lock file (what its holder wrote)."""
    try:
        info = json.loads(os.pread(fd, 1 << 16, 0) or b"{}")
        return f"pid {info['pid']}, started {info['started']}: {info['command']}"
    except (OSError, ValueError, KeyError):
        return "its pid is not recorded yet"
