"""Linear dynamics of frictional disks that rotate: M q'' = -D q - B q' with rotations.

The state of each active disk is (u_x, u_y, theta) (d0, d0, rad), stored in blocks
[n, 3, nb] with the block index innermost; D and B are the 3n x 3n matrices of
``operators.frictional`` (normal spring with its geometric term, normal dashpot eta_n = eps,
tangential spring k_t = kt k_n and dashpot eta_t = etat eta_n on the tangential slip at the
contact point) applied matrix-free by ``frictional_force_block``, and
M = diag(m, m, I_i), m = 1, I_i = m a_i^2 / 2 (docs/PHYSICS.md, "Frictional disks with
rotations").

Standing waves (Eq. (3) and its rotational analogue): q(0) = 0 and, for a wave vector k
along a box axis,

    L: u_dot_i(0) = A sin(k . r_i) k_hat,   T: u_dot_i(0) = A sin(k . r_i) t_hat,
    R: theta_dot_i(0) = A sin(k . r_i)  (rad/t0),

the other components zero. Records, every ``sample_every`` steps: the Fourier velocities
u_L(k, t), u_T(k, t) of Eq. (5) and the rotational one

    u_R(k, t) = sum_i theta_dot_i(t) exp(-i k . r_i(t)),   r_i(t) = r_i(0) + u_i(t)

(r_i(0) with ``fixed_positions``), the kinetic energy sum [m |u_dot_i|^2 + I_i
theta_dot_i^2] / 2, the potential energy q.D q / 2, F.M^-1 F of the whole force
F = -D q - B vp (``force_squared``, as ``simulation.simulate`` records it; at eps = 0 the
|D q|^2_M of the shadow energy), and the dissipated work W(t) = int_0^t vp.B vp dt.

Integrator
----------
The scheme of ``dynamics.simulation`` with the mass matrix: velocity Verlet in which the
damping force of the new step uses the predicted velocity vp_{n+1} = v_n + dt a_n,

    q_{n+1} = q_n + dt v_n + dt^2/2 a_n,   a_{n+1} = -M^-1 (D q_{n+1} + B vp_{n+1}),
    v_{n+1} = v_n + dt/2 (a_n + a_{n+1}),

run in the half-step form of ``kernels.vv_steps`` (w_{p+1/2} = w_{p-1/2} + dt a_p,
q_{p+1} = q_p + dt w_{p+1/2}, vp_{p+1} = w_{p+1/2} + dt/2 a_p, v_p = w_{p-1/2} + dt/2 a_p).
In mass-weighted coordinates x = M^1/2 q it is that scheme for M^-1/2 D M^-1/2 and
M^-1/2 B M^-1/2, so everything said there holds with those matrices: at eps = 0 it
conserves E~ = v.M v/2 + q.D q/2 - dt^2/8 |D q|^2_M (``shadow_energy``) exactly, for
eps > 0 E(0) - E(t) = W(t) + O(dt^2), each mode of the discrete record obeys the scalar
map of ``dynamics.schemes`` (the analysis maps fitted poles back exactly), and it is stable
for dt below ``simulation.stability_limit`` of (lambda_max, beta_max), the largest
eigenvalues of the two mass-weighted matrices (Lanczos, 40 products). Each step is ONE
parallel pass over fixed chunks of rows (``_fr_steps``, many steps per numba call, the
state in ping-pong buffers as in ``kernels.vv_steps``): for row i the force -D q - B vp from
its neighbours' q and vp (two accumulators, the arithmetic of
``operators.frictional._frictional_chunk``; blocks in groups of four lanes side by side)
and at once the half-step update of row i into the other buffers. The power vp.B vp and the
record sums are reduced per chunk and added in chunk order, so a run does not depend on the
thread count nor on how its steps are cut into calls. ``_TwoPassIntegrator`` keeps the
former form (a contact pass on a doubled block (q, 0 | 0, vp), then a row-local update,
records on the host): the same states bit for bit, the records to ~1e-15 (tested).

Backends (``simulate_frictional(..., backend=...)``, ``BACKENDS``): "numba" (the default;
``FrictionalIntegrator``, the CPU kernels above) and "jax" (``rotations_jax``,
``JaxFrictionalIntegrator``: the same scheme and records in float64 on the default JAX
device, the contact pass over an ELLPACK table in CSR order and the steps in
``lax.fori_loop`` chunks between records, the device loop of the frictionless JAX backend,
``jax_backend.record_loop``). The two agree to rounding (~1e-15 relative measured, the sums
over disks run in another order), not bitwise; each is bitwise independent of how the steps
are cut into chunks, and resumes a checkpoint bit for bit. The spectral bounds, the
carried frequency and the record of t = 0 are computed on the CPU for both. Any other
name is refused before any work (InputError naming the accepted ones); "jax" without JAX
installed names the package to install.

Time step: by default ``simulation.accurate_verlet_timestep``: ``steps_per_period`` (120)
steps per period of the carried frequency max_b sqrt(v0.D v0 / v0.M v0), at most
0.4 dt_limit, shortened to end on t_max exactly; records at Nyquist 2 omega_max. A given
dt at or above the stability limit is refused.

At k_t = eta_t = 0 the rotations carry no force and L and T runs give the records of
``simulation.simulate`` to round-off (the sums run in another order). pol R needs a
tangential force (k_t > 0, or eta_t > 0 with eps > 0). The run file is that of
``simulation.simulate`` (docs/FORMATS.md) with pol "R" allowed, the variables
``u_r_real``, ``u_r_imag`` [mode, time] and the attributes ``rotations`` = 1, ``kt``,
``etat``, ``lever``, ``inertia`` (``backend`` names the backend, as for ``simulate``);
checkpoints, resume, progress and snapshots come from the driver every integrator shares
(``driver.drive``), snapshots with the angles and spins, on both backends.
"""

from __future__ import annotations

import json
import math
import numbers
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import xarray as xr
from numba import njit, prange

from granular_sound.accel.flags import slp_vectorize
from granular_sound.dynamics import kernels
from granular_sound.dynamics.backends import get_backend
from granular_sound.dynamics.driver import RunBuffers, drive
from granular_sound.dynamics.rotational_state import (
    N_REC_FIELDS,
    REC_UR_IM,
    REC_UR_RE,
    FrictionalBase,
    RotationalState,
)
from granular_sound.dynamics.simulation import (
    VERLET_STEPS_PER_PERIOD,
    SpectralBounds,
    _fingerprint,
    _load_checkpoint,
    _run_dataset,
    _save_checkpoint,
    _write_run,
    default_sample_every,
    fitted_timestep,
    open_run,
    plan_outputs,
    position_start,
    record_count,
    validate_run_parameters,
    verlet_step,
)
from granular_sound.dynamics.waves import (
    DEFAULT_AMPLITUDE,
    Mode,
    check_mode,
    unit_vectors,
)
from granular_sound.errors import InputError
from granular_sound.jamming.packing import Packing, PackingState, analyse
from granular_sound.operators.frictional import (
    RotationalOperator,
    _check_lever,
    build_rotational_operator,
    check_friction,
    frictional_force_block,
)
from granular_sound.operators.products import CHUNK, PARALLEL_MIN_CHUNKS
from granular_sound.operators.spectral import lanczos_largest
from granular_sound.resources import check_memory, run_bytes
from granular_sound.version import __version__

