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
eigenvalues of the two mass-weighted matrices (Lanczos, 40 products). One pass over the
contacts per step gives -D q and -B vp together: the block is doubled, (q, 0) in its first
nb columns and (0, vp) in its last nb (undamped runs use nb columns); one row-local pass
(``_update``) then advances the state. Sums over disks run over fixed chunks in chunk
order, so a run does not depend on the thread count.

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
import numbers
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import xarray as xr
from numba import njit, prange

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


class FrictionalIntegrator(FrictionalBase):
    """The scheme of the module docstring for a block of initial velocities [n, 3, nb], on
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
        nb, h = self.nb, self.dt
        q = self.qx[:, :, :nb]
        vp = self.vx[:, :, nb:] if self.damped else np.zeros_like(v0)
        q[...] = 0.0
        pow0 = np.zeros(nb)
        a0 = np.zeros_like(v0)
        if self.damped:
            vp[...] = v0
            _, fb = self._forces()
            a0 = self.inv_mass * fb
            pow0 = -np.einsum("icb,icb->b", v0, fb)
        zero = np.zeros_like(v0)
        rec0 = self.record(q, v0, zero, zero)  # q = 0: D q = 0, force_squared 0 as recorded
        w = v0 + 0.5 * h * a0
        q[...] = h * w
        if self.damped:
            vp[...] = v0 + h * a0
        return RotationalState(0, q, vp, w, np.zeros(nb), pow0), rec0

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
