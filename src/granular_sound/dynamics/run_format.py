"""The names and versions that identify a run file and its checkpoint (docs/FORMATS.md)."""

from __future__ import annotations

import os

RUN_FORMAT = "granular-sound run"
RUN_FORMAT_VERSION = 1
CHECKPOINT_FORMAT = "granular-sound checkpoint"


def run_complete(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a finished run file: format RUN_FORMAT and ``complete = 1``. A
    run interrupted after a checkpoint leaves a partial run file (``complete = 0``) beside
    its checkpoint; that one, a missing file and one that cannot be read give False.
    Reads the file's attributes only."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            fmt = f.attrs.get("format")
            fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
            done = f.attrs.get("complete", 0)
            return fmt == RUN_FORMAT and int(getattr(done, "item", lambda: done)()) == 1
    except (OSError, ValueError, TypeError):
        return False
