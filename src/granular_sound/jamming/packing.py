"""Disordered jammed packings of bidisperse disks (paper Sec. II A).

A 50:50 mixture of disks with d_L = 1.4 d_S and mean diameter d0 = (d_L + d_S)/2 = 1,
equal masses m = 1, placed at random in a periodic box whose size gives the area
fraction phi = pi sum_i d_i^2 / (4 Lx Ly) (the paper's formula lacks the pi: docs/PHYSICS.md),
then relaxed by FIRE until max_i |F_i|/m < tolerance.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import numbers
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from granular_sound.errors import InputError, MinimizationFailed
from granular_sound.geometry.box import Box
from granular_sound.geometry.ordering import morton_order
from granular_sound.jamming.contacts import (
    Contacts,
    contact_forces,
    coordination,
    find_contacts,
    find_rattlers,
    pressure,
)
from granular_sound.jamming.fire import FireParams, FireState, fire_minimize, n_domains
from granular_sound.jamming.minimizers import DOMAIN_DISKS, check_minimizer, resolve_minimizer
from granular_sound.jamming.mixture import bidisperse_diameters, box_for
from granular_sound.jamming.neighbors import check_box_for_cutoff
from granular_sound.jamming.newton import NewtonParams, NewtonStep, factor_bytes, newton_minimize
from granular_sound.resources import check_memory, packing_bytes
from granular_sound.version import __version__

PHI_JAMMING = 0.8433  # bidisperse 1:1.4 disks, O'Hern et al. (2003)


@dataclass
class Packing:
    """Positions [n, 2] (d0), diameters [n] (d0), the box, and what made it."""

    positions: np.ndarray
    diameters: np.ndarray
    box: Box
    metadata: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(len(self.diameters))

    @property
    def phi(self) -> float:
        """Area fraction pi sum d_i^2 / (4 A) (with the pi of the erratum in docs/PHYSICS.md)."""
        return float(np.pi * np.sum(self.diameters**2) / (4.0 * self.box.area))

    @property
    def identity(self) -> str:
        """SHA-256 of positions, diameters and box: names the packing in every output."""
        h = hashlib.sha256()
        for a in (self.positions, self.diameters, self.box.lengths):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        return h.hexdigest()

    def reordered(self, order: np.ndarray) -> Packing:
        return Packing(self.positions[order], self.diameters[order], self.box, dict(self.metadata))

    def tiled(self, tx: int, ty: int) -> Packing:
        """The packing repeated tx x ty times in a box tx L_x by ty L_y, in Morton order.

        The copies touch as the periodic images did, so a jammed packing stays in exact
        mechanical equilibrium with the same local contact network (for benchmarks and
        tests at sizes FIRE would take long to make; not a new disordered sample)."""
        if int(tx) < 1 or int(ty) < 1:
            raise InputError(f"tiles {tx} x {ty}: need integers >= 1")
        b = self.box
        shifts = np.array([[i * b.lx, j * b.ly] for j in range(ty) for i in range(tx)])
        pos = (self.positions[None, :, :] + shifts[:, None, :]).reshape(-1, 2)
        box = Box(tx * b.lx, ty * b.ly)
        order = morton_order(pos, box)
        meta = dict(self.metadata, tiles=f"{tx}x{ty}")
        return Packing(box.wrap(pos[order]), np.tile(self.diameters, tx * ty)[order], box, meta)


@dataclass(frozen=True)
class PackingState:
    """The mechanical state of a packing: contacts, rattlers and derived numbers."""

    contacts: Contacts
    rattlers: np.ndarray
    z: float
    pressure: float
    energy: float  # per particle, k_n d0^2
    max_force: float  # max_i |F_i| (k_n d0), from the contact list alone

    @property
    def n_rattlers(self) -> int:
        return int(self.rattlers.sum())

    def jammed(self, tolerance: float) -> bool:
        """Mechanically stable and rigid: forces balanced, positive pressure, Z >= 2d."""
        return bool(self.max_force < tolerance and self.pressure > 0 and self.z >= 4.0 - 1e-12)


def analyse(packing: Packing) -> PackingState:
    """Contacts, rattlers, Z of non-rattlers, pressure, energy per particle, max force."""
    c = find_contacts(packing.positions, packing.diameters, packing.box)
    n = packing.n
    rattlers = find_rattlers(n, c)
    f = contact_forces(n, c)
    return PackingState(
        contacts=c,
        rattlers=rattlers,
        z=coordination(c, rattlers),
        pressure=pressure(c, packing.box),
        energy=float(0.5 * np.sum(c.overlap**2) / n),
        max_force=float(np.sqrt((f**2).sum(1)).max()) if n else 0.0,
    )


def _shown(v):
    """A value as a message shows it: numpy scalars as plain Python numbers."""
    return v.item() if isinstance(v, np.generic) else v


def validate_packing_parameters(
    n, phi, size_ratio, fraction_large, aspect_ratio, tolerance, max_iterations
) -> None:
    """Check every parameter of ``make_packing`` before any work, and that the packing fits
    in memory (:mod:`granular_sound.resources`); raise InputError. NaN fails every check."""
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 2:
        raise InputError(f"N = {_shown(n)!r}: the number of disks must be an integer >= 2")
    for name, v in (("phi", phi), ("size ratio", size_ratio), ("fraction large", fraction_large),
                    ("aspect ratio", aspect_ratio), ("tolerance", tolerance)):
        if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
            raise InputError(f"{name} = {_shown(v)!r}: must be a finite number")
    if not 0.0 < phi < 1.0:
        raise InputError(f"phi = {_shown(phi)!r}: the area fraction must lie in (0, 1)")
    if not size_ratio >= 1.0:
        raise InputError(f"size ratio = {_shown(size_ratio)!r}: must be >= 1 (d_L / d_S)")
    if not 0.0 <= fraction_large <= 1.0:
        raise InputError(f"fraction large = {_shown(fraction_large)!r}: must lie in [0, 1]")
    if not aspect_ratio > 0:
        raise InputError(f"aspect ratio = {_shown(aspect_ratio)!r}: must be > 0 (Ly / Lx)")
    if not tolerance > 0:
        raise InputError(f"tolerance = {_shown(tolerance)!r}: must be > 0 (max |F|/m in "
                         "d0/t0^2)")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, numbers.Integral) \
            or max_iterations < 1:
        raise InputError(f"max iterations = {_shown(max_iterations)!r}: must be an integer >= 1")
    check_memory(packing_bytes(n), f"a packing of N = {int(n)} disks")


def make_packing(
    n: int,
    seed: int = 0,
    phi: float = 0.9,
    size_ratio: float = 1.4,
    fraction_large: float = 0.5,
    aspect_ratio: float = 1.0,
    tolerance: float = 1e-9,
    max_iterations: int = 2_000_000,
    fire_params: FireParams | None = None,
    observer: Callable[[FireState], None] | None = None,
    backend: str = "numba",
    observe_every: int = 1000,
    minimizer: str = "auto",
    newton_params: NewtonParams | None = None,
    newton_observer: Callable[[NewtonStep], None] | None = None,
) -> Packing:
    """A packing relaxed by FIRE 2.0 from uniformly random positions drawn from ``seed``.

    The same seed and parameters give a bit-identical packing on the same machine
    (and the same number of threads). Particles come out in Morton order.
    Raises ``MinimizationFailed`` when ``max_iterations`` is not enough. ``backend``:
    "numba" or "jax" (FIRE on a JAX device, ``fire_jax``; a different, equally relaxed
    packing from the same start).

    ``minimizer`` (``jamming.minimizers``): "fire" (FIRE with one control for the box),
    "domain-fire" (FIRE with a control per domain of ``fire_params.domain_disks`` disks,
    ``DOMAIN_DISKS`` where that is 0; numba backend only), "newton" (FIRE to
    ``newton_params.handover``, then Newton steps on the sparse Hessian, ``jamming.newton``;
    numba backend only; ``max_iterations`` bounds its FIRE iterations, ``newton_observer``
    sees each step) or "auto" (domain-fire from ``minimizers.DOMAIN_FIRE_MIN_N`` disks on,
    fire below). The metadata's ``minimizer_name`` is the one that ran.
    """
    validate_packing_parameters(
        n, phi, size_ratio, fraction_large, aspect_ratio, tolerance, max_iterations
    )
    check_minimizer(minimizer)
    minimizer = resolve_minimizer(minimizer, n, backend)
    if fire_params is not None and fire_params.domain_disks and minimizer != "domain-fire":
        raise InputError(f"fire_params.domain_disks = {fire_params.domain_disks}: only with "
                         f'minimizer "domain-fire" (or "auto" at N >= 2^17), not {minimizer!r}')
    if minimizer == "domain-fire":
        if backend != "numba":
            raise InputError(f'minimizer "domain-fire" runs on the numba backend only, not '
                             f'{backend!r}')
        fire_params = fire_params or FireParams()
        if not fire_params.domain_disks:
            fire_params = dataclasses.replace(fire_params, domain_disks=DOMAIN_DISKS)
    if minimizer == "newton":
        if backend != "numba":
            raise InputError(f'minimizer "newton" runs FIRE on the numba backend only, not '
                             f'{backend!r}')
        newton_params = newton_params or NewtonParams()
        newton_params.check()
        check_memory(factor_bytes(n), f"the Cholesky factor of the Hessian of {int(n)} disks")
    diam = bidisperse_diameters(n, size_ratio, fraction_large)
    box = box_for(diam, phi, aspect_ratio)
    check_box_for_cutoff(box, diam)  # the skin shrinks to fit (neighbors.fitted_skin)
    rng = np.random.default_rng(seed)
    pos = rng.random((n, 2)) * box.lengths
    order = morton_order(pos, box)
    pos, diam = pos[order], diam[order]
    t0 = time.perf_counter()
    if minimizer == "newton":
        return _newton_packing(pos, diam, box, t0, seed, n, phi, size_ratio, fraction_large,
                               aspect_ratio, tolerance, max_iterations, fire_params,
                               newton_params, observer, newton_observer, observe_every)
    result = fire_minimize(
        pos, diam, box, tolerance, max_iterations, fire_params, observer=observer,
        observe_every=observe_every, backend=backend,
    )
    if not result.converged:
        raise MinimizationFailed(_not_converged(result, tolerance, max_iterations,
                                                fire_params or FireParams()))
    extra = {"minimizer_name": "fire"}
    how = "FIRE 2.0 (semi-implicit Euler)"
    if minimizer == "domain-fire":
        domains = n_domains(n, fire_params.domain_disks)
        how += f", a control per domain ({domains} domains)"
        extra = {"minimizer_name": "domain-fire", "fire_domains": int(domains)}
    packing = _sorted_packing(
        result.positions, diam, box, t0, seed, n, phi, size_ratio, fraction_large,
        aspect_ratio, tolerance, max_iterations, fire_params, result.iterations,
        result.neighbor_builds, result.max_force, how, **extra)
    if backend != "numba":
        packing.metadata["fire_backend"] = str(backend)
    return packing


def _not_converged(result, tolerance: float, max_iterations: int, params: FireParams,
                   hint: bool = True) -> str:
    """Why FIRE stopped short of ``tolerance``: a stall or the iteration budget (``hint``:
    and which parameter to raise)."""
    if result.stalled:
        why = (f"FIRE stalled: its best max |F| did not halve within "
               f"{params.stall_iterations} iterations (max |F| = {result.max_force:.3e} "
               f"after {result.iterations} iterations, tolerance {tolerance:g})")
        return why + ("; raise stall_iterations" if hint else "")
    why = (f"FIRE did not reach max |F| < {tolerance:g} within {max_iterations} iterations "
           f"(max |F| = {result.max_force:.3e})")
    return why + ("; raise max_iterations" if hint else "")


def _sorted_packing(positions, diam, box, t0, seed, n, phi, size_ratio, fraction_large,
                    aspect_ratio, tolerance, max_iterations, fire_params, iterations,
                    neighbor_builds, max_force, minimizer, **extra) -> Packing:
    """The minimised disks in Morton order, with the metadata every packing carries (the
    parameters, the minimiser and its counts, the version) and ``extra``."""
    order = morton_order(positions, box)
    packing = Packing(positions[order], diam[order], box)
    packing.metadata.update(
        seed=int(seed),
        n=int(n),
        phi=float(phi),
        size_ratio=float(size_ratio),
        fraction_large=float(fraction_large),
        aspect_ratio=float(aspect_ratio),
        tolerance=float(tolerance),
        max_iterations=int(max_iterations),
        iterations=int(iterations),
        neighbor_builds=int(neighbor_builds),
        fire_max_force=float(max_force),
        wall_time=float(time.perf_counter() - t0),
        minimizer=minimizer,
        fire_params=json.dumps(dataclasses.asdict(fire_params or FireParams())),
        **extra,
        version=__version__,
    )
    return packing


def _newton_packing(pos, diam, box, t0, seed, n, phi, size_ratio, fraction_large,
                    aspect_ratio, tolerance, max_iterations, fire_params, newton_params,
                    observer, newton_observer, observe_every) -> Packing:
    """``make_packing`` with ``minimizer="newton"`` from the sorted random start."""
    result = newton_minimize(pos, diam, box, tolerance, newton_params, fire_params,
                             max_fire_iterations=max_iterations, fire_observer=observer,
                             observer=newton_observer, observe_every=observe_every)
    if not result.converged:
        raise MinimizationFailed(
            f"FIRE + Newton did not reach max |F| < {tolerance:g} ({result.reason}; max |F| = "
            f"{result.max_force:.3e}, {result.fire_iterations} FIRE iterations, "
            f"{result.newton_steps} Newton steps); raise max_iterations"
        )
    return _sorted_packing(
        result.positions, diam, box, t0, seed, n, phi, size_ratio, fraction_large,
        aspect_ratio, tolerance, max_iterations, fire_params, result.fire_iterations,
        result.neighbor_builds, result.max_force,
        "FIRE 2.0 (semi-implicit Euler), then Newton (CHOLMOD, trust region)",
        minimizer_name="newton",
        newton_params=json.dumps(dataclasses.asdict(newton_params)),
        fire_iterations=int(result.fire_iterations),
        fire_fallbacks=int(result.fire_fallbacks),
        newton_steps=int(result.newton_steps),
        newton_rejected_steps=int(result.rejected_steps),
        factorizations=int(result.factorizations),
        failed_factorizations=int(result.failed_factorizations),
        pcg_iterations=int(result.pcg_iterations))


def relax(packing: Packing, tolerance: float = 1e-9, max_iterations: int = 2_000_000,
          backend: str = "numba") -> Packing:
    """Relax a configuration (e.g. a file made elsewhere) by FIRE to ``tolerance``
    (``backend`` as in :func:`make_packing`; with domains where ``minimizer="auto"`` would
    take them, cut from the disks in Morton order whatever the file's order, which the
    result keeps)."""
    domains = DOMAIN_DISKS if resolve_minimizer("auto", packing.n, backend) == "domain-fire" \
        else 0
    order = morton_order(packing.positions, packing.box) if domains else \
        np.arange(packing.n)
    result = fire_minimize(
        packing.positions[order], packing.diameters[order], packing.box, tolerance,
        max_iterations, FireParams(domain_disks=domains), backend=backend,
    )
    positions = np.empty_like(result.positions)
    positions[order] = result.positions
    if not result.converged:
        raise MinimizationFailed(_not_converged(result, tolerance, max_iterations,
                                                FireParams(), hint=False))
    meta = dict(packing.metadata)
    meta.update(relaxed_iterations=int(result.iterations), tolerance=float(tolerance))
    return Packing(positions, packing.diameters.copy(), packing.box, meta)
