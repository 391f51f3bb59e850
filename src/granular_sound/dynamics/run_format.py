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
    import numpy as np

    try:
        with h5py.File(path, "r") as f:
            fmt = f.attrs.get("format")
            done = np.ravel(f.attrs.get("complete", 0))  # netCDF stores a scalar as [x]
    except OSError:
        return False
    fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
    return fmt == RUN_FORMAT and done.size == 1 and done[0] == 1
