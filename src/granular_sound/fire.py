"""FIRE 2.0 energy minimisation of harmonic disks (Guenole et al., Comput. Mater. Sci. 175,
109584 (2020); FIRE: Bitzek et al., PRL 97, 170201 (2006)).

The paper (Sec. II A) stops once the largest acceleration |F_i|/m < 1e-9 d0/t0^2. Masses
are m = 1, so acceleration and force coincide. The state is explicit (``FireState``) and
the loop is a generator (``fire_iterate``) so observers (progress bars, logs) plug in
without touching the algorithm; ``fire_minimize`` runs it to convergence.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from .box import Box
from .energy import harmonic_forces_kernel
from .neighbors import neighbor_list


@dataclass(frozen=True)
class FireParams:
    """FIRE 2.0 parameters (times in t0). Defaults follow Guenole et al. (2020), Table 1,
    with dt_start chosen for harmonic disks of unit stiffness and mass."""

    dt_start: float = 0.1
    dt_max: float = 1.0
    dt_min: float = 0.002
    n_delay: int = 20
    f_inc: float = 1.1
    f_dec: float = 0.5
    alpha_start: float = 0.25
    f_alpha: float = 0.99
    n_negative_max: int = 2000
    skin: float = 0.3


@dataclass
class FireState:
    """Everything FIRE carries between iterations (arrays of shape [n, 2])."""

    positions: np.ndarray
    velocities: np.ndarray
    forces: np.ndarray
    dt: float
    alpha: float
    n_positive: int = 0
    n_negative: int = 0
    iteration: int = 0
    energy: float = np.inf
    max_force: float = np.inf
    neighbor_builds: int = 0
    extra: dict = field(default_factory=dict)


@dataclass
class FireResult:
    positions: np.ndarray
    iterations: int
    max_force: float
    energy: float
    converged: bool
    wall_time: float
    neighbor_builds: int


@njit(parallel=True, cache=True)
def _md_update(pos, vel, force, dt, alpha):
    """Semi-implicit Euler step with FIRE velocity mixing (Guenole et al., Alg. 2)."""
    n = pos.shape[0]
    vv = 0.0
    ff = 0.0
    for i in prange(n):
        vel[i, 0] += dt * force[i, 0]
        vel[i, 1] += dt * force[i, 1]
        vv += vel[i, 0] * vel[i, 0] + vel[i, 1] * vel[i, 1]
        ff += force[i, 0] * force[i, 0] + force[i, 1] * force[i, 1]
    scale = 0.0
    if ff > 0.0:
        scale = alpha * np.sqrt(vv / ff)
    for i in prange(n):
        vel[i, 0] = (1.0 - alpha) * vel[i, 0] + scale * force[i, 0]
        vel[i, 1] = (1.0 - alpha) * vel[i, 1] + scale * force[i, 1]
        pos[i, 0] += dt * vel[i, 0]
        pos[i, 1] += dt * vel[i, 1]


@njit(parallel=True, cache=True)
def _reductions(force, vel, pos, ref, e_i):
    """Power P = F.v, max |F_i|^2, max squared displacement since ``ref``, total energy."""
    n = pos.shape[0]
    power = 0.0
    energy = 0.0
    f2 = np.empty(n)
    d2 = np.empty(n)
    for i in prange(n):
        power += force[i, 0] * vel[i, 0] + force[i, 1] * vel[i, 1]
        energy += e_i[i]
        f2[i] = force[i, 0] * force[i, 0] + force[i, 1] * force[i, 1]
        dx = pos[i, 0] - ref[i, 0]
        dy = pos[i, 1] - ref[i, 1]
        d2[i] = dx * dx + dy * dy
    return power, np.max(f2), np.max(d2), energy


class _Forces:
    """Force evaluation with a Verlet list that is rebuilt when a disk moved skin/2."""

    def __init__(self, diameters: np.ndarray, box: Box, skin: float):
        self.diam = np.ascontiguousarray(diameters, dtype=np.float64)
        self.box = box
        self.skin = skin
        self.ref = None
        self.builds = 0
        self.e_i = np.empty(len(self.diam))

    def rebuild(self, pos: np.ndarray) -> None:
        pos[:] = self.box.wrap(pos)
        self.offsets, self.nbr = neighbor_list(pos, self.diam, self.box, self.skin)
        self.ref = pos.copy()
        self.builds += 1

    def __call__(self, pos, vel, force):
        b = self.box
        harmonic_forces_kernel(pos, self.diam, self.offsets, self.nbr, b.lx, b.ly, force, self.e_i)
        power, f2max, d2max, energy = _reductions(force, vel, pos, self.ref, self.e_i)
        if d2max > (0.5 * self.skin) ** 2:
            self.rebuild(pos)
            harmonic_forces_kernel(
                pos, self.diam, self.offsets, self.nbr, b.lx, b.ly, force, self.e_i
            )
            power, f2max, d2max, energy = _reductions(force, vel, pos, self.ref, self.e_i)
        return power, float(np.sqrt(f2max)), float(energy)


def fire_iterate(
    positions: np.ndarray,
    diameters: np.ndarray,
    box: Box,
    params: FireParams | None = None,
) -> Iterator[FireState]:
    """Yield the FIRE 2.0 state after every iteration (the caller decides when to stop).

    ``positions`` [n, 2] (d0) is copied; the yielded state is updated in place.
    """
    p = params or FireParams()
    pos = np.ascontiguousarray(positions, dtype=np.float64).copy()
    vel = np.zeros_like(pos)
    force = np.zeros_like(pos)
    ev = _Forces(diameters, box, p.skin)
    ev.rebuild(pos)
    power, fmax, energy = ev(pos, vel, force)
    state = FireState(pos, vel, force, p.dt_start, p.alpha_start, energy=energy, max_force=fmax)
    yield state
    while True:
        state.iteration += 1
        if power > 0.0:
            state.n_positive += 1
            state.n_negative = 0
            if state.n_positive > p.n_delay:
                state.dt = min(state.dt * p.f_inc, p.dt_max)
                state.alpha *= p.f_alpha
        else:
            state.n_positive = 0
            state.n_negative += 1
            if state.n_negative > p.n_negative_max:
                state.extra["stuck"] = True
                return
            if state.iteration >= p.n_delay:
                if state.dt * p.f_dec >= p.dt_min:
                    state.dt *= p.f_dec
                state.alpha = p.alpha_start
            pos -= 0.5 * state.dt * vel
            vel[:] = 0.0
        _md_update(pos, vel, force, state.dt, state.alpha)
        power, state.max_force, state.energy = ev(pos, vel, force)
        state.neighbor_builds = ev.builds
        yield state


def fire_minimize(
    positions: np.ndarray,
    diameters: np.ndarray,
    box: Box,
    tolerance: float = 1e-9,
    max_iterations: int = 1_000_000,
    params: FireParams | None = None,
    observer: Callable[[FireState], None] | None = None,
    observe_every: int = 1000,
) -> FireResult:
    """Minimise the harmonic energy until max_i |F_i|/m < ``tolerance`` (d0/t0^2).

    Returns the relaxed positions wrapped into the box. ``converged`` is False when the
    iteration budget ran out first (the caller decides whether that is an error).
    """
    t0 = time.perf_counter()
    state = None
    for state in fire_iterate(positions, diameters, box, params):
        if observer is not None and state.iteration % observe_every == 0:
            observer(state)
        if state.max_force < tolerance or state.iteration >= max_iterations:
            break
    assert state is not None
    return FireResult(
        positions=box.wrap(state.positions),
        iterations=state.iteration,
        max_force=state.max_force,
        energy=state.energy,
        converged=state.max_force < tolerance,
        wall_time=time.perf_counter() - t0,
        neighbor_builds=state.neighbor_builds,
    )