__all__ = [
    "POLARISATIONS",
    "INTEGRATOR",
    "RotationalMode",
    "as_rotational_modes",
    "rotational_mode_product",
    "rotational_initial_velocities",
    "rotational_bounds",
    "rotational_carried_frequency",
    "FrictionalBase",
    "FrictionalIntegrator",
    "BACKENDS",
    "check_frictional_backend",
    "simulate_frictional",
]

POLARISATIONS = ("L", "T", "R")
BACKENDS = ("numba", "jax")
INTEGRATOR = ("velocity Verlet with rotations, M = diag(m, m, I), damping force at the "
              "predicted velocity v_n + dt a_n (second order; symplectic at eps = 0)")
LANCZOS_ITERATIONS = 40


# ------------------------------------------------------------------------------- modes
@dataclass(frozen=True)
class RotationalMode:
    """One standing wave of a frictional run: k index n >= 1, polarisation "L" | "T" | "R",
    axis "x" | "y" (``waves.Mode`` with the rotational polarisation added)."""

    k_index: int
    pol: str
    direction: str

    def __post_init__(self) -> None:
        if self.pol not in POLARISATIONS:
            raise InputError(f"polarisation {self.pol!r}: accepted values are L, T and R "
                             "(R: rotational, theta_dot = A sin(k.r))")
        checked = Mode(self.k_index, "L", self.direction)  # k index and axis
        object.__setattr__(self, "k_index", checked.k_index)

    @property
    def label(self) -> str:
        return f"{self.pol}{self.direction}{self.k_index}"


def as_rotational_modes(modes: Iterable) -> list[RotationalMode]:
    """Modes from ``RotationalMode``, ``waves.Mode`` or (k_index, pol, direction) tuples;
    InputError if none is given or one is given twice."""
    out = []
    for m in modes:
        if isinstance(m, RotationalMode):
            out.append(m)
        elif isinstance(m, Mode):
            out.append(RotationalMode(m.k_index, m.pol, m.direction))
        else:
            out.append(RotationalMode(*m))
    if not out:
        raise InputError("no modes given: need at least one (k index, polarisation, direction)")
    seen: set[RotationalMode] = set()
    for m in out:
        if m in seen:
            raise InputError(f"mode (k index {m.k_index}, polarisation {m.pol}, direction "
                             f"{m.direction}) is given twice: give each mode once")
        seen.add(m)
    return out


def rotational_mode_product(k_indices, pols, directions) -> list[RotationalMode]:
    """The block k x pol x dir (k slowest, direction fastest), pol among L, T, R."""
    for name, values in (("k index", k_indices), ("polarisation", pols),
                         ("direction", directions)):
        twice = sorted({v for v in values if list(values).count(v) > 1}, key=str)
        if twice:
            raise InputError(f"{name} {twice[0]!r} is given twice: give each value once")
    return as_rotational_modes([(n, p, d) for n in k_indices for p in pols for d in directions])


def _wave_vectors(box, modes: list[RotationalMode]) -> np.ndarray:
    return np.array([box.wave_vector(m.k_index, 0) if m.direction == "x" else
                     box.wave_vector(0, m.k_index) for m in modes], dtype=np.float64)


def rotational_initial_velocities(positions: np.ndarray, k: np.ndarray, pols,
                                  amplitude: float = DEFAULT_AMPLITUDE) -> np.ndarray:
    """(u_dot, theta_dot)(0) [n, 3, nb] of the module docstring: A sin(k_b . r_i) along
    k_hat (L), t_hat (T) or in theta (R); positions [n, 2] (d0), k [nb, 2] (1/d0)."""
    r = np.asarray(positions, dtype=np.float64)
    k = np.atleast_2d(np.asarray(k, dtype=np.float64))
    khat, that = unit_vectors(k)
    s = amplitude * np.sin(r @ k.T)  # [n, nb]
    out = np.zeros((len(r), 3, len(k)))
    for b, p in enumerate(pols):
        if p == "R":
            out[:, 2, b] = s[:, b]
        else:
            e = khat[b] if p == "L" else that[b]
            out[:, 0, b] = s[:, b] * e[0]
            out[:, 1, b] = s[:, b] * e[1]
    return out


# ---------------------------------------------------------------------- bounds and step
def _apply(rop: RotationalOperator, kt: float, eta: float, eta_t: float, q: np.ndarray,
           v: np.ndarray) -> np.ndarray:
    op = rop.op
    out = np.empty(q.shape)
    frictional_force_block(op.offsets, op.neighbors, op.nx, op.ny, op.a, rop.lever_i,
                           rop.lever_j, float(kt), float(eta), float(eta_t),
                           np.ascontiguousarray(q), np.ascontiguousarray(v), out)
    return out


def _start_vector(positions: np.ndarray) -> np.ndarray:
    """A start vector [n, 3, 1] that depends on each disk's position alone (the first two
    components those of ``simulation.position_start``)."""
    x, y = np.asarray(positions, dtype=np.float64).T
    uz = np.sin(26.6517 * x + 53.4201 * y) * 31415.9265
    out = np.empty((len(x), 3, 1))
    out[:, :2] = position_start(positions)
    out[:, 2, 0] = uz - np.floor(uz) - 0.5
    return out


def rotational_bounds(rop: RotationalOperator, eps: float, kt: float, etat: float,
                      positions: np.ndarray | None = None,
                      iterations: int = LANCZOS_ITERATIONS) -> SpectralBounds:
    """Lanczos estimates of lambda_max(M^-1/2 D M^-1/2) (1/t0^2) and
    beta_max = eps lambda_max(M^-1/2 B M^-1/2 / eta_n) (1/t0), matrix-free.

    ``positions`` [n, 2] (operator order): a start vector that depends on them alone, so the
    estimate does not depend on the order of the disks; else a seeded random one."""
    if rop.n == 0 or len(rop.op.neighbors) == 0:
        raise InputError("the packing has no contacts between active particles: no dynamics")
    s = (1.0 / np.sqrt(rop.masses)).reshape(rop.n, 3, 1)
    start = (_start_vector(positions) if positions is not None
             else np.random.default_rng(0).standard_normal((rop.n, 3, 1)))
    zero = np.zeros_like(start)

    def dot(x, y):
        return float(np.sum(x * y))

    def largest(apply):
        return lanczos_largest(apply, start, dot, iterations).theta

    lam = largest(lambda x: -s * _apply(rop, kt, 0.0, 0.0, s * x, zero))
    beta = 0.0
    if eps > 0:
        beta = eps * largest(lambda x: -s * _apply(rop, 0.0, 1.0, etat, zero, s * x))
    return SpectralBounds(lam, beta, float(eps))


