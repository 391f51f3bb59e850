"""Linear dynamics of standing waves: Eq. (1) of the paper, m q'' = -D q - B q'.

Initial conditions (Eq. (3)): q(0) = 0, q_dot_i(0) = A sin(k . r_i(0)), for a *block* of
modes (k x polarisation x direction) advanced together, the block index innermost in the
state arrays [n, 2, nb] so one pass over the contact data serves every mode. Recorded
every ``sample_every`` steps: the Fourier velocities u_L(k, t), u_T(k, t) of Eq. (5) (not
the trajectory), the kinetic and potential energies and the dissipated energy, into the
run file of docs/FORMATS.md. Units d0 = m = k_n = 1 (t0 = 1), eps = eta_n.

Integrator
----------
Velocity Verlet in which the damping force of the new step uses the predicted velocity
vp_{n+1} = v_n + dt a_n:

    q_{n+1} = q_n + dt v_n + dt^2/2 a_n
    a_{n+1} = -D q_{n+1} - B vp_{n+1}
    v_{n+1} = v_n + dt/2 (a_n + a_{n+1})

with a_0 = -B v_0 (exact, q_0 = 0). At eps = 0 it is velocity Verlet: symplectic, and for
this linear system it conserves exactly the quadratic "shadow" energy
E~ = |v|^2/2 + q.D q/2 - dt^2/8 |D q|^2 (recorded as ``shadow_energy``), so the energy
E = |v|^2/2 + q.D q/2 only oscillates, by O((omega dt)^2), without drift. For eps > 0 the
predicted velocity differs from v_{n+1} by O(dt^2), so the scheme stays second order with
one force evaluation per step. It is run in the equivalent half-step form of
``kernels.vv_steps`` (w_{n+1/2} = v_n + dt/2 a_n), which needs one contact pass per step
and stores no acceleration. The dissipated energy W(t) = int_0^t vp.B vp dt is accumulated
by the trapezoid rule at every step, so E(0) - E(t) = W(t) + O(dt^2) (``dissipated_energy``).

Time step
---------
omega_max = sqrt(lambda_max(D)) and beta_max = eps lambda_max(B/eta_n) are estimated by
Lanczos iteration (40 matrix-free products from a fixed random start, deterministic).
The stability limit dt_lim is the largest dt for which the scalar version of the scheme,
x'' = -lambda x - beta x', is stable for every (lambda, beta) = s (lambda_max, beta_max),
0 < s <= 1, and for (lambda_max, 0), (0, beta_max): it is 2/omega_max at eps = 0 and 1/beta
for a purely damped mode. A dt above dt_lim is refused. The default step is chosen by
accuracy on the frequency the block carries, Omega_c = max over its columns of
sqrt(v0.D v0 / v0.v0) (``implicit.carried_frequency``):

    dt = min(2 pi / (120 Omega_c), f(eps) dt_lim), rounded down to 3 significant digits

(``accurate_verlet_timestep``; f = ``stability_fraction(eps)``: 0.8 up to eps = 0.5,
0.4 above). The analysis maps the fitted pole of one mode back to
Eq. (1) exactly; what is left is the spread of the band around Omega_c, whose mapped Gamma
this scheme gets low by at most VERLET_GAMMA_ERROR (Omega_c dt)^2 = 1e-3 at 120 steps
per period (docs/PHYSICS.md); the bound f dt_lim keeps the high-frequency part of a
long wave accurate too (tests/test_step_accuracy.py, BENCHMARKS.md 4c). The older rule
dt = min(0.1 * 2/omega_max, 0.25 * dt_lim) (:func:`default_timestep`, omega_max dt = 0.2)
is recorded beside it (``dt_default``). At eps = 0 the energy E = E~ + dt^2/8 |D q|^2
oscillates by at most (omega_max dt)^2/4 relative and does not drift: E~ is conserved to
round-off over 1e5 steps (tests/test_dynamics.py). The default ``sample_every`` puts the
Nyquist frequency of the records at twice omega_max:
sample_every = max(1, floor(pi / (2 omega_max dt))).

A run ends on t_max exactly, on its last record (one uniform grid of records, as the
analysis needs): the default dt is shortened to t_max / (m sample_every), m the number of
record intervals rounded up (``fitted_timestep``: less than one interval per t_max
shorter); a dt given by the caller must make t_max a whole number of record intervals, or
the run is refused with the nearest accepted t_max (``record_count``).

Checkpoints and resume
----------------------
Every ``checkpoint_interval`` seconds (and on SIGINT/SIGTERM, at the end of the current
chunk of steps) the full state (q, vp, w, the
dissipation accumulators, the step), the records so far and a fingerprint of the run
parameters and the packing identity are written atomically to the checkpoint file
(default ``OUT.ckpt``), together with a partial run file (``complete = 0``). A resumed run
continues from the checkpoint and gives bitwise the same records as an uninterrupted run:
the kernels' reductions have a fixed order, independent of the number of threads and of how
the steps are grouped into calls.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np
import xarray as xr

from granular_sound.dynamics import kernels
from granular_sound.dynamics.backends import StepState, get_backend
from granular_sound.dynamics.driver import RunBuffers, _Threads, drive
from granular_sound.dynamics.implicit import (
    CrankNicolson,
    accurate_sample_every,
    accurate_timestep,
    carried_frequency,
    factor_bytes_estimate,
    run_steps_per_period,
)
from granular_sound.dynamics.run_format import CHECKPOINT_FORMAT, RUN_FORMAT, RUN_FORMAT_VERSION
from granular_sound.dynamics.schemes import check_scheme, one_step_matrix
from granular_sound.dynamics.waves import (
    DEFAULT_AMPLITUDE,
    Mode,
    as_modes,
    check_mode,
    initial_velocities,
    mode_block,
)
from granular_sound.errors import (
    InputError,
    OutputExists,
)
from granular_sound.io.atomic import atomic_path, check_output
from granular_sound.jamming.packing import Packing, PackingState, analyse
from granular_sound.operators.contact_operator import ContactOperator, build_operator
from granular_sound.operators.spectral import lanczos_largest
from granular_sound.resources import check_memory, run_bytes
from granular_sound.version import __version__

__all__ = [
    "INTEGRATOR",
    "SpectralBounds",
    "Integrator",
    "estimate_bounds",
    "position_start",
    "stability_limit",
    "default_timestep",
    "default_sample_every",
    "validate_run_parameters",
    "record_count",
    "fitted_timestep",
    "accurate_verlet_timestep",
    "verlet_step",
    "STABILITY_FRACTION",
    "STABILITY_FRACTION_WEAK_DAMPING",
    "WEAK_DAMPING_EPS",
    "stability_fraction",
    "VERLET_STEPS_PER_PERIOD",
    "VERLET_GAMMA_ERROR",
    "T_MAX_RTOL",
    "simulate",
    "open_run",
    "RUN_FORMAT",
    "RUN_FORMAT_VERSION",
]

IMPLICIT_INTEGRATOR = ("Crank-Nicolson (implicit trapezoidal rule), one sparse LU "
                       "factorisation per run (second order; A-stable)")
INTEGRATOR = ("velocity Verlet, damping force at the predicted velocity v_n + dt a_n "
              "(second order; symplectic at eps = 0)")
SAFETY_UNDAMPED = 0.1  # dt <= 0.1 * 2/omega_max
SAFETY_DAMPED = 0.25  # dt <= 0.25 * dt_lim
LANCZOS_ITERATIONS = 40


# ------------------------------------------------------------------ spectral bounds, dt
@dataclass(frozen=True)
class SpectralBounds:
    """lambda_max(D) (k_n/m), beta_max = eps lambda_max(B/eta_n) (1/t0), and dt_lim (t0)."""

    lambda_max: float
    beta_max: float
    eps: float

    @property
    def omega_max(self) -> float:
        return math.sqrt(max(self.lambda_max, 0.0))

    # NOTE: cached: each stability_limit is ~1300 2x2 eigenvalue problems (0.1-0.3 s), and
    # the driver, every checkpoint and the run file ask for both
    @cached_property
    def dt_limit(self) -> float:
        return stability_limit(self.lambda_max, self.beta_max)

    @cached_property
    def dt_default(self) -> float:
        return default_timestep(self.lambda_max, self.beta_max)


def position_start(positions: np.ndarray) -> np.ndarray:
    """A pseudo-random start vector [n, 2, 1] that is a function of each disk's position
    [n, 2] alone, so that a bound estimated from it does not depend on the order of the
    disks in a file (a hash of the position: fractional parts of a fast sine)."""
    x, y = np.asarray(positions, dtype=np.float64).T
    ux = np.sin(12.9898 * x + 78.233 * y) * 43758.5453
    uy = np.sin(39.3468 * x + 11.135 * y) * 24634.6345
    return np.stack([ux - np.floor(ux) - 0.5, uy - np.floor(uy) - 0.5], axis=1)[..., None]


def estimate_bounds(op: ContactOperator, eps: float, backend="numba",
                    iterations: int = LANCZOS_ITERATIONS,
                    positions: np.ndarray | None = None) -> SpectralBounds:
    """Lanczos estimates of lambda_max(D) and eps lambda_max(B/eta_n) (matrix-free).

    With ``positions`` [n, 2] (operator order) the start vector is ``position_start`` of
    them, so the estimate is the same for any order of the disks; else a seeded random one.
    """
    be = get_backend(backend)
    data = be.prepare(op, np.zeros((op.n, 2)))
    shape = (op.n, 2, 1)
    zero = be.asarray(np.zeros(shape))

    def dot(x, y):
        return be.dot(be.asarray(x), be.asarray(y))

    def negated(f):
        h = np.asarray(be.to_host(f))
        if h.flags.writeable and h.dtype == np.float64:
            return np.negative(h, out=h)
        return -h

    def apply_d(x):
        return negated(be.force(data, 0.0, be.asarray(x), zero))

    def apply_b(x):
        return negated(be.force(data, 1.0, zero, be.asarray(x)))

    if op.n == 0 or len(op.neighbors) == 0:
        raise InputError("the packing has no contacts between active particles: no dynamics")
    if positions is None:
        start = np.random.default_rng(0).standard_normal(shape)
    else:
        start = position_start(positions)

    def largest(apply):
        return lanczos_largest(apply, start, lambda x, y: float(dot(x, y)[0]), iterations).theta

    lam = largest(apply_d)
    beta = eps * largest(apply_b) if eps > 0 else 0.0
    return SpectralBounds(lam, beta, float(eps))


def _stable(h: float, lam: float, beta: float) -> bool:
    return float(np.abs(np.linalg.eigvals(one_step_matrix(h, lam, beta))).max()) <= 1.0 + 1e-12


def _scalar_limit(lam: float, beta: float) -> float:
    hi = min(2.0 / math.sqrt(lam) if lam > 0 else math.inf, 1.0 / beta if beta > 0 else math.inf)
    hi = 1.0001 * hi if math.isfinite(hi) else 1e6
    lo = 0.0
    while _stable(hi, lam, beta):  # NOTE: the bounds above are exact at the corners
        lo, hi = hi, 2.0 * hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _stable(mid, lam, beta) else (lo, mid)
    return lo


def stability_limit(lambda_max: float, beta_max: float) -> float:
    """Largest stable dt (t0) of the scheme for the modes bounded by (lambda_max, beta_max).

    Exactly 2/omega_max at beta_max = 0 and 1/beta_max at lambda_max = 0; in between the
    minimum over the scalar modes s (lambda_max, beta_max), 0 < s <= 1, and the corners.
    (D and B do not commute, so for eps > 0 this is an estimate; B is close to eps times
    the contact part of D, which puts the stiffest modes near that line.)
    """
    pairs = [(lambda_max, 0.0), (0.0, beta_max)]
    if beta_max > 0:
        pairs += [(s * lambda_max, s * beta_max) for s in np.linspace(0.05, 1.0, 20)]
    limits = [_scalar_limit(lam, b) for lam, b in pairs if lam > 0 or b > 0]
    return float(min(limits)) if limits else math.inf


def _floor_sig(x: float, digits: int = 3) -> float:
    e = math.floor(math.log10(x))
    m = math.floor(x / 10.0 ** (e - digits + 1) * (1 + 1e-12))
    return float(f"{m}e{e - digits + 1}")


def default_timestep(lambda_max: float, beta_max: float) -> float:
    """min(0.1 * 2/omega_max, 0.25 * dt_lim), rounded down to 3 significant digits (t0)."""
    cands = [SAFETY_DAMPED * stability_limit(lambda_max, beta_max)]
    if lambda_max > 0:
        cands.append(SAFETY_UNDAMPED * 2.0 / math.sqrt(lambda_max))
    return _floor_sig(min(cands))


#: Velocity Verlet's step by accuracy stays below this fraction of its stability limit
#: where the damping is strong, eps > WEAK_DAMPING_EPS: the broad lines' own O(dt^2)
#: error (eps = 1, N = 4096, k = 0.52: Omega off by 2.5e-5 at 0.4 dt_lim, 1.0e-4 at 0.8).
#: Also the fraction of the dynamics with rotations at every eps (measured there at 0.4
#: only).
STABILITY_FRACTION = 0.4
#: The fraction at 0 <= eps <= WEAK_DAMPING_EPS (undamped included): the fits' errors grow
#: as dt^2 and stay within the goals there (BENCHMARKS.md 4c: N = 4096, eps 0-0.5, and
#: N = 65536, eps 0-0.5, at the longest waves, where this bound decides).
STABILITY_FRACTION_WEAK_DAMPING = 0.8
#: The largest eps at which STABILITY_FRACTION_WEAK_DAMPING bounds the step.
WEAK_DAMPING_EPS = 0.5


def stability_fraction(eps: float) -> float:
    """The fraction of the stability limit that bounds velocity Verlet's step by accuracy
    in the frictionless dynamics (linear and nonlinear) at damping ``eps``:
    STABILITY_FRACTION_WEAK_DAMPING for eps <= WEAK_DAMPING_EPS, else STABILITY_FRACTION."""
    eps = _finite("eps", eps)
    return STABILITY_FRACTION_WEAK_DAMPING if eps <= WEAK_DAMPING_EPS else STABILITY_FRACTION


#: Velocity Verlet's default accuracy: steps per period of the carried frequency. The map
#: of a fitted pole (``analysis.integrator_map``) is exact for a damped mode, but a line
#: broadened by scattering (a spread of undamped modes) widens by dOmega'/dOmega =
#: 1 + (Omega dt)^2/8 while the pole map assumes 1 + (Omega dt)^2/2: the mapped Gamma of a
#: purely scattered line is low by 0.37 (Omega dt)^2, 1e-3 at 120 steps per period.
#: (Crank-Nicolson's map is analytic in the pole, the same for both kinds of width.)
VERLET_STEPS_PER_PERIOD = 120
#: The coefficient of that bound: |dGamma / Gamma| <= VERLET_GAMMA_ERROR (Omega dt)^2.
VERLET_GAMMA_ERROR = 0.37


def accurate_verlet_timestep(dt_limit: float, omega: float,
                             steps_per_period: float = VERLET_STEPS_PER_PERIOD,
                             fraction: float = STABILITY_FRACTION) -> float:
    """Velocity Verlet's step chosen by accuracy (t0): ``steps_per_period`` steps per period
    of the carried frequency ``omega`` (at the default 120 the mapped Omega is exact for
    one mode and the mapped Gamma within VERLET_GAMMA_ERROR (Omega dt)^2 = 1e-3 for a line
    broadened by scattering), bounded by ``fraction`` of the stability limit ``dt_limit``
    (the frictionless dynamics: :func:`stability_fraction` of its eps); rounded down to 3
    significant digits. At the lowest wave numbers the bound decides: at 0.4, 4x the step
    of :func:`default_timestep` at eps <= 0.3, 1.6x at eps = 1."""
    accurate = accurate_timestep(omega, steps_per_period)
    if not (math.isfinite(dt_limit) and dt_limit > 0):
        raise InputError(f"stability limit {dt_limit!r}: must be a finite number > 0")
    if not (_finite("fraction", fraction) > 0 and fraction < 1):
        raise InputError(f"fraction = {fraction!r} of the stability limit: must be in (0, 1)")
    return _floor_sig(min(accurate, fraction * dt_limit))


def verlet_step(dt: float | None, bounds: SpectralBounds, omega_c: float,
                steps_per_period: float | None = None, what: str = "integrator",
                fraction: float = STABILITY_FRACTION) -> float:
    """The velocity-Verlet step of a run: ``dt`` if given (refused at or above the
    stability limit of ``bounds``, with the numbers), else :func:`accurate_verlet_timestep`
    on the carried frequency ``omega_c``, bounded by ``fraction`` of the limit. ``what``
    names the integrator in the message."""
    lim = bounds.dt_limit
    if dt is None:
        return accurate_verlet_timestep(lim, omega_c, steps_per_period or VERLET_STEPS_PER_PERIOD,
                                        fraction)
    if dt >= lim:
        raise InputError(
            f"dt = {float(dt)!r} is above the stability limit {lim:.5g} t0 of the {what} for "
            f"this packing (omega_max = {bounds.omega_max:.5g}, 2/omega_max = "
            f"{2 / bounds.omega_max:.5g}, beta_max = {bounds.beta_max:.4g}); default dt "
            f"would be {bounds.dt_default:.4g}")
    return float(dt)


def default_sample_every(dt: float, omega_max: float) -> int:
    """Steps between records: Nyquist frequency pi/(sample_every dt) >= 2 omega_max."""
    return max(1, int(math.floor(math.pi / (2.0 * omega_max * dt) + 1e-9)))


#: t_max is accepted when within this relative distance of a whole number of record intervals.
T_MAX_RTOL = 1e-9


def record_count(t_max: float, dt: float, sample_every: int) -> int:
    """Records of a run to ``t_max`` (t = 0 included); InputError unless t_max is a whole
    number n >= 1 of record intervals sample_every * dt (within T_MAX_RTOL), the message
    giving the nearest accepted values. The run then ends exactly at t_max (to rounding),
    on its last record: the records keep one uniform grid, and a resumed run the same
    steps."""
    interval = float(sample_every) * float(dt)
    ratio = float(t_max) / interval
    k = int(round(ratio)) if math.isfinite(ratio) else 0
    what = f"sample_every x dt = {int(sample_every)} x {float(dt):.6g} = {interval:.6g} t0"
    if k < 1:
        raise InputError(f"t_max = {float(t_max)!r} is shorter than one record interval "
                         f"({what}): accepted t_max = {float(f'{interval:.12g}')!r} or a "
                         "multiple of it")
    if abs(float(t_max) - k * interval) > T_MAX_RTOL * float(t_max):
        lo = math.floor(ratio)
        shown = [f"{float(f'{m * interval:.12g}')!r} ({m} intervals)" for m in (lo, lo + 1)
                 if m >= 1]
        raise InputError(f"t_max = {float(t_max)!r} is not a whole number of record intervals "
                         f"({what}): the nearest accepted values are {' and '.join(shown)}; "
                         "or leave dt to its default, which is fitted to t_max")
    return k + 1


def fitted_timestep(t_max: float, dt_max: float, sample_every: int) -> float:
    """The largest dt <= dt_max (to rounding) that makes t_max a whole number m of record
    intervals: dt = t_max / (m sample_every), m = ceil(t_max / (sample_every dt_max)). It
    is at most one record interval per t_max smaller than dt_max (0.2 % for 500 records),
    so it keeps the stability margin and the records' Nyquist frequency of dt_max, and it
    depends only on (t_max, dt_max, sample_every): a rerun or a resume gets the same step.
    InputError when t_max is shorter than one interval of dt_max."""
    interval = float(sample_every) * float(dt_max)
    ratio = float(t_max) / interval
    k = round(ratio) if math.isfinite(ratio) else 0
    if k >= 1 and abs(float(t_max) - k * interval) <= T_MAX_RTOL * float(t_max):
        return float(dt_max)  # already a whole number: the step of the rule, unchanged
    if not ratio >= 1.0 - T_MAX_RTOL:
        raise InputError(f"t_max = {float(t_max)!r} is shorter than one record interval of the "
                         f"default step (sample_every x dt = {int(sample_every)} x "
                         f"{float(dt_max):.6g} = {interval:.6g} t0): accepted t_max >= "
                         f"{float(f'{interval:.12g}')!r}")
    m = max(1, math.ceil(ratio * (1.0 - T_MAX_RTOL)))
    return float(t_max) / (m * int(sample_every))


# ------------------------------------------------------------------ the integrator
class Integrator:
    """Eq. (1) for a block of initial velocities on one contact operator.

    ``start(v0)`` returns the state after step 0 and the record of t = 0; ``advance(state,
    n_steps, sample_every)`` runs n_steps fused steps on the backend and returns the
    records of the sampled steps (fields ``kernels.REC_FIELDS``, [n_rec, 8, nb]). k [nb, 2]
    is the wave vector of each column's Fourier record; r_i = r_i(0) + u_i(t) unless
    ``fixed_positions``.
    """

    def __init__(self, op: ContactOperator, positions: np.ndarray, eps: float, dt: float,
                 k: np.ndarray, fixed_positions: bool = False, backend="numba"):
        self.backend = get_backend(backend)
        self.op = op
        self.eps = float(eps)
        self.dt = float(dt)
        self.k = np.ascontiguousarray(np.atleast_2d(k), dtype=np.float64)
        self.fixed = bool(fixed_positions)
        self.data = self.backend.prepare(op, np.asarray(positions, dtype=np.float64))
        self.phases = self.backend.phases(self.data, self.k)

    def record0(self, v0) -> np.ndarray:
        """The record [8, nb] of t = 0 (q = 0, v = v0)."""
        be = self.backend
        v = be.asarray(v0)
        zero = be.asarray(np.zeros_like(be.to_host(v)))
        u = be.fourier(self.data.r0, zero, v, self.k, self.fixed)
        kn = np.linalg.norm(self.k, axis=1)
        khx, khy = self.k[:, 0] / kn, self.k[:, 1] / kn
        ul = u[0] * khx + u[1] * khy
        ut = -u[0] * khy + u[1] * khx
        rec = np.zeros((kernels.N_REC_FIELDS, self.k.shape[0]))
        rec[kernels.REC_UL_RE], rec[kernels.REC_UL_IM] = ul.real, ul.imag
        rec[kernels.REC_UT_RE], rec[kernels.REC_UT_IM] = ut.real, ut.imag
        rec[kernels.REC_KE] = 0.5 * be.dot(v, v)
        return rec

    def start(self, v0) -> tuple[StepState, np.ndarray]:
        be = self.backend
        h = self.dt
        v = be.asarray(v0)
        zero = be.asarray(np.zeros_like(be.to_host(v)))
        a0 = be.force(self.data, self.eps, zero, v)  # = -B v0 since q0 = 0
        w = v + 0.5 * h * a0
        state = be.new_state(0, h * w, v + h * a0, w, np.zeros(v.shape[2]), -be.dot(v, a0))
        return state, self.record0(v)

    def advance(self, state: StepState, n_steps: int, sample_every: int, snap_step: int = -1):
        return self.backend.advance(self.data, state, self.eps, self.dt, n_steps, sample_every,
                                    self.k, self.phases, self.fixed, snap_step)


# ------------------------------------------------------------------ validation
def _finite(name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v):
        shown = v.item() if isinstance(v, np.generic) else v
        raise InputError(f"{name} = {shown!r}: must be a finite number")
    return float(v)


def validate_run_parameters(eps, t_max, dt=None, sample_every=None, amplitude=DEFAULT_AMPLITUDE,
                            snapshot_times: Sequence[float] = ()) -> None:
    """InputError for a bad scalar parameter of :func:`simulate` (before any work)."""
    if (eps := _finite("eps", eps)) < 0:
        raise InputError(f"eps = {eps!r}: the inelasticity must be >= 0")
    if (t_max := _finite("t_max", t_max)) <= 0:
        raise InputError(f"t_max = {t_max!r}: must be > 0 (t0)")
    if dt is not None and (dt := _finite("dt", dt)) <= 0:
        raise InputError(f"dt = {dt!r}: must be > 0 (t0)")
    if sample_every is not None and (isinstance(sample_every, bool) or not isinstance(
            sample_every, numbers.Integral) or sample_every < 1):
        shown = sample_every.item() if isinstance(sample_every, np.generic) else sample_every
        raise InputError(f"sample_every = {shown!r}: must be an integer >= 1 (steps)")
    if (amplitude := _finite("amplitude", amplitude)) <= 0:
        raise InputError(f"amplitude = {amplitude!r}: must be > 0 (d0/t0)")
    for t in snapshot_times:
        if not 0 <= (t := _finite("snapshot time", t)) <= t_max:
            raise InputError(f"snapshot time {t!r}: must lie in [0, t_max = {t_max!r}]")


# ------------------------------------------------------------------ run files
def _fingerprint(params: dict) -> str:
    return hashlib.sha256(json.dumps(params, sort_keys=True).encode()).hexdigest()


def _differences(a: dict, b: dict) -> str:
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return "; ".join(f"{k}: {a.get(k)!r} there, {b.get(k)!r} here" for k in keys[:4])


def _run_dataset(records: np.ndarray, n_done: int, ctx: dict, snapshots: list,
                 complete: bool, steps_done: int) -> xr.Dataset:
    modes: list[Mode] = ctx["modes"]
    k = ctx["k"]
    box = ctx["box"]
    rec = records[:n_done]  # [time, field, mode]
    times = np.arange(n_done) * ctx["sample_every"] * ctx["dt"]
    dims = ("mode", "time")

    def var(f):
        return (dims, np.ascontiguousarray(rec[:, f, :].T))

    ke = rec[:, kernels.REC_KE, :].T
    pe = rec[:, kernels.REC_PE, :].T
    shadow = ke + pe - ctx["dt"] ** 2 / 8.0 * rec[:, kernels.REC_F2, :].T
    data_vars = {
        "kx": ("mode", k[:, 0]),
        "ky": ("mode", k[:, 1]),
        "k": ("mode", np.linalg.norm(k, axis=1)),
        "k_index_x": ("mode", np.array([m.k_index if m.direction == "x" else 0 for m in modes],
                                       dtype=np.int64)),
        "k_index_y": ("mode", np.array([m.k_index if m.direction == "y" else 0 for m in modes],
                                       dtype=np.int64)),
        "pol": ("mode", np.array([m.pol for m in modes], dtype=object)),
        "direction": ("mode", np.array([m.direction for m in modes], dtype=object)),
        "u_l_real": var(kernels.REC_UL_RE),
        "u_l_imag": var(kernels.REC_UL_IM),
        "u_t_real": var(kernels.REC_UT_RE),
        "u_t_imag": var(kernels.REC_UT_IM),
        "kinetic_energy": (dims, ke),
        "potential_energy": (dims, pe),
        "dissipated_energy": (dims, np.ascontiguousarray(rec[:, kernels.REC_W, :].T)),
        "shadow_energy": (dims, shadow),
    }
    coords = {"time": ("time", times), "mode": ("mode", np.arange(len(modes), dtype=np.int64))}
    if snapshots:
        snaps = sorted(snapshots, key=lambda s: s[0])
        n_total = ctx["n_total"]
        active = ctx["active"]
        r0_all = ctx["positions_all"]
        nb = len(modes)
        pos = np.broadcast_to(r0_all[None, None], (len(snaps), nb, n_total, 2)).copy()
        vel = np.zeros((len(snaps), nb, n_total, 2))
        for s, (_, q, v) in enumerate(snaps):
            pos[s][:, active, :] += np.transpose(q, (2, 0, 1))
            vel[s][:, active, :] = np.transpose(v, (2, 0, 1))
        coords["snapshot_time"] = ("snapshot", np.array([s[0] for s in snaps]) * ctx["dt"])
        coords["particle"] = ("particle", np.arange(n_total, dtype=np.int64))
        coords["xy"] = ("xy", np.array(["x", "y"], dtype=object))
        data_vars["snapshot_velocities"] = (("snapshot", "mode", "particle", "xy"), vel)
        data_vars["snapshot_positions"] = (("snapshot", "mode", "particle", "xy"), pos)
        data_vars["diameter"] = ("particle", ctx["diameters"])
        inmask = np.zeros(n_total, dtype=np.int8)
        inmask[active] = 1
        data_vars["in_dynamics"] = ("particle", inmask)
    b = ctx["bounds"]
    attrs = {
        "format": RUN_FORMAT,
        "format_version": RUN_FORMAT_VERSION,
        "version": __version__,
        "eps": ctx["eps"],
        "dt": ctx["dt"],
        "sample_every": ctx["sample_every"],
        "t_max": ctx["n_steps"] * ctx["dt"],
        "t_max_requested": ctx["t_max"],
        "amplitude": ctx["amplitude"],
        "n": ctx["n_total"],
        "n_active": len(ctx["active"]),
        "rattlers_excluded": int(ctx["exclude_rattlers"]),
        "n_rattlers": ctx["n_rattlers"],
        "fixed_positions": int(ctx["fixed_positions"]),
        "lx": box.lx,
        "ly": box.ly,
        "packing": ctx["packing_path"],
        "packing_id": ctx["packing_id"],
        "packing_seed": ctx["packing_seed"],
        "integrator": ctx["integrator"],
        "scheme": ctx["scheme"],
        "backend": ctx["backend"],
        "steps_done": int(steps_done),
        "n_steps": int(ctx["n_steps"]),
        "complete": int(complete),
        "omega_max": b.omega_max,
        "beta_max": b.beta_max,
        "dt_limit": b.dt_limit,
        "dt_default": b.dt_default,
        "dt_rule": ctx["dt_rule"],
        "carried_frequency": ctx["omega_c"],
        # raw relative error of the carried mode's frequency, mapped out by the analysis:
        # Verlet Omega' = (2/dt) asin(Omega dt/2), Crank-Nicolson (2/dt) atan(Omega dt/2)
        "frequency_error_raw": (ctx["omega_c"] * ctx["dt"]) ** 2
        / (12.0 if ctx["scheme"] == "crank-nicolson" else 24.0),
        "run_fingerprint": ctx["fingerprint"],
        "mass": 1.0,
        "k_n": 1.0,
    }
    return xr.Dataset(data_vars, coords=coords, attrs=attrs)


def _write_run(ds: xr.Dataset, path: Path) -> None:
    with atomic_path(path) as tmp:
        ds.to_netcdf(tmp, engine="h5netcdf")


def open_run(path: str | os.PathLike) -> xr.Dataset:
    """A run file (loaded into memory, file closed)."""
    with xr.open_dataset(path, engine="h5netcdf") as ds:
        return ds.load()


def _save_checkpoint(path: Path, state: StepState, backend, records, n_done, snapshots,
                     params: dict, fingerprint: str) -> None:
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = CHECKPOINT_FORMAT
            f.attrs["fingerprint"] = fingerprint
            f.attrs["params"] = json.dumps(params, sort_keys=True)
            f.attrs["step"] = int(state.step)
            f.attrs["n_records"] = int(n_done)
            for name in ("q", "vp", "w"):
                f.create_dataset(name, data=backend.to_host(getattr(state, name)))
            f.create_dataset("diss", data=np.asarray(state.diss))
            f.create_dataset("pow_prev", data=np.asarray(state.pow_prev))
            f.create_dataset("records", data=records[:n_done])
            g = f.create_group("snapshots")
            for idx, (step, q, v) in enumerate(snapshots):
                s = g.create_group(str(idx))
                s.attrs["step"] = int(step)
                s.create_dataset("q", data=q)
                s.create_dataset("v", data=v)


def run_outputs(out, checkpoint, overwrite: bool, resume: bool, packing_path: str = ""
                ) -> tuple[Path | None, Path | None]:
    """(run file, checkpoint) paths of a run, checked by the write policy before any work:
    an existing file is refused unless ``overwrite`` or ``resume``, either one being the
    packing file ``packing_path`` always, and a checkpoint that is the run file itself. The
    checkpoint defaults to ``out + ".ckpt"`` when ``out`` is given."""
    out_path = Path(out) if out is not None else None
    ckpt_path = (Path(checkpoint) if checkpoint is not None else
                 (out_path.with_name(out_path.name + ".ckpt") if out_path is not None else None))
    inputs = [packing_path] if packing_path else []
    if out_path is not None:
        try:
            check_output(out_path, overwrite=overwrite or resume, inputs=inputs, kind="run")
        except OutputExists:
            raise OutputExists(out_path, f"output {str(out_path)!r} exists", resumable=True) \
                from None
    if ckpt_path is not None:
        try:
            check_output(ckpt_path, overwrite=overwrite or resume, inputs=inputs,
                         kind="checkpoint")
        except OutputExists:
            raise OutputExists(ckpt_path, f"checkpoint {str(ckpt_path)!r} exists (a run was "
                               "interrupted)", resumable=True) from None
        if out_path is not None and ckpt_path.resolve() == out_path.resolve():
            raise InputError(f"checkpoint {str(ckpt_path)!r} is the run file itself")
    return out_path, ckpt_path


def prior_run(resume: bool, out_path: Path | None, ckpt_path: Path | None,
              read_checkpoint: Callable[[Path], tuple[dict, str]]) -> tuple:
    """What a resume continues from: (parameters, fingerprint, "checkpoint" | "run file" |
    None) of the checkpoint (read by ``read_checkpoint``), else of a complete run file;
    (None, None, None) without ``resume`` or either file."""
    if resume and ckpt_path is not None and ckpt_path.exists():
        params, fp = read_checkpoint(ckpt_path)
        return params, fp, "checkpoint"
    if resume and out_path is not None and out_path.exists():
        try:
            with xr.open_dataset(out_path, engine="h5netcdf") as old:
                if old.attrs.get("format") != RUN_FORMAT:
                    raise InputError(f"{str(out_path)!r} is not a granular-sound run file")
                fp = str(old.attrs.get("run_fingerprint", ""))
                params = json.loads(old.attrs.get("run_parameters", "{}"))
                return params, fp, ("run file" if int(old.attrs.get("complete", 0)) else None)
        except (OSError, ValueError) as exc:
            raise InputError(f"cannot resume from {str(out_path)!r}: it cannot be read "
                             f"({exc})") from exc
    return None, None, None


@dataclass
class Prior:
    """The outputs of a run and what a resume continues from (``plan_outputs``)."""

    out_path: Path | None
    ckpt_path: Path | None
    params: dict | None
    fingerprint: str | None
    kind: str | None  # "checkpoint", "run file" (complete) or None

    def check(self, params: dict, fingerprint: str, say: Callable[[str], None]) -> bool:
        """Refuse a checkpoint or run file of a different run (OutputExists, naming the
        differing parameters); True if the run file is already complete."""
        if self.fingerprint is not None and self.kind is not None \
                and self.fingerprint != fingerprint:
            where = self.ckpt_path if self.kind == "checkpoint" else self.out_path
            raise OutputExists(where, f"{self.kind} {str(where)!r} is from a different run "
                               f"({_differences(self.params, params)})")
        if self.kind == "run file":
            say(f"{self.out_path}: the run is already complete")
            return True
        return False

    def finish(self, ds: xr.Dataset) -> xr.Dataset:
        """Write the complete run ``ds`` (atomically) and remove the checkpoint."""
        if self.out_path is not None:
            _write_run(ds, self.out_path)
        if self.ckpt_path is not None and self.ckpt_path.exists():
            self.ckpt_path.unlink()
        return ds


def plan_outputs(out, checkpoint, overwrite: bool, resume: bool, packing_path: str,
                 dt, sample_every, chunk_steps,
                 read_checkpoint: Callable[[Path], tuple[dict, str]] | None = None) -> tuple:
    """Before any work: ``chunk_steps`` checked, the outputs by the write policy
    (``run_outputs``) and what a resume continues from (``prior_run``). Returns
    (``Prior``, dt, sample_every): an unspecified dt / sample_every takes the stored
    value, so a resume does not depend on recomputing the default bit for bit."""
    if chunk_steps is not None and (not isinstance(chunk_steps, numbers.Integral)
                                    or chunk_steps < 1):
        raise InputError(f"chunk_steps = {chunk_steps!r}: must be an integer >= 1")
    out_path, ckpt_path = run_outputs(out, checkpoint, overwrite, resume, packing_path)
    params, fp, kind = prior_run(resume, out_path, ckpt_path,
                                 read_checkpoint or _read_checkpoint_params)
    if params is not None and kind is not None:
        dt = params.get("dt") if dt is None else dt
        sample_every = params.get("sample_every") if sample_every is None else sample_every
    return Prior(out_path, ckpt_path, params, fp, kind), dt, sample_every


def _read_checkpoint_params(path: Path) -> tuple[dict, str]:
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != CHECKPOINT_FORMAT:
                raise InputError(f"{str(path)!r} is not a granular-sound checkpoint")
            return json.loads(f.attrs["params"]), str(f.attrs["fingerprint"])
    except OSError as exc:
        raise InputError(f"checkpoint {str(path)!r} cannot be read: {exc}") from exc


def _load_checkpoint(path: Path, backend):
    with h5py.File(path, "r") as f:
        state = backend.new_state(int(f.attrs["step"]), np.array(f["q"]), np.array(f["vp"]),
                                  np.array(f["w"]), np.array(f["diss"]), np.array(f["pow_prev"]))
        records = np.array(f["records"])
        snaps = [(int(g.attrs["step"]), np.array(g["q"]), np.array(g["v"]))
                 for _, g in sorted(f["snapshots"].items(), key=lambda kv: int(kv[0]))]
    return state, records, snaps


# ------------------------------------------------------------------ the driver
def simulate(
    packing: Packing,
    state: PackingState | None,
    eps: float,
    modes: Iterable,
    t_max: float,
    dt: float | None = None,
    sample_every: int | None = None,
    amplitude: float = DEFAULT_AMPLITUDE,
    fixed_positions: bool = False,
    exclude_rattlers: bool = True,
    out: str | os.PathLike | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    backend="numba",
    snapshot_times: Sequence[float] = (),
    overwrite: bool = False,
    checkpoint_interval: float = 300.0,
    chunk_steps: int | None = None,
    observer: Callable[[dict], None] | None = None,
    packing_path: str = "",
    echo: Callable[[str], None] | None = None,
    integrator: str = "verlet",
    steps_per_period: float | None = None,
) -> xr.Dataset:
    """Integrate Eq. (1) for a block of standing waves (Eq. (3)) and record Eq. (5).

    ``integrator``: "verlet" (explicit, the fused kernels of ``backend``; dt below the
    stability limit) or "crank-nicolson" (implicit, ``dynamics.implicit``: any dt; the
    default dt gives ``steps_per_period`` steps (default 40) per period of the highest
    frequency the block carries, ``implicit.carried_frequency``, records at Nyquist
    >= 4 times it; runs on the CPU whatever ``backend``).

    modes: ``Mode`` objects or (k_index, pol, direction) tuples, advanced as one block.
    t_max, dt in t0 (dt None: the default rule of the module docstring); records every
    ``sample_every`` steps (None: Nyquist at 2 omega_max) up to t_max exactly: the default
    dt is shortened to make t_max a whole number of record intervals
    (:func:`fitted_timestep`); with a given dt, a t_max that is not one is refused
    (:func:`record_count`: an InputError gives the nearest accepted values). amplitude
    |A| in d0/t0. ``out``: the netCDF run file of docs/FORMATS.md (.nc, written
    atomically; an existing one is refused unless ``overwrite`` or ``resume``, and one that
    is the packing file ``packing_path`` always).
    The memory the run needs (records, state, snapshots) is checked before it starts.
    ``checkpoint`` (default ``out + ".ckpt"`` when ``out`` is given) is written every
    ``checkpoint_interval`` seconds; ``resume`` continues from it (InputError if it belongs
    to a different run). ``snapshot_times``: full velocity snapshots (t0, rounded to steps).
    ``observer(info)`` is called after every chunk of steps (info: step, n_steps, time,
    wall). ``chunk_steps`` fixes the steps per kernel call (results do not depend on it).
    Returns the run as an ``xarray.Dataset`` (the content of the run file).
    """
    say = echo or (lambda _msg: None)
    check_scheme(integrator)
    implicit = integrator == "crank-nicolson"
    validate_run_parameters(eps, t_max, dt, sample_every, amplitude, snapshot_times)
    if steps_per_period is not None and not _finite("steps_per_period", steps_per_period) >= 4:
        raise InputError(f"steps_per_period = {steps_per_period!r}: must be a number >= 4")
    be = get_backend(backend)
    modes = as_modes(modes)
    for m in modes:
        check_mode(m, packing.box, packing.n)
    prior, dt, sample_every = plan_outputs(out, checkpoint, overwrite, resume, packing_path,
                                           dt, sample_every, chunk_steps)
    out_path, ckpt_path = prior.out_path, prior.ckpt_path

    st = state if state is not None else analyse(packing)
    # NOTE: the disks in Morton order whatever the file's order (a packing made here already
    # is): the kernels' gathers stay local; every per-disk output maps back through op.active
    op = build_operator(packing, st, exclude_rattlers=exclude_rattlers, reorder=True)
    threads = _Threads(isinstance(backend, str) and be.name == "numba"
                       and kernels.use_parallel(op.n))
    with threads.lanczos(be, op):
        bounds = estimate_bounds(op, eps, be, positions=packing.positions[op.active])
    threads.auto = threads.auto and not implicit and chunk_steps is None
    lim = bounds.dt_limit
    fit_dt = dt is None
    k, pol_vec = mode_block(packing.box, modes)
    r0 = packing.positions[op.active]
    omega_c = carried_frequency(op, initial_velocities(r0, k, pol_vec, 1.0))
    fraction = stability_fraction(eps)  # Verlet's bound by accuracy
    if implicit:
        spp = run_steps_per_period(eps, omega_c, steps_per_period)
        if dt is None:
            dt = accurate_timestep(omega_c, spp)
        if sample_every is None:
            sample_every = accurate_sample_every(float(dt), omega_c)
        check_memory(factor_bytes_estimate(op.n), f"the sparse factorisation of the implicit "
                     f"step for {op.n} active disks")
        lim = math.inf
    else:
        dt = verlet_step(dt, bounds, omega_c, steps_per_period, fraction=fraction)
    dt = float(dt)
    if sample_every is None:
        sample_every = default_sample_every(dt, bounds.omega_max)
    sample_every = int(sample_every)
    interval = sample_every * dt
    n_snapshots = len(set(snapshot_times))
    need = run_bytes(packing.n, len(modes), t_max / interval + 1, n_snapshots)
    check_memory(need, f"a run of {len(modes)} modes on {packing.n} disks to t_max = "
                 f"{float(t_max):g} ({t_max / interval + 1:.3g} records of {interval:.4g} t0)")
    if fit_dt:  # the default step, shortened so that the run ends on t_max exactly
        dt = fitted_timestep(t_max, dt, sample_every)
    n_records = record_count(t_max, dt, sample_every)
    n_steps = (n_records - 1) * sample_every
    # a time between the last record and t_max is taken at the last step
    snap_steps = sorted({min(int(round(t / dt)), n_steps) for t in snapshot_times})
    description = IMPLICIT_INTEGRATOR if implicit else INTEGRATOR
    params = {
        "packing_id": packing.identity,
        "eps": float(eps),
        "dt": dt,
        "sample_every": sample_every,
        "n_steps": n_steps,
        "amplitude": float(amplitude),
        "modes": [[m.k_index, m.pol, m.direction] for m in modes],
        "fixed_positions": bool(fixed_positions),
        "exclude_rattlers": bool(exclude_rattlers),
        "snapshot_steps": snap_steps,
        "integrator": description,
    }
    fingerprint = _fingerprint(params)
    if prior.check(params, fingerprint, say):
        return open_run(out_path)

    active = op.active
    if implicit:
        integ = CrankNicolson(op, r0, eps, dt, k, fixed_positions)
    else:
        integ = Integrator(op, r0, eps, dt, k, fixed_positions, be)
    nb = len(modes)
    meta = packing.metadata
    spp_default = spp if implicit else steps_per_period or VERLET_STEPS_PER_PERIOD
    ctx = {
        "modes": modes, "k": k, "box": packing.box, "sample_every": sample_every, "dt": dt,
        "n_steps": n_steps, "t_max": float(t_max), "eps": float(eps),
        "amplitude": float(amplitude), "n_total": packing.n, "active": active,
        "exclude_rattlers": exclude_rattlers, "n_rattlers": st.n_rattlers,
        "fixed_positions": fixed_positions, "packing_path": str(packing_path),
        "packing_id": packing.identity, "packing_seed": int(meta.get("seed", -1)),
        "backend": "scipy" if implicit else be.name, "bounds": bounds,
        "fingerprint": fingerprint, "scheme": integrator, "integrator": description,
        "positions_all": packing.positions, "diameters": packing.diameters,
        "omega_c": omega_c,
        "dt_rule": (f"accuracy: {spp_default:.3g} steps per period of the carried frequency"
                    + ("" if implicit else f", <= {fraction:g} dt_limit")
                    if fit_dt else "given"),
    }
    records = np.zeros((n_records, kernels.N_REC_FIELDS, nb))
    if prior.kind == "checkpoint":
        sstate, old, snapshots = _load_checkpoint(ckpt_path, be)
        n_done = len(old)
        records[:n_done] = old
        say(f"resuming from {ckpt_path} at step {sstate.step} of {n_steps}")
    else:
        v0 = initial_velocities(r0, k, pol_vec, amplitude)
        sstate, records[0] = integ.start(v0)
        n_done = 1
        snapshots = [(0, np.zeros_like(v0), v0.copy())] if 0 in snap_steps else []
    fitted = ", by accuracy, fitted to t_max" if fit_dt else ""
    say(f"eps = {eps:g}, {integrator}, {nb} modes, N_active = {op.n}, dt = {dt:.5g}{fitted} (limit "
        f"{lim:.4g}, omega_max = {bounds.omega_max:.4g}), {n_steps} steps, record every "
        f"{sample_every}, last record at t = {n_steps * dt:.6g}")

    def dataset(complete: bool) -> xr.Dataset:
        ds = _run_dataset(records, buf.n_done, ctx, buf.snapshots, complete, sstate.step)
        ds.attrs["run_parameters"] = json.dumps(params, sort_keys=True)
        return ds

    def save_checkpoint() -> None:
        _save_checkpoint(ckpt_path, sstate, be, records, buf.n_done, buf.snapshots, params,
                         fingerprint)
        if out_path is not None:
            _write_run(dataset(False), out_path)

    buf = RunBuffers(records, n_done, snapshots)

    def diverged(step: int) -> str:
        if implicit:
            return (f"the implicit solve gave non-finite velocities by step {step} "
                    f"(dt = {dt:.4g}): S = I + h B/2 + h^2 D/4 is not positive definite "
                    "to working precision; the last checkpoint is kept")
        return (f"the integration diverged at step {step} (dt = {dt:.4g}, "
                f"estimated limit {lim:.4g}): use a smaller dt")

    drive(integ, sstate, buf, n_steps=n_steps, sample_every=sample_every, dt=dt,
          snap_steps=snap_steps, threads=threads, chunk_steps=chunk_steps,
          checkpoint_interval=checkpoint_interval,
          save_checkpoint=save_checkpoint if ckpt_path is not None else None,
          progress=progress, label=f"eps={eps:g} nb={nb}", observer=observer,
          diverged=diverged, to_host=be.to_host, say=say)
    return prior.finish(dataset(True))
