"""JAX set-up and the host-side tables the JAX kernels read (dynamics and FIRE)."""

from __future__ import annotations

import jax
import numpy as np
from numba import njit, prange

from granular_sound.errors import InputError


def enable_x64() -> None:
    """Allow float64 device arrays (process-wide JAX setting; JAX defaults to float32)."""
    jax.config.update("jax_enable_x64", True)


# ------------------------------------------------------------------- host-side tables
@njit(parallel=True, cache=True)
def _pad_rows(offsets, neighbors, cols, z_max, nbr_out, cols_out):
    """ELLPACK [z_max, n] from CSR; padding j = i with zero coefficients."""
    n = offsets.shape[0] - 1
    nc = cols.shape[0]
    for i in prange(n):
        lo = offsets[i]
        deg = offsets[i + 1] - lo
        for e in range(z_max):
            if e < deg:
                nbr_out[e, i] = neighbors[lo + e]
                for c in range(nc):
                    cols_out[c, e, i] = cols[c, lo + e]
            else:
                nbr_out[e, i] = i
                for c in range(nc):
                    cols_out[c, e, i] = 0.0


def padded_table(offsets: np.ndarray, neighbors: np.ndarray,
                 columns: tuple[np.ndarray, ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """The CSR list (offsets [n+1], neighbors [m]) as an ELLPACK table.

    Returns (nbr [z_max, n] int32, cols [len(columns), z_max, n] float64) with z_max the
    largest row length (at least 1); entry e of row i is its e-th CSR entry, and rows
    shorter than z_max are padded with j = i and 0.0 in every column.
    """
    offsets = np.ascontiguousarray(offsets, dtype=np.int64)
    n = len(offsets) - 1
    if n >= 2**31 - 1:
        raise InputError(f"N = {n}: the jax backend indexes particles with int32")
    z_max = max(1, int(np.diff(offsets).max())) if n else 1
    m = len(neighbors)
    cols = np.empty((len(columns), m), dtype=np.float64)
    for c, col in enumerate(columns):
        cols[c] = col
    nbr = np.empty((z_max, n), dtype=np.int32)
    out = np.empty((len(columns), z_max, n), dtype=np.float64)
    _pad_rows(offsets, np.ascontiguousarray(neighbors, dtype=np.int32), cols, z_max, nbr, out)
    return nbr, out
