"""Matrix-free products with D and B over the contact list (the right side of Eq. (1)).

Contact data are those of ``ContactOperator``: CSR ``offsets`` [n+1] int64, ``neighbors``
[2m] int32, unit normals ``nx``, ``ny`` [2m] and scaled overlaps ``a = xi/r`` [2m]. The 2x2
stiffness block of a contact is K = n n^T - a t t^T with t = (-n_y, n_x) (eqs. A3-A6), the
damping block eta n n^T (eqs. A8-A11); (D q)_i = sum_j K_ij (q_i - q_j) and
(B v)_i = eta sum_j n_ij [n_ij . (v_i - v_j)] (eqs. A15-A16). Vectors come in blocks
[n, 2, nb] (the block index innermost). The integrator's fused kernels
(``dynamics.kernels``) evaluate the same law; the tests hold them to these products.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

CHUNK = 128
"""Rows per chunk: the unit of parallel work and of the deterministic reductions."""
PARALLEL_MIN_CHUNKS = 64
"""Below this many chunks (N < 8192) the kernels run on one thread: a parallel region costs
~10-100 us to open (far more on a loaded machine), more than a whole step of a small system.
Serial and parallel runs give bitwise the same results."""


@njit(inline="always", fastmath=False)
def _force_chunk(c, offsets, neighbors, nx, ny, a, eta, q, v, out, fx, fy):
    n = q.shape[0]
    nb = q.shape[2]
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        for b in range(nb):
            fx[b] = 0.0
            fy[b] = 0.0
        for p in range(offsets[i], offsets[i + 1]):
            j = neighbors[p]
            ex = nx[p]
            ey = ny[p]
            ap = a[p]
            for b in range(nb):
                # K dq = n (n.dq) - a t (t.dq) with t = (-ey, ex); B dv = eta n (n.dv)
                dqx = q[i, 0, b] - q[j, 0, b]
                dqy = q[i, 1, b] - q[j, 1, b]
                dvn = (v[i, 0, b] - v[j, 0, b]) * ex + (v[i, 1, b] - v[j, 1, b]) * ey
                sn = ex * dqx + ey * dqy + eta * dvn
                at = ap * (ex * dqy - ey * dqx)
                fx[b] -= sn * ex + at * ey
                fy[b] -= sn * ey - at * ex
        for b in range(nb):
            out[i, 0, b] = fx[b]
            out[i, 1, b] = fy[b]


@njit(parallel=True, cache=True, fastmath=False)
def force_block(offsets, neighbors, nx, ny, a, eta, q, v, out):
    """out = -(D q) - (B v) for a block of state vectors (the right side of Eq. (1)).

    q, v, out: [n, 2, nb] float64 (d0, d0/t0, d0/t0^2). ``eta`` is eta_n (= eps in our
    units); pass eta = 0 to get -D q alone. Implements eqs. A3-A6 and A15-A16 of the paper.
    """
    n = q.shape[0]
    nb = q.shape[2]
    nchunk = (n + CHUNK - 1) // CHUNK
    if nchunk >= PARALLEL_MIN_CHUNKS:
        for c in prange(nchunk):
            fx = np.empty(nb)
            fy = np.empty(nb)
            _force_chunk(c, offsets, neighbors, nx, ny, a, eta, q, v, out, fx, fy)
    else:
        fx = np.empty(nb)
        fy = np.empty(nb)
        for c in range(nchunk):
            _force_chunk(c, offsets, neighbors, nx, ny, a, eta, q, v, out, fx, fy)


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
