"""Atomic file writing: write to a temporary file beside the target, then rename.

A crash or interrupt leaves either the old file or the new one, never half of either.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from granular_sound.errors import InputError


def check_writable(path: str | os.PathLike, overwrite: bool = True) -> Path:
    """Refuse, before any work, an output path whose folder is missing or read-only."""
    p = Path(path)
    folder = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise InputError(f"output path {str(p)!r} is a directory: give a file name")
    if not folder.is_dir():
        raise InputError(f"output path {str(p)!r}: folder {str(folder)!r} does not exist")
    if not os.access(folder, os.W_OK):
        raise InputError(f"output path {str(p)!r}: folder {str(folder)!r} is not writable")
    if p.exists() and not overwrite:
        raise InputError(f"output {str(p)!r} exists: pass --overwrite to replace it")
    return p


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; rename it onto ``path`` on success."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent or ".")
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, target)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
