"""FIRE 2.0 energy minimisation of harmonic disks (Guenole et al., Comput. Mater. Sci. 175,
109584 (2020); FIRE: Bitzek et al., PRL 97, 170201 (2006)).

The paper (Sec. II A) stops once the largest acceleration |F_i|/m < 1e-9 d0/t0^2. Masses
are m = 1, so acceleration and force coincide. The state is explicit (``FireState``) and
the loop is a generator (``fire_iterate``) so observers (progress bars, logs) plug in
without touching the algorithm; ``fire_minimize`` runs it to convergence.

With ``FireParams.domain_disks`` > 0 the control (P = F.v, dt, alpha, the restart) runs per
domain of that many consecutive disks in Morton order (``_steps_domains``; the minimiser
"domain-fire" of ``jamming.minimizers``): a rearrangement restarts its own domain, not
the whole box. The forces, the list and the convergence test are the same.

Performance notes (measured figures: BENCHMARKS.md, "Packings"):

- Many iterations run inside one numba call, for as long as the Verlet list stays valid
  (no disk moved more than skin/2 since the last build), so the Python side costs
  nothing per iteration; the call returns only to rebuild the list, to call an observer,
  or at convergence.
- One iteration is two passes over the particles: (A) the FIRE velocity mixing and the
  semi-implicit Euler step, and (B) the forces fused with every reduction FIRE needs
  (P = F.v, |v|^2, |F|^2, max |F_i|^2, the energy, the largest displacement since the
  list was built). The norm of the kicked velocity that the mixing needs comes from
  |v + dt F|^2 = |v|^2 + 2 dt F.v + dt^2 |F|^2, so no third pass is needed.
- Sums run over a fixed number of contiguous chunks that depends on N only, and are
  added in chunk order: the result is bit-identical whatever the number of threads,
  and the serial and parallel drivers give the same numbers (each pair is one function,
  ``jit.serial_and_parallel``). From _Engine.AUTO_MIN_N disks on the engine times both and
  runs the faster (``_Engine``): on a shared, loaded machine the parallel one can be many
  times slower than one thread.
- The force pass (``fire_forces.force_chunk``) runs over the Verlet list in groups of four
  rows, four disks at a time in SIMD registers (exact: the same bits as row by row). It
  skips the minimum-image arithmetic for groups none of whose pairs crosses the periodic
  boundary (all but ~1-2 % of them; exact, see ``forces.displacement``), and the Verlet
  list holds uint32 indices.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator

import numba
import numpy as np
from numba import njit, prange

from granular_sound.accel.flags import slp_vectorize
from granular_sound.geometry.box import Box
from granular_sound.jamming.fire_driver import (
    CONVERGED,
    MAX_STEPS,
    NONFINITE,
    REBUILD,
    STUCK,
    FireParams,
    FireResult,
    FireState,
    run_engine,
)
from granular_sound.jamming.fire_forces import force_chunk, group_layout
from granular_sound.jamming.jit import serial_and_parallel
from granular_sound.jamming.neighbors import build_neighbor_list, fitted_skin

# Float state st[...] and integer state ist[...] shared with the kernels.
_DT, _ALPHA, _POWER, _V2, _F2, _FMAX2, _ENERGY, _D2MAX = range(8)
_IT, _NPOS, _NNEG = range(3)


def _n_chunks(n: int) -> int:
    """Number of reduction chunks: a function of N alone (this fixes the summation order)."""
    return int(min(256, max(1, n // 1024)))


def n_domains(n: int, domain_disks: int) -> int:
    """Domains of FIRE's control for ``n`` disks and ``FireParams.domain_disks`` (0: none,
    one global control): n // domain_disks, at least 1, consecutive disks in Morton order;
    a function of N and the parameter alone (it fixes the summation order too)."""
    return 0 if domain_disks == 0 else max(1, int(n) // int(domain_disks))


@njit(cache=True)
def _update_chunk(pos, vel, force, lo, hi, dt, keep, scale, back):
    """FIRE mixing v <- (1 - alpha)(v + dt F) + alpha |v + dt F| F/|F| and x <- x + dt v
    (Guenole et al., Alg. 2, semi-implicit Euler), after the half step back when P <= 0."""
    half = 0.5 * dt
    for i in range(lo, hi):
        vx = vel[i, 0]
        vy = vel[i, 1]
        if back:
            pos[i, 0] -= half * vx
            pos[i, 1] -= half * vy
            vx = 0.0
            vy = 0.0
        fx = force[i, 0]
        fy = force[i, 1]
        vx = keep * (vx + dt * fx) + scale * fx
        vy = keep * (vy + dt * fy) + scale * fy
        vel[i, 0] = vx
        vel[i, 1] = vy
        pos[i, 0] += dt * vx
        pos[i, 1] += dt * vy


@njit(cache=True)
def _combine(part, st):
    """Add the chunk sums in chunk order (deterministic) into the state."""
    pw = 0.0
    v2 = 0.0
    f2 = 0.0
    en = 0.0
    fm = 0.0
    dm = 0.0
    for c in range(part.shape[0]):
        pw += part[c, 0]
        v2 += part[c, 1]
        f2 += part[c, 2]
        en += part[c, 3]
        fm = max(fm, part[c, 4])
        dm = max(dm, part[c, 5])
    st[_POWER] = pw
    st[_V2] = v2
    st[_F2] = f2
    st[_ENERGY] = en
    st[_FMAX2] = fm
    st[_D2MAX] = dm


@njit(cache=True)
def _decide(st, ist, prm):
    """The FIRE 2.0 time-step and alpha control for one iteration (from P of the last).

    Returns (stuck, back, keep, scale): back = half step back and zero velocities first;
    keep = 1 - alpha and scale = alpha |v + dt F| / |F| are the mixing coefficients.
    """
    dt_max, dt_min, n_delay, f_inc, f_dec, alpha_start, f_alpha, n_neg_max = (
        prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6], prm[7])
    ist[_IT] += 1
    back = False
    if st[_POWER] > 0.0:
        ist[_NPOS] += 1
        ist[_NNEG] = 0
        if ist[_NPOS] > n_delay:
            st[_DT] = min(st[_DT] * f_inc, dt_max)
            st[_ALPHA] *= f_alpha
    else:
        ist[_NPOS] = 0
        ist[_NNEG] += 1
        if ist[_NNEG] > n_neg_max:
            return True, False, 0.0, 0.0
        if ist[_IT] >= n_delay:
            if st[_DT] * f_dec >= dt_min:
                st[_DT] *= f_dec
            st[_ALPHA] = alpha_start
        back = True
    dt = st[_DT]
    alpha = st[_ALPHA]
    f2 = st[_F2]
    if back:
        vv = dt * dt * f2
    else:
        vv = st[_V2] + 2.0 * dt * st[_POWER] + dt * dt * f2
        if vv < 0.0:
            vv = 0.0
    scale = 0.0
    if f2 > 0.0:
        scale = alpha * np.sqrt(vv / f2)
    return False, back, 1.0 - alpha, scale


def _forces(pos, vel, force, ref, diam, offsets, nbr, wrap, lx, ly, part, st, gfirst, gbase,
            gmode, ell):
    """The force pass (B) alone: forces [n, 2] into ``force`` and FIRE's sums into ``st``
    (``fire_forces.force_chunk`` per chunk, then ``_combine``)."""
    n = pos.shape[0]
    nc = part.shape[0]
    for c in prange(nc):
        force_chunk(pos, vel, force, ref, diam, offsets, nbr, wrap, lx, ly,
                    c * n // nc, (c + 1) * n // nc, part, c, gfirst, gbase, gmode, ell)
    _combine(part, st)


def _steps(pos, vel, force, ref, diam, offsets, nbr, wrap, lx, ly, part, st, gfirst, gbase,
           gmode, ell, ist, prm, max_steps, tol, d2_limit):
    """Up to ``max_steps`` FIRE iterations; stops early at convergence (checked before each
    step), when the Verlet list became invalid (after the step), or when stuck."""
    n = pos.shape[0]
    nc = part.shape[0]
    for _ in range(max_steps):
        if np.sqrt(st[_FMAX2]) < tol:
            return CONVERGED
        stuck, back, keep, scale = _decide(st, ist, prm)
        if stuck:
            return STUCK
        dt = st[_DT]
        for c in prange(nc):
            _update_chunk(pos, vel, force, c * n // nc, (c + 1) * n // nc, dt, keep, scale,
                          back)
        for c in prange(nc):
            force_chunk(pos, vel, force, ref, diam, offsets, nbr, wrap, lx, ly,
                        c * n // nc, (c + 1) * n // nc, part, c, gfirst, gbase, gmode, ell)
        _combine(part, st)
        if not st[_FMAX2] <= 1e300 or not abs(st[_POWER]) <= 1e300:
            return NONFINITE
        if st[_D2MAX] > d2_limit:
            return REBUILD
    return MAX_STEPS


def _steps_domains(pos, vel, force, ref, diam, offsets, nbr, wrap, lx, ly, part, st, gfirst,
                   gbase, gmode, ell, ist, prm, max_steps, tol, d2_limit, dst, dist):
    """``_steps`` with FIRE's control per domain: the chunks of the reduction are the domains
    (consecutive disks in Morton order), and each runs ``_decide`` on its own P = F.v, |v|^2
    and |F|^2 with its own dt, alpha and counters (rows of ``dst`` [domains, 8] and ``dist``
    [domains, 4], laid out as ``st`` and ``ist``; column 3 of ``dist`` flags a stuck
    domain). A rearrangement resets the velocities and the step of its own domain only.
    Convergence, the list check and the returned status are those of ``_steps``."""
    n = pos.shape[0]
    nc = part.shape[0]
    for _ in range(max_steps):
        if np.sqrt(st[_FMAX2]) < tol:
            return CONVERGED
        ist[_IT] += 1
        for c in prange(nc):
            stuck, back, keep, scale = _decide(dst[c], dist[c], prm)
            if stuck:
                dist[c, 3] = 1
            _update_chunk(pos, vel, force, c * n // nc, (c + 1) * n // nc, dst[c, _DT], keep,
                          scale, back)
        for c in prange(nc):
            force_chunk(pos, vel, force, ref, diam, offsets, nbr, wrap, lx, ly,
                        c * n // nc, (c + 1) * n // nc, part, c, gfirst, gbase, gmode, ell)
        stuck = False
        for c in range(nc):
            dst[c, _POWER] = part[c, 0]
            dst[c, _V2] = part[c, 1]
            dst[c, _F2] = part[c, 2]
            stuck = stuck or dist[c, 3] != 0
        _combine(part, st)
        if stuck:
            return STUCK
        if not st[_FMAX2] <= 1e300 or not abs(st[_POWER]) <= 1e300:
            return NONFINITE
        if st[_D2MAX] > d2_limit:
            return REBUILD
    return MAX_STEPS


# The serial and parallel drivers: the same chunks in the same order (one body, its prange a
# range in the serial kernel), so the same numbers to the last bit.
_forces_ser, _forces_par = serial_and_parallel(_forces)
_steps_ser, _steps_par = serial_and_parallel(_steps)
_steps_domains_ser, _steps_domains_par = serial_and_parallel(_steps_domains)


@njit(cache=True)
def _wrap_inplace(pos, lx, ly):
    """Box.wrap in place (numpy's float mod, then L folded to 0), without temporaries."""
    for i in range(pos.shape[0]):
        for a in range(2):
            length = lx if a == 0 else ly
            m = np.fmod(pos[i, a], length)
            if m != 0.0:
                if m < 0.0:
                    m += length
            else:
                m = 0.0
            if m >= length:
                m = 0.0
            pos[i, a] = m


class _Engine:
    """The arrays of one minimisation and the Verlet list (rebuilt when a disk moved skin/2).

    From ``AUTO_MIN_N`` disks on (and with more than one numba thread) it picks, while it
    runs, the faster of the serial and the parallel kernels: it times blocks of ``BLOCK``
    iterations and tries the other kind for ``PROBE`` iterations now and then (after
    ``PROBE_EVERY`` iterations, an interval that doubles each time the probe loses; one
    thread must be ``SERIAL_MARGIN`` cheaper to be preferred). After
    each switch, ``SETTLE`` iterations run untimed first: the first iterations on the
    other kind pay for moving the arrays between the cores' caches (and for waking the
    threads), and timed they make the parallel kernels look slower than they are (an
    engine that times them runs 1.2-1.4x slower than parallel-only at N = 8192-16384). On
    a dedicated machine the parallel kernels win from N ~ 4096 on; on a shared, loaded one
    (other processes on the same cores) every barrier can wait for a descheduled thread,
    and they can run 3-4x slower than one thread even at N = 65536. Both kinds give the
    same numbers to the last bit, so the choice never changes the result.
    """

    AUTO_MIN_N = 4096
    BLOCK = 64
    PROBE = 16
    SETTLE = 8
    PROBE_EVERY = 512
    PROBE_EVERY_MAX = 65536
    SERIAL_MARGIN = 0.9

    def __init__(self, positions, diameters, box: Box, p: FireParams):
        self.params = p
        self.pos = np.ascontiguousarray(positions, dtype=np.float64).copy()
        n = self.pos.shape[0]
        self.vel = np.zeros_like(self.pos)
        self.force = np.zeros_like(self.pos)
        self.diam = np.ascontiguousarray(diameters, dtype=np.float64)
        self.box = box
        self.skin = fitted_skin(p.skin, box, self.diam)
        self.d2_limit = (0.5 * self.skin) ** 2
        self.domains = n_domains(n, p.domain_disks)
        self.part = np.zeros((self.domains or _n_chunks(n), 6))
        self.st = np.zeros(8)
        self.st[_DT] = p.dt_start
        self.st[_ALPHA] = p.alpha_start
        self.ist = np.zeros(3, dtype=np.int64)
        # FIRE's control per domain (``_steps_domains``); unused with one global control
        self.dst = np.zeros((max(self.domains, 1), 8))
        self.dst[:, _DT] = p.dt_start
        self.dst[:, _ALPHA] = p.alpha_start
        self.dist = np.zeros((max(self.domains, 1), 4), dtype=np.int64)
        self.prm = np.array([p.dt_max, p.dt_min, p.n_delay, p.f_inc, p.f_dec, p.alpha_start,
                             p.f_alpha, p.n_negative_max], dtype=np.float64)
        self.auto = n >= self.AUTO_MIN_N and numba.get_num_threads() > 1
        self.mode = 1 if self.auto else 0  # 0 serial, 1 parallel
        self.cost = [None, None]  # seconds per iteration, running estimate per mode
        self.next_probe = self.PROBE_EVERY
        self.interval = self.PROBE_EVERY
        self.probing = False
        self.switched = False  # the last block was the untimed one after a switch
        self.warm = [False, False]
        self.builds = 0
        self.rebuild()
        self.evaluate()

    def rebuild(self) -> None:
        _wrap_inplace(self.pos, self.box.lx, self.box.ly)
        self.offsets, self.nbr, self.wrap = build_neighbor_list(
            self.pos, self.diam, self.box, self.skin, np.uint32, return_wrap=True,
            parallel=self.mode == 1,
        )
        self.groups = group_layout(self.offsets, self.nbr, self.wrap, self.part.shape[0],
                                   parallel=self.mode == 1)
        self.ref = self.pos.copy()
        self.builds += 1

    def _args(self):
        b = self.box
        return (self.pos, self.vel, self.force, self.ref, self.diam, self.offsets, self.nbr,
                self.wrap, b.lx, b.ly, self.part, self.st, *self.groups)

    def evaluate(self) -> None:
        """Forces and FIRE's sums at the current positions (and, with domains, each
        domain's P, |v|^2 and |F|^2 for its next control step)."""
        with slp_vectorize():  # fire_forces.force_chunk's lanes vectorise (when compiled)
            (_forces_par if self.mode == 1 else _forces_ser)(*self._args())
        if self.domains:
            self.dst[:, _POWER] = self.part[:, 0]
            self.dst[:, _V2] = self.part[:, 1]
            self.dst[:, _F2] = self.part[:, 2]

    def _choose(self) -> tuple[int, bool]:
        """Pick the mode of the next block (the cheaper one, the other now and then) and
        return (block length, whether to time it)."""
        if self.switched:  # the untimed block after a switch is done: now time this mode
            self.switched = False
            return self.PROBE, True
        if self.cost[1] is None:
            want, self.probing = 1, True
        elif self.cost[0] is None:
            want, self.probing = 0, True
        else:
            best = 0 if self.cost[0] <= self.SERIAL_MARGIN * self.cost[1] else 1
            want, self.probing = best, False
            if self.ist[_IT] >= self.next_probe:
                want, self.probing = 1 - best, True
        if want != self.mode:
            self.mode = want
            self.switched = True
            return self.SETTLE, False
        return (self.PROBE if self.probing else self.BLOCK), True

    def _measured(self, c: float) -> None:
        if not self.warm[self.mode]:  # the first call may load or compile the kernel
            self.warm[self.mode] = True
            return
        old = self.cost[self.mode]
        self.cost[self.mode] = c if old is None else 0.5 * (old + c)
        if self.probing:
            other = self.cost[1 - self.mode]
            lost = other is not None and (self.cost[self.mode] > other if self.mode == 1
                                          else self.cost[0] > self.SERIAL_MARGIN * other)
            self.interval = min(2 * self.interval, self.PROBE_EVERY_MAX) if lost else \
                self.PROBE_EVERY
            self.next_probe = int(self.ist[_IT]) + self.interval

    def advance(self, max_steps: int, tol: float) -> int:
        """Run up to ``max_steps`` iterations (rebuilding the list as needed)."""
        done = 0
        while done < max_steps:
            todo = max_steps - done
            timed = False
            if self.auto:
                block, timed = self._choose()
                todo = min(todo, block)
            it0 = int(self.ist[_IT])
            t0 = time.perf_counter()
            with slp_vectorize():
                if self.domains:
                    steps = _steps_domains_par if self.mode == 1 else _steps_domains_ser
                    status = steps(*self._args(), self.ist, self.prm, todo, tol,
                                   self.d2_limit, self.dst, self.dist)
                else:
                    steps = _steps_par if self.mode == 1 else _steps_ser
                    status = steps(*self._args(), self.ist, self.prm, todo, tol,
                                   self.d2_limit)
            k = int(self.ist[_IT]) - it0
            if timed and k > 0:
                self._measured((time.perf_counter() - t0) / k)
            done += k
            if status == REBUILD:
                self.rebuild()
                self.evaluate()
            elif status != MAX_STEPS:
                return status
        return MAX_STEPS

    def sync(self, state: FireState) -> None:
        """Copy the engine's counters into ``state`` (per-domain control: the mean dt and
        alpha over the domains)."""
        if self.domains:
            state.dt = float(np.mean(self.dst[:, _DT]))
            state.alpha = float(np.mean(self.dst[:, _ALPHA]))
        else:
            state.dt = float(self.st[_DT])
            state.alpha = float(self.st[_ALPHA])
        state.iteration = int(self.ist[_IT])
        state.n_positive = int(self.ist[_NPOS])
        state.n_negative = int(self.ist[_NNEG])
        state.energy = float(self.st[_ENERGY])
        state.max_force = float(np.sqrt(self.st[_FMAX2]))
        state.neighbor_builds = self.builds

    def new_state(self) -> FireState:
        s = FireState(self.pos, self.vel, self.force, 0.0, 0.0)
        self.sync(s)
        return s


def fire_iterate(
    positions: np.ndarray,
    diameters: np.ndarray,
    box: Box,
    params: FireParams | None = None,
) -> Iterator[FireState]:
    """Yield the FIRE 2.0 state after every iteration (the caller decides when to stop).

    ``positions`` [n, 2] (d0) is copied; the yielded state is updated in place. The
    trajectory is the same as ``fire_minimize``'s (same kernels), one call per iteration.
    """
    eng = _Engine(positions, diameters, box, params or FireParams())
    state = eng.new_state()
    yield state
    while True:
        status = eng.advance(1, -1.0)
        eng.sync(state)
        if status == STUCK:
            state.extra["stuck"] = True
            return
        if status == NONFINITE:
            state.extra["nonfinite"] = True
            return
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
    backend: str = "numba",
) -> FireResult:
    """Minimise the harmonic energy until max_i |F_i|/m < ``tolerance`` (d0/t0^2).

    Returns the relaxed positions wrapped into the box. ``converged`` is False when the
    iteration budget ran out first (the caller decides whether that is an error).
    ``observer`` is called every ``observe_every`` iterations (iteration 0 included).
    ``backend``: "numba" (these kernels) or "jax" (``fire_jax``: the same algorithm on a
    JAX device; not bit-identical to numba).
    """
    if backend != "numba":
        return _other_backend(backend)(positions, diameters, box, tolerance, max_iterations,
                                       params, observer, observe_every)
    t0 = time.perf_counter()
    eng = _Engine(positions, diameters, box, params or FireParams())
    return run_engine(eng, box, tolerance, max_iterations, observer, observe_every, t0,
                      eng.params.stall_iterations)


def _other_backend(backend: str):
    """``fire_minimize`` of a non-numba backend (InputError if unknown or not installed)."""
    import importlib.util

    from granular_sound.errors import InputError

    if backend != "jax":
        raise InputError(f"FIRE backend {backend!r}: accepted are numba, jax")
    if importlib.util.find_spec("jax") is None:
        raise InputError('FIRE backend "jax" needs the jax package, which is not installed: '
                         'pip install "granular-sound[jax]"')
    from granular_sound.jamming.fire_jax import fire_minimize as jax_fire_minimize

    return jax_fire_minimize