def rotational_carried_frequency(rop: RotationalOperator, kt: float, v0: np.ndarray) -> float:
    """max over the columns of v0 [n, 3, nb] of sqrt(v.D v / v.M v) (1/t0): the rms frequency
    of each standing wave's weight over the normal modes."""
    v0 = np.ascontiguousarray(v0, dtype=np.float64)
    dv = -_apply(rop, kt, 0.0, 0.0, v0, np.zeros_like(v0))
    m = rop.masses.reshape(rop.n, 3, 1)
    rq = np.einsum("icb,icb->b", v0, dv) / np.einsum("icb,icb->b", v0, m * v0)
    return float(np.sqrt(max(float(np.max(rq)), 0.0)))


# ------------------------------------------------------------------------ the integrator
@njit(inline="always", fastmath=False)
def _update_chunk(c, fx, inv_mass, h, nb, damped, record, qx, vx, w, v_out, pw_part):
    n = qx.shape[0]
    hh = 0.5 * h
    for b in range(nb):
        pw_part[c, b] = 0.0
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        for d in range(3):
            mi = inv_mass[i, d]
            for b in range(nb):
                fb = fx[i, d, nb + b] if damped else 0.0
                acc = mi * (fx[i, d, b] + fb)
                if damped:
                    pw_part[c, b] -= vx[i, d, nb + b] * fb
                if record:
                    v_out[i, d, b] = w[i, d, b] + hh * acc
                wn = w[i, d, b] + h * acc
                w[i, d, b] = wn
                qx[i, d, b] += h * wn
                if damped:
                    vx[i, d, nb + b] = wn + hh * acc


@njit(parallel=True, cache=True, fastmath=False)
def _update(fx, inv_mass, h, nb, damped, record, qx, vx, w, v_out, pw_part):
    """The row-local part of one step after the force pass: a_p = M^-1 (fx[..., :nb] +
    fx[..., nb:]) (-D q_p and -B vp_p of the doubled block; the second half only if
    ``damped``), v_p = w + h/2 a_p into ``v_out`` (if ``record``), w += h a_p,
    q += h w, vp = w + h/2 a_p; ``pw_part`` [n_chunks, nb] the power vp_p.B vp_p per chunk
    (summed in chunk order by the caller: independent of the thread count)."""
    nchunk = (qx.shape[0] + CHUNK - 1) // CHUNK
    if nchunk >= PARALLEL_MIN_CHUNKS:
        for c in prange(nchunk):
            _update_chunk(c, fx, inv_mass, h, nb, damped, record, qx, vx, w, v_out, pw_part)
    else:
        for c in range(nchunk):
            _update_chunk(c, fx, inv_mass, h, nb, damped, record, qx, vx, w, v_out, pw_part)


