"""Atomic file writes: a hidden temporary file beside the target, then ``os.replace``.

A run killed mid-write leaves either the old file or the new one, never a partial one. The file
gets the mode any newly created file would get (``0o666 & ~umask``: 0644 under umask 022), not
the private 0600 of :func:`tempfile.mkstemp`, so colleagues on a shared file system can read the
outputs.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def _umask() -> int:
    """The process umask, read without changing it where possible (``os.umask`` sets it, which
    races with other threads creating files)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    m = os.umask(0o022)
    os.umask(m)
    return m


def file_mode() -> int:
    """The mode ``open(path, "w")`` gives a new file: ``0o666 & ~umask``."""
    return 0o666 & ~_umask()


def dir_mode() -> int:
    """The mode ``os.mkdir`` gives a new directory: ``0o777 & ~umask``."""
    return 0o777 & ~_umask()


def public_mkdtemp(prefix: str, dir) -> Path:
    """:func:`tempfile.mkdtemp` (hidden staging directory) with the mode of an ordinary new
    directory instead of 0700, so a staging directory renamed into place is readable by others."""
    d = Path(tempfile.mkdtemp(prefix=prefix, dir=dir))
    os.chmod(d, dir_mode())
    return d


def atomic_write(path, write, binary: bool = False, fsync: bool = False) -> Path:
    """Call ``write(f)`` on a temporary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        os.fchmod(fd, file_mode())
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"newline": ""})) as f:
            write(f)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path, text: str, fsync: bool = False) -> Path:
    """:func:`atomic_write` of a string."""
    return atomic_write(path, lambda f: f.write(text), fsync=fsync)
