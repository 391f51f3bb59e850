"""Space-filling-curve ordering of particles (Morton / Z-order).

Particles that are close in space are put close in memory, so that the gathers of the
contact kernels hit the cache: measured to matter by an order of magnitude at N = 2^21.
"""

from __future__ import annotations

import numpy as np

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
