"""JAX backend of the kernel seam (``backends.py``): the integrator of Eq. (1) on a GPU.

The same code runs on the CPU (the test suite, CI) and on an accelerator; select it with
``get_backend("jax")`` or ``simulate(..., backend="jax")``, or pass
``JaxBackend(dtype="float32")``. It implements every method of
:class:`granular_sound.backends.NumbaBackend` with the same semantics and the same record
layout (``kernels.REC_FIELDS``), and is checked against it on the same input
(tests/test_backend_jax.py, benchmarks/gpu_check.py).

Layout
------
- State blocks are device arrays [n, 2, nb] (d0, d0/t0), the block index innermost as in
  the numba backend, so a neighbour gather fetches the 2 nb numbers of a particle at once.
- Contact data is an ELLPACK table built on the host from the CSR operator
  (:func:`padded_table`): ``neighbors`` [z_max, n] int32 and ``nx``, ``ny``, ``a``
  [z_max, n], column e holding the e-th contact of every particle, so that on a GPU the
  threads of consecutive particles read consecutive words. Rows with fewer than z_max
  contacts are padded with j = i and zero coefficients, which add exactly 0.
- The contacts of a row are summed in CSR order (a Python loop over the z_max columns,
  unrolled at trace time), as the numba kernels do (``contact_sum="stacked"`` instead sums
  them in one XLA reduction, an alternative layout for the compiler to time on a GPU); the
  sums over particles of the records and of the dissipation power are XLA reductions,
  whose order differs from the numba chunks: results agree with numba to rounding
  (~1e-15 relative measured on N = 256 and 1024), not bitwise.

Steps
-----
``advance`` runs whole chunks of steps inside one jitted call: ``lax.fori_loop`` over the
records, each a loop of plain steps followed by one record step that also computes the
record's reductions on the device (L and T parts of Eq. (5), kinetic and potential energy,
|D q|^2-like force square, dissipated energy), written into a device buffer of
``RECORD_BUFFER`` records that comes back to the host once per call. Plain steps are always
the same loop body, so how steps are grouped into calls does not change the results
(bitwise on a given device and XLA version; tested on the CPU). The device loop
(:func:`record_loop`, :func:`repeat_steps`) and its host side (:func:`call_plan`,
:func:`advance_calls`) are generic over the step and record functions: the integrator with
rotations (``rotations_jax``) runs on them too. On an accelerator
``unroll`` plain steps share one trip of the device loop, since every trip costs a host
round trip for its predicate (how many steps run unrolled then depends on the grouping;
benchmarks/gpu_check.py reports whether the records stay bitwise the same). The reference
positions and the phase table cos, sin(k . r_i(0)) are computed on the host in float64
(``kernels.phase_table``) even for float32 runs: at r ~ 10^3 d0 a float32 phase would be
off by 1e-4 rad.

float64 turns on ``jax_enable_x64`` (process-wide). float32 keeps the state, the contact
data and the reductions in float32 (about 7 digits; see tests for the measured error).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from granular_sound.accel.jax_support import enable_x64, padded_table
from granular_sound.dynamics import kernels
from granular_sound.dynamics.state import OperatorData, StepState
from granular_sound.errors import InputError

__all__ = ["JaxBackend", "JaxOperatorData", "padded_table", "enable_x64", "RECORD_BUFFER",
           "record_loop", "repeat_steps", "call_plan", "advance_calls", "phases_at",
           "fourier_sum"]

RECORD_BUFFER = 256
"""Records per jitted call (the device buffer [RECORD_BUFFER, 8, nb]); more are split."""
DTYPES = ("float64", "float32")
CONTACT_SUMS = ("loop", "stacked")


@dataclass
class JaxOperatorData(OperatorData):
    """``OperatorData`` of the jax backend: ``neighbors``, ``nx``, ``ny``, ``a`` are device
    tables [z_max, n] (see :func:`padded_table`), ``offsets`` the host CSR offsets [n+1] and
    ``r0`` the host float64 reference positions [n, 2] (d0)."""

    z_max: int = 0


# ------------------------------------------------------------------- device kernels
def _gather(x, j):
    return x.at[j].get(mode="promise_in_bounds")


def _contact_pass(tab, q, vp, eta, damped: bool, energy: bool):
    """Contact sums of every row over the ELLPACK table (in CSR order, as numba).

    Returns (fx, fy) [n, nb] = -(D q + B vp) (eqs. A3-A6, A16-A17; damping only if
    ``damped``), pw [n, nb] = vp_i . (B vp)_i (the row's share of the dissipation power
    vp.B vp) and pe [n, nb] = sum_e dq.K dq (four times the row's potential energy), the
    last two None when not asked for.

    NOTE: the elastic part -(D q), the damping part -(B vp) and pe are accumulated
    separately and leave as one stacked array [n, terms, nb], and the power is taken from
    -(B vp) afterwards: then every gathered neighbour value feeds a single fused kernel.
    Computing eta (n.dv)^2 per contact instead makes XLA materialise the gathered
    velocities for a second consumer (3.6x slower damped steps on the CPU).
    """
    nbr, nx, ny, a = tab
    qx, qy = q[:, 0], q[:, 1]
    zero = jnp.zeros_like(qx)
    fx, fy = zero, zero
    if damped:
        vx, vy = vp[:, 0], vp[:, 1]
        bx, by = zero, zero
    pe = zero
    for e in range(nbr.shape[0]):
        j = nbr[e]
        ex = nx[e][:, None]
        ey = ny[e][:, None]
        ae = a[e][:, None]
        qj = _gather(q, j)
        dqx = qx - qj[:, 0]
        dqy = qy - qj[:, 1]
        ndq = ex * dqx + ey * dqy
        tdq = ex * dqy - ey * dqx
        at = ae * tdq
        fx = fx - (ndq * ex + at * ey)
        fy = fy - (ndq * ey - at * ex)
        if damped:
            vj = _gather(vp, j)
            edv = eta * ((vx - vj[:, 0]) * ex + (vy - vj[:, 1]) * ey)
            bx = bx - edv * ex
            by = by - edv * ey
        if energy:
            pe = pe + (ndq * ndq - ae * tdq * tdq)
    parts = [fx, fy] + ([bx, by] if damped else []) + ([pe] if energy else [])
    t = jnp.stack(parts, axis=1)
    fx, fy = t[:, 0], t[:, 1]
    pw = None
    if damped:
        bx, by = t[:, 2], t[:, 3]
        fx, fy = fx + bx, fy + by
        pw = -(vx * bx + vy * by)
    return fx, fy, pw, (t[:, -1] if energy else None)


def _contact_pass_stacked(tab, q, vp, eta, damped: bool, energy: bool):
    """As :func:`_contact_pass` (``contact_sum="stacked"``): all terms of a contact are
    stacked into [z, n, terms, nb] and summed over the table's slots in one reduction, so
    the gathers feed a single fused reduction (an alternative for GPUs; on the CPU XLA
    materialises the stack and it is 3-10x slower than the loop)."""
    nbr, nx, ny, a = tab
    ex = nx[:, :, None]  # [z, n, 1]
    ey = ny[:, :, None]
    ae = a[:, :, None]
    qj = _gather(q, nbr)  # [z, n, 2, nb]
    dqx = q[None, :, 0] - qj[:, :, 0]
    dqy = q[None, :, 1] - qj[:, :, 1]
    ndq = ex * dqx + ey * dqy
    tdq = ex * dqy - ey * dqx
    sn = ndq
    terms = []
    if damped:
        vj = _gather(vp, nbr)
        dvn = (vp[None, :, 0] - vj[:, :, 0]) * ex + (vp[None, :, 1] - vj[:, :, 1]) * ey
        edv = eta * dvn
        sn = ndq + edv
        terms.append(0.5 * edv * dvn)
    at = ae * tdq
    terms = [-(sn * ex + at * ey), -(sn * ey - at * ex)] + terms
    if energy:
        terms.append(ndq * ndq - ae * tdq * tdq)
    total = jnp.sum(jnp.stack(terms, axis=2), axis=0)  # [n, n_terms, nb]
    fx, fy = total[:, 0], total[:, 1]
    pw = total[:, 2] if damped else None
    pe = total[:, -1] if energy else None
    return fx, fy, pw, pe


def _contacts(tab, q, vp, eta, damped, energy, contact_sum):
    if contact_sum == "stacked":
        return _contact_pass_stacked(tab, q, vp, eta, damped, energy)
    return _contact_pass(tab, q, vp, eta, damped, energy)


@partial(jax.jit, static_argnames=("contact_sum",))
def _force(tab, eta, q, v, contact_sum="loop"):
    fx, fy, _, _ = _contacts(tab, q, v, eta, True, False, contact_sum)
    return jnp.stack([fx, fy], axis=1)


def _rotate(c0, s0, d):
    """cos, sin(phi0 + d) from c0, s0 = cos, sin(phi0): Taylor series to 8th order for
    |d| < 0.05 (error < 2e-17), else cos/sin (as ``kernels._rotate``)."""
    d2 = d * d
    cd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0 - d2 * (1.0 / 720.0 - d2 / 40320.0)))
    sd = d * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0 - d2 / 5040.0)))
    small = jnp.abs(d) < 0.05
    cd = jnp.where(small, cd, jnp.cos(d))
    sd = jnp.where(small, sd, jnp.sin(d))
    return c0 * cd - s0 * sd, s0 * cd + c0 * sd


def _project(ux, uy, kv):
    """(Re u_L, Im u_L, Re u_T, Im u_T) from u_x, u_y [2, nb] (re, im) and k_hat."""
    khx, khy = kv[2], kv[3]
    return (ux[0] * khx + uy[0] * khy, ux[1] * khx + uy[1] * khy,
            -ux[0] * khy + uy[0] * khx, -ux[1] * khy + uy[1] * khx)


def phases_at(ph_c, ph_s, kv, q, fixed: bool):
    """cos, sin(k_b . r_i) [n, nb] at r_i = r_i(0) + u_i (q [n, >= 2, nb]; the first two
    components are u_x, u_y), or at r_i(0) if ``fixed``; from the table of r_i(0)."""
    if fixed:
        return ph_c, ph_s
    return _rotate(ph_c, ph_s, kv[0] * q[:, 0] + kv[1] * q[:, 1])


def fourier_sum(x, cs, sn):
    """(Re, Im) [nb] of sum_i x_i e^{-I k . r_i} for x [n, nb] (cs, sn from phases_at)."""
    return jnp.sum(x * cs, 0), -jnp.sum(x * sn, 0)


@partial(jax.jit, static_argnames=("fixed",))
def _fourier(ph_c, ph_s, kv, q, v, fixed):
    cs, sn = phases_at(ph_c, ph_s, kv, q, fixed)
    return jnp.stack([*fourier_sum(v[:, 0], cs, sn), *fourier_sum(v[:, 1], cs, sn)])


@jax.jit
def _dot(x, y):
    return jnp.sum(x[:, 0] * y[:, 0] + x[:, 1] * y[:, 1], axis=0)


def _plain_step(carry, tab, eta, h, damped, contact_sum):
    """One step of ``kernels.vv_steps`` without a record: (q, vp, w, W, P) -> next."""
    q, vp, w, diss, pprev = carry
    fx, fy, pw, _ = _contacts(tab, q, vp, eta, damped, False, contact_sum)
    acc = jnp.stack([fx, fy], axis=1)
    w = w + h * acc
    qn = q + h * w
    if damped:
        vp = w + (0.5 * h) * acc
        pwt = jnp.sum(pw, axis=0)
        diss = diss + (0.5 * h) * (pprev + pwt)
        pprev = pwt
    return qn, vp, w, diss, pprev


def _record_step(carry, tab, eta, h, ph_c, ph_s, kv, damped, fixed, contact_sum):
    """One step that also returns its record [8, nb] (fields ``kernels.REC_FIELDS``)."""
    q, vp, w, diss, pprev = carry
    hh = 0.5 * h
    fx, fy, pw, pe = _contacts(tab, q, vp, eta, damped, True, contact_sum)
    acc = jnp.stack([fx, fy], axis=1)
    v = w + hh * acc
    w = w + h * acc
    qn = q + h * w
    if damped:
        vp = w + hh * acc
        pwt = jnp.sum(pw, axis=0)
        diss = diss + hh * (pprev + pwt)
        pprev = pwt
    vx, vy = v[:, 0], v[:, 1]
    cs, sn = phases_at(ph_c, ph_s, kv, q, fixed)
    ux, uy = fourier_sum(vx, cs, sn), fourier_sum(vy, cs, sn)
    ke = jnp.sum(0.5 * (vx * vx + vy * vy), 0)
    pot = jnp.sum(0.25 * pe, 0)
    f2 = jnp.sum(fx * fx + fy * fy, 0)
    rec = jnp.stack([*_project(ux, uy, kv), ke, pot, f2, diss])
    return (qn, vp, w, diss, pprev), rec


def repeat_steps(m, step, carry, unroll: int = 1):
    """``step`` (carry -> carry) applied m times (m traced): m // unroll trips of a device
    loop of ``unroll`` steps, then m % unroll single trips (on a GPU every trip costs a
    host round trip for its predicate, comparable to a whole step at N <= 2^16)."""
    if unroll > 1:
        def many(_, c):
            for _u in range(unroll):
                c = step(c)
            return c

        carry = lax.fori_loop(0, m // unroll, many, carry)
        m = m % unroll
    return lax.fori_loop(0, m, lambda _, c: step(c), carry)


def record_loop(plain, record, carry, n_first, n_rec, s, n_last, n_buf: int, rec_shape,
                dtype, unroll: int = 1):
    """The device loop of one ``advance`` call: n_first plain steps, then n_rec times (a
    record step, s - 1 plain steps before each but the first), then n_last plain steps.

    ``plain(carry) -> carry`` and ``record(carry) -> (carry, record rec_shape)`` are one
    step each; the records go into a buffer [n_buf, *rec_shape]. Returns (carry, buffer).
    Shared by this backend and ``rotations_jax``."""

    def segment(r, cr):
        c, recs = cr
        m = jnp.where(r == 0, n_first, s - 1)
        c = repeat_steps(m, plain, c, unroll)
        c, rec = record(c)
        return c, lax.dynamic_update_index_in_dim(recs, rec, r, 0)

    recs = jnp.zeros((n_buf, *rec_shape), dtype=dtype)
    carry, recs = lax.fori_loop(0, n_rec, segment, (carry, recs))
    return repeat_steps(n_last, plain, carry, unroll), recs


def call_plan(p: int, p_end: int, s: int, n_buf: int = RECORD_BUFFER):
    """How steps p + 1 .. p_end split into calls of :func:`record_loop` with at most
    ``n_buf`` records each (records on the multiples of s): yields (first record step r1,
    n_first, n_rec, n_last, the step after the call). Host side."""
    while p < p_end:
        r1 = (p // s + 1) * s
        if r1 > p_end:
            n_first, n_rec, n_last = 0, 0, p_end - p
            p_next = p_end
        else:
            left = (p_end - r1) // s + 1
            n_rec = min(n_buf, left)
            n_first = r1 - 1 - p
            last_rec = r1 + (n_rec - 1) * s
            n_last = p_end - last_rec if n_rec == left else 0
            p_next = last_rec + n_last
        yield r1, n_first, n_rec, n_last, p_next
        p = p_next


@partial(jax.jit, static_argnames=("damped", "fixed", "n_buf", "unroll", "contact_sum"))
def _advance(tab, q, vp, w, diss, pprev, eta, h, ph_c, ph_s, kv, n_first, n_rec, s, n_last,
             damped, fixed, n_buf, unroll=1, contact_sum="loop"):
    """n_first plain steps, then n_rec times (a record step, s - 1 plain steps before each
    but the first), then n_last plain steps. Returns the new state and the records."""

    def plain(c):
        return _plain_step(c, tab, eta, h, damped, contact_sum)

    def record(c):
        return _record_step(c, tab, eta, h, ph_c, ph_s, kv, damped, fixed, contact_sum)

    return record_loop(plain, record, (q, vp, w, diss, pprev), n_first, n_rec, s, n_last,
                       n_buf, (kernels.N_REC_FIELDS, q.shape[2]), q.dtype, unroll)


@partial(jax.jit, static_argnames=("damped", "contact_sum"))
def _snapshot(tab, q, vp, w, eta, h, damped, contact_sum="loop"):
    """(q_p, v_p) of the next step p from its state (q_p, vp_p, w_{p-1/2})."""
    fx, fy, _, _ = _contacts(tab, q, vp, eta, damped, False, contact_sum)
    return q, w + (0.5 * h) * jnp.stack([fx, fy], axis=1)


# ------------------------------------------------------------------- the backend
class JaxBackend:
    """Backend on the default JAX device (GPU if present, else CPU).

    ``dtype``: "float64" (default; enables ``jax_enable_x64``) or "float32". ``unroll``:
    plain steps per trip of the device loop (None: 4 on an accelerator, 1 on the CPU).
    ``contact_sum``: "loop" (the contacts of a row added slot by slot, CSR order) or
    "stacked" (one reduction over the slots; see ``_contact_pass_stacked``).
    Methods and semantics as :class:`granular_sound.backends.NumbaBackend`; the host arrays
    it returns (records, dots, Fourier sums) are float64 whatever the device dtype.
    """

    name = "jax"

    def __init__(self, dtype: str = "float64", unroll: int | None = None,
                 contact_sum: str = "loop"):
        if dtype not in DTYPES:
            raise InputError(f"dtype {dtype!r}: the jax backend accepts {', '.join(DTYPES)}")
        if contact_sum not in CONTACT_SUMS:
            raise InputError(f"contact_sum {contact_sum!r}: accepted are "
                             f"{', '.join(CONTACT_SUMS)}")
        self.contact_sum = contact_sum
        if unroll is None:
            unroll = 1 if jax.default_backend() == "cpu" else 4
        if isinstance(unroll, bool) or not isinstance(unroll, int) or unroll < 1:
            raise InputError(f"unroll = {unroll!r}: must be an integer >= 1")
        self.unroll = unroll
        if dtype == "float64":
            enable_x64()
        self.dtype = jnp.dtype(dtype)
        if dtype == "float32":
            self.name = "jax-float32"

    @property
    def device(self):
        """The device the arrays live on (``jax.devices()[0]``)."""
        return jax.devices()[0]

    # -- data and blocks
    def prepare(self, op, positions: np.ndarray) -> JaxOperatorData:
        nbr, cols = padded_table(op.offsets, op.neighbors, (op.nx, op.ny, op.a))
        dev = [jnp.asarray(c, dtype=self.dtype) for c in cols]
        return JaxOperatorData(
            offsets=np.ascontiguousarray(op.offsets, dtype=np.int64),
            neighbors=jnp.asarray(nbr), nx=dev[0], ny=dev[1], a=dev[2],
            r0=np.ascontiguousarray(positions, dtype=np.float64),
            n=int(len(op.offsets) - 1), z_max=int(nbr.shape[0]))

    def _tab(self, data: JaxOperatorData):
        return (data.neighbors, data.nx, data.ny, data.a)

    def asarray(self, x):
        return jnp.asarray(x, dtype=self.dtype)

    def to_host(self, x) -> np.ndarray:
        return np.asarray(x, dtype=np.float64)

    def _scalar(self, x):
        return jnp.asarray(x, dtype=self.dtype)

    def _kvec(self, k: np.ndarray):
        """[4, nb] device: kx, ky, k_hat_x, k_hat_y (k_hat in float64 on the host)."""
        k = np.atleast_2d(np.asarray(k, dtype=np.float64))
        kn = np.sqrt(k[:, 0] * k[:, 0] + k[:, 1] * k[:, 1])
        with np.errstate(invalid="ignore", divide="ignore"):
            kv = np.stack([k[:, 0], k[:, 1], k[:, 0] / kn, k[:, 1] / kn])
        return jnp.asarray(kv, dtype=self.dtype)

    # -- the operations of the seam
    def force(self, data: JaxOperatorData, eta: float, q, v):
        """-(D q) - eta (B/eta_n) v for blocks q, v [n, 2, nb] (a device array)."""
        return _force(self._tab(data), self._scalar(eta), self.asarray(q), self.asarray(v),
                      contact_sum=self.contact_sum)

    def phases(self, data: JaxOperatorData, k: np.ndarray):
        """cos, sin(k_b . r_i(0)) [n, nb] on the device (computed in float64 on the host)."""
        return self._phases(data.r0, k)

    def _phases(self, r0: np.ndarray, k: np.ndarray):
        k = np.atleast_2d(np.asarray(k, dtype=np.float64))
        r0 = np.ascontiguousarray(r0, dtype=np.float64)
        ph_c = np.empty((r0.shape[0], k.shape[0]))
        ph_s = np.empty_like(ph_c)
        kernels.phase_table(r0, np.ascontiguousarray(k[:, 0]), np.ascontiguousarray(k[:, 1]),
                            ph_c, ph_s)
        return jnp.asarray(ph_c, dtype=self.dtype), jnp.asarray(ph_s, dtype=self.dtype)

    def fourier(self, r0, q, v, k: np.ndarray, fixed: bool) -> np.ndarray:
        """u_dot(k_b) = sum_i v_i e^{-I k_b . r_i} (Eq. (5)) as host complex [2, nb]."""
        ph_c, ph_s = self._phases(np.asarray(r0, dtype=np.float64), k)
        out = np.asarray(_fourier(ph_c, ph_s, self._kvec(k), self.asarray(q), self.asarray(v),
                                  bool(fixed)), dtype=np.float64)
        return np.stack([out[0] + 1j * out[1], out[2] + 1j * out[3]])

    def dot(self, x, y) -> np.ndarray:
        """sum_i x_i . y_i per column, host float64 [nb]."""
        return np.asarray(_dot(self.asarray(x), self.asarray(y)), dtype=np.float64)

    def new_state(self, step: int, q, vp, w, diss, pow_prev) -> StepState:
        return StepState(int(step), self.asarray(q), self.asarray(vp), self.asarray(w),
                         self.asarray(np.asarray(diss, dtype=np.float64)),
                         self.asarray(np.asarray(pow_prev, dtype=np.float64)))

    def advance(self, data: JaxOperatorData, state: StepState, eta: float, dt: float,
                n_steps: int, sample_every: int, k: np.ndarray, phases, fixed: bool,
                snap_step: int = -1):
        """Advance ``state`` by ``n_steps`` steps of ``kernels.vv_steps`` on the device.

        Returns (records [n_rec, 8, nb] host float64 of the sampled steps in (step, step +
        n_steps], index of the first of them, (q, v) [n, 2, nb] at ``snap_step`` or None).
        """
        damped = float(eta) != 0.0
        tab, eta_d, h, kv = self._tab(data), self._scalar(eta), self._scalar(dt), self._kvec(k)

        def call(n_first, n_rec, s, n_last):
            carry, buf = _advance(tab, state.q, state.vp, state.w, state.diss,
                                  state.pow_prev, eta_d, h, phases[0], phases[1], kv, n_first,
                                  n_rec, s, n_last, damped=damped, fixed=bool(fixed),
                                  n_buf=RECORD_BUFFER, unroll=self.unroll,
                                  contact_sum=self.contact_sum)
            state.q, state.vp, state.w, state.diss, state.pow_prev = carry
            return buf

        def snapshot():
            return _snapshot(tab, state.q, state.vp, state.w, eta_d, h, damped,
                             contact_sum=self.contact_sum)

        return advance_calls(state, n_steps, sample_every, snap_step, kernels.N_REC_FIELDS,
                             call, snapshot)


def advance_calls(state, n_steps: int, sample_every: int, snap_step: int, n_fields: int,
                  call, snapshot):
    """The host side of an ``advance`` of ``n_steps`` steps from ``state`` (its ``step``
    and block ``q`` [n, c, nb]), shared by this backend and ``rotations_jax``.

    ``call(n_first, n_rec, s, n_last)`` runs one jitted :func:`record_loop` on the state
    (updating its arrays, not its step) and returns the device record buffer;
    ``snapshot()`` returns (q_p, v_p) of the next step p. The calls follow
    :func:`call_plan`; with p = ``snap_step`` in the range, they stop before p for the
    snapshot. Returns (records [n_rec, n_fields, nb] host float64 of the sampled steps in
    (step, step + n_steps], index of the first of them, the snapshot or None)."""
    s = int(sample_every)
    if s < 1:
        raise InputError(f"sample_every = {sample_every!r}: must be an integer >= 1")
    p0 = int(state.step)
    p_end = p0 + int(n_steps)
    first = p0 // s + 1
    last = p_end // s
    records = np.zeros((max(0, last - first + 1), n_fields, state.q.shape[2]))
    pending = []

    def run_to(p_stop: int) -> None:
        for r1, n_first, n_rec, n_last, p_next in call_plan(int(state.step), p_stop, s):
            buf = call(n_first, n_rec, s if n_rec else 1, n_last)
            state.step = p_next
            if n_rec:
                pending.append((r1, n_rec, buf))

    snap = None
    if p0 < snap_step <= p_end:
        run_to(snap_step - 1)
        snap = snapshot()
    run_to(p_end)
    for r1, n_rec, buf in pending:
        records[r1 // s - first: r1 // s - first + n_rec] = np.asarray(buf)[:n_rec]
    return records, first, snap


def device_description() -> str:
    """One line naming the default JAX device (platform and kind)."""
    d = jax.devices()[0]
    return f"{d.platform}: {getattr(d, 'device_kind', str(d))}"


def bytes_per_step(data: JaxOperatorData, nb: int, damped: bool, dtype_bytes: int = 8) -> int:
    """Bytes a plain step must move on this layout: the ELLPACK table (int32 index and three
    coefficients per slot, padding included) + the state read and written once (q, w and,
    when damped, vp). Gathers of neighbour rows, records and write-allocate are not counted.
    """
    table = data.z_max * data.n * (4 + 3 * dtype_bytes)
    arrays = 6 if damped else 4
    return int(table + arrays * data.n * 2 * nb * dtype_bytes)

