"""Atomic replacement of a dataset directory: a staging copy made of hard links, swapped in whole.

A LeRobot dataset written one file per episode (``DemoWriter``) has two kinds of files:

- *immutable* ones under ``data/``, ``videos/`` and ``meta/episodes/``: written once, for one
  episode, and never opened for writing again;
- *mutable* ones (``meta/info.json``, ``meta/stats.json``, ``meta/tasks.parquet``, the run log):
  rewritten in place by every episode.

``clone_tree`` makes a staging directory that hard-links the immutable files (no data is copied)
and copies the mutable ones, so writing into the staging directory can never change a file of the
original. ``exchange`` then swaps the two directory entries in one ``renameat2(RENAME_EXCHANGE)``
call: a reader of ``root`` sees either the whole old tree or the whole new one, never a mixture,
and a process killed at any instant leaves one of the two at ``root``.
"""

import ctypes
import errno
import os
import shutil
from pathlib import Path

IMMUTABLE_DIRS = ("data", "videos", "meta/episodes")
"""Directories whose files are never rewritten once the episode that wrote them is committed."""
DATASET_DIRS = ("meta", "data", "videos")
"""Top-level directories that belong to a dataset; any other directory (``images/`` frames of an
unsaved episode, lerobot's ``tmp*`` encoding folders) is scratch and is not carried over."""

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def is_immutable(relative: Path) -> bool:
    return any(relative.is_relative_to(d) for d in IMMUTABLE_DIRS)


def dataset_files(root: Path) -> list[Path]:
    """Paths (relative to ``root``) of the files that make up the dataset: top-level files and the
    files under ``DATASET_DIRS``."""
    files = [Path(p.name) for p in root.iterdir() if p.is_file()]
    for top in DATASET_DIRS:
        files += [p.relative_to(root) for p in (root / top).rglob("*") if p.is_file()]
    return sorted(files)


def clone_tree(source: Path, target: Path) -> None:
    """Make ``target`` (must not exist) a staging copy of the dataset at ``source``: immutable files
    hard-linked, mutable ones copied."""
    target.mkdir(parents=True)
    for relative in dataset_files(source):
        _place(source / relative, target / relative, link=is_immutable(relative))


def sync_tree(source: Path, target: Path) -> None:
    """Bring the staging copy ``target`` up to date with ``source`` (after ``exchange`` left the
    previous state in ``target``): link the new immutable files, copy every mutable one, remove
    what ``source`` no longer has."""
    wanted = set(dataset_files(source))
    for relative in set(dataset_files(target)) - wanted:
        (target / relative).unlink()
    for relative in sorted(wanted):
        immutable = is_immutable(relative)
        if not (immutable and (target / relative).exists()):
            _place(source / relative, target / relative, link=immutable)


def _place(source: Path, target: Path, link: bool) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.exists():
        target.unlink()
    if link:
        os.link(source, target)
    else:
        shutil.copy2(source, target)


def fsync_tree(root: Path) -> None:
    """Flush to disk the files of ``root`` that are not hard links (the ones this episode wrote or
    copied) and every directory, so that a commit also survives a power loss."""
    for directory, _, names in os.walk(root):
        for name in names:
            path = os.path.join(directory, name)
            if os.stat(path).st_nlink == 1:
                _fsync(path, os.O_RDONLY)
        _fsync(directory, os.O_RDONLY | os.O_DIRECTORY)


def _fsync(path: str, flags: int) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def exchange(a: Path, b: Path) -> None:
    """Atomically swap the directory entries ``a`` and ``b`` (Linux ``renameat2(RENAME_EXCHANGE)``;
    both must exist on the same file system)."""
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) != 0:
        code = ctypes.get_errno()
        raise OSError(code, f"cannot swap {a} and {b} atomically: {os.strerror(code)}")
    _fsync(str(Path(a).parent), os.O_RDONLY | os.O_DIRECTORY)


def check_exchange_supported(directory: Path) -> None:
    """Raise ``OSError`` naming the problem if ``exchange`` does not work in ``directory``."""
    probe = [directory / f".exchange-probe-{os.getpid()}-{i}" for i in range(2)]
    try:
        for path in probe:
            path.mkdir()
        exchange(*probe)
    except (OSError, AttributeError) as error:
        code = getattr(error, "errno", None)
        if code in (errno.EINVAL, errno.ENOSYS, None):
            raise OSError(errno.EINVAL,
                          f"the file system of {directory} cannot swap directories atomically "
                          "(renameat2 RENAME_EXCHANGE), which crash-safe recording needs: record onto a "
                          "local ext4, xfs, btrfs or tmpfs directory") from error
        raise
    finally:
        for path in probe:
            if path.exists():
                path.rmdir()
