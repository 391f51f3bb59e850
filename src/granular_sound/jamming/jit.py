"""One Python function compiled twice: as a parallel and as a serial numba kernel.

A kernel whose loop over chunks is a ``prange`` runs that loop on numba's threads when it
is compiled with ``parallel=True``, and as a plain ``range`` otherwise, so the serial and
the parallel driver of the same chunks have one body. The serial copy is a new function
object over the same code with its own ``__qualname__`` (``<name>_serial``): numba's
on-disk cache files a kernel under its qualified name and looks it up by a hash of its
bytecode, signature and machine, not by its compile options, so two compilations of one
function object with cache=True would share one entry and the second would load the first
(the serial kernel would run in parallel, or the reverse). Apart by name, both load from
the cache (tests/test_fire_forces.py checks it in a fresh process).
"""

from __future__ import annotations

import types

from numba import njit


def serial_and_parallel(impl, **options):
    """``(serial, parallel)`` numba dispatchers of ``impl`` (its ``prange`` a ``range`` in
    the serial one), both with ``cache=True`` and the other ``options``."""
    twin = types.FunctionType(impl.__code__, impl.__globals__, impl.__name__ + "_serial",
                              impl.__defaults__, impl.__closure__)
    twin.__qualname__ = impl.__qualname__ + "_serial"
    twin.__module__ = impl.__module__
    twin.__doc__ = impl.__doc__
    serial = njit(cache=True, **options)(twin)
    parallel = njit(parallel=True, cache=True, **options)(impl)
    return serial, parallel