class _TwoPassIntegrator(FrictionalBase):
    """The reference two-pass form of ``FrictionalIntegrator`` (kept for the tests): per
    step a Python loop of two numba calls, the contact pass on the doubled block
    (``frictional_force_block``) and the row-local ``_update``; records on the host.

    The scheme of the module docstring for a block of initial velocities [n, 3, nb], on
    the CPU (numba kernels; ``rotations_jax.JaxFrictionalIntegrator`` is the JAX one).

    ``rop``: the rotational operator (disks in its order); ``positions`` [n, 2] r_i(0);
    ``eps`` = eta_n, ``kt`` = k_t / k_n, ``etat`` = eta_t / eta_n; ``k`` [nb, 2] the wave
    vector of each column's Fourier record. ``start(v0)`` returns the state after step 0
    and the record of t = 0; ``advance(state, n_steps, sample_every)`` runs n_steps steps
    and returns (records [n_rec, N_REC_FIELDS, nb] of the sampled steps, index of the first).
    """

    def __init__(self, rop: RotationalOperator, positions: np.ndarray, eps: float, kt: float,
                 etat: float, dt: float, k: np.ndarray, fixed_positions: bool = False):
        super().__init__(rop, positions, eps, kt, etat, dt, k, fixed_positions)
        nb = self.nb
        self.inv_mass2 = np.ascontiguousarray(self.inv_mass[:, :, 0])
        self.pw_part = np.zeros(((rop.n + CHUNK - 1) // CHUNK, nb))
        self.v_rec = np.empty((rop.n, 3, nb))
        width = 2 * nb if self.damped else nb
        # NOTE: the doubled block: columns [0, nb) hold (q, 0), columns [nb, 2 nb) (0, vp),
        # so one contact pass returns -D q and -B vp apart
        self.qx = np.zeros((rop.n, 3, width))
        self.vx = np.zeros((rop.n, 3, width))
        self.fx = np.empty((rop.n, 3, width))

    # the two parts of the force on the current block
    def _forces(self) -> tuple[np.ndarray, np.ndarray | None]:
        op = self.rop.op
        frictional_force_block(op.offsets, op.neighbors, op.nx, op.ny, op.a, self.rop.lever_i,
                               self.rop.lever_j, self.kt, self.eps, self.eta_t, self.qx,
                               self.vx, self.fx)
        nb = self.nb
        return self.fx[:, :, :nb], (self.fx[:, :, nb:] if self.damped else None)

    def start(self, v0: np.ndarray) -> tuple[RotationalState, np.ndarray]:
        v0 = self._check_start(v0)
        nb = self.nb
        q = self.qx[:, :, :nb]
        vp = self.vx[:, :, nb:] if self.damped else np.zeros_like(v0)
        q[...] = 0.0
        fb = None
        if self.damped:
            vp[...] = v0
            _, fb = self._forces()
        return self._first_step(v0, fb, q, vp)

    def restore(self, step: int, q, vp, w, diss, pow_prev) -> RotationalState:
        """The state of a checkpoint (``RotationalState`` fields), written into this
        integrator's force blocks."""
        nb = self.nb
        qv = self.qx[:, :, :nb]
        qv[...] = q
        vpv = self.vx[:, :, nb:] if self.damped else np.zeros_like(qv)
        if self.damped:
            vpv[...] = vp
        return RotationalState(int(step), qv, vpv, np.array(w, dtype=np.float64),
                               np.array(diss, dtype=np.float64),
                               np.array(pow_prev, dtype=np.float64))

    def advance(self, state: RotationalState, n_steps: int, sample_every: int,
                snap_step: int = -1) -> tuple[np.ndarray, int, tuple | None]:
        """Run ``n_steps`` steps; returns (records [n_rec, N_REC_FIELDS, nb] of the sampled
        steps in (step, step + n_steps], index of the first of them, (q_p, v_p) [n, 3, nb]
        at ``snap_step`` or None), the protocol of ``driver.drive``."""
        h, hh = self.dt, 0.5 * self.dt
        recs = []
        first = state.step // sample_every + 1
        snap = None
        for _ in range(int(n_steps)):
            p = state.step + 1
            fd, fb = self._forces()
            rec_step = p % sample_every == 0
            want = rec_step or p == snap_step  # v_p is formed on these steps only
            if want:  # q_p before the update; fx holds its forces until the next pass
                q_p = state.q.copy()
                force = fd if fb is None else fd + fb
            _update(self.fx, self.inv_mass2, h, self.nb, self.damped, want, self.qx,
                    self.vx, state.w, self.v_rec, self.pw_part)
            if fb is not None:
                pw = self.pw_part.sum(axis=0)  # a fixed order over the chunks
                state.diss += hh * (state.pow_prev + pw)
                state.pow_prev = pw
            if rec_step:
                rec = self.record(q_p, self.v_rec, fd, force)
                rec[kernels.REC_W] = state.diss
                recs.append(rec)
            if p == snap_step:
                snap = (q_p, self.v_rec.copy())
            state.step = p
        out = np.array(recs) if recs else np.zeros((0, N_REC_FIELDS, self.nb))
        return out, first, snap


# ------------------------------------------------------------- the one-pass step kernels
# Fields of the sums of a record step (``_fr_steps``, ``sums[r, field, b]``): the Fourier
# sums of the three velocity components (real, imaginary), sum m v.v, sum q.(-D q),
# |F|^2_M; then the dissipated work W_p.
_S_UXR, _S_UXI, _S_UYR, _S_UYI, _S_URR, _S_URI, _S_KE, _S_PE, _S_F2, _S_W = range(10)
N_SUM_FIELDS = 10


@njit(inline="always", fastmath=False)
def _fr_lane(i, b, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, q, vp, damped):
    """-D q and -B vp of row i, lane b, in scalars: (fdx, fdy, tdd, fbx, fby, tbb).

    The arithmetic of ``operators.frictional._frictional_chunk`` term by term on the
    columns (q, 0) and (0, vp) of its doubled block, less the terms that are exact zeros
    there, so each part is bitwise that column of the doubled pass. ``damped``: a literal
    (undamped, vp is not read)."""
    x0 = q[i, 0, b]
    y0 = q[i, 1, b]
    o0 = q[i, 2, b]
    fdx = 0.0
    fdy = 0.0
    tdd = 0.0
    fbx = 0.0
    fby = 0.0
    tbb = 0.0
    u0 = vp[i, 0, b] if damped else 0.0
    v0 = vp[i, 1, b] if damped else 0.0
    w0 = vp[i, 2, b] if damped else 0.0
    bu = np.uint64(b)  # unsigned indices: no wraparound selects in the contact loop
    for p in range(np.uint64(offsets[i]), np.uint64(offsets[i + 1])):
        j = np.uint32(neighbors[p])
        ex = nx[p]
        ey = ny[p]
        l1 = li[p]
        l2 = lj[p]
        # normal spring and the geometric term
        dqx = x0 - q[j, 0, bu]
        dqy = y0 - q[j, 1, bu]
        sn = ex * dqx + ey * dqy
        tdq = ex * dqy - ey * dqx
        at = a[p] * tdq
        # tangential spring on delta_t = t.u_ij - (l_i th_i + l_j th_j)
        ft = kt * (tdq - (l1 * o0 + l2 * q[j, 2, bu]))
        st = ft - at
        fdx -= sn * ex - st * ey
        fdy -= sn * ey + st * ex
        tdd += ft * l1
        if damped:  # normal and tangential dashpots on the predicted velocity
            dvx = u0 - vp[j, 0, bu]
            dvy = v0 - vp[j, 1, bu]
            snb = eta * (dvx * ex + dvy * ey)
            ftb = etat * ((ex * dvy - ey * dvx) - (l1 * w0 + l2 * vp[j, 2, bu]))
            fbx -= snb * ex - ftb * ey
            fby -= snb * ey + ftb * ex
            tbb += ftb * l1
    return fdx, fdy, tdd, fbx, fby, tbb


def _group_source(width: int, damped: bool) -> str:
    """Source of ``_fr_group{width}_{d|u}``: ``_fr_lane`` for ``width`` lanes side by side
    in scalars (the contact data read once for all of them, SLP-vectorisable), the forces
    written to out[0:6, b0 + k]."""
    name = f"_fr_group{width}_{'d' if damped else 'u'}"
    ks = range(width)
    L = [f"def {name}(i0, b0, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, q, vp, out):",
         "    i = np.uint64(i0)"]  # unsigned indices: no wraparound selects in the loop
    L += [f"    B{k} = np.uint64(b0 + {k})" for k in ks]
    for k in ks:
        L += [f"    x{k} = q[i, 0, B{k}]", f"    y{k} = q[i, 1, B{k}]",
              f"    o{k} = q[i, 2, B{k}]"]
        for f in ("fdx", "fdy", "tdd") + (("fbx", "fby", "tbb") if damped else ()):
            L.append(f"    {f}{k} = 0.0")
        if damped:
            L += [f"    u{k} = vp[i, 0, B{k}]", f"    v{k} = vp[i, 1, B{k}]",
                  f"    w{k} = vp[i, 2, B{k}]"]
    L += ["    for p in range(np.uint64(offsets[i0]), np.uint64(offsets[i0 + 1])):",
          "        j = np.uint32(neighbors[p])",
          "        ex = nx[p]", "        ey = ny[p]", "        l1 = li[p]", "        l2 = lj[p]",
          "        ap = a[p]"]
    for k in ks:
        L += [f"        dqx{k} = x{k} - q[j, 0, B{k}]",
              f"        dqy{k} = y{k} - q[j, 1, B{k}]",
              f"        sn{k} = ex * dqx{k} + ey * dqy{k}",
              f"        tdq{k} = ex * dqy{k} - ey * dqx{k}",
              f"        at{k} = ap * tdq{k}",
              f"        ft{k} = kt * (tdq{k} - (l1 * o{k} + l2 * q[j, 2, B{k}]))",
              f"        st{k} = ft{k} - at{k}",
              f"        fdx{k} -= sn{k} * ex - st{k} * ey",
              f"        fdy{k} -= sn{k} * ey + st{k} * ex",
              f"        tdd{k} += ft{k} * l1"]
        if damped:
            L += [f"        dvx{k} = u{k} - vp[j, 0, B{k}]",
                  f"        dvy{k} = v{k} - vp[j, 1, B{k}]",
                  f"        snb{k} = eta * (dvx{k} * ex + dvy{k} * ey)",
                  f"        ftb{k} = etat * ((ex * dvy{k} - ey * dvx{k})"
                  f" - (l1 * w{k} + l2 * vp[j, 2, B{k}]))",
                  f"        fbx{k} -= snb{k} * ex - ftb{k} * ey",
                  f"        fby{k} -= snb{k} * ey + ftb{k} * ex",
                  f"        tbb{k} += ftb{k} * l1"]
    for k in ks:
        for r, f in enumerate(("fdx", "fdy", "tdd", "fbx", "fby", "tbb")):
            val = f"{f}{k}" if (damped or r < 3) else "0.0"
            L.append(f"    out[{r}, B{k}] = {val}")
    return "\n".join(L) + "\n"


def _make_group(width: int, damped: bool):
    name = f"_fr_group{width}_{'d' if damped else 'u'}"
    space: dict = {"np": np}
    exec(compile(_group_source(width, damped), f"<rotations {name}>", "exec"), space)
    return njit(inline="always", fastmath=False)(space[name])


GROUP = 4
"""Lanes of a block evaluated side by side (``_fr_group4_*``; the rest one by one)."""
_fr_group4_d = _make_group(GROUP, True)
_fr_group4_u = _make_group(GROUP, False)


@njit(inline="always", fastmath=False)
def _fr_dof(i, d, b, fd, fb, mi, h, hh, q, qn, vpn, w, damped):
    """The update of ``_update_chunk`` for one component: a_p = mi (fd + fb),
    w += h a_p, qn = q + h w, vpn = w + h/2 a_p; returns (q_p, v_p = w_old + h/2 a_p)."""
    acc = mi * (fd + fb)
    wo = w[i, d, b]
    qo = q[i, d, b]
    wn = wo + h * acc
    w[i, d, b] = wn
    qn[i, d, b] = qo + h * wn
    if damped:
        vpn[i, d, b] = wn + hh * acc
    return qo, wo + hh * acc


@njit(inline="always", fastmath=False)
def _fr_chunk(c, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, mass, inv_mass, h, q,
              qn, vp, vpn, w, part, damped, rec, snap, r0, kx, ky, fixed, snap_q, snap_v):
    """One step of the rows of chunk c (``_fr_steps``): for each row and lane its force
    (``_fr_lane``) and at once its update (``_fr_dof``), the power vp_p.B vp_p into
    ``part[c, 0]``, on a record step the record sums into ``part[c, 1 + _S_*]``, on the
    snapshot step (q_p, v_p) into (snap_q, snap_v). ``damped`` a literal."""
    n = q.shape[0]
    nb = q.shape[2]
    hh = 0.5 * h
    for b in range(nb):
        part[c, 0, b] = 0.0
    if rec:
        for f in range(1, N_SUM_FIELDS):
            for b in range(nb):
                part[c, f, b] = 0.0
    fo = np.empty((6, nb))  # forces of the lanes of a row done in groups
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        m0 = inv_mass[i, 0]
        m1 = inv_mass[i, 1]
        m2 = inv_mass[i, 2]
        n4 = nb - nb % GROUP
        for b in range(0, n4, GROUP):
            if damped:
                _fr_group4_d(i, b, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, q, vp,
                             fo)
            else:
                _fr_group4_u(i, b, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, q, vp,
                             fo)
        for b in range(nb):
            if b >= n4:
                fdx, fdy, tdd, fbx, fby, tbb = _fr_lane(i, b, offsets, neighbors, nx, ny, a,
                                                        li, lj, kt, eta, etat, q, vp, damped)
            else:
                fdx = fo[0, b]
                fdy = fo[1, b]
                tdd = fo[2, b]
                fbx = fo[3, b]
                fby = fo[4, b]
                tbb = fo[5, b]
            if damped:  # in the order of _update_chunk: x, y, theta
                part[c, 0, b] -= vp[i, 0, b] * fbx
                part[c, 0, b] -= vp[i, 1, b] * fby
                part[c, 0, b] -= vp[i, 2, b] * tbb
            qx, vx = _fr_dof(i, 0, b, fdx, fbx, m0, h, hh, q, qn, vpn, w, damped)
            qy, vy = _fr_dof(i, 1, b, fdy, fby, m1, h, hh, q, qn, vpn, w, damped)
            qo, vo = _fr_dof(i, 2, b, tdd, tbb, m2, h, hh, q, qn, vpn, w, damped)
            if snap:
                snap_q[i, 0, b] = qx
                snap_q[i, 1, b] = qy
                snap_q[i, 2, b] = qo
                snap_v[i, 0, b] = vx
                snap_v[i, 1, b] = vy
                snap_v[i, 2, b] = vo
            if rec:
                rx = r0[i, 0]
                ry = r0[i, 1]
                if not fixed:
                    rx += qx
                    ry += qy
                ph = kx[b] * rx + ky[b] * ry
                cs = math.cos(ph)
                sn = math.sin(ph)
                part[c, 1 + _S_UXR, b] += vx * cs
                part[c, 1 + _S_UXI, b] -= vx * sn
                part[c, 1 + _S_UYR, b] += vy * cs
                part[c, 1 + _S_UYI, b] -= vy * sn
                part[c, 1 + _S_URR, b] += vo * cs
                part[c, 1 + _S_URI, b] -= vo * sn
                part[c, 1 + _S_KE, b] += ((mass[i, 0] * vx) * vx + (mass[i, 1] * vy) * vy
                                          + (mass[i, 2] * vo) * vo)
                part[c, 1 + _S_PE, b] += qx * fdx + qy * fdy + qo * tdd
                gx = fdx + fbx
                gy = fdy + fby
                go = tdd + tbb
                part[c, 1 + _S_F2, b] += (m0 * gx) * gx + (m1 * gy) * gy + (m2 * go) * go


@njit(inline="always", fastmath=False)
def _fr_loop(parallel, nchunk, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, mass,
             inv_mass, h, q, qn, vp, vpn, w, part, damped, rec, snap, r0, kx, ky, fixed,
             snap_q, snap_v):
    if parallel:
        for c in prange(nchunk):
            _fr_chunk(c, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, mass, inv_mass,
                      h, q, qn, vp, vpn, w, part, damped, rec, snap, r0, kx, ky, fixed,
                      snap_q, snap_v)
    else:
        for c in range(nchunk):
            _fr_chunk(c, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, mass, inv_mass,
                      h, q, qn, vp, vpn, w, part, damped, rec, snap, r0, kx, ky, fixed,
                      snap_q, snap_v)


@njit(parallel=True, cache=True, fastmath=False)
def _fr_steps(offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, damped, mass, inv_mass, h,
              step0, n_steps, sample_every, rec_offset, r0, kx, ky, fixed, qa, qb, pa, pb, w,
              diss, pow_prev, sums, part, snap_step, snap_q, snap_v):
    """Advance M q'' = -D q - B q' with rotations by ``n_steps`` steps of size ``h``, each
    ONE pass over fixed chunks of rows (``_fr_chunk``): a row's force -D q_p - B vp_p from
    its neighbours in the current buffers and at once its half-step update (module
    docstring) into the other ones, ping-pong as in ``kernels._vv_steps``.

    On entry step ``step0`` is done and (qa, pa, w) hold (q_p, vp_p, w_{p-1/2}),
    p = step0 + 1; (qb, pb) are spare; on exit the state is in (qa, pa) if ``n_steps`` is
    even, else in (qb, pb). All state arrays [n, 3, nb]; not ``damped``: pa, pb are neither
    read nor written. ``mass``, ``inv_mass`` [n, 3]. ``diss``, ``pow_prev`` [nb] carry the
    dissipated work (trapezoid of the power vp.B vp) between calls. A step p with
    p % sample_every == 0 writes the sums of ``_S_*`` to ``sums[p // sample_every -
    rec_offset, :, b]`` (phases k_b . (r0 + q_p), or k_b . r0 if ``fixed``; the host turns
    them into a record); step ``snap_step`` writes (q_p, v_p) to (snap_q, snap_v). ``part``
    [n_chunks, 1 + N_SUM_FIELDS, nb]: per-chunk sums, added in chunk order, so the results
    do not depend on the thread count nor on how the steps are cut into calls.
    """
    n = qa.shape[0]
    nb = qa.shape[2]
    nchunk = (n + CHUNK - 1) // CHUNK
    parallel = nchunk >= PARALLEL_MIN_CHUNKS
    hh = 0.5 * h
    for s in range(n_steps):
        p = step0 + s + 1
        if s % 2 == 0:
            q, qn, vp, vpn = qa, qb, pa, pb
        else:
            q, qn, vp, vpn = qb, qa, pb, pa
        rec = p % sample_every == 0
        snap = p == snap_step
        # lean steps in loops of their own (see kernels._vv_steps)
        if rec or snap:
            if damped:
                _fr_loop(parallel, nchunk, offsets, neighbors, nx, ny, a, li, lj, kt, eta,
                         etat, mass, inv_mass, h, q, qn, vp, vpn, w, part, True, rec, snap, r0,
                         kx, ky, fixed, snap_q, snap_v)
            else:
                _fr_loop(parallel, nchunk, offsets, neighbors, nx, ny, a, li, lj, kt, eta,
                         etat, mass, inv_mass, h, q, qn, vp, vpn, w, part, False, rec, snap,
                         r0, kx, ky, fixed, snap_q, snap_v)
        elif damped:
            _fr_loop(parallel, nchunk, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat,
                     mass, inv_mass, h, q, qn, vp, vpn, w, part, True, False, False, r0, kx,
                     ky, fixed, snap_q, snap_v)
        else:
            _fr_loop(parallel, nchunk, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat,
                     mass, inv_mass, h, q, qn, vp, vpn, w, part, False, False, False, r0, kx,
                     ky, fixed, snap_q, snap_v)
        if damped:
            for b in range(nb):
                pw = 0.0
                for c in range(nchunk):
                    pw += part[c, 0, b]
                diss[b] += hh * (pow_prev[b] + pw)
                pow_prev[b] = pw
        if rec:
            r = p // sample_every - rec_offset
            for f in range(N_SUM_FIELDS - 1):
                for b in range(nb):
                    acc = 0.0
                    for c in range(nchunk):
                        acc += part[c, 1 + f, b]
                    sums[r, f, b] = acc
            for b in range(nb):
                sums[r, _S_W, b] = diss[b]


class FrictionalIntegrator(FrictionalBase):
    """The scheme of the module docstring for a block of initial velocities [n, 3, nb], on
    the CPU (numba kernels; ``rotations_jax.JaxFrictionalIntegrator`` is the JAX one).

    ``rop``: the rotational operator (disks in its order); ``positions`` [n, 2] r_i(0);
    ``eps`` = eta_n, ``kt`` = k_t / k_n, ``etat`` = eta_t / eta_n; ``k`` [nb, 2] the wave
    vector of each column's Fourier record. ``start(v0)`` returns the state after step 0
    and the record of t = 0; ``advance(state, n_steps, sample_every)`` runs n_steps steps
    in one numba call (``_fr_steps``: one pass over the rows per step, records reduced per
    chunk in the kernel) and returns (records [n_rec, N_REC_FIELDS, nb] of the sampled
    steps, index of the first). The state's q and vp are this integrator's ping-pong
    buffers; a state from elsewhere (a checkpoint, ``restore``) is copied into them.
    ``_TwoPassIntegrator`` is the former two-pass form (the same records to ~1e-15).
    """

    def __init__(self, rop: RotationalOperator, positions: np.ndarray, eps: float, kt: float,
                 etat: float, dt: float, k: np.ndarray, fixed_positions: bool = False):
        super().__init__(rop, positions, eps, kt, etat, dt, k, fixed_positions)
        n, nb = rop.n, self.nb
        self.mass2 = np.ascontiguousarray(self.mass[:, :, 0])
        self.inv_mass2 = np.ascontiguousarray(self.inv_mass[:, :, 0])
        self.part = np.zeros(((n + CHUNK - 1) // CHUNK, 1 + N_SUM_FIELDS, nb))
        self._q = [np.zeros((n, 3, nb)), np.zeros((n, 3, nb))]
        if self.damped:
            self._p = [np.zeros((n, 3, nb)), np.zeros((n, 3, nb))]
        else:  # never read nor written; the state's vp stays zero
            zero = np.zeros((n, 3, nb))
            self._p = [zero, zero]
        self._kx = np.ascontiguousarray(self.k[:, 0])
        self._ky = np.ascontiguousarray(self.k[:, 1])
        self._no_snap = np.zeros((0, 3, nb))

    def start(self, v0: np.ndarray) -> tuple[RotationalState, np.ndarray]:
        v0 = self._check_start(v0)
        q, vp = self._q[0], self._p[0]
        fb = (_apply(self.rop, 0.0, self.eps, self.eta_t, np.zeros_like(v0), v0)
              if self.damped else None)
        return self._first_step(v0, fb, q, vp)

    def restore(self, step: int, q, vp, w, diss, pow_prev) -> RotationalState:
        """The state of a checkpoint (``RotationalState`` fields), written into this
        integrator's buffers."""
        qv, vpv = self._q[0], self._p[0]
        qv[...] = q
        if self.damped:
            vpv[...] = vp
        return RotationalState(int(step), qv, vpv, np.array(w, dtype=np.float64),
                               np.array(diss, dtype=np.float64),
                               np.array(pow_prev, dtype=np.float64))

    def _records(self, sums: np.ndarray) -> np.ndarray:
        """Records [n_rec, N_REC_FIELDS, nb] from the kernel's sums (``_S_*``), the fields
        of ``FrictionalBase.record``."""
        out = np.zeros((len(sums), N_REC_FIELDS, self.nb))
        khx, khy = self.khat[:, 0], self.khat[:, 1]
        uxr, uxi = sums[:, _S_UXR], sums[:, _S_UXI]
        uyr, uyi = sums[:, _S_UYR], sums[:, _S_UYI]
        out[:, kernels.REC_UL_RE] = uxr * khx + uyr * khy
        out[:, kernels.REC_UL_IM] = uxi * khx + uyi * khy
        out[:, kernels.REC_UT_RE] = -uxr * khy + uyr * khx
        out[:, kernels.REC_UT_IM] = -uxi * khy + uyi * khx
        out[:, REC_UR_RE] = sums[:, _S_URR]
        out[:, REC_UR_IM] = sums[:, _S_URI]
        out[:, kernels.REC_KE] = 0.5 * sums[:, _S_KE]
        out[:, kernels.REC_PE] = -0.5 * sums[:, _S_PE]
        out[:, kernels.REC_F2] = sums[:, _S_F2]
        out[:, kernels.REC_W] = sums[:, _S_W]
        return out

    def advance(self, state: RotationalState, n_steps: int, sample_every: int,
                snap_step: int = -1) -> tuple[np.ndarray, int, tuple | None]:
        """Run ``n_steps`` steps; returns (records [n_rec, N_REC_FIELDS, nb] of the sampled
        steps in (step, step + n_steps], index of the first of them, (q_p, v_p) [n, 3, nb]
        at ``snap_step`` or None), the protocol of ``driver.drive``."""
        n_steps, sample_every = int(n_steps), int(sample_every)
        n, nb = self.rop.n, self.nb
        qa, qb = self._q
        pa, pb = self._p
        if state.q is not qa:
            qa[...] = state.q
            state.q = qa
        if self.damped and state.vp is not pa:
            pa[...] = state.vp
            state.vp = pa
        for name in ("w", "diss", "pow_prev"):
            x = getattr(state, name)
            if not (isinstance(x, np.ndarray) and x.dtype == np.float64
                    and x.flags.c_contiguous and x.flags.writeable):
                setattr(state, name, np.array(x, dtype=np.float64))
        first = state.step // sample_every + 1
        n_rec = max(0, (state.step + n_steps) // sample_every - first + 1)
        sums = np.zeros((n_rec, N_SUM_FIELDS, nb))
        snapping = state.step < snap_step <= state.step + n_steps
        snap_q = np.empty((n, 3, nb)) if snapping else self._no_snap
        snap_v = np.empty((n, 3, nb)) if snapping else self._no_snap
        op = self.rop.op
        with slp_vectorize():
            _fr_steps(op.offsets, op.neighbors, op.nx, op.ny, op.a, self.rop.lever_i,
                      self.rop.lever_j, self.kt, self.eps, self.eta_t, self.damped, self.mass2,
                      self.inv_mass2, self.dt, int(state.step), n_steps, sample_every, first,
                      self.r0, self._kx, self._ky, self.fixed, qa, qb, pa, pb, state.w,
                      state.diss, state.pow_prev, sums, self.part,
                      int(snap_step) if snapping else -1, snap_q, snap_v)
        if n_steps % 2:
            self._q = [qb, qa]
            self._p = [pb, pa]
            state.q = qb
            if self.damped:
                state.vp = pb
        state.step += n_steps
        return self._records(sums), first, ((snap_q, snap_v) if snapping else None)


# ------------------------------------------------------------------------------ driver
def check_frictional_backend(backend) -> str:
    """``backend`` if it is one of ``BACKENDS``, else InputError naming it and the accepted
    ones; "jax" without JAX installed: InputError naming the package to install."""
    if not isinstance(backend, str) or backend not in BACKENDS:
        raise InputError(f"backend {backend!r}: accepted backends with rotations are "
                         f"{', '.join(BACKENDS)}")
    if backend == "jax":
        get_backend("jax")  # the install hint when JAX is missing
    return backend


def _integrator(backend: str, *args):
    if backend == "jax":
        from granular_sound.dynamics.rotations_jax import JaxFrictionalIntegrator

        return JaxFrictionalIntegrator(*args)
    return FrictionalIntegrator(*args)


def _check_rotational_pols(modes: list[RotationalMode], kt: float, etat: float,
                           eps: float) -> None:
    if any(m.pol == "R" for m in modes) and kt == 0 and (etat == 0 or eps == 0):
        raise InputError(f"pol R with k_t / k_n = {kt:g} and eta_t = {etat * eps:g}: without a "
                         "tangential spring or dashpot no force acts on the rotations, "
                         "theta_dot keeps its initial value; accepted: kt > 0, or etat > 0 "
                         "with eps > 0")


def simulate_frictional(
    packing: Packing,
    state: PackingState | None,
    eps: float,
    modes: Iterable,
    t_max: float,
    kt: float,
    etat: float,
    dt: float | None = None,
    sample_every: int | None = None,
    amplitude: float = DEFAULT_AMPLITUDE,
    fixed_positions: bool = False,
    exclude_rattlers: bool = True,
    out: str | os.PathLike | None = None,
    overwrite: bool = False,
    lever: str = "contact",
    steps_per_period: float | None = None,
    progress: bool = False,
    observer: Callable[[dict], None] | None = None,
    packing_path: str = "",
    echo: Callable[[str], None] | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    checkpoint_interval: float = 300.0,
    chunk_steps: int | None = None,
    snapshot_times: Sequence[float] = (),
    backend: str = "numba",
) -> xr.Dataset:
    """Integrate M q'' = -D q - B q' with rotations for a block of standing waves L, T, R.

    ``kt`` = k_t / k_n, ``etat`` = eta_t / eta_n (>= 0), eps = eta_n; ``lever`` of the
    tangential springs as in ``operators.frictional``. modes: ``RotationalMode``,
    ``waves.Mode`` or (k_index, pol, direction) tuples with pol L, T or R, one block. dt,
    sample_every, t_max, amplitude (d0/t0 for L and T, rad/t0 for R), ``fixed_positions``,
    ``exclude_rattlers``, ``out`` (the run file, written atomically; an existing one is
    refused unless ``overwrite`` or ``resume``), ``checkpoint`` (default ``out + ".ckpt"``),
    ``resume``, ``checkpoint_interval``, ``chunk_steps`` and ``snapshot_times`` as in
    ``simulation.simulate``: a resumed run gives the same records bit for bit. Snapshots
    hold q, v of the translations (``snapshot_positions``, ``snapshot_velocities``) and the
    angle and angular velocity of every disk (``snapshot_angles``,
    ``snapshot_spins``, rad and rad/t0). ``observer(info)`` after every chunk of steps
    (step, n_steps, time, wall).
    ``backend``: "numba" (CPU) or "jax" (``dynamics.rotations_jax``, CPU or GPU, float64;
    the records agree with numba's to rounding), recorded in the run file's ``backend``
    attribute; the run parameters do not name it, so a checkpoint of either resumes on
    either. Anything else is refused before any work.
    Returns the run as an ``xarray.Dataset`` (the content of the run file).
    """
    say = echo or (lambda _msg: None)
    check_frictional_backend(backend)
    validate_run_parameters(eps, t_max, dt, sample_every, amplitude, snapshot_times)
    check_friction(kt, etat)
    _check_lever(lever)
    modes = as_rotational_modes(modes)
    for m in modes:
        check_mode(m, packing.box, packing.n)
    _check_rotational_pols(modes, float(kt), float(etat), float(eps))
    if steps_per_period is not None and not (isinstance(steps_per_period, numbers.Real)
                                             and steps_per_period >= 4):
        raise InputError(f"steps per period = {steps_per_period!r}: must be a number >= 4")
    prior, dt, sample_every = plan_outputs(out, checkpoint, overwrite, resume, packing_path,
                                           dt, sample_every, chunk_steps)
    out_path, ckpt_path = prior.out_path, prior.ckpt_path

    st = state if state is not None else analyse(packing)
    rop = build_rotational_operator(packing, st, exclude_rattlers=exclude_rattlers,
                                    reorder=True, lever=lever)
    active = rop.op.active
    r0 = packing.positions[active]
    bounds = rotational_bounds(rop, float(eps), float(kt), float(etat), positions=r0)
    lim = bounds.dt_limit
    k = _wave_vectors(packing.box, modes)
    pols = [m.pol for m in modes]
    omega_c = rotational_carried_frequency(rop, float(kt),
                                           rotational_initial_velocities(r0, k, pols, 1.0))
    fit_dt = dt is None
    dt = verlet_step(dt, bounds, omega_c, steps_per_period, "integrator with rotations")
    if sample_every is None:
        sample_every = default_sample_every(dt, bounds.omega_max)
    sample_every = int(sample_every)
    interval = sample_every * dt
    nb = len(modes)
    n_snapshots = len(set(snapshot_times))
    # NOTE: three components and a doubled block where damped: as 3 times the modes
    check_memory(run_bytes(packing.n, 3 * nb, t_max / interval + 1, n_snapshots),
                 f"a run with rotations of {nb} modes on {packing.n} disks to t_max = "
                 f"{float(t_max):g} ({t_max / interval + 1:.3g} records of {interval:.4g} t0)")
    if fit_dt:
        dt = fitted_timestep(t_max, dt, sample_every)
    n_records = record_count(t_max, dt, sample_every)
    n_steps = (n_records - 1) * sample_every
    snap_steps = sorted({min(int(round(t / dt)), n_steps) for t in snapshot_times})
    params = {
        "packing_id": packing.identity,
        "eps": float(eps),
        "kt": float(kt),
        "etat": float(etat),
        "lever": lever,
        "dt": dt,
        "sample_every": sample_every,
        "n_steps": n_steps,
        "amplitude": float(amplitude),
        "modes": [[m.k_index, m.pol, m.direction] for m in modes],
        "fixed_positions": bool(fixed_positions),
        "exclude_rattlers": bool(exclude_rattlers),
        "snapshot_steps": snap_steps,
        "integrator": INTEGRATOR,
    }
    fingerprint = _fingerprint(params)
    if prior.check(params, fingerprint, say):
        return open_run(out_path)
    integ = _integrator(backend, rop, r0, eps, kt, etat, dt, k, fixed_positions)
    records = np.zeros((n_records, N_REC_FIELDS, nb))
    if prior.kind == "checkpoint":
        sstate, old, snapshots = _load_checkpoint(ckpt_path, _CheckpointHost(integ))
        records[:len(old)] = old
        buf = RunBuffers(records, len(old), snapshots)
        say(f"resuming from {ckpt_path} at step {sstate.step} of {n_steps}")
    else:
        v0 = rotational_initial_velocities(r0, k, pols, amplitude)
        sstate, records[0] = integ.start(v0)
        buf = RunBuffers(records, 1, [(0, np.zeros_like(v0), v0.copy())] if 0 in snap_steps
                         else [])
    fitted = ", by accuracy, fitted to t_max" if fit_dt else ""
    say(f"eps = {eps:g}, k_t/k_n = {kt:g}, eta_t/eta_n = {etat:g}, verlet with rotations "
        f"({backend}), "
        f"{nb} modes, N_active = {rop.n}, dt = {dt:.5g}{fitted} (limit {lim:.4g}, "
        f"omega_max = {bounds.omega_max:.4g}), {n_steps} steps, record every {sample_every}")
    ctx = {
        "modes": modes, "k": k, "box": packing.box, "sample_every": sample_every, "dt": dt,
        "n_steps": n_steps, "t_max": float(t_max), "eps": float(eps),
        "amplitude": float(amplitude), "n_total": packing.n, "active": active,
        "exclude_rattlers": exclude_rattlers, "n_rattlers": st.n_rattlers,
        "fixed_positions": fixed_positions, "packing_path": str(packing_path),
        "packing_id": packing.identity, "packing_seed": int(packing.metadata.get("seed", -1)),
        "backend": backend, "bounds": bounds, "fingerprint": fingerprint, "scheme": "verlet",
        "integrator": INTEGRATOR, "positions_all": packing.positions,
        "diameters": packing.diameters, "omega_c": omega_c,
        "dt_rule": (f"accuracy: {steps_per_period or VERLET_STEPS_PER_PERIOD:g} steps per "
                    "period of the carried frequency, <= 0.4 dt_limit" if fit_dt else "given"),
    }

    def dataset(complete: bool) -> xr.Dataset:
        return _frictional_dataset(buf, ctx, complete, sstate.step, params, kt, etat, eps,
                                   lever)

    def save_checkpoint() -> None:
        _save_checkpoint(ckpt_path, sstate, _CheckpointHost(integ), records, buf.n_done,
                         buf.snapshots, params, fingerprint)
        if out_path is not None:
            _write_run(dataset(False), out_path)

    drive(integ, sstate, buf, n_steps=n_steps, sample_every=sample_every, dt=dt,
          snap_steps=snap_steps, chunk_steps=chunk_steps,
          checkpoint_interval=checkpoint_interval,
          save_checkpoint=save_checkpoint if ckpt_path is not None else None,
          progress=progress, label=f"eps={eps:g} kt={kt:g} nb={nb}", observer=observer,
          diverged=lambda step: (f"the integration with rotations diverged at step {step} "
                                 f"(dt = {dt:.4g}, estimated limit {lim:.4g}): use a "
                                 "smaller dt"), say=say)
    return prior.finish(dataset(True))


class _CheckpointHost:
    """The backend face the checkpoint helpers of ``simulation`` use (``new_state``,
    ``to_host``), for a frictional run: states are restored into the integrator's blocks."""

    def __init__(self, integ: FrictionalBase):
        self.new_state = integ.restore

    @staticmethod
    def to_host(x):
        return np.asarray(x)


def _frictional_dataset(buf, ctx: dict, complete: bool, steps_done: int, params: dict, kt,
                        etat, eps, lever) -> xr.Dataset:
    """The run file of a frictional run: the frictionless variables of ``_run_dataset``
    (snapshots from the translations), u_R, and the rotations of the snapshots."""
    n_done = buf.n_done
    snaps = sorted(buf.snapshots, key=lambda x: x[0])
    ds = _run_dataset(buf.records[:, :kernels.N_REC_FIELDS], n_done, ctx,
                      [(st, q[:, :2], v[:, :2]) for st, q, v in snaps], complete, steps_done)
    dims = ("mode", "time")
    ds["u_r_real"] = (dims, np.ascontiguousarray(buf.records[:n_done, REC_UR_RE, :].T))
    ds["u_r_imag"] = (dims, np.ascontiguousarray(buf.records[:n_done, REC_UR_IM, :].T))
    if snaps:
        nb = buf.records.shape[2]
        angles = np.zeros((len(snaps), nb, ctx["n_total"]))
        spins = np.zeros((len(snaps), nb, ctx["n_total"]))
        for s, (_, q, v) in enumerate(snaps):
            angles[s][:, ctx["active"]] = q[:, 2].T
            spins[s][:, ctx["active"]] = v[:, 2].T
        ds["snapshot_angles"] = (("snapshot", "mode", "particle"), angles)
        ds["snapshot_spins"] = (("snapshot", "mode", "particle"), spins)
    ds.attrs.update(rotations=1, kt=float(kt), etat=float(etat), eta_t=float(etat) * float(eps),
                    lever=lever, inertia="I_i = m a_i^2 / 2, m = 1", version=__version__,
                    run_parameters=json.dumps(params, sort_keys=True))
    return ds
