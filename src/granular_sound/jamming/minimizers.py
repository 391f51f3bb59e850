"""The packings' minimisers by name, and the rule that picks one for ``"auto"`` (no
kernels are loaded here: the study's configuration checks names with it).

- ``fire``: FIRE 2.0 with one control for the whole box (Guenole et al. 2020; the
  paper's protocol, ``jamming.fire``).
- ``domain-fire``: the same FIRE with a control per domain of ``DOMAIN_DISKS``
  consecutive disks in Morton order (``FireParams.domain_disks``): a rearrangement
  resets the velocities and the step of its own domain, not of the whole box.
- ``newton``: FIRE to a loose tolerance, then Newton steps on the sparse Hessian
  (``jamming.newton``).
- ``auto``: ``domain-fire`` from ``DOMAIN_FIRE_MIN_N`` disks on (numba), ``fire`` below
  (and on JAX). One
  control needs fewer iterations up to 2^16 disks; from 2^18 on a rearrangement somewhere
  in the box resets FIRE almost every few hundred iterations, and at 2^21 one control
  does not reach 1e-9 in 1e5 iterations (BENCHMARKS.md, "FIRE with domains").
"""

from __future__ import annotations

from granular_sound.errors import InputError

MINIMIZERS = ("auto", "fire", "domain-fire", "newton")

#: ``auto`` takes FIRE with domains from this many disks on
DOMAIN_FIRE_MIN_N = 2**17

#: disks per domain of ``domain-fire`` where ``FireParams.domain_disks`` is 0
DOMAIN_DISKS = 8192


def check_minimizer(name, what: str = "minimizer") -> None:
    """InputError unless ``name`` is one of ``MINIMIZERS`` (``what`` names the option)."""
    if name not in MINIMIZERS:
        raise InputError(f"{what} {name!r}: accepted are {', '.join(MINIMIZERS)}")


def resolve_minimizer(name: str, n: int, backend: str = "numba") -> str:
    """The minimiser that ``name`` runs for ``n`` disks on FIRE's ``backend`` (``auto``
    resolved: FIRE with domains exists on numba only, so on JAX ``auto`` is ``fire``)."""
    check_minimizer(name)
    if name == "auto":
        big = int(n) >= DOMAIN_FIRE_MIN_N and backend == "numba"
        return "domain-fire" if big else "fire"
    return name
