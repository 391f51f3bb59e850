"""The write policy of every output, and atomic writing.

:func:`check_output` is called for each output before any work starts, by every command
and by the library's writers:

- an output that is one of the inputs (the same file: same device and inode,
  ``os.path.samefile``, whatever its name) is always refused, even with ``overwrite``;
- an output that exists is refused unless ``overwrite`` (:class:`OutputExists`);
- the output's extension must be one of its format's (:data:`SUFFIXES`);
- its folder must exist and accept a new file: a temporary file is created there and
  removed (a test of permissions alone is not enough: root may "write" in /proc);
- a folder given as the output is refused.

:func:`atomic_path` then writes: to a temporary file beside the target, renamed onto it
(``os.replace``) when complete, so a crash or interrupt leaves either the old file or the
new one, never half of either. The new file gets the permissions ``0o666 & ~umask`` of a
file created by ``open`` (``mkstemp`` alone would leave it 0600).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path

from granular_sound.errors import InputError, OutputError, OutputExists

#: Accepted extensions of each kind of output (lower case).
SUFFIXES = {
    "packing": (".h5", ".hdf5"),
    "gsd": (".gsd",),
    "xyz": (".xyz", ".extxyz"),
    "run": (".nc",),
    "checkpoint": (".ckpt",),
    "analysis": (".nc",),
    "matrices": (".npz",),
    "csv": (".csv",),
    "figure": (".png", ".pdf", ".svg"),
    "json": (".json",),
    "toml": (".toml",),
    "markdown": (".md",),
}

#: What each kind is called in messages.
KIND_NAMES = {
    "packing": "packing (HDF5)",
    "gsd": "GSD",
    "xyz": "extended XYZ",
    "run": "run (netCDF)",
    "checkpoint": "checkpoint",
    "analysis": "analysis (netCDF)",
    "matrices": "matrices (.npz)",
    "csv": "CSV",
    "figure": "figure",
}


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def check_output(path: str | os.PathLike, *, overwrite: bool = False,
                 inputs: Iterable[str | os.PathLike] = (), kind: str | None = None,
                 probe: bool = True) -> Path:
    """Apply the write policy of the module docstring to ``path``; return it as a Path.

    ``inputs``: the files the computation reads (an output that is one of them is refused).
    ``kind``: a key of :data:`SUFFIXES` whose extensions the name must carry (None: any).
    ``probe``: create and remove a temporary file in the folder (the real test of writing).
    Raises :class:`OutputExists` for an existing output without ``overwrite``, else
    :class:`InputError`.
    """
    p = Path(path)
    if not str(path).strip():
        raise InputError("output path is empty: give a file name")
    if p.is_dir():
        raise InputError(f"output {str(p)!r} is a folder: give a file name")
    for inp in inputs:
        if inp is not None and p.exists() and _same_file(p, Path(inp)):
            raise InputError(f"output {str(p)!r} is the input {str(inp)!r}: writing it would "
                             "destroy the input; give another output file")
    if kind is not None:
        suffixes = SUFFIXES[kind]
        if p.suffix.lower() not in suffixes:
            name = KIND_NAMES.get(kind, kind)
            raise InputError(f"output {str(p)!r}: {name} files end in "
                             f"{' or '.join(suffixes)}")
    if p.exists() and not overwrite:
        raise OutputExists(p)
    folder = p.parent
    if not folder.exists():
        raise InputError(f"output {str(p)!r}: folder {str(folder)!r} does not exist")
    if not folder.is_dir():
        raise InputError(f"output {str(p)!r}: {str(folder)!r} is not a folder")
    if p.exists() and not p.is_file():
        raise InputError(f"output {str(p)!r} exists and is not a regular file")
    if probe:
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".probe", dir=folder)
        except OSError as exc:
            raise InputError(f"output {str(p)!r}: cannot create a file in folder "
                             f"{str(folder)!r} ({exc.strerror or exc})") from None
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
    return p


def check_writable(path: str | os.PathLike, overwrite: bool = True) -> Path:
    """:func:`check_output` without a format or inputs (kept for older callers)."""
    return check_output(path, overwrite=overwrite)


def check_distinct(paths: Iterable[str | os.PathLike | None]) -> None:
    """InputError when two outputs name the same file."""
    seen: dict[str, str] = {}
    for p in paths:
        if p is None:
            continue
        key = os.path.normcase(os.path.abspath(os.fspath(p)))
        if key in seen:
            raise InputError(f"output {os.fspath(p)!r} is given twice: give each output its "
                             "own file")
        seen[key] = os.fspath(p)


def current_umask() -> int:
    """The process's umask, read without changing it where /proc allows."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    old = os.umask(0o022)  # NOTE: briefly changes the umask (not thread-safe); no /proc here
    os.umask(old)
    return old


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success give it the permissions
    ``0o666 & ~umask`` and rename it onto ``path``. An OSError while writing becomes an
    :class:`OutputError` (the temporary file is removed, the target untouched)."""
    target = Path(path)
    folder = target.parent
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise OutputError(f"cannot write {str(target)!r}: cannot create a file in "
                          f"{str(folder)!r} ({exc.strerror or exc})") from None
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        try:
            yield tmp_path
            os.chmod(tmp_path, 0o666 & ~current_umask())
            os.replace(tmp_path, target)
        except OutputError:
            raise
        except OSError as exc:
            raise OutputError(f"writing {str(target)!r} failed: "
                              f"{exc.strerror or exc}") from exc
    finally:
        if tmp_path.exists():
            tmp_path.unlink()
