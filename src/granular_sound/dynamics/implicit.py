"""Eq. (1) by the implicit trapezoidal rule (Crank-Nicolson), for the longest waves.

With m = 1 and y = (q, v), Eq. (1) is y' = A y, A = [[0, I], [-D, -B]]; the trapezoidal
rule (1 - h A/2) y_{p+1} = (1 + h A/2) y_p eliminates to one symmetric positive definite
solve per step,

    S v_{p+1} = R v_p - h D q_p,   S = I + (h/2) B + (h^2/4) D,   R = I - (h/2) B - (h^2/4) D,
    q_{p+1}   = q_p + (h/2) (v_p + v_{p+1}).

It is A-stable (any h), second order, conserves E = |v|^2/2 + q.D q/2 exactly at eps = 0,
and at eps > 0 dissipates exactly E_p - E_{p+1} = h v_m.B v_m with v_m = (v_p + v_{p+1})/2.
A mode of frequency Omega is carried with the poles of (2/h) artanh(h A/2)
(``dynamics.schemes``), so h is set by the accuracy wanted at the frequencies a run carries,
not by the packing's highest frequency: at the lowest wave numbers a step tens of times
longer than velocity Verlet's. The price is one sparse Cholesky factorisation of S per
(packing, eps, h) (CHOLMOD through cholespy; SuperLU through scipy without pivoting, S
being positive definite, where cholespy is not installed), reused for every step and every
column of the block.

Records are those of the explicit integrator (``kernels.REC_FIELDS``): u_L, u_T of Eq. (5)
with r_i(t) = r_i(0) + u_i(t) (or r_i(0) with ``fixed_positions``), the kinetic and
potential energies, |F|^2 with F = -D q - B v, and the dissipated work summed as above.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from granular_sound.dynamics import kernels
from granular_sound.dynamics.backends import get_backend
from granular_sound.dynamics.state import StepState
from granular_sound.errors import ComputationError, InputError
from granular_sound.operators.contact_operator import ContactOperator
from granular_sound.operators.matrices import BlockPattern, damping_matrix, hessian_matrix
from granular_sound.operators.products import apply_d

__all__ = ["CrankNicolson", "STEPS_PER_PERIOD", "carried_frequency", "accurate_timestep",
           "accurate_sample_every", "choose_integrator", "factor_bytes_estimate"]

STEPS_PER_PERIOD = 60
"""Default accuracy target: steps per period of the highest frequency a block carries. The
raw frequency error of one mode is then (Omega dt)^2 / 12 = 9e-4 relative, which the
analysis maps back exactly (``analysis.integrator_map``); what is left, from the spread of
the band around Omega, is below 1e-4 in Omega and 1e-3 in Gamma
(tests/test_step_accuracy.py)."""


def carried_frequency(op: ContactOperator, v0: np.ndarray) -> float:
    """The highest rms frequency sqrt(v.D v / v.v) over the columns of a block v0 [n, 2, nb]:
    the frequency around which a standing wave's weight over the normal modes lies (1/t0)."""
    n, _, nb = v0.shape
    v = np.asarray(v0, dtype=np.float64).reshape(2 * n, nb)
    dv = apply_d(op, np.ascontiguousarray(v0, dtype=np.float64)).reshape(2 * n, nb)
    rq = np.einsum("ib,ib->b", v, dv) / np.einsum("ib,ib->b", v, v)
    return float(np.sqrt(np.max(rq)))


def accurate_timestep(omega: float, steps_per_period: float = STEPS_PER_PERIOD) -> float:
    """dt = 2 pi / (steps_per_period omega), rounded down to 3 significant digits (t0)."""
    if not (np.isfinite(omega) and omega > 0):
        raise InputError(f"carried frequency {omega!r}: must be a finite number > 0")
    if not (np.isfinite(steps_per_period) and steps_per_period >= 4):
        raise InputError(f"steps per period = {steps_per_period!r}: must be a number >= 4")
    dt = 2 * np.pi / (steps_per_period * omega)
    e = int(np.floor(np.log10(dt)))
    return float(f"{int(np.floor(dt / 10.0 ** (e - 2) * (1 + 1e-12)))}e{e - 2}")


