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
from typing import TYPE_CHECKING

import numpy as np

from granular_sound.dynamics import kernels
from granular_sound.dynamics.backends import get_backend
from granular_sound.dynamics.contact_law import (
    _P_F2,
    _P_KE,
    _P_PE,
    _P_POW,
    _P_UXI,
    _P_UXR,
    _P_UYI,
    _P_UYR,
)
from granular_sound.dynamics.implicit_kernels import cn_products, cn_update
from granular_sound.dynamics.state import StepState
from granular_sound.errors import ComputationError, InputError
from granular_sound.operators.contact_operator import ContactOperator
from granular_sound.operators.products import apply_d

if TYPE_CHECKING:
    import scipy.sparse as sp

__all__ = ["CrankNicolson", "STEPS_PER_PERIOD", "MIN_DECAY", "carried_frequency",
           "accurate_timestep", "accurate_sample_every", "choose_integrator",
           "factor_bytes_estimate", "implicit_steps_per_period", "run_steps_per_period"]

STEPS_PER_PERIOD = 30
"""Default accuracy target: steps per period of the highest frequency a block carries. The
raw frequency error of one mode is then (Omega dt)^2 / 12 = 3.7e-3 relative; the analysis
maps the records back to Eq. (1) pole by pole (``analysis.integrator_map.unmap_vaf``),
exactly for a sum of modes, and what is left of a disordered packing's line is below 1e-4
in Omega and 1e-3 in Gamma (tests/test_step_accuracy.py, BENCHMARKS.md)."""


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


MIN_DECAY = 1.0
"""The least decay, over one period of the block's L mode, of the weight that
Crank-Nicolson cannot map. A standing wave puts part of its weight on modes far above its
own frequency; those with Omega h > 2 the scheme carries at frequencies compressed towards
its Nyquist frequency pi / h, too many and too close to resolve as poles, so
``analysis.integrator_map.unmap_vaf`` leaves them as recorded, where they bias the fitted
Gamma unless they have died out. They lie above Omega_k = 2 / h = s Omega_L / pi (s steps
per L period) and decay at least at Gamma(Omega_k) = eps Omega_k^2 / 2 (B ~ eps D on the
normal part), so over one L period P = 2 pi / Omega_L by the exponent
X = Gamma(Omega_k) P = eps s^2 Omega_L / pi. Measured against fine Verlet
(``benchmarks/verify_steps.py``, BENCHMARKS.md 4c): every block with X >= 0.77 meets the fit
goals (N = 4096 and 65536, eps 0.02-1), every one with X <= 0.69 misses them (eps 0.02 at
N = 65536, k index 2, 30 steps per period, X = 0.31: Gamma off by 4.9e-3); at eps = 0
nothing decays and the bias grows as Omega_L falls (N = 65536, k index 2: 1.2e-3).
``implicit_steps_per_period`` asks X >= 1."""


def implicit_steps_per_period(eps: float, omega: float) -> float:
    """Crank-Nicolson's steps per period of ``omega`` (the block's L frequency, 1/t0) at
    damping ``eps``: STEPS_PER_PERIOD, or more where the weight the map cannot restore would
    not decay by e^-MIN_DECAY within one period, s = sqrt(pi MIN_DECAY / (eps omega));
    infinite at eps = 0, where it never decays (the study takes Verlet there)."""
    if not (np.isfinite(omega) and omega > 0):
        raise InputError(f"frequency {omega!r}: must be a finite number > 0")
    if not (np.isfinite(eps) and eps >= 0):
        raise InputError(f"eps = {eps!r}: must be a finite number >= 0")
    if eps == 0:
        return float("inf")
    return max(float(STEPS_PER_PERIOD), float(np.sqrt(np.pi * MIN_DECAY / (eps * omega))))


