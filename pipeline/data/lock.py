"""An exclusive lock on a dataset root while one process writes or repairs it.

The lock is ``fcntl.flock`` on ``<parent>/.<name>.lock``, beside the root (not inside it: a commit
swaps the root with its staging directory). While held, the file holds the holder's pid, start time
and command line, which a refused second writer names; ``release()`` removes it. The kernel drops
the lock when the holder exits, however it exits (SIGKILL included), so a file left behind by a
killed holder never blocks anyone.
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
        while True:
            self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _holder(self._fd)
                os.close(self._fd)
                self._fd = None
                raise DatasetLockedError(
                    f"{self.root} is being written by another process ({holder}); nothing was changed. Wait for "
                    "it to finish, or write to another root.") from None
            if _is_linked(self._fd, self.path):
                break
            os.close(self._fd)  # its holder removed the file between our open and our lock: lock the new one
        os.ftruncate(self._fd, 0)
        os.write(self._fd, json.dumps(dict(pid=os.getpid(), started=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                           command=" ".join(sys.argv))).encode())
        os.fsync(self._fd)

    def release(self) -> None:
        """Remove the lock file and drop the lock (idempotent)."""
        if self._fd is None:
            return
        self.path.unlink(missing_ok=True)
        fcntl.flock(self._fd, fcntl.LOCK_UN)
        os.close(self._fd)
        self._fd = None

    def __enter__(self) -> "DatasetLock":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.release()


def _is_linked(fd: int, path: Path) -> bool:
    """True if the open file ``fd`` is the file at ``path`` (not one removed since it was opened)."""
    try:
        return os.fstat(fd).st_ino == os.stat(path).st_ino
    except FileNotFoundError:
        return False


def _holder(fd: int) -> str:
    """'pid P, started T: COMMAND' from a held lock file (what its holder wrote)."""
    try:
        info = json.loads(os.pread(fd, 1 << 16, 0) or b"{}")
        return f"pid {info['pid']}, started {info['started']}: {info['command']}"
    except (OSError, ValueError, KeyError):
        return "its pid is not recorded yet"
