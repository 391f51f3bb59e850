"""The state and the host record of the integrators of disks with rotations, shared by the
CPU integrator (``dynamics.rotations``) and the JAX one (``dynamics.rotations_jax``).

A record holds the fields of ``kernels.REC_FIELDS`` (the Fourier velocities u_L, u_T of
Eq. (5), the kinetic and potential energies, the whole force's |F|^2_M), then the real and
imaginary parts of the rotational Fourier velocity u_R(k, t) = sum_i theta_dot_i(t)
exp(-i k . r_i(t)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from granular_sound.dynamics import kernels
from granular_sound.errors import InputError
from granular_sound.operators.frictional import RotationalOperator

# Fields of one record: kernels.REC_FIELDS, then the rotational Fourier velocity.
REC_UR_RE, REC_UR_IM = kernels.N_REC_FIELDS, kernels.N_REC_FIELDS + 1
N_REC_FIELDS = kernels.N_REC_FIELDS + 2


@dataclass
class RotationalState:
    """The integrator state after ``step`` completed steps: q = q_p, vp = vp_p,
    w = w_{p-1/2} for p = step + 1 (views [n, 3, nb] into the doubled force blocks);
    ``diss`` [nb] the dissipated work so far, ``pow_prev`` [nb] the last power vp.B vp."""

    step: int
    q: np.ndarray
    vp: np.ndarray
    w: np.ndarray
    diss: np.ndarray
    pow_prev: np.ndarray


class FrictionalBase:
    """What the integrators of both backends share: the parameters, the masses and the host
    ``record`` of a state (used for t = 0 on both, for every record on numba)."""

    def __init__(self, rop: RotationalOperator, positions: np.ndarray, eps: float, kt: float,
                 etat: float, dt: float, k: np.ndarray, fixed_positions: bool = False):
        self.rop = rop
        self.eps = float(eps)
        self.kt = float(kt)
        self.eta_t = float(etat) * float(eps)
        self.dt = float(dt)
        self.k = np.ascontiguousarray(np.atleast_2d(k), dtype=np.float64)
        self.fixed = bool(fixed_positions)
        self.r0 = np.ascontiguousarray(positions, dtype=np.float64)
        self.mass = rop.masses.reshape(rop.n, 3, 1)
        self.inv_mass = 1.0 / self.mass
        self.damped = self.eps != 0.0 or self.eta_t != 0.0
        self.nb = self.k.shape[0]
        kn = np.linalg.norm(self.k, axis=1)
        self.khat = self.k / kn[:, None]

    def _check_start(self, v0) -> np.ndarray:
        v0 = np.asarray(v0, dtype=np.float64)
        if v0.shape != (self.rop.n, 3, self.nb):
            raise InputError(f"initial velocities {v0.shape}: need [{self.rop.n}, 3, {self.nb}]")
        return v0

    def _first_step(self, v0: np.ndarray, fb: np.ndarray | None, q: np.ndarray,
                    vp: np.ndarray) -> tuple[RotationalState, np.ndarray]:
        """The state after step 0 from q = 0, v = v0 and the damping force fb = -B v0 (None
        undamped), written into the buffers ``q`` and ``vp``; and the record of t = 0."""
        a0 = np.zeros_like(v0) if fb is None else self.inv_mass * fb
        pow0 = np.zeros(self.nb) if fb is None else -np.einsum("icb,icb->b", v0, fb)
        zero = np.zeros_like(v0)
        rec0 = self.record(zero, v0, zero, zero)  # q = 0: D q = 0, force_squared 0 as recorded
        w = v0 + 0.5 * self.dt * a0
        q[...] = self.dt * w
        if self.damped:
            vp[...] = v0 + self.dt * a0
        return RotationalState(0, q, vp, w, np.zeros(self.nb), pow0), rec0

    def record(self, q: np.ndarray, v: np.ndarray, fd: np.ndarray,
               force: np.ndarray) -> np.ndarray:
        """The record [N_REC_FIELDS, nb] of a state: q, v [n, 3, nb], fd = -D q and the
        whole force ``force`` = -D q - B vp (its |.|^2_M is the ``force_squared`` field, as
        in ``kernels.vv_steps``; at eps = 0 it is |D q|^2_M of the shadow energy)."""
        rec = np.zeros((N_REC_FIELDS, self.nb))
        r = self.r0[:, :, None] if self.fixed else self.r0[:, :, None] + q[:, :2]
        ph = self.k[None, :, 0] * r[:, 0] + self.k[None, :, 1] * r[:, 1]  # [n, nb]
        e = np.exp(-1j * ph)
        ux = np.sum(v[:, 0] * e, axis=0)
        uy = np.sum(v[:, 1] * e, axis=0)
        ur = np.sum(v[:, 2] * e, axis=0)
        khx, khy = self.khat[:, 0], self.khat[:, 1]
        ul = ux * khx + uy * khy
        ut = -ux * khy + uy * khx
        rec[kernels.REC_UL_RE], rec[kernels.REC_UL_IM] = ul.real, ul.imag
        rec[kernels.REC_UT_RE], rec[kernels.REC_UT_IM] = ut.real, ut.imag
        rec[REC_UR_RE], rec[REC_UR_IM] = ur.real, ur.imag
        rec[kernels.REC_KE] = 0.5 * np.einsum("icb,icb->b", self.mass * v, v)
        rec[kernels.REC_PE] = -0.5 * np.einsum("icb,icb->b", q, fd)
        rec[kernels.REC_F2] = np.einsum("icb,icb->b", self.inv_mass * force, force)
        return rec
