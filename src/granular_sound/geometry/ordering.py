"""Space-filling-curve ordering of particles (Morton / Z-order).

Particles that are close in space are put close in memory, so that the gathers of the
contact kernels hit the cache: measured to matter by an order of magnitude at N = 2^21.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from granular_sound.geometry.box import Box


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Interleave zeros between the lower 21 bits of ``v`` (uint64)."""
    v = v.astype(np.uint64) & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


def morton_keys(positions: np.ndarray, box: Box, cell: float = 1.0) -> np.ndarray:
    """Morton key of each position on a grid of spacing ~``cell`` (d0); shape [n]."""
    pos = box.wrap(np.asarray(positions, dtype=np.float64))
    ncell = np.maximum(np.floor(box.lengths / cell), 1.0)
    idx = np.minimum((pos / box.lengths * ncell).astype(np.int64), ncell.astype(np.int64) - 1)
    return _spread_bits(idx[:, 0]) | (_spread_bits(idx[:, 1]) << np.uint64(1))


def morton_order(positions: np.ndarray, box: Box, cell: float = 1.0) -> np.ndarray:
    """Permutation (int64, shape [n]) that sorts particles along the Morton curve.

    Stable, so ties keep their input order and the result is deterministic.
    """
    return np.argsort(morton_keys(positions, box, cell), kind="stable")


@njit(cache=True)
def _pair_order(i, j, n):
    order = np.empty(i.shape[0], dtype=np.int64)
    start = np.zeros(n + 1, dtype=np.int64)
    for k in range(i.shape[0]):
        start[i[k] + 1] += 1
    for r in range(n):
        start[r + 1] += start[r]
    fill = start[:-1].copy()
    for k in range(i.shape[0]):  # a stable counting sort by row
        order[fill[i[k]]] = k
        fill[i[k]] += 1
    for r in range(n):  # then a stable insertion sort of each row (a few entries) by j
        for a in range(start[r] + 1, start[r + 1]):
            x = order[a]
            key = j[x]
            b = a - 1
            while b >= start[r] and j[order[b]] > key:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = x
    return order


def pair_order(i: np.ndarray, j: np.ndarray, n: int) -> np.ndarray:
    """The permutation that sorts pairs (i, j) [m] by i, then by j (ties in input order):
    ``np.lexsort((j, i))`` exactly, for row indices 0 <= i < ``n``, in O(m + n) (a counting
    sort by row, then each row sorted; rows of a contact list hold a few entries; the
    contacts and the operator of a shuffled 2^21 file, BENCHMARKS.md 4d)."""
    i = np.ascontiguousarray(i, dtype=np.int64)
    j = np.ascontiguousarray(j, dtype=np.int64)
    if i.shape != j.shape or i.ndim != 1:
        raise ValueError(f"pair_order: i {i.shape} and j {j.shape} must be one array shape")
    if i.size and not (0 <= int(i.min()) and int(i.max()) < int(n)):
        raise ValueError(f"pair_order: row indices must lie in [0, {int(n)})")
    return _pair_order(i, j, int(n))
