"""What every FIRE backend shares: the parameters, the state, the result, the stop codes of
a block of iterations and the driver loop (``run_engine``) that observers plug into."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from granular_sound.errors import InputError
from granular_sound.geometry.box import Box


@dataclass(frozen=True)
class FireParams:
    """FIRE 2.0 parameters (times in t0). Defaults follow Guenole et al. (2020), Table 1,
    with dt_start chosen for harmonic disks of unit stiffness and mass, and dt_max = 0.5
    (not 10 dt_start = 1.0): the stiffest mode of a packing at phi = 0.9 has
    omega_max^2 = 5.8 k_n/m (2/omega_max = 0.83), and with dt_max >= 0.6 FIRE keeps
    overshooting, resetting and halving dt. dt_max = 0.5 took 6-12x fewer iterations to
    1e-9 at phi = 0.85, 0.9 and 0.95 (N = 2048-16384, benchmarks/results_packing.md);
    0.3-0.55 are all about as fast. alpha_start = 0.1 (FIRE 1's value, Bitzek et al.
    2006), not 0.25: 13 % fewer iterations over 23 runs at phi = 0.9 (N = 4096-262144,
    fewer in 17 of them), 31 % and 14 % fewer at phi = 0.85 and 0.95, and the same Z and
    pressure (BENCHMARKS.md, "FIRE parameters"). skin = 0.45 d0 (it was 0.3): at N = 2^21 the
    first 2000 iterations take 134 s instead of 174 s (187 instead of 290 list builds), at
    4096-65536 whole runs are 3-12 % cheaper per iteration; the longer list costs 4-9 % per
    iteration between builds (0.6 builds still less often but costs more; BENCHMARKS.md)."""

    dt_start: float = 0.1
    dt_max: float = 0.5
    dt_min: float = 0.002
    n_delay: int = 20
    f_inc: float = 1.1
    f_dec: float = 0.5
    alpha_start: float = 0.1
    f_alpha: float = 0.99
    n_negative_max: int = 2000
    skin: float = 0.45
    #: 0: one control for the whole box (FIRE 2.0 as published). > 0: the box is cut into
    #: domains of about this many disks (consecutive in Morton order, ``fire.n_domains``),
    #: each with its own P = F.v check, dt and alpha: a rearrangement resets its own domain
    #: only (``fire._steps_domains``; BENCHMARKS.md, "FIRE with domains").
    domain_disks: int = 0
    #: a run stalls, and stops unconverged, when its best max |F| has not halved within
    #: this many iterations (0: never; ``run_engine``). At N = 2^21 with domains the best
    #: took up to 14000 iterations to halve; with one control it did not in 60000.
    stall_iterations: int = 100_000

    def __post_init__(self):
        for name, zero in (("domain_disks", "one global control"),
                           ("stall_iterations", "never")):
            d = getattr(self, name)
            if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
                raise InputError(f"FireParams.{name} = {d!r}: must be an integer >= 0 "
                                 f"(0: {zero})")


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
    stalled: bool = False


#: iterations between two stall checks of ``run_engine``
STALL_CHECK_EVERY = 1000


# Why a block of iterations stopped.
CONVERGED, MAX_STEPS, REBUILD, STUCK, NONFINITE = 0, 1, 2, 3, 4


def run_engine(eng, box: Box, tolerance: float, max_iterations: int,
               observer: Callable[[FireState], None] | None, observe_every: int,
               t0: float, stall_iterations: int = 0) -> FireResult:
    """Drive a FIRE engine (``new_state``, ``advance(steps, tolerance) -> status``,
    ``sync(state)``) to convergence, the budget, or a stop; shared by every backend.
    ``stall_iterations`` > 0: stop, stalled, once the best max |F| so far has not halved
    within that many iterations (checked every ``STALL_CHECK_EVERY``)."""
    state = eng.new_state()
    every = max(1, int(observe_every))
    best, best_at = np.inf, 0
    while True:
        if observer is not None and state.iteration % every == 0:
            observer(state)
        if state.max_force < tolerance or state.iteration >= max_iterations:
            break
        steps = max_iterations - state.iteration
        if observer is not None:
            steps = min(steps, every - state.iteration % every)
        if stall_iterations:
            steps = min(steps, STALL_CHECK_EVERY)
        status = eng.advance(steps, tolerance)
        eng.sync(state)
        if stall_iterations:
            if state.max_force < 0.5 * best:
                best, best_at = state.max_force, state.iteration
            elif state.iteration - best_at >= stall_iterations:
                state.extra["stalled"] = True
                break
        if status == STUCK:
            state.extra["stuck"] = True
            break
        if status == NONFINITE:
            # NaN/inf forces (coincident disks, or an overflow): give up, not converged.
            state.extra["nonfinite"] = True
            break
    if hasattr(eng, "build_time"):
        state.extra["build_time"] = eng.build_time
    return FireResult(
        positions=box.wrap(state.positions),
        iterations=state.iteration,
        max_force=state.max_force,
        energy=state.energy,
        converged=state.max_force < tolerance,
        wall_time=time.perf_counter() - t0,
        neighbor_builds=state.neighbor_builds,
        stalled=bool(state.extra.get("stalled", False)),
    )
