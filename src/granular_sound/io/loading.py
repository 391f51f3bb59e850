"""Loading a packing for a computation: read any supported file, check its force balance,
relax it or refuse it. Shared by every command that takes a packing."""

from __future__ import annotations

import math
import numbers
import os
from collections.abc import Callable

from granular_sound.errors import InputError, NotInEquilibrium
from granular_sound.io.formats import load_configuration
from granular_sound.jamming.packing import MinimizationFailed, Packing, PackingState, analyse, relax


def load_packing(
    path: str | os.PathLike,
    tolerance: float = 1e-9,
    allow_relax: bool = True,
    echo: Callable[[str], None] | None = None,
    configuration: Packing | None = None,
) -> tuple[Packing, PackingState]:
    """A packing in mechanical equilibrium (max |F_i|/m < tolerance) and its state.

    A configuration above the tolerance is relaxed by FIRE (``allow_relax``) or refused
    with :class:`~granular_sound.errors.NotInEquilibrium`; either way ``echo`` is told its
    max force. A non-finite max force is always refused. ``configuration``: the file's
    content already read by :func:`load_configuration` (not read again).
    """
    if isinstance(tolerance, bool) or not isinstance(tolerance, numbers.Real) \
            or not (math.isfinite(tolerance) and tolerance > 0):
        shown = tolerance.item() if hasattr(tolerance, "item") else tolerance
        raise InputError(f"tolerance = {shown!r}: must be a finite number > 0")
    packing = configuration if configuration is not None else load_configuration(path)
    state = analyse(packing)
    # NOTE: "not (f < tol)", so that a NaN or infinite force fails the check
    if not (state.max_force < tolerance):
        msg = (f"{os.fspath(path)}: max |F|/m = {state.max_force:.3e} is above the tolerance "
               f"{float(tolerance):.1e} (not in mechanical equilibrium)")
        if not math.isfinite(state.max_force):
            raise InputError(msg)
        if not allow_relax:
            raise NotInEquilibrium(msg)
        if echo:
            echo(msg + "; relaxing it with FIRE")
        try:
            packing = relax(packing, tolerance)
        except MinimizationFailed as exc:
            raise InputError(f"{os.fspath(path)}: {exc}") from exc
        state = analyse(packing)
        if echo:
            echo(f"relaxed: max |F|/m = {state.max_force:.3e}")
    elif echo:
        echo(f"{os.fspath(path)}: max |F|/m = {state.max_force:.3e} < {float(tolerance):.1e}")
    return packing, state
