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
longer than velocity Verlet's. The price is one sparse LU factorisation of S per
(packing, eps, h) (SuperLU through scipy, fill-reducing ordering of S + S^T), reused for
every step and every column of the block.

Records are those of the explicit integrator (``kernels.REC_FIELDS``): u_L, u_T of Eq. (5)
with r_i(t) = r_i(0) + u_i(t) (or r_i(0) with ``fixed_positions``), the kinetic and
potential energies, |F|^2 with F = -D q - B v, and the dissipated work summed as above.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from granular_sound.dynamics import kernels
from granular_sound.dynamics.backends import get_backend
from granular_sound.errors import ComputationError, InputError
from granular_sound.operators.contact_operator import ContactOperator
from granular_sound.operators.matrices import BlockPattern, damping_matrix, hessian_matrix

__all__ = ["CrankNicolson"]


class CrankNicolson:
    """The trapezoidal-rule propagator of Eq. (1) on one contact operator.

    ``op``: the contact operator (its n active disks); ``positions`` [n, 2] their reference
    positions r_i(0) (d0); ``eps`` = eta_n; ``dt`` the step (t0, any value > 0); ``k`` [nb, 2]
    the wave vector of each column's record. ``run(v0, n_steps, sample_every)`` integrates
    a block v0 [n, 2, nb] from q = 0 and returns the records [n_rec, 8, nb] of steps
    0, sample_every, 2 sample_every, ... <= n_steps.
    """

    def __init__(self, op: ContactOperator, positions: np.ndarray, eps: float, dt: float,
                 k: np.ndarray, fixed_positions: bool = False):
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
        self.D = hessian_matrix(op, pattern)
        self.B = damping_matrix(op, self.eps, pattern)
        h = self.dt
        eye = sp.identity(2 * op.n, format="csr")
        c = 0.5 * h * self.B + 0.25 * h * h * self.D
        self.R = (eye - c).tocsr()
        try:
            self.lu = splu((eye + c).tocsc(), permc_spec="MMD_AT_PLUS_A")
        except RuntimeError as exc:  # SuperLU: a singular factor
            raise ComputationError(f"the factorisation of S = I + h B/2 + h^2 D/4 failed "
                                   f"(dt = {h}): {exc}") from exc

    def _record(self, q, v, diss) -> np.ndarray:
        """One record [8, nb] of the state q, v [2n, nb] and the work ``diss`` [nb]."""
        n = self.op.n
        nb = q.shape[1]
        q3 = np.ascontiguousarray(q.reshape(n, 2, nb))
        v3 = np.ascontiguousarray(v.reshape(n, 2, nb))
        u = self.backend.fourier(self.r0, q3, v3, self.k, self.fixed)
        kn = np.linalg.norm(self.k, axis=1)
        khx, khy = self.k[:, 0] / kn, self.k[:, 1] / kn
        ul = u[0] * khx + u[1] * khy
        ut = -u[0] * khy + u[1] * khx
        dq = self.D @ q
        force = -dq - self.B @ v
        rec = np.empty((kernels.N_REC_FIELDS, nb))
        rec[kernels.REC_UL_RE], rec[kernels.REC_UL_IM] = ul.real, ul.imag
        rec[kernels.REC_UT_RE], rec[kernels.REC_UT_IM] = ut.real, ut.imag
        rec[kernels.REC_KE] = 0.5 * np.einsum("ib,ib->b", v, v)
        rec[kernels.REC_PE] = 0.5 * np.einsum("ib,ib->b", q, dq)
        rec[kernels.REC_F2] = np.einsum("ib,ib->b", force, force)
        rec[kernels.REC_W] = diss
        return rec

    def run(self, v0: np.ndarray, n_steps: int, sample_every: int) -> np.ndarray:
        """Records [n_steps // sample_every + 1, 8, nb] from q = 0, v = v0 [n, 2, nb]."""
        if int(n_steps) < 0 or int(sample_every) < 1:
            raise InputError(f"n_steps = {n_steps!r}, sample_every = {sample_every!r}: need "
                             "n_steps >= 0 and sample_every >= 1")
        n = self.op.n
        v0 = np.asarray(v0, dtype=np.float64)
        nb = v0.shape[2]
        v = v0.reshape(2 * n, nb).copy()
        q = np.zeros_like(v)
        diss = np.zeros(nb)
        h = self.dt
        records = [self._record(q, v, diss)]
        for p in range(1, int(n_steps) + 1):
            v_new = self.lu.solve(self.R @ v - h * (self.D @ q))
            vm = 0.5 * (v + v_new)
            q += h * vm
            diss += h * np.einsum("ib,ib->b", vm, self.B @ vm)
            v = v_new
            if p % sample_every == 0:
                if not np.isfinite(v).all():
                    raise ComputationError(f"the implicit solve gave non-finite velocities at "
                                           f"step {p} (dt = {h})")
                records.append(self._record(q, v, diss))
        return np.array(records)
