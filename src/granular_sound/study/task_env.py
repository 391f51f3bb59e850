"""What every study task sets up in the process that runs it (a Dask worker or this one)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path


def limit_threads(threads: int | None) -> None:
    if threads:
        import numba

        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))


@contextlib.contextmanager
def no_worker_client():
    """Dask's own scheduler set to "synchronous" inside a task: xarray asks dask which
    scheduler runs (for its file locks), and on a worker that question alone creates a
    client of the cluster, which then fails noisily when the cluster is shut down (Ctrl-C)."""
    try:
        import dask
    except ImportError:  # pragma: no cover - dask is a dependency
        yield
        return
    with dask.config.set(scheduler="synchronous"):
        yield


def finished(out: str | os.PathLike) -> bool:
    """Whether a task's output ``out`` is done: the file exists and, for a run file
    (``.nc``), is complete (``dynamics.run_format.run_complete``). A block interrupted
    after a checkpoint leaves a partial run file beside the checkpoint; its task is not
    done, and resumes from the checkpoint."""
    p = Path(out)
    if not p.exists():
        return False
    if p.suffix != ".nc":
        return True
    from granular_sound.dynamics.run_format import run_complete

    return run_complete(p)