def accurate_sample_every(dt: float, omega: float) -> int:
    """Steps between records of an implicit run: Nyquist frequency >= 4 omega."""
    return max(1, int(np.floor(np.pi / (4.0 * omega * dt) + 1e-9)))


# The fallback cost model of choose_integrator (no measured model given), from `python
# benchmarks/bench_implicit.py --sizes 14 16 18 --blocks 1 4` (2 vCPU Xeon, CHOLMOD): an
# implicit step costs 25-50 explicit ones of the same block, the factorisation 1500 (2^14)
# to 9000 (2^18) of them.
IMPLICIT_STEP_COST = 50.0
FACTOR_COST_2E18 = 9000.0


def choose_integrator(n: int, n_explicit: int, n_implicit: int, costs=None, *, nb: int = 4,
                      eps: float = 0.0, sample_every: int = 1) -> str:
    """"crank-nicolson" when the implicit run (its factorisation and ``n_implicit`` steps)
    costs less than the explicit run of ``n_explicit`` steps, else "verlet".

    ``costs``: a measured cost model (``study.costs.CostModel``: anything with
    ``explicit_seconds(n, nb, eps, n_steps, n_records)`` and ``implicit_seconds(n, nb,
    n_steps)``) for a block of ``nb`` vectors at ``eps``, the explicit run recording every
    ``sample_every`` steps; None: the fixed model above (an implicit step costs
    IMPLICIT_STEP_COST explicit steps, the factorisation FACTOR_COST_2E18 (n / 2^18)^0.8).
    Deterministic: a function of the nominal size ``n``, the step counts and the model's
    numbers alone, so every sample of a study given one model chooses alike."""
    if costs is not None:
        explicit = costs.explicit_seconds(n, nb, eps, int(n_explicit),
                                          int(n_explicit) // max(1, int(sample_every)))
        implicit = costs.implicit_seconds(n, nb, int(n_implicit))
        return "crank-nicolson" if implicit < explicit else "verlet"
    factor = FACTOR_COST_2E18 * (max(int(n), 1) / 2**18) ** 0.8
    implicit = IMPLICIT_STEP_COST * int(n_implicit) + factor
    return "crank-nicolson" if implicit < int(n_explicit) else "verlet"


def factor_bytes_estimate(n_active: int, solver: str | None = None) -> int:
    """Bytes the factorisation of S needs for n active disks, for the memory check before
    work: c n2 log2(n2) + 32 MiB with n2 = 2 n (the fill of a 2D contact network under a
    fill-reducing ordering). CHOLMOD (the default solver): c = 90 B, against what it holds
    after factorising 47, 155, 513 MiB at N = 2^14, 2^16, 2^18 (estimate 74, 223, 885 MiB;
    ``benchmarks/bench_implicit.py``), the margin for the factorisation's own peak; 8.3 GB
    at 2^21. SuperLU (minimum degree, no supernodes): c = 360 B."""
    n2 = 2 * max(int(n_active), 2)
    c = 360 if (solver or default_solver()) == "superlu" else 90
    return int(c * n2 * np.log2(n2)) + 32 * 2**20


SOLVERS = ("cholmod", "superlu")


def default_solver() -> str:
    """"cholmod" when cholespy is installed (a supernodal Cholesky: at N = 2^14 8x faster
    to factor and 8-16x faster to solve than SuperLU, BENCHMARKS.md), else "superlu"."""
    return "cholmod" if importlib.util.find_spec("cholespy") is not None else "superlu"


class _Cholmod:
    """S = L L^T by CHOLMOD (cholespy); ``solve(b)`` for b [2n] or [2n, nb]."""

    def __init__(self, s: sp.csr_matrix):
        import cholespy

        s = s.tocsr()
        self._f = cholespy.CholeskySolverD(s.shape[0], s.indptr.astype(np.int32),
                                           s.indices.astype(np.int32),
                                           np.ascontiguousarray(s.data), cholespy.MatrixType.CSR)

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(b, dtype=np.float64)
        x = np.empty_like(b)
        self._f.solve(b, x)
        return x


class CrankNicolson:
    """The trapezoidal-rule propagator of Eq. (1) on one contact operator.

    ``op``: the contact operator (its n active disks); ``positions`` [n, 2] their reference
    positions r_i(0) (d0); ``eps`` = eta_n; ``dt`` the step (t0, any value > 0); ``k`` [nb, 2]
    the wave vector of each column's record. ``run(v0, n_steps, sample_every)`` integrates
    a block v0 [n, 2, nb] from q = 0 and returns the records [n_rec, 8, nb] of steps
    0, sample_every, 2 sample_every, ... <= n_steps.
    """

    def __init__(self, op: ContactOperator, positions: np.ndarray, eps: float, dt: float,
                 k: np.ndarray, fixed_positions: bool = False, solver: str | None = None):
        if not (np.isfinite(dt) and dt > 0):
            raise InputError(f"time step dt = {dt!r}: must be a finite number > 0")
        if not (np.isfinite(eps) and eps >= 0):
            raise InputError(f"eps = {eps!r}: must be a finite number >= 0")
        self.op, self.eps, self.dt = op, float(eps), float(dt)
        self.k = np.ascontiguousarray(np.atleast_2d(k), dtype=np.float64)
        self.fixed = bool(fixed_positions)
        self.backend = get_backend("numba")
        self.r0 = np.ascontiguousarray(positions, dtype=np.float64)
        pattern = BlockPattern.of(op)
        # the products D q, B v of every step are the matrix-free kernels of the explicit
        # integrator (products.force_block); the sparse D and B only build S
        self.data = self.backend.prepare(op, self.r0)
        h = self.dt
        eye = sp.identity(2 * op.n, format="csr")
        c = 0.5 * h * damping_matrix(op, self.eps, pattern) + 0.25 * h * h * hessian_matrix(
            op, pattern)
        self.solver = solver or default_solver()
        if self.solver not in SOLVERS:
            raise InputError(f"solver {self.solver!r}: accepted are {', '.join(SOLVERS)}")
        try:
            if self.solver == "cholmod":
                self.lu = _Cholmod(eye + c)
            else:
                # S is symmetric positive definite: no pivoting, a symmetric ordering (30x
                # faster to factor, 8x faster to solve than partial pivoting at N = 2^14)
                self.lu = splu((eye + c).tocsc(), permc_spec="MMD_AT_PLUS_A",
                               diag_pivot_thresh=0.0, options={"SymmetricMode": True})
        except (RuntimeError, ValueError) as exc:  # a factor that is not positive definite
            raise ComputationError(f"the factorisation of S = I + h B/2 + h^2 D/4 failed "
                                   f"(dt = {h}): {exc}") from exc

    def _force(self, q: np.ndarray, v: np.ndarray, eta: float) -> np.ndarray:
        """-(D q) - eta (B / eta_n) v [2n, nb] for q, v [2n, nb] (one contact pass)."""
        n = self.op.n
        nb = q.shape[1]
        out = self.backend.force(self.data, eta, np.ascontiguousarray(q).reshape(n, 2, nb),
                                 np.ascontiguousarray(v).reshape(n, 2, nb))
        return out.reshape(2 * n, nb)

    def _record(self, q, v, dq, bv, diss) -> np.ndarray:
        """One record [8, nb] of the state q, v [2n, nb] with its products dq = D q and
        bv = B v, and the work ``diss`` [nb]."""
        n = self.op.n
        nb = q.shape[1]
        q3 = np.ascontiguousarray(q.reshape(n, 2, nb))
        v3 = np.ascontiguousarray(v.reshape(n, 2, nb))
        u = self.backend.fourier(self.r0, q3, v3, self.k, self.fixed)
        kn = np.linalg.norm(self.k, axis=1)
        khx, khy = self.k[:, 0] / kn, self.k[:, 1] / kn
        ul = u[0] * khx + u[1] * khy
        ut = -u[0] * khy + u[1] * khx
        force = -dq - bv
        rec = np.empty((kernels.N_REC_FIELDS, nb))
        rec[kernels.REC_UL_RE], rec[kernels.REC_UL_IM] = ul.real, ul.imag
        rec[kernels.REC_UT_RE], rec[kernels.REC_UT_IM] = ut.real, ut.imag
        rec[kernels.REC_KE] = 0.5 * np.einsum("ib,ib->b", v, v)
        rec[kernels.REC_PE] = 0.5 * np.einsum("ib,ib->b", q, dq)
        rec[kernels.REC_F2] = np.einsum("ib,ib->b", force, force)
        rec[kernels.REC_W] = diss
        return rec

    def _products(self, q, v) -> tuple[np.ndarray, np.ndarray]:
        """(D q, B v), each [2n, nb]."""
        dq = -self._force(q, np.zeros_like(v), 0.0)
        bv = -self._force(np.zeros_like(q), v, self.eps) if self.eps > 0 else np.zeros_like(v)
        return dq, bv

    # -------------------------------------------- the integrator protocol of simulate()
    name = "crank-nicolson"

    def start(self, v0) -> tuple[StepState, np.ndarray]:
        """The state after step 0 (q = 0, v = v0 [n, 2, nb]) and the record of t = 0."""
        v0 = np.asarray(v0, dtype=np.float64)
        nb = v0.shape[2]
        v = v0.reshape(2 * self.op.n, nb).copy()
        q = np.zeros_like(v)
        state = StepState(0, q.reshape(v0.shape), v.reshape(v0.shape), np.zeros((1, 2, nb)),
                          np.zeros(nb), np.zeros(nb))
        return state, self._record(q, v, *self._products(q, v), state.diss)

    def advance(self, state: StepState, n_steps: int, sample_every: int,
                snap_step: int = -1):
        """Advance ``state`` (q = state.q, v = state.vp, work = state.diss) in place by
        ``n_steps``; returns (records of the sampled steps in (step, step + n_steps], index
        of the first of them, (q, v) at ``snap_step`` or None), as ``Integrator.advance``."""
        n = self.op.n
        nb = state.q.shape[2]
        q = state.q.reshape(2 * n, nb)
        v = state.vp.reshape(2 * n, nb)
        s = int(sample_every)
        first = state.step // s + 1
        recs, snap = [], None
        h = self.dt
        zeros = np.zeros_like(v)
        bv = -self._force(zeros, v, self.eps) if self.eps > 0 else zeros
        for p in range(state.step + 1, state.step + int(n_steps) + 1):
            # R v - h D q = v - D (h q + h^2/4 v) - (h/2) B v: one contact pass
            v_new = self.lu.solve(v + self._force(h * q + (0.25 * h * h) * v, (0.5 * h) * v,
                                                  self.eps))
            vm = 0.5 * (v + v_new)
            q += h * vm
            bv_new = -self._force(zeros, v_new, self.eps) if self.eps > 0 else zeros
            # E_p - E_{p+1} = h vm.B vm exactly, with B vm = (B v_p + B v_{p+1}) / 2
            state.diss += h * np.einsum("ib,ib->b", vm, 0.5 * (bv + bv_new))
            v[:] = v_new
            bv = bv_new
            if p % s == 0:
                dq = -self._force(q, zeros, 0.0)
                recs.append(self._record(q, v, dq, bv, state.diss))
            if p == snap_step:
                snap = (q.reshape(n, 2, nb).copy(), v.reshape(n, 2, nb).copy())
        state.step += int(n_steps)
        records = np.array(recs) if recs else np.zeros((0, kernels.N_REC_FIELDS, nb))
        return records, first, snap

    def run(self, v0: np.ndarray, n_steps: int, sample_every: int) -> np.ndarray:
        """Records [n_steps // sample_every + 1, 8, nb] from q = 0, v = v0 [n, 2, nb]."""
        if int(n_steps) < 0 or int(sample_every) < 1:
            raise InputError(f"n_steps = {n_steps!r}, sample_every = {sample_every!r}: need "
                             "n_steps >= 0 and sample_every >= 1")
        state, rec0 = self.start(v0)
        recs, _, _ = self.advance(state, n_steps, sample_every)
        return np.concatenate([rec0[None], recs])
