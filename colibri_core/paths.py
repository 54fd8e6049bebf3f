"""Output paths checked before any work starts: one line saying why a folder or file cannot be
written (``--out`` on a read-only disk, under a file, ...), instead of a traceback after the work.

Nothing is created: the check probes the nearest existing folder with a temporary file that it
removes again.
"""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path


class OutputPathError(ValueError):
    """An output path cannot be written."""


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _probe(folder: Path, path: Path, what: str) -> None:
    """Create and remove a temporary file in ``folder`` (the only reliable writability test:
    ``os.access`` ignores read-only mounts and ACLs)."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".colibri-write-check-", dir=folder)
    except OSError as exc:
        reason = "read-only file system" if exc.errno == errno.EROFS else (exc.strerror or str(exc)).lower()
        raise OutputPathError(f"{what} {path}: cannot write in {folder} ({reason})") from None
    os.close(fd)
    os.unlink(tmp)


def check_output_dir(path: str | Path, what: str = "--out") -> Path:
    """Raise :class:`OutputPathError` unless ``path`` is (or can be created as) a writable folder."""
    path = Path(path).expanduser()
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{what} {path}: exists and is not a folder")
    base = _nearest_existing(path)
    if not base.is_dir():
        raise OutputPathError(f"{what} {path}: cannot be created, {base} is a file, not a folder")
    _probe(base, path, what)
    return path


def check_output_file(path: str | Path, what: str = "--out") -> Path:
    """Raise :class:`OutputPathError` unless the file ``path`` can be written (its folder exists or
    can be created, and it is not itself a folder)."""
    path = Path(path).expanduser()
    if path.is_dir():
        raise OutputPathError(f"{what} {path}: is a folder, not a file")
    base = _nearest_existing(path.parent)
    if not base.is_dir():
        raise OutputPathError(f"{what} {path}: cannot be created, {base} is a file, not a folder")
    _probe(base, path, what)
    return path
