"""The JAX backend of the integrator with rotations: ``rotations.simulate_frictional(...,
backend="jax")`` (CPU or GPU, float64).

The scheme, the state and the records are those of ``rotations.FrictionalIntegrator``
(the predicted-velocity velocity Verlet of the ``rotations`` module docstring, records
[N_REC_FIELDS, nb]); the device side follows the frictionless JAX backend
(``jax_backend``) and shares its pieces:

- contact data: the ELLPACK table of ``accel.jax_support.padded_table`` with the columns
  n_x, n_y, a, l_i, l_j (padded slots j = i with zero coefficients and lever arms, which
  add exactly 0); the contacts of a row are summed slot by slot in CSR order, as
  ``operators.frictional.frictional_force_block`` does, in the same arithmetic: -D q and
  -B vp leave one pass apart (the doubled block of the numba integrator);
- steps: ``jax_backend.record_loop`` (``lax.fori_loop`` over the records of a call, plain
  steps between them, ``unroll`` steps per device-loop trip on an accelerator) in calls of
  at most ``jax_backend.RECORD_BUFFER`` records planned by ``jax_backend.advance_calls``;
  how the steps are grouped into calls does not change the results (bitwise on a given
  device and XLA version);
- records: computed on the device from the phase table cos, sin(k . r_i(0)) (host float64)
  rotated by k . u_i (``jax_backend.phases_at``), u_L, u_T (Eq. (5)), u_R, kinetic and
  potential energy, force_squared |F|^2_M and the dissipated work. The sums over disks are
  XLA reductions, in another order than numba's chunks: the records agree with numba to
  rounding (~1e-15 relative measured on the 8x8 crystal and N = 256), not bitwise.

The spectral bounds (Lanczos) and the carried frequency stay on the CPU (numba) for both
backends; the record of t = 0 is the host ``FrictionalBase.record``.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from granular_sound.accel.jax_support import padded_table
from granular_sound.dynamics.jax_backend import (
    RECORD_BUFFER,
    JaxBackend,
    _gather,
    _project,
    advance_calls,
    fourier_sum,
    phases_at,
    record_loop,
)
from granular_sound.dynamics.rotational_state import (
    N_REC_FIELDS,
    FrictionalBase,
    RotationalState,
)
from granular_sound.errors import InputError
from granular_sound.operators.frictional import RotationalOperator

__all__ = ["JaxFrictionalIntegrator"]


# ------------------------------------------------------------------- device kernels
def _contact_pass(tab, coef, q, vp, damped: bool):
    """(-D q, -B vp) [n, 3, nb] (forces and torques; the second None unless ``damped``):
    per contact the terms of ``frictional_force_block`` on the (q, 0) and (0, vp) halves
    of its doubled block. ``coef`` = (k_t, eta_n, eta_t)."""
    nbr, nx, ny, a, li, lj = tab
    kt, eta, etat = coef
    qx, qy, qt = q[:, 0], q[:, 1], q[:, 2]
    zero = jnp.zeros_like(qx)
    fx, fy, tq = zero, zero, zero
    if damped:
        vx, vy, vt = vp[:, 0], vp[:, 1], vp[:, 2]
        bx, by, bt = zero, zero, zero
    for e in range(nbr.shape[0]):
        j = nbr[e]
        ex = nx[e][:, None]
        ey = ny[e][:, None]
        ae = a[e][:, None]
        l1 = li[e][:, None]
        l2 = lj[e][:, None]
        qj = _gather(q, j)
        dqx = qx - qj[:, 0]
        dqy = qy - qj[:, 1]
        ndq = ex * dqx + ey * dqy
        tdq = ex * dqy - ey * dqx
        at = ae * tdq
        ft = kt * (tdq - (l1 * qt + l2 * qj[:, 2]))  # k_t delta_t
        st = ft - at
        fx = fx - (ndq * ex - st * ey)
        fy = fy - (ndq * ey + st * ex)
        tq = tq + ft * l1
        if damped:
            vj = _gather(vp, j)
            dvx = vx - vj[:, 0]
            dvy = vy - vj[:, 1]
            sn = eta * (dvx * ex + dvy * ey)
            gt = etat * ((ex * dvy - ey * dvx) - (l1 * vt + l2 * vj[:, 2]))  # eta_t delta_t'
            bx = bx - (sn * ex - gt * ey)
            by = by - (sn * ey + gt * ex)
            bt = bt + gt * l1
    # NOTE: one stacked array, so that every gathered neighbour value feeds one fused
    # kernel (see jax_backend._contact_pass)
    parts = [fx, fy, tq] + ([bx, by, bt] if damped else [])
    t = jnp.stack(parts, axis=1)
    return t[:, :3], (t[:, 3:] if damped else None)


def _step(carry, tab, coef, inv_mass, h, damped: bool):
    """One step of the row-local update of ``rotations._update``: (q, vp, w, W, P) ->
    next, and (q_p, v_p, -D q_p, the whole force) of the step for its record."""
    q, vp, w, diss, pprev = carry
    hh = 0.5 * h
    fd, fb = _contact_pass(tab, coef, q, vp, damped)
    force = fd + fb if damped else fd
    acc = inv_mass * force
    v = w + hh * acc
    w = w + h * acc
    qn = q + h * w
    if damped:
        pw = -jnp.sum(vp * fb, axis=(0, 1))  # vp_p . B vp_p
        vp = w + hh * acc
        diss = diss + hh * (pprev + pw)
        pprev = pw
    return (qn, vp, w, diss, pprev), (q, v, fd, force)


def _record(state_p, diss, mass, inv_mass, ph_c, ph_s, kv, fixed: bool):
    """The record [N_REC_FIELDS, nb] of ``FrictionalBase.record`` on the device."""
    q, v, fd, force = state_p
    cs, sn = phases_at(ph_c, ph_s, kv, q, fixed)
    ux, uy, ur = (fourier_sum(v[:, c], cs, sn) for c in range(3))
    ke = 0.5 * jnp.sum(mass * v * v, axis=(0, 1))
    pe = -0.5 * jnp.sum(q * fd, axis=(0, 1))
    f2 = jnp.sum(inv_mass * force * force, axis=(0, 1))
    return jnp.stack([*_project(ux, uy, kv), ke, pe, f2, diss, *ur])


@partial(jax.jit, static_argnames=("damped", "fixed", "n_buf", "unroll"))
def _advance(tab, coef, mass, inv_mass, q, vp, w, diss, pprev, h, ph_c, ph_s, kv, n_first,
             n_rec, s, n_last, damped, fixed, n_buf, unroll=1):
    """``jax_backend.record_loop`` of the steps with rotations: (state, records)."""

    def plain(c):
        return _step(c, tab, coef, inv_mass, h, damped)[0]

    def record(c):
        c, state_p = _step(c, tab, coef, inv_mass, h, damped)
        return c, _record(state_p, c[3], mass, inv_mass, ph_c, ph_s, kv, fixed)

    return record_loop(plain, record, (q, vp, w, diss, pprev), n_first, n_rec, s, n_last,
                       n_buf, (N_REC_FIELDS, q.shape[2]), q.dtype, unroll)


@partial(jax.jit, static_argnames=("damped",))
def _snapshot(tab, coef, inv_mass, q, vp, w, h, damped):
    """(q_p, v_p) of the next step p from its state (q_p, vp_p, w_{p-1/2})."""
    fd, fb = _contact_pass(tab, coef, q, vp, damped)
    force = fd + fb if damped else fd
    return q, w + (0.5 * h) * (inv_mass * force)


@jax.jit
def _damping_start(tab, coef, inv_mass, v):
    """-B v0 at q = 0, as a0 = M^-1 (-B v0), and the power v0.B v0 [nb]."""
    _, fb = _contact_pass(tab, coef, jnp.zeros_like(v), v, True)
    return inv_mass * fb, -jnp.sum(v * fb, axis=(0, 1))


# ------------------------------------------------------------------- the integrator
class JaxFrictionalIntegrator(FrictionalBase):
    """``rotations.FrictionalIntegrator`` on JAX: the same protocol (``start``,
    ``restore``, ``advance``), states ``RotationalState`` of device arrays.

    ``backend``: the ``JaxBackend`` whose device, float64 set-up and ``unroll`` it uses
    (default ``JaxBackend()``); a float32 one is refused.
    """

    def __init__(self, rop: RotationalOperator, positions: np.ndarray, eps: float, kt: float,
                 etat: float, dt: float, k: np.ndarray, fixed_positions: bool = False,
                 backend: JaxBackend | None = None):
        super().__init__(rop, positions, eps, kt, etat, dt, k, fixed_positions)
        be = backend if backend is not None else JaxBackend()
        if be.dtype != jnp.float64:
            raise InputError(f"the jax backend with rotations runs in float64, not {be.dtype}")
        self.be = be
        op = rop.op
        nbr, cols = padded_table(op.offsets, op.neighbors,
                                 (op.nx, op.ny, op.a, rop.lever_i, rop.lever_j))
        self.tab = (jnp.asarray(nbr), *(be.asarray(c) for c in cols))
        self.coef = tuple(be._scalar(x) for x in (self.kt, self.eps, self.eta_t))
        self.h = be._scalar(self.dt)
        self.mass_d = be.asarray(self.mass)
        self.inv_mass_d = be.asarray(self.inv_mass)
        self.ph_c, self.ph_s = be._phases(self.r0, self.k)
        self.kv = be._kvec(self.k)

    def start(self, v0: np.ndarray) -> tuple[RotationalState, np.ndarray]:
        v0 = self._check_start(v0)
        zero = np.zeros_like(v0)
        rec0 = self.record(zero, v0, zero, zero)  # q = 0: D q = 0, force_squared 0
        v = self.be.asarray(v0)
        if self.damped:
            a0, pow0 = _damping_start(self.tab, self.coef, self.inv_mass_d, v)
        else:
            a0, pow0 = jnp.zeros_like(v), self.be.asarray(np.zeros(self.nb))
        w = v + 0.5 * self.dt * a0
        vp = v + self.dt * a0 if self.damped else jnp.zeros_like(v)
        return RotationalState(0, self.dt * w, vp, w, self.be.asarray(np.zeros(self.nb)),
                               pow0), rec0

    def restore(self, step: int, q, vp, w, diss, pow_prev) -> RotationalState:
        """The state of a checkpoint (``RotationalState`` fields) on the device."""
        be = self.be
        return RotationalState(int(step), be.asarray(q), be.asarray(vp), be.asarray(w),
                               be.asarray(np.asarray(diss, dtype=np.float64)),
                               be.asarray(np.asarray(pow_prev, dtype=np.float64)))

    def advance(self, state: RotationalState, n_steps: int, sample_every: int,
                snap_step: int = -1) -> tuple[np.ndarray, int, tuple | None]:
        """Run ``n_steps`` steps; returns (records [n_rec, N_REC_FIELDS, nb] host float64
        of the sampled steps in (step, step + n_steps], index of the first of them,
        (q_p, v_p) [n, 3, nb] at ``snap_step`` or None), the protocol of ``driver.drive``."""

        def call(n_first, n_rec, s, n_last):
            carry, buf = _advance(self.tab, self.coef, self.mass_d, self.inv_mass_d, state.q,
                                  state.vp, state.w, state.diss, state.pow_prev, self.h,
                                  self.ph_c, self.ph_s, self.kv, n_first, n_rec, s, n_last,
                                  damped=self.damped, fixed=self.fixed, n_buf=RECORD_BUFFER,
                                  unroll=self.be.unroll)
            state.q, state.vp, state.w, state.diss, state.pow_prev = carry
            return buf

        def snapshot():
            q, v = _snapshot(self.tab, self.coef, self.inv_mass_d, state.q, state.vp,
                             state.w, self.h, self.damped)
            return np.asarray(q, dtype=np.float64), np.asarray(v, dtype=np.float64)

        return advance_calls(state, n_steps, sample_every, snap_step, N_REC_FIELDS, call,
                             snapshot)
