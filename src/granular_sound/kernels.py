"""Matrix-free numba kernels of the linear operators D and B (the CPU backend).

This is the kernel seam: the dynamics calls only the functions of this module (through a
backend object), so an accelerator backend replaces these and nothing around them.

State vectors come in blocks: arrays of shape [n, 2, nb] (C order), so for particle i the
x components of all nb vectors are contiguous; one pass over the contacts serves the whole
block, which is what makes a block of 8 far cheaper than 8 runs.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(parallel=True, cache=True, fastmath=False)
def force_block(offsets, neighbors, nx, ny, a, eta, q, v, out):
    """out = -(D q) - (B v) for a block of state vectors.

    q, v, out: [n, 2, nb]. ``eta`` is eta_n (B = eta_n * sum n n^T blocks); pass
    eta = 0 to get -D q alone. Implements eqs. (1), A3-A6 and A15-A16 of the paper.
    """
    n = q.shape[0]
    nb = q.shape[2]
    for i in prange(n):
        fx = np.zeros(nb)
        fy = np.zeros(nb)
        for p in range(offsets[i], offsets[i + 1]):
            j = neighbors[p]
            ex = nx[p]
            ey = ny[p]
            ap = a[p]
            kxx = ex * ex - ap * ey * ey
            kyy = ey * ey - ap * ex * ex
            kxy = (1.0 + ap) * ex * ey
            for b in range(nb):
                dqx = q[i, 0, b] - q[j, 0, b]
                dqy = q[i, 1, b] - q[j, 1, b]
                dvn = (v[i, 0, b] - v[j, 0, b]) * ex + (v[i, 1, b] - v[j, 1, b]) * ey
                fx[b] -= kxx * dqx + kxy * dqy + eta * dvn * ex
                fy[b] -= kxy * dqx + kyy * dqy + eta * dvn * ey
        for b in range(nb):
            out[i, 0, b] = fx[b]
            out[i, 1, b] = fy[b]


def apply_d(op, q: np.ndarray) -> np.ndarray:
    """D q for q of shape [n, 2] or [n, 2, nb] (a new array of the same shape)."""
    qb = q[..., None] if q.ndim == 2 else q
    qb = np.ascontiguousarray(qb, dtype=np.float64)
    out = np.empty_like(qb)
    force_block(op.offsets, op.neighbors, op.nx, op.ny, op.a, 0.0, qb, np.zeros_like(qb), out)
    out = -out
    return out[..., 0] if q.ndim == 2 else out


def apply_b(op, v: np.ndarray, eta: float) -> np.ndarray:
    """B v (with viscosity eta_n) for v of shape [n, 2] or [n, 2, nb]."""
    vb = v[..., None] if v.ndim == 2 else v
    vb = np.ascontiguousarray(vb, dtype=np.float64)
    out = np.empty_like(vb)
    force_block(op.offsets, op.neighbors, op.nx, op.ny, op.a, eta, np.zeros_like(vb), vb, out)
    out = -out
    return out[..., 0] if v.ndim == 2 else out
