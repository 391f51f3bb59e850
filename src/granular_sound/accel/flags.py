"""Compiling numba kernels with LLVM's SLP vectoriser.

Some hot loops are written as independent "lanes" side by side in scalars (four state
vectors of the linear dynamics, ``kernels._row_lane4``). LLVM's SLP
("superword-level parallelism") vectoriser packs such lanes into one SIMD register;
numba keeps it off by default, after miscompilations reported in other code (numba PR
#8852). ``slp_vectorize()`` switches it on while a kernel compiles: numba reads the flag
each time it builds an LLVM pass pipeline, so nothing compiled outside the block is
affected, and a kernel loaded from numba's cache is unaffected by the flag. Every kernel
compiled this way is tested bitwise against a scalar path (tests/test_kernels.py): the
vectoriser reorders nothing within a lane (no fastmath).
"""

from __future__ import annotations

from contextlib import contextmanager

import numba


@contextmanager
def slp_vectorize():
    """Numba's SLP vectoriser on for the duration of the block (compiles inside it)."""
    old = numba.config.SLP_VECTORIZE
    numba.config.SLP_VECTORIZE = 1
    try:
        yield
    finally:
        numba.config.SLP_VECTORIZE = old
