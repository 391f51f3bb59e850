"""FIRE 2.0 energy minimisation of harmonic disks on a JAX device (CPU or GPU).

The algorithm and parameters are those of :mod:`granular_sound.jamming.fire` (Guenole et al.,
Comput. Mater. Sci. 175, 109584 (2020), Alg. 2 with semi-implicit Euler; ``FireParams``):
the same time-step and alpha control, the same mixing v <- (1 - alpha)(v + dt F) + alpha
|v + dt F| F/|F| with |v + dt F|^2 from the reductions of the last force pass, the same
half step back on P = F.v <= 0, the same stopping rule max_i |F_i|/m < tolerance (d0/t0^2;
paper Sec. II A) and the same Verlet list (skin ``FireParams.skin``, rebuilt when a disk
moved more than skin/2). Forces follow eq. A2: F_i = sum_j k_n xi_ij n_ij, xi = (d_i + d_j)/2
- r_ij > 0 (k_n = m = 1, forces in k_n d0, energies in k_n d0^2).

Layout: positions, velocities, forces [n, 2] float64 on the device; the Verlet list is
built on the host (``neighbors.neighbor_list``) and padded to an ELLPACK table [z, n] int32
(padding j = i, masked out; z rounded up to a multiple of 4 and never shrunk, so a rebuild
rarely triggers a recompilation). Iterations run inside one jitted ``lax.while_loop``; the
device checks after every iteration whether a disk moved skin/2, and the call returns to
the host only to rebuild the list, at convergence, when stuck, or when the iteration budget
(an observer's interval) is used up. ``unroll`` iterations run per loop trip (masked once
the loop should stop), which saves the per-trip host round trip of a GPU loop.

The reductions are XLA's, not the numba chunks, so the trajectory is not bit-identical to
the numba one; FIRE's path is chaotic, so final packings differ, with the same statistics
(Z, pressure; tests/test_backend_jax.py). Float64 only: |F| < 1e-9 at box lengths ~10^3 d0
is out of float32's reach.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from granular_sound.accel.jax_support import enable_x64, padded_table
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
from granular_sound.jamming.neighbors import fitted_skin, neighbor_list

__all__ = ["fire_minimize", "JaxFireEngine"]

_RUNNING = -1
# scalar state sc[...] (float64) and integer state ic[...]
_DT, _ALPHA, _POWER, _V2, _F2, _FMAX2, _ENERGY, _D2MAX = range(8)
_IT, _NPOS, _NNEG, _COUNT, _STATUS = range(5)
_Z_STEP = 4


def _forces(pos, vel, ref, diam, nbr, box):
    """Forces [n, 2] of eq. A2 over the padded Verlet list and FIRE's reductions:
    (F, [P = F.v, |v|^2, |F|^2, max_i |F_i|^2, E, max_i |r_i - r_i(ref)|^2])."""
    lx, ly, inv_lx, inv_ly = box
    n = pos.shape[0]
    x, y = pos[:, 0], pos[:, 1]
    ii = lax.iota(jnp.int32, n)
    fx = jnp.zeros_like(x)
    fy = jnp.zeros_like(x)
    en = jnp.zeros_like(x)
    for e in range(nbr.shape[0]):
        j = nbr[e]
        valid = j != ii
        pj = pos.at[j].get(mode="promise_in_bounds")
        dj = diam.at[j].get(mode="promise_in_bounds")
        dx = x - pj[:, 0]
        dy = y - pj[:, 1]
        dx = dx - lx * jnp.floor(dx * inv_lx + 0.5)
        dy = dy - ly * jnp.floor(dy * inv_ly + 0.5)
        s = 0.5 * (diam + dj)
        r = jnp.sqrt(dx * dx + dy * dy)
        xi = jnp.where(valid, jnp.maximum(s - r, 0.0), 0.0)
        c = xi / jnp.where(valid, r, 1.0)
        fx = fx + c * dx
        fy = fy + c * dy
        en = en + 0.25 * xi * xi
    vx, vy = vel[:, 0], vel[:, 1]
    ff = fx * fx + fy * fy
    ddx = x - ref[:, 0]
    ddy = y - ref[:, 1]
    red = jnp.stack([jnp.sum(fx * vx + fy * vy), jnp.sum(vx * vx + vy * vy), jnp.sum(ff),
                     jnp.max(ff), jnp.sum(en), jnp.max(ddx * ddx + ddy * ddy)])
    return jnp.stack([fx, fy], axis=1), red


def _with_reductions(sc, red):
    return (sc.at[_POWER].set(red[0]).at[_V2].set(red[1]).at[_F2].set(red[2])
            .at[_FMAX2].set(red[3]).at[_ENERGY].set(red[4]).at[_D2MAX].set(red[5]))


@jax.jit
def _evaluate(pos, vel, ref, diam, nbr, box, sc):
    force, red = _forces(pos, vel, ref, diam, nbr, box)
    return force, _with_reductions(sc, red)


def _iteration(pos, vel, force, sc, ic, ref, diam, nbr, box, prm):
    """One FIRE 2.0 iteration (``fire._decide``, ``_update_chunk``, ``_force_chunk``).

    Returns the new (pos, vel, force, sc, ic) and whether FIRE is stuck (more than
    n_negative_max consecutive P <= 0: then pos, vel, force must be left unchanged)."""
    dt_max, dt_min, n_delay, f_inc, f_dec, alpha_start, f_alpha, n_neg_max = prm
    dt, alpha, power, v2, f2 = sc[_DT], sc[_ALPHA], sc[_POWER], sc[_V2], sc[_F2]
    it = ic[_IT] + 1
    up = power > 0.0
    npos = jnp.where(up, ic[_NPOS] + 1, 0)
    nneg = jnp.where(up, 0, ic[_NNEG] + 1)
    stuck = (~up) & (nneg > n_neg_max)
    grow = up & (npos > n_delay)
    shrink = (~up) & (it >= n_delay)
    dt = jnp.where(grow, jnp.minimum(dt * f_inc, dt_max),
                   jnp.where(shrink & (dt * f_dec >= dt_min), dt * f_dec, dt))
    alpha = jnp.where(grow, alpha * f_alpha, jnp.where(shrink, alpha_start, alpha))
    back = ~up
    vv = jnp.where(back, dt * dt * f2, jnp.maximum(v2 + 2.0 * dt * power + dt * dt * f2, 0.0))
    scale = jnp.where(f2 > 0.0, alpha * jnp.sqrt(vv / jnp.where(f2 > 0.0, f2, 1.0)), 0.0)
    keep = 1.0 - alpha
    p1 = jnp.where(back, pos - (0.5 * dt) * vel, pos)
    v1 = jnp.where(back, 0.0, vel)
    v2n = keep * (v1 + dt * force) + scale * force
    p2 = p1 + dt * v2n
    f_new, red = _forces(p2, v2n, ref, diam, nbr, box)
    sc_new = _with_reductions(sc.at[_DT].set(dt).at[_ALPHA].set(alpha), red)
    ic_new = ic.at[_IT].set(it).at[_NPOS].set(npos).at[_NNEG].set(nneg)
    return p2, v2n, f_new, sc_new, ic_new, stuck


@partial(jax.jit, static_argnames=("unroll",))
def _fire_block(pos, vel, force, sc, ic, ref, diam, nbr, box, prm, max_steps, tol, d2_limit,
                unroll):
    """Up to ``max_steps`` iterations (``fire._steps_ser``): stops before an iteration once
    max |F| < tol, after one when the forces are not finite (NONFINITE) or the list became
    invalid (REBUILD), or when stuck.
    ic[_COUNT] counts the iterations of this call, ic[_STATUS] says why it stopped."""
    ic = ic.at[_COUNT].set(0).at[_STATUS].set(_RUNNING)

    def running(c):
        sc_, ic_ = c[3], c[4]
        return ((ic_[_STATUS] == _RUNNING) & (ic_[_COUNT] < max_steps)
                & ~(jnp.sqrt(sc_[_FMAX2]) < tol))

    def body(c):
        for _ in range(unroll):
            go = running(c)
            p, v, f, s_, i_ = c
            p2, v2, f2, s2, i2, stuck = _iteration(p, v, f, s_, i_, ref, diam, nbr, box, prm)
            move = go & ~stuck
            bad = ~(s2[_FMAX2] <= 1e300) | ~(jnp.abs(s2[_POWER]) <= 1e300)
            status = jnp.where(stuck, STUCK, jnp.where(
                bad, NONFINITE, jnp.where(s2[_D2MAX] > d2_limit, REBUILD, _RUNNING)))
            i2 = i2.at[_COUNT].set(i_[_COUNT] + 1).at[_STATUS].set(status)
            # NOTE: stuck keeps the old positions and dt, alpha but the new counters
            # (as fire._decide, which returns before touching them)
            c = (jnp.where(move, p2, p), jnp.where(move, v2, v), jnp.where(move, f2, f),
                 jnp.where(move, s2, s_), jnp.where(go, i2, i_))
        return c

    pos, vel, force, sc, ic = lax.while_loop(running, body, (pos, vel, force, sc, ic))
    return pos, vel, force, sc, ic


class JaxFireEngine:
    """The device arrays of one minimisation and its host-built Verlet list.

    positions [n, 2] (d0, copied), diameters [n] (d0). ``unroll``: iterations per device
    loop trip (None: 4 on an accelerator, 1 on the CPU).
    """

    def __init__(self, positions, diameters, box: Box, p: FireParams, unroll: int | None = None):
        enable_x64()
        self.box = box
        self.params = p
        self.unroll = int(unroll if unroll is not None
                          else (1 if jax.default_backend() == "cpu" else 4))
        self.diam_host = np.ascontiguousarray(diameters, dtype=np.float64)
        self.skin = fitted_skin(p.skin, box, self.diam_host)
        self.d2_limit = (0.5 * self.skin) ** 2
        self.diam = jnp.asarray(self.diam_host)
        self.boxv = jnp.asarray([box.lx, box.ly, 1.0 / box.lx, 1.0 / box.ly])
        self.prm = jnp.asarray([p.dt_max, p.dt_min, p.n_delay, p.f_inc, p.f_dec,
                                p.alpha_start, p.f_alpha, p.n_negative_max],
                               dtype=jnp.float64)
        pos = np.ascontiguousarray(positions, dtype=np.float64)
        self.vel = jnp.zeros(pos.shape, dtype=jnp.float64)
        sc = np.zeros(8)
        sc[_DT] = p.dt_start
        sc[_ALPHA] = p.alpha_start
        self.sc = jnp.asarray(sc)
        self.ic = jnp.zeros(5, dtype=jnp.int64)
        self.z = 0
        self.builds = 0
        self.build_time = 0.0
        self.pos = jnp.asarray(pos)
        self.rebuild()
        self.evaluate()

    def rebuild(self) -> None:
        """Wrap the positions into the box and rebuild the padded Verlet list (host)."""
        t0 = time.perf_counter()
        pos = self.box.wrap(np.asarray(self.pos))
        offsets, nbr = neighbor_list(pos, self.diam_host, self.box, self.skin)
        table, _ = padded_table(offsets, nbr)
        z = max(self.z, _Z_STEP * math.ceil(table.shape[0] / _Z_STEP))
        if z > table.shape[0]:
            pad = np.broadcast_to(np.arange(len(pos), dtype=np.int32),
                                  (z - table.shape[0], len(pos)))
            table = np.concatenate([table, pad])
        self.z = z
        self.nbr = jnp.asarray(table)
        self.pos = jnp.asarray(pos)
        self.ref = self.pos
        self.builds += 1
        self.build_time += time.perf_counter() - t0

    def evaluate(self) -> None:
        self.force, self.sc = _evaluate(self.pos, self.vel, self.ref, self.diam, self.nbr,
                                        self.boxv, self.sc)

    def advance(self, max_steps: int, tol: float) -> int:
        """Run up to ``max_steps`` iterations, rebuilding the list as needed; the status."""
        done = 0
        while done < max_steps:
            self.pos, self.vel, self.force, self.sc, self.ic = _fire_block(
                self.pos, self.vel, self.force, self.sc, self.ic, self.ref, self.diam,
                self.nbr, self.boxv, self.prm, int(max_steps - done), float(tol),
                float(self.d2_limit), unroll=self.unroll)
            ic = np.asarray(self.ic)
            done += int(ic[_COUNT])
            status = int(ic[_STATUS])
            if status == _RUNNING:
                return CONVERGED if self.max_force < tol else MAX_STEPS
            if status != REBUILD:
                return status
            self.rebuild()
            self.evaluate()
            if self.max_force < tol:
                return CONVERGED
        return MAX_STEPS

    @property
    def iteration(self) -> int:
        return int(self.ic[_IT])

    @property
    def max_force(self) -> float:
        return math.sqrt(float(np.asarray(self.sc)[_FMAX2]))

    def sync(self, state: FireState) -> None:
        """Copy the device state into ``state`` (positions etc. as host arrays)."""
        sc = np.asarray(self.sc)
        ic = np.asarray(self.ic)
        state.positions = np.asarray(self.pos)
        state.velocities = np.asarray(self.vel)
        state.forces = np.asarray(self.force)
        state.dt = float(sc[_DT])
        state.alpha = float(sc[_ALPHA])
        state.iteration = int(ic[_IT])
        state.n_positive = int(ic[_NPOS])
        state.n_negative = int(ic[_NNEG])
        state.energy = float(sc[_ENERGY])
        state.max_force = float(np.sqrt(sc[_FMAX2]))
        state.neighbor_builds = self.builds

    def new_state(self) -> FireState:
        s = FireState(np.empty(0), np.empty(0), np.empty(0), 0.0, 0.0)
        self.sync(s)
        return s


def fire_minimize(
    positions: np.ndarray,
    diameters: np.ndarray,
    box: Box,
    tolerance: float = 1e-9,
    max_iterations: int = 1_000_000,
    params: FireParams | None = None,
    observer: Callable[[FireState], None] | None = None,
    observe_every: int = 1000,
    unroll: int | None = None,
) -> FireResult:
    """``fire.fire_minimize`` on the JAX device: minimise until max_i |F_i|/m < tolerance.

    Same arguments and result (``FireResult``, positions wrapped into the box, host
    float64 [n, 2]); ``observer`` gets a host copy of the state every ``observe_every``
    iterations. ``unroll`` as in :class:`JaxFireEngine`.
    """
    t0 = time.perf_counter()
    params = params or FireParams()
    if params.domain_disks:
        from granular_sound.errors import InputError

        raise InputError(f"FireParams.domain_disks = {params.domain_disks}: FIRE with domains "
                         "runs on the numba backend only")
    eng = JaxFireEngine(positions, diameters, box, params, unroll)
    return run_engine(eng, box, tolerance, max_iterations, observer, observe_every, t0,
                      params.stall_iterations)
