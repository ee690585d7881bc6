"""Writing files so that an interrupted writer never leaves a partial file behind."""

from __future__ import annotations

import errno
import os
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

TMP_SUFFIX = ".tmp"
"""Suffix of `atomic_write`'s temporary files (named `.NAME.RANDOM.tmp` beside their target)."""

_umask_lock = threading.Lock()


def current_umask() -> int:
    """The process's umask (reading it means setting it; the lock keeps threads from racing)."""
    with _umask_lock:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def atomic_write(path: str | Path, write: Callable[[BinaryIO], Any]) -> None:
    """Write through `write(handle)` to a temporary file in the same folder, flush and fsync it,
    rename it over `path`, then fsync the folder so that the rename itself is durable.

    The file gets the mode `open` would give it (`0o666 & ~umask`), not mkstemp's private 0600,
    so that a shared filesystem serves it to the other machines' users. An OSError without a
    file name gets `path` as its file name, so that its message says where it happened.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TMP_SUFFIX)
    except OSError as error:
        raise _with_filename(error, path) from None
    try:
        with os.fdopen(fd, "wb") as handle:
            os.fchmod(handle.fileno(), 0o666 & ~current_umask())
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException as error:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(error, OSError):
            raise _with_filename(error, path) from None
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _with_filename(error: OSError, path: Path) -> OSError:
    if error.filename is not None:
        return error
    return type(error)(error.errno, error.strerror or str(error), str(path))


def remove_stale_temporaries(root: str | Path) -> int:
    """Delete the temporary files a killed `atomic_write` left anywhere under `root`; their count."""
    removed = 0
    for tmp in Path(root).rglob(f".*{TMP_SUFFIX}"):
        if tmp.is_file():
            tmp.unlink(missing_ok=True)
            removed += 1
    return removed


def check_writable(path: str | Path, what: str = "output") -> None:
    """Raise OSError naming `path` unless it can be created or written, before any work starts.

    Nothing is created: the nearest existing folder on the way must be writable (and `path`
    itself, where it exists). A file where a folder must be is an error too.
    """
    path = Path(path).absolute()
    probe = path
    while not probe.exists():
        probe = probe.parent
    if probe != path and not probe.is_dir():
        raise NotADirectoryError(errno.ENOTDIR, f"{what} cannot be made: {probe} is a file, not a folder", str(path))
    if not os.access(probe, os.W_OK | (os.X_OK if probe.is_dir() else 0)):
        raise PermissionError(errno.EACCES, f"{what} is not writable ({probe} is read-only or not ours)", str(path))