def run_steps_per_period(eps: float, omega: float, steps_per_period: float | None = None
                         ) -> float:
    """The steps per period of ``omega`` (the run's L frequency, 1/t0) a Crank-Nicolson run
    at damping ``eps`` takes: ``steps_per_period`` if given, else
    ``implicit_steps_per_period``; at eps = 0, where that rule allows no step,
    STEPS_PER_PERIOD (a run asked for there, with the bias ``MIN_DECAY`` describes). The
    step is ``accurate_timestep(omega, run_steps_per_period(...))``."""
    s = steps_per_period or implicit_steps_per_period(eps, omega)
    return float(s) if np.isfinite(s) else float(STEPS_PER_PERIOD)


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
    fill-reducing ordering). CHOLMOD (the default solver): c = 60 B, against what it holds
    after factorising 47, 155, 513 MiB at N = 2^14, 2^16, 2^18 (estimate 60, 159, 602 MiB;
    ``benchmarks/bench_implicit.py``); 5.6 GB at 2^21, where a whole Crank-Nicolson run of
    four modes (packing, operator, D and B, this factorisation and its solves) peaked at
    8.6 GB (BENCHMARKS.md 6). SuperLU (minimum degree, no supernodes): c = 360 B."""
    n2 = 2 * max(int(n_active), 2)
    c = 360 if (solver or default_solver()) == "superlu" else 60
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

    def solve_into(self, b: np.ndarray, x: np.ndarray) -> None:
        """x = S^-1 b for C-contiguous b, x [2n, nb] (x written in place)."""
        self._f.solve(b, x)


class _SuperLU:
    """S = L U by SuperLU (scipy) without pivoting, S being symmetric positive definite:
    a symmetric ordering, 30x faster to factor and 8x faster to solve than partial pivoting
    at N = 2^14. ``solve(b)``, ``solve_into(b, x)`` as ``_Cholmod``."""

    def __init__(self, s: sp.csr_matrix):
        from scipy.sparse.linalg import splu

        self._f = splu(s.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options={"SymmetricMode": True})

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._f.solve(np.asarray(b, dtype=np.float64))

    def solve_into(self, b: np.ndarray, x: np.ndarray) -> None:
        x[...] = self._f.solve(b)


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
        self._kx = np.ascontiguousarray(self.k[:, 0])
        self._ky = np.ascontiguousarray(self.k[:, 1])
        self.fixed = bool(fixed_positions)
        self.backend = get_backend("numba")
        self.r0 = np.ascontiguousarray(positions, dtype=np.float64)
        # scipy.sparse only here: a Verlet run imports none of it (0.2-0.4 s at start-up)
        import scipy.sparse as sp

        from granular_sound.operators.matrices import BlockPattern, damping_matrix, hessian_matrix

        pattern = BlockPattern.of(op)
        # the products D q, D v, B v of every step are matrix-free
        # (``implicit_kernels.cn_products``); the sparse D and B only build S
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
                self.lu = _SuperLU(eye + c)
        except (RuntimeError, ValueError) as exc:  # a factor that is not positive definite
            raise ComputationError(f"the factorisation of S = I + h B/2 + h^2 D/4 failed "
                                   f"(dt = {h}): {exc}") from exc

    def _buffers(self, nb: int) -> None:
        """Work arrays of a block of nb vectors: the solve's output (then v_m), the right
        side, B v, the phase table of the records and the kernels' partial sums."""
        if getattr(self, "_nb", None) == nb:
            return
        n = self.op.n
        self._nb = nb
        self._x = np.zeros((n, 2, nb))
        self._rhs = np.zeros((n, 2, nb))
        self._bv = np.zeros((n, 2, nb))
        self._ph = self.backend.phases(self.data, self.k)
        self._part = np.empty((kernels.n_chunks(n), kernels.N_REC_FIELDS, nb))
        self._sums = np.empty((kernels.N_REC_FIELDS, nb))
        self._pw = np.empty(nb)
        self._key = None
        self._parallel = kernels.use_parallel(n)

    def _pass(self, q, v, with_work: bool, rec: bool) -> np.ndarray:
        """``implicit_kernels.cn_products`` of the state (q, v): rhs and B v into the work
        arrays; returns the sums [8, nb] (v_m.B v from the v_m in ``_x`` if
        ``with_work``)."""
        d = self.data
        cn_products(d.offsets, d.neighbors, d.nx, d.ny, d.a, self.eps, self.dt, q, v,
                    self._x, self._rhs, self._bv, self._ph[0], self._ph[1], self._kx,
                    self._ky, self.fixed, with_work, rec, self._parallel, self._part,
                    self._sums)
        return self._sums

    def _record(self, sums: np.ndarray, diss: np.ndarray) -> np.ndarray:
        """One record [8, nb] (``kernels.REC_FIELDS``) from the sums of a recording pass."""
        kn = np.linalg.norm(self.k, axis=1)
        khx, khy = self.k[:, 0] / kn, self.k[:, 1] / kn
        uxr, uxi, uyr, uyi = sums[_P_UXR], sums[_P_UXI], sums[_P_UYR], sums[_P_UYI]
        rec = np.empty((kernels.N_REC_FIELDS, sums.shape[1]))
        rec[kernels.REC_UL_RE] = uxr * khx + uyr * khy
        rec[kernels.REC_UL_IM] = uxi * khx + uyi * khy
        rec[kernels.REC_UT_RE] = -uxr * khy + uyr * khx
        rec[kernels.REC_UT_IM] = -uxi * khy + uyi * khx
        rec[kernels.REC_KE] = sums[_P_KE]
        rec[kernels.REC_PE] = sums[_P_PE]
        rec[kernels.REC_F2] = sums[_P_F2]
        rec[kernels.REC_W] = diss
        return rec

    # -------------------------------------------- the integrator protocol of simulate()
    name = "crank-nicolson"

    def start(self, v0) -> tuple[StepState, np.ndarray]:
        """The state after step 0 (q = 0, v = v0 [n, 2, nb]) and the record of t = 0."""
        v0 = np.asarray(v0, dtype=np.float64)
        nb = v0.shape[2]
        self._buffers(nb)
        v = np.ascontiguousarray(v0).copy()
        q = np.zeros_like(v)
        state = StepState(0, q, v, np.zeros((1, 2, nb)), np.zeros(nb), np.zeros(nb))
        rec = self._record(self._pass(q, v, False, True), state.diss)
        self._key = (state, 0, q, v)
        return state, rec

    def advance(self, state: StepState, n_steps: int, sample_every: int,
                snap_step: int = -1):
        """Advance ``state`` (q = state.q, v = state.vp, work = state.diss) in place by
        ``n_steps``; returns (records of the sampled steps in (step, step + n_steps], index
        of the first of them, (q, v) at ``snap_step`` or None), as ``Integrator.advance``.

        Per step: one solve with S, ``cn_update`` and one contact pass (``cn_products``,
        which also gives the next step's right side). A call that does not continue the
        state of the previous one (a resumed state) starts with the pass of its state."""
        n = self.op.n
        nb = state.q.shape[2]
        self._buffers(nb)
        state.q = np.ascontiguousarray(state.q, dtype=np.float64)
        state.vp = np.ascontiguousarray(state.vp, dtype=np.float64)
        if not self._continues(state):
            self._pass(state.q, state.vp, False, False)
        s = int(sample_every)
        first = state.step // s + 1
        last = (state.step + int(n_steps)) // s
        records = np.zeros((max(0, last - first + 1), kernels.N_REC_FIELDS, nb))
        snap = None
        h = self.dt
        damped = self.eps > 0
        q = state.q
        for p in range(state.step + 1, state.step + int(n_steps) + 1):
            self.lu.solve_into(self._rhs.reshape(2 * n, nb), self._x.reshape(2 * n, nb))
            v, x = state.vp, self._x
            cn_update(h, q, v, x, self._bv, damped, self._parallel, self._part, self._pw)
            state.vp, self._x = x, v  # v_{p+1}; the work array holds v_m
            rec = p % s == 0
            sums = self._pass(q, state.vp, damped, rec)
            if damped:
                state.diss += (0.5 * h) * (self._pw + sums[_P_POW])
            if rec:
                records[p // s - first] = self._record(sums, state.diss)
            if p == snap_step:
                snap = (q.copy(), state.vp.copy())
        state.step += int(n_steps)
        self._key = (state, state.step, state.q, state.vp)
        return records, first, snap

    def _continues(self, state: StepState) -> bool:
        """Whether the work arrays hold the products of ``state`` as the last call left it."""
        key = self._key
        return (key is not None and key[0] is state and key[1] == state.step
                and key[2] is state.q and key[3] is state.vp)

    def run(self, v0: np.ndarray, n_steps: int, sample_every: int) -> np.ndarray:
        """Records [n_steps // sample_every + 1, 8, nb] from q = 0, v = v0 [n, 2, nb]."""
        if int(n_steps) < 0 or int(sample_every) < 1:
            raise InputError(f"n_steps = {n_steps!r}, sample_every = {sample_every!r}: need "
                             "n_steps >= 0 and sample_every >= 1")
        state, rec0 = self.start(v0)
        recs, _, _ = self.advance(state, n_steps, sample_every)
        return np.concatenate([rec0[None], recs])
