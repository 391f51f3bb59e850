"""Matrix-free numba kernels of the linear dynamics (the CPU backend; see ``backends.py``).

This is the kernel seam: the dynamics calls only the operations of a backend object, and
the ``numba`` backend is a thin wrapper around the functions of this module, so an
accelerator backend replaces these and nothing around them.

Conventions (units d0 = m = k_n = 1, so the mass drops out and force = acceleration):

- State vectors come in *blocks*: C-contiguous float64 arrays of shape [n, 2, nb], the
  block index innermost, so for particle i the x components of all nb vectors are
  contiguous; one pass over the contact data serves the whole block.
- Contact data (``operators.ContactOperator``): CSR ``offsets`` [n+1] int64, ``neighbors``
  [2m] int32, unit normals ``nx``, ``ny`` [2m] and scaled overlaps ``a = xi/r`` [2m]. The
  2x2 block of a contact is K = n n^T - a t t^T (paper eqs. A3-A6), the damping block
  eta n n^T (eqs. A8-A11); (D q)_i = sum_j K_ij (q_i - q_j), (B v)_i = eta sum_j
  n_ij [n_ij . (v_i - v_j)] (eqs. A15-A16). The integrator's kernels evaluate K dq as
  (1 + a) n (n.dq) - a dq with fused multiply-adds (``_acc``, ``intrinsics.fma``).
- One vector (nb = 1) takes its forces from a half contact list (``half_list``,
  ``_half_block``) when the caller passes one, as the numba backend does: a contact
  between two rows of one block of ``HALF_BLOCK`` rows is evaluated once and acts on both
  (Newton's third law), which reads half the contact data. Its sums run in another order,
  so it agrees with the full-list kernels (and with that vector in a block) to round-off,
  not bitwise. Without a half list one vector takes the full-list rows below.
- Particles are processed in fixed chunks of ``CHUNK`` rows, and every sum over particles is
  a sum of per-chunk partial sums taken in chunk order, so all results are bitwise
  independent of the number of threads and of how steps are grouped into calls.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

from granular_sound.accel.flags import slp_vectorize
from granular_sound.accel.intrinsics import fma, prefetch, store_fence, store_nt2
from granular_sound.operators.products import CHUNK, PARALLEL_MIN_CHUNKS

PREFETCH_BYTES = 16384
"""How far ahead (bytes of one state array) the lean step prefetches the state rows it will
read and write (``_lean_chunk``): 16 KB in each of up to five arrays, well inside a 256 KB
L2. Measured at N = 2^21 (BENCHMARKS.md): 4-32 KB all make blocks of four and eight 10-20 %
faster than no prefetch, 16-32 KB ~5 % faster than 4-8 KB for a block of eight; one vector
is unchanged. Prefetching the contact data as well made one vector ~10 % slower and was
dropped."""

NT_MIN_ROWS = 1 << 19
"""From this many particles on, a one-vector lean step writes q_next and vp_next with
non-temporal stores (no write-allocate: 32 of ~270 bytes per particle less traffic), if
their data are 16-byte aligned. Measured at 2^21 only (BENCHMARKS.md); smaller states may
stay in cache from step to step, where stores that bypass it could only hurt."""

HALF_BLOCK = 1024
"""Rows per block of the half contact list of one-vector steps (``half_list``,
``_half_block``); a multiple of ``CHUNK``. In a Morton-ordered packing a block of 1024 is a
compact patch, and ~95 % of its contacts join two of its own rows (2.58 stored contacts
per row against 4.87 in the full list, measured on the benchmark packing)."""

# Fields of one record (kernel output ``records[r, field, b]``).
REC_UL_RE, REC_UL_IM, REC_UT_RE, REC_UT_IM, REC_KE, REC_PE, REC_F2, REC_W = range(8)
N_REC_FIELDS = 8
REC_FIELDS = ("u_l_real", "u_l_imag", "u_t_real", "u_t_imag", "kinetic_energy",
              "potential_energy", "force_squared", "dissipated_energy")
# Per-chunk partial sums (``part[c, field, b]``).
_P_UXR, _P_UXI, _P_UYR, _P_UYI, _P_KE, _P_PE, _P_F2, _P_POW = range(8)
N_PART_FIELDS = 8


def n_chunks(n: int) -> int:
    """Number of row chunks for ``n`` particles."""
    return max(1, (n + CHUNK - 1) // CHUNK)


def use_parallel(n: int) -> bool:
    """Whether the kernels should open a parallel region for ``n`` particles."""
    return n_chunks(n) >= PARALLEL_MIN_CHUNKS


# ------------------------------------------------------------------- Fourier projection
@njit(inline="always", fastmath=False)
def _fourier_chunk(c, r0, q, v, kx, ky, fixed, part):
    n = q.shape[0]
    nb = q.shape[2]
    for f in range(4):
        for b in range(nb):
            part[c, f, b] = 0.0
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        for b in range(nb):
            rx = r0[i, 0]
            ry = r0[i, 1]
            if not fixed:
                rx += q[i, 0, b]
                ry += q[i, 1, b]
            ph = kx[b] * rx + ky[b] * ry
            cs = math.cos(ph)
            sn = math.sin(ph)
            part[c, 0, b] += v[i, 0, b] * cs
            part[c, 1, b] -= v[i, 0, b] * sn
            part[c, 2, b] += v[i, 1, b] * cs
            part[c, 3, b] -= v[i, 1, b] * sn


@njit(parallel=True, cache=True, fastmath=False)
def fourier_block(r0, q, v, kx, ky, fixed, part, out):
    """u_dot(k_b, t) = sum_i v_i exp(-I k_b . r_i) for every column b (paper Eq. (5)).

    r0 [n, 2] reference positions r_i(0) (d0); q, v [n, 2, nb] displacements and velocities;
    kx, ky [nb] the wave vector of each column (1/d0); r_i = r0_i + q_i unless ``fixed``.
    ``part`` [n_chunks, 4, nb] is scratch. out [4, nb] = (Re u_x, Im u_x, Re u_y, Im u_y)
    (d0/t0). One pass over the particles for the whole block.
    """
    n = q.shape[0]
    nb = q.shape[2]
    nchunk = (n + CHUNK - 1) // CHUNK
    if nchunk >= PARALLEL_MIN_CHUNKS:
        for c in prange(nchunk):
            _fourier_chunk(c, r0, q, v, kx, ky, fixed, part)
    else:
        for c in range(nchunk):
            _fourier_chunk(c, r0, q, v, kx, ky, fixed, part)
    for f in range(4):
        for b in range(nb):
            s = 0.0
            for c in range(nchunk):
                s += part[c, f, b]
            out[f, b] = s


# ------------------------------------------------------------- fused integrator steps
@njit(inline="always", fastmath=False)
def _contacts_undamped(i, offsets, neighbors, nx, ny, a, q, sx, sy, tx, ty):
    """(sx, sy, tx, ty) [nb] += the contacts of row i, by ``_acc`` (the row's force is
    t - s)."""
    nb = q.shape[2]
    for e in range(offsets[i], offsets[i + 1]):
        j = neighbors[e]
        ex = nx[e]
        ey = ny[e]
        ae = a[e]
        ce = 1.0 + ae
        for b in range(nb):
            sx[b], sy[b], tx[b], ty[b] = _acc(ex, ey, ae, ce, q[i, 0, b] - q[j, 0, b],
                                              q[i, 1, b] - q[j, 1, b],
                                              sx[b], sy[b], tx[b], ty[b])


@njit(inline="always", fastmath=False)
def _contacts_damped(i, offsets, neighbors, nx, ny, a, eta, q, vp, sx, sy, tx, ty, pw):
    """As ``_contacts_undamped`` with the damping, by ``_acc_damped``; pw [nb] += eta
    (n.dv)^2."""
    nb = q.shape[2]
    for e in range(offsets[i], offsets[i + 1]):
        j = neighbors[e]
        ex = nx[e]
        ey = ny[e]
        ae = a[e]
        ce = 1.0 + ae
        for b in range(nb):
            sx[b], sy[b], tx[b], ty[b], pw[b] = _acc_damped(
                ex, ey, ae, ce, eta, q[i, 0, b] - q[j, 0, b], q[i, 1, b] - q[j, 1, b],
                vp[i, 0, b] - vp[j, 0, b], vp[i, 1, b] - vp[j, 1, b],
                sx[b], sy[b], tx[b], ty[b], pw[b])


@njit(inline="always", fastmath=False)
def _contacts_energy(i, offsets, neighbors, nx, ny, a, q, pe):
    """pe [nb] += dq.K dq = (n.dq)^2 - a (t.dq)^2 over the contacts of row i (record steps)."""
    nb = q.shape[2]
    for e in range(offsets[i], offsets[i + 1]):
        j = neighbors[e]
        ex = nx[e]
        ey = ny[e]
        ae = a[e]
        for b in range(nb):
            dqx = q[i, 0, b] - q[j, 0, b]
            dqy = q[i, 1, b] - q[j, 1, b]
            ndq = ex * dqx + ey * dqy
            tdq = ex * dqy - ey * dqx
            pe[b] += ndq * ndq - ae * tdq * tdq


@njit(inline="always", fastmath=False)
def _rotate(c0, s0, d):
    """(cos, sin) of (phi0 + d) from c0 = cos phi0, s0 = sin phi0.

    For |d| < 0.05 (the displacements are ~1e-3 d0, so k.u is small) by Taylor series to
    the 8th order, error < 2e-17; otherwise by libm.
    """
    if abs(d) < 0.05:
        d2 = d * d
        cd = 1.0 - d2 * (0.5 - d2 * (1.0 / 24.0 - d2 * (1.0 / 720.0 - d2 / 40320.0)))
        sd = d * (1.0 - d2 * (1.0 / 6.0 - d2 * (1.0 / 120.0 - d2 / 5040.0)))
    else:
        cd = math.cos(d)
        sd = math.sin(d)
    return c0 * cd - s0 * sd, s0 * cd + c0 * sd


@njit(parallel=True, cache=True, fastmath=False)
def phase_table(r0, kx, ky, ph_c, ph_s):
    """ph_c, ph_s [n, nb] = cos, sin(k_b . r0_i) for the records of :func:`vv_steps`."""
    n = r0.shape[0]
    nb = kx.shape[0]
    for i in prange(n):
        for b in range(nb):
            ph = kx[b] * r0[i, 0] + ky[b] * r0[i, 1]
            ph_c[i, b] = math.cos(ph)
            ph_s[i, b] = math.sin(ph)


@njit(inline="always", fastmath=False)
def _vv_chunk(c, offsets, neighbors, nx, ny, a, eta, h, ph_c, ph_s, kx, ky, fixed, q, qn, vp,
              vpn, w, part, rec, snap, snap_q, snap_v, pre, fpre):
    """One step of the rows of chunk c with records and snapshot (see ``_vv_steps``).

    ``pre``: the forces come from ``fpre`` [2 n] and the chunk's dissipation power is
    already in ``part[c, _P_POW]`` (a one-vector step, from ``_half_block``)."""
    n = q.shape[0]
    nb = q.shape[2]
    damped = eta != 0.0
    hh = 0.5 * h
    for f in range(N_PART_FIELDS):
        if f != _P_POW or not pre:
            for b in range(nb):
                part[c, f, b] = 0.0
    sx = np.empty(nb)
    sy = np.empty(nb)
    tx = np.empty(nb)
    ty = np.empty(nb)
    pw = np.empty(nb)
    pe = np.empty(nb)
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        for b in range(nb):
            sx[b] = 0.0
            sy[b] = 0.0
            tx[b] = 0.0
            ty[b] = 0.0
            pw[b] = 0.0
            pe[b] = 0.0
        if pre:
            pass
        elif damped:
            _contacts_damped(i, offsets, neighbors, nx, ny, a, eta, q, vp, sx, sy, tx, ty, pw)
        else:
            _contacts_undamped(i, offsets, neighbors, nx, ny, a, q, sx, sy, tx, ty)
        if rec:
            _contacts_energy(i, offsets, neighbors, nx, ny, a, q, pe)
        for b in range(nb):
            if pre:
                ax = fpre[2 * i]
                ay = fpre[2 * i + 1]
            else:
                ax = tx[b] - sx[b]
                ay = ty[b] - sy[b]
            wx = w[i, 0, b]
            wy = w[i, 1, b]
            vx = fma(hh, ax, wx)
            vy = fma(hh, ay, wy)
            wx = fma(h, ax, wx)
            wy = fma(h, ay, wy)
            w[i, 0, b] = wx
            w[i, 1, b] = wy
            qx = q[i, 0, b]
            qy = q[i, 1, b]
            qn[i, 0, b] = fma(h, wx, qx)
            qn[i, 1, b] = fma(h, wy, qy)
            if damped:
                vpn[i, 0, b] = fma(hh, ax, wx)
                vpn[i, 1, b] = fma(hh, ay, wy)
                if not pre:
                    part[c, _P_POW, b] += 0.5 * pw[b]  # each contact is seen from both sides
            if rec:
                part[c, _P_KE, b] += 0.5 * (vx * vx + vy * vy)
                part[c, _P_PE, b] += 0.25 * pe[b]
                part[c, _P_F2, b] += ax * ax + ay * ay
                cs = ph_c[i, b]
                sn = ph_s[i, b]
                if not fixed:
                    cs, sn = _rotate(cs, sn, kx[b] * qx + ky[b] * qy)
                part[c, _P_UXR, b] += vx * cs
                part[c, _P_UXI, b] -= vx * sn
                part[c, _P_UYR, b] += vy * cs
                part[c, _P_UYI, b] -= vy * sn
            if snap:
                snap_q[i, 0, b] = qx
                snap_q[i, 1, b] = qy
                snap_v[i, 0, b] = vx
                snap_v[i, 1, b] = vy


@njit(inline="always", fastmath=False)
def _acc(ex, ey, ae, ce, dqx, dqy, sx, sy, tx, ty):
    """Add one contact of a row to the sums (sx, sy) = sum_j s_j n_j and (tx, ty) =
    sum_j a_j dq_j of one lane, with s = (1 + a) n.dq and dq = q_i - q_j.

    The contact block of eqs. A3-A6 is K = n n^T - a t t^T = (1 + a) n n^T - a 1 (n, t
    orthonormal), so K dq = s n - a dq and the row's force is -(D q)_i = t - s: 10
    operations per contact and lane with fused multiply-adds, against 17 for the product
    written with the tangent. Returns the new (sx, sy, tx, ty)."""
    sn = ce * fma(dqx, ex, dqy * ey)
    return fma(sn, ex, sx), fma(sn, ey, sy), fma(ae, dqx, tx), fma(ae, dqy, ty)


@njit(inline="always", fastmath=False)
def _acc_damped(ex, ey, ae, ce, eta, dqx, dqy, dvx, dvy, sx, sy, tx, ty, pw):
    """``_acc`` with the damping of eqs. A8-A11, B dv = eta n (n.dv) with dv = vp_i - vp_j:
    s = (1 + a) n.dq + eta n.dv, and pw += eta (n.dv)^2 (the contact's dissipated power,
    counted from both rows). Returns the new (sx, sy, tx, ty, pw)."""
    dvn = fma(dvx, ex, dvy * ey)
    edv = eta * dvn
    sn = fma(ce, fma(dqx, ex, dqy * ey), edv)
    return (fma(sn, ex, sx), fma(sn, ey, sy), fma(ae, dqx, tx), fma(ae, dqy, ty),
            fma(edv, dvn, pw))


@njit(inline="always", fastmath=False)
def _finish_lane(i, b, h, damped, qx, qy, fx, fy, q, qn, vpn, w):
    """The velocity-Verlet update of lane b of row i from its force (fx, fy)."""
    hh = 0.5 * h
    wx = fma(h, fx, w[i, 0, b])
    wy = fma(h, fy, w[i, 1, b])
    w[i, 0, b] = wx
    w[i, 1, b] = wy
    qn[i, 0, b] = fma(h, wx, qx)
    qn[i, 1, b] = fma(h, wy, qy)
    if damped:
        vpn[i, 0, b] = fma(hh, fx, wx)
        vpn[i, 1, b] = fma(hh, fy, wy)


@njit(inline="always", fastmath=False)
def _row_lane1(i, b, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w, part, c):
    """Lane b of row i of a lean step, in scalars (see ``_lean_chunk``)."""
    damped = eta != 0.0
    x0 = q[i, 0, b]
    y0 = q[i, 1, b]
    sx0 = 0.0
    sy0 = 0.0
    tx0 = 0.0
    ty0 = 0.0
    lo = np.uint64(offsets[i])
    hi = np.uint64(offsets[i + 1])
    if damped:
        u0 = vp[i, 0, b]
        v0 = vp[i, 1, b]
        pw0 = 0.0
        for e in range(lo, hi):
            j = np.uint32(neighbors[e])
            ex = nx[e]
            ey = ny[e]
            ae = a[e]
            ce = 1.0 + ae
            sx0, sy0, tx0, ty0, pw0 = _acc_damped(
                ex, ey, ae, ce, eta, x0 - q[j, 0, b], y0 - q[j, 1, b],
                u0 - vp[j, 0, b], v0 - vp[j, 1, b], sx0, sy0, tx0, ty0, pw0)
        part[c, _P_POW, b] += 0.5 * pw0
    else:
        for e in range(lo, hi):
            j = np.uint32(neighbors[e])
            ex = nx[e]
            ey = ny[e]
            ae = a[e]
            ce = 1.0 + ae
            sx0, sy0, tx0, ty0 = _acc(ex, ey, ae, ce, x0 - q[j, 0, b],
                                          y0 - q[j, 1, b], sx0, sy0, tx0, ty0)
    _finish_lane(i, b, h, damped, x0, y0, tx0 - sx0, ty0 - sy0, q, qn, vpn, w)


@njit(inline="always", fastmath=False)
def _row_lane4(i, b, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w, part, c):
    """Lanes b..b+3 of row i of a lean step, the row state in scalars: the arithmetic of
    ``_row_lane1`` per lane, written out for four lanes side by side so that LLVM's SLP
    vectoriser packs them into SIMD registers (``vv_steps`` is compiled with it on): one
    pass over a row's contacts then serves four state vectors at the cost of ~1.5.
    (Written out by hand: helpers that pass 4-tuples make numba's parfor array analysis
    fail with "Dimension mismatch" once inlined into the parallel ``_vv_steps``.)"""
    damped = eta != 0.0
    b1 = b + 1
    b2 = b + 2
    b3 = b + 3
    x0 = q[i, 0, b]
    x1 = q[i, 0, b1]
    x2 = q[i, 0, b2]
    x3 = q[i, 0, b3]
    y0 = q[i, 1, b]
    y1 = q[i, 1, b1]
    y2 = q[i, 1, b2]
    y3 = q[i, 1, b3]
    sx0 = sx1 = sx2 = sx3 = 0.0
    sy0 = sy1 = sy2 = sy3 = 0.0
    tx0 = tx1 = tx2 = tx3 = 0.0
    ty0 = ty1 = ty2 = ty3 = 0.0
    lo = np.uint64(offsets[i])
    hi = np.uint64(offsets[i + 1])
    if damped:
        u0 = vp[i, 0, b]
        u1 = vp[i, 0, b1]
        u2 = vp[i, 0, b2]
        u3 = vp[i, 0, b3]
        v0 = vp[i, 1, b]
        v1 = vp[i, 1, b1]
        v2 = vp[i, 1, b2]
        v3 = vp[i, 1, b3]
        pw0 = pw1 = pw2 = pw3 = 0.0
        for e in range(lo, hi):
            j = np.uint32(neighbors[e])
            ex = nx[e]
            ey = ny[e]
            ae = a[e]
            ce = 1.0 + ae
            sx0, sy0, tx0, ty0, pw0 = _acc_damped(
                ex, ey, ae, ce, eta, x0 - q[j, 0, b], y0 - q[j, 1, b],
                u0 - vp[j, 0, b], v0 - vp[j, 1, b], sx0, sy0, tx0, ty0, pw0)
            sx1, sy1, tx1, ty1, pw1 = _acc_damped(
                ex, ey, ae, ce, eta, x1 - q[j, 0, b1], y1 - q[j, 1, b1],
                u1 - vp[j, 0, b1], v1 - vp[j, 1, b1], sx1, sy1, tx1, ty1, pw1)
            sx2, sy2, tx2, ty2, pw2 = _acc_damped(
                ex, ey, ae, ce, eta, x2 - q[j, 0, b2], y2 - q[j, 1, b2],
                u2 - vp[j, 0, b2], v2 - vp[j, 1, b2], sx2, sy2, tx2, ty2, pw2)
            sx3, sy3, tx3, ty3, pw3 = _acc_damped(
                ex, ey, ae, ce, eta, x3 - q[j, 0, b3], y3 - q[j, 1, b3],
                u3 - vp[j, 0, b3], v3 - vp[j, 1, b3], sx3, sy3, tx3, ty3, pw3)
        part[c, _P_POW, b] += 0.5 * pw0
        part[c, _P_POW, b1] += 0.5 * pw1
        part[c, _P_POW, b2] += 0.5 * pw2
        part[c, _P_POW, b3] += 0.5 * pw3
    else:
        for e in range(lo, hi):
            j = np.uint32(neighbors[e])
            ex = nx[e]
            ey = ny[e]
            ae = a[e]
            ce = 1.0 + ae
            sx0, sy0, tx0, ty0 = _acc(ex, ey, ae, ce, x0 - q[j, 0, b],
                                          y0 - q[j, 1, b], sx0, sy0, tx0, ty0)
            sx1, sy1, tx1, ty1 = _acc(ex, ey, ae, ce, x1 - q[j, 0, b1],
                                          y1 - q[j, 1, b1], sx1, sy1, tx1, ty1)
            sx2, sy2, tx2, ty2 = _acc(ex, ey, ae, ce, x2 - q[j, 0, b2],
                                          y2 - q[j, 1, b2], sx2, sy2, tx2, ty2)
            sx3, sy3, tx3, ty3 = _acc(ex, ey, ae, ce, x3 - q[j, 0, b3],
                                          y3 - q[j, 1, b3], sx3, sy3, tx3, ty3)
    _finish_lane(i, b, h, damped, x0, y0, tx0 - sx0, ty0 - sy0, q, qn, vpn, w)
    _finish_lane(i, b1, h, damped, x1, y1, tx1 - sx1, ty1 - sy1, q, qn, vpn, w)
    _finish_lane(i, b2, h, damped, x2, y2, tx2 - sx2, ty2 - sy2, q, qn, vpn, w)
    _finish_lane(i, b3, h, damped, x3, y3, tx3 - sx3, ty3 - sy3, q, qn, vpn, w)


@njit(inline="always", fastmath=False)
def _row_lane8(i, b, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w, part, c):
    """``_row_lane4`` for eight lanes b..b+7: one pass over the contacts loads the contact
    data once for eight state vectors, and the SLP vectoriser packs each quantity into
    one 512-bit register (AVX-512) or two 256-bit ones. Written out by hand for the reason
    given in ``_row_lane4``; tested bitwise against the recording kernel like it."""
    damped = eta != 0.0
    b1 = b + 1
    b2 = b + 2
    b3 = b + 3
    b4 = b + 4
    b5 = b + 5
    b6 = b + 6
    b7 = b + 7
    x0 = q[i, 0, b]
    x1 = q[i, 0, b1]
    x2 = q[i, 0, b2]
    x3 = q[i, 0, b3]
    x4 = q[i, 0, b4]
    x5 = q[i, 0, b5]
    x6 = q[i, 0, b6]
    x7 = q[i, 0, b7]
    y0 = q[i, 1, b]
    y1 = q[i, 1, b1]
    y2 = q[i, 1, b2]
    y3 = q[i, 1, b3]
    y4 = q[i, 1, b4]
    y5 = q[i, 1, b5]
    y6 = q[i, 1, b6]
    y7 = q[i, 1, b7]
    sx0 = sx1 = sx2 = sx3 = sx4 = sx5 = sx6 = sx7 = 0.0
    sy0 = sy1 = sy2 = sy3 = sy4 = sy5 = sy6 = sy7 = 0.0
    tx0 = tx1 = tx2 = tx3 = tx4 = tx5 = tx6 = tx7 = 0.0
    ty0 = ty1 = ty2 = ty3 = ty4 = ty5 = ty6 = ty7 = 0.0
    lo = np.uint64(offsets[i])
    hi = np.uint64(offsets[i + 1])
    if damped:
        u0 = vp[i, 0, b]
        u1 = vp[i, 0, b1]
        u2 = vp[i, 0, b2]
        u3 = vp[i, 0, b3]
        u4 = vp[i, 0, b4]
        u5 = vp[i, 0, b5]
        u6 = vp[i, 0, b6]
        u7 = vp[i, 0, b7]
        v0 = vp[i, 1, b]
        v1 = vp[i, 1, b1]
        v2 = vp[i, 1, b2]
        v3 = vp[i, 1, b3]
        v4 = vp[i, 1, b4]
        v5 = vp[i, 1, b5]
        v6 = vp[i, 1, b6]
        v7 = vp[i, 1, b7]
        pw0 = pw1 = pw2 = pw3 = pw4 = pw5 = pw6 = pw7 = 0.0
        for e in range(lo, hi):
            j = np.uint32(neighbors[e])
            ex = nx[e]
            ey = ny[e]
            ae = a[e]
            ce = 1.0 + ae
            sx0, sy0, tx0, ty0, pw0 = _acc_damped(
                ex, ey, ae, ce, eta, x0 - q[j, 0, b], y0 - q[j, 1, b],
                u0 - vp[j, 0, b], v0 - vp[j, 1, b], sx0, sy0, tx0, ty0, pw0)
            sx1, sy1, tx1, ty1, pw1 = _acc_damped(
                ex, ey, ae, ce, eta, x1 - q[j, 0, b1], y1 - q[j, 1, b1],
                u1 - vp[j, 0, b1], v1 - vp[j, 1, b1], sx1, sy1, tx1, ty1, pw1)
            sx2, sy2, tx2, ty2, pw2 = _acc_damped(
                ex, ey, ae, ce, eta, x2 - q[j, 0, b2], y2 - q[j, 1, b2],
                u2 - vp[j, 0, b2], v2 - vp[j, 1, b2], sx2, sy2, tx2, ty2, pw2)
            sx3, sy3, tx3, ty3, pw3 = _acc_damped(
                ex, ey, ae, ce, eta, x3 - q[j, 0, b3], y3 - q[j, 1, b3],
                u3 - vp[j, 0, b3], v3 - vp[j, 1, b3], sx3, sy3, tx3, ty3, pw3)
            sx4, sy4, tx4, ty4, pw4 = _acc_damped(
                ex, ey, ae, ce, eta, x4 - q[j, 0, b4], y4 - q[j, 1, b4],
                u4 - vp[j, 0, b4], v4 - vp[j, 1, b4], sx4, sy4, tx4, ty4, pw4)
            sx5, sy5, tx5, ty5, pw5 = _acc_damped(
                ex, ey, ae, ce, eta, x5 - q[j, 0, b5], y5 - q[j, 1, b5],
                u5 - vp[j, 0, b5], v5 - vp[j, 1, b5], sx5, sy5, tx5, ty5, pw5)
            sx6, sy6, tx6, ty6, pw6 = _acc_damped(
                ex, ey, ae, ce, eta, x6 - q[j, 0, b6], y6 - q[j, 1, b6],
                u6 - vp[j, 0, b6], v6 - vp[j, 1, b6], sx6, sy6, tx6, ty6, pw6)
            sx7, sy7, tx7, ty7, pw7 = _acc_damped(
                ex, ey, ae, ce, eta, x7 - q[j, 0, b7], y7 - q[j, 1, b7],
                u7 - vp[j, 0, b7], v7 - vp[j, 1, b7], sx7, sy7, tx7, ty7, pw7)
        part[c, _P_POW, b] += 0.5 * pw0
        part[c, _P_POW, b1] += 0.5 * pw1
        part[c, _P_POW, b2] += 0.5 * pw2
        part[c, _P_POW, b3] += 0.5 * pw3
        part[c, _P_POW, b4] += 0.5 * pw4
        part[c, _P_POW, b5] += 0.5 * pw5
        part[c, _P_POW, b6] += 0.5 * pw6
        part[c, _P_POW, b7] += 0.5 * pw7
    else:
        for e in range(lo, hi):
            j = np.uint32(neighbors[e])
            ex = nx[e]
            ey = ny[e]
            ae = a[e]
            ce = 1.0 + ae
            sx0, sy0, tx0, ty0 = _acc(ex, ey, ae, ce, x0 - q[j, 0, b],
                                          y0 - q[j, 1, b], sx0, sy0, tx0, ty0)
            sx1, sy1, tx1, ty1 = _acc(ex, ey, ae, ce, x1 - q[j, 0, b1],
                                          y1 - q[j, 1, b1], sx1, sy1, tx1, ty1)
            sx2, sy2, tx2, ty2 = _acc(ex, ey, ae, ce, x2 - q[j, 0, b2],
                                          y2 - q[j, 1, b2], sx2, sy2, tx2, ty2)
            sx3, sy3, tx3, ty3 = _acc(ex, ey, ae, ce, x3 - q[j, 0, b3],
                                          y3 - q[j, 1, b3], sx3, sy3, tx3, ty3)
            sx4, sy4, tx4, ty4 = _acc(ex, ey, ae, ce, x4 - q[j, 0, b4],
                                          y4 - q[j, 1, b4], sx4, sy4, tx4, ty4)
            sx5, sy5, tx5, ty5 = _acc(ex, ey, ae, ce, x5 - q[j, 0, b5],
                                          y5 - q[j, 1, b5], sx5, sy5, tx5, ty5)
            sx6, sy6, tx6, ty6 = _acc(ex, ey, ae, ce, x6 - q[j, 0, b6],
                                          y6 - q[j, 1, b6], sx6, sy6, tx6, ty6)
            sx7, sy7, tx7, ty7 = _acc(ex, ey, ae, ce, x7 - q[j, 0, b7],
                                          y7 - q[j, 1, b7], sx7, sy7, tx7, ty7)
    _finish_lane(i, b, h, damped, x0, y0, tx0 - sx0, ty0 - sy0, q, qn, vpn, w)
    _finish_lane(i, b1, h, damped, x1, y1, tx1 - sx1, ty1 - sy1, q, qn, vpn, w)
    _finish_lane(i, b2, h, damped, x2, y2, tx2 - sx2, ty2 - sy2, q, qn, vpn, w)
    _finish_lane(i, b3, h, damped, x3, y3, tx3 - sx3, ty3 - sy3, q, qn, vpn, w)
    _finish_lane(i, b4, h, damped, x4, y4, tx4 - sx4, ty4 - sy4, q, qn, vpn, w)
    _finish_lane(i, b5, h, damped, x5, y5, tx5 - sx5, ty5 - sy5, q, qn, vpn, w)
    _finish_lane(i, b6, h, damped, x6, y6, tx6 - sx6, ty6 - sy6, q, qn, vpn, w)
    _finish_lane(i, b7, h, damped, x7, y7, tx7 - sx7, ty7 - sy7, q, qn, vpn, w)


@njit(inline="always", fastmath=False)
def _row_lane2(i, b, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w, part, c):
    """Lanes b, b+1 of row i: ``_row_lane4`` for two lanes (blocks of 2, 3, 6, 7 ...),
    written out in scalars for the same reason (measured: a block of 2 at 2^18 took
    2.9 ms per step with it, 5.1 ms as two single lanes)."""
    damped = eta != 0.0
    b1 = b + 1
    x0 = q[i, 0, b]
    x1 = q[i, 0, b1]
    y0 = q[i, 1, b]
    y1 = q[i, 1, b1]
    sx0 = sx1 = 0.0
    sy0 = sy1 = 0.0
    tx0 = tx1 = 0.0
    ty0 = ty1 = 0.0
    lo = np.uint64(offsets[i])
    hi = np.uint64(offsets[i + 1])
    if damped:
        u0 = vp[i, 0, b]
        u1 = vp[i, 0, b1]
        v0 = vp[i, 1, b]
        v1 = vp[i, 1, b1]
        pw0 = pw1 = 0.0
        for e in range(lo, hi):
            j = np.uint32(neighbors[e])
            ex = nx[e]
            ey = ny[e]
            ae = a[e]
            ce = 1.0 + ae
            sx0, sy0, tx0, ty0, pw0 = _acc_damped(
                ex, ey, ae, ce, eta, x0 - q[j, 0, b], y0 - q[j, 1, b],
                u0 - vp[j, 0, b], v0 - vp[j, 1, b], sx0, sy0, tx0, ty0, pw0)
            sx1, sy1, tx1, ty1, pw1 = _acc_damped(
                ex, ey, ae, ce, eta, x1 - q[j, 0, b1], y1 - q[j, 1, b1],
                u1 - vp[j, 0, b1], v1 - vp[j, 1, b1], sx1, sy1, tx1, ty1, pw1)
        part[c, _P_POW, b] += 0.5 * pw0
        part[c, _P_POW, b1] += 0.5 * pw1
    else:
        for e in range(lo, hi):
            j = np.uint32(neighbors[e])
            ex = nx[e]
            ey = ny[e]
            ae = a[e]
            ce = 1.0 + ae
            sx0, sy0, tx0, ty0 = _acc(ex, ey, ae, ce, x0 - q[j, 0, b],
                                          y0 - q[j, 1, b], sx0, sy0, tx0, ty0)
            sx1, sy1, tx1, ty1 = _acc(ex, ey, ae, ce, x1 - q[j, 0, b1],
                                          y1 - q[j, 1, b1], sx1, sy1, tx1, ty1)
    _finish_lane(i, b, h, damped, x0, y0, tx0 - sx0, ty0 - sy0, q, qn, vpn, w)
    _finish_lane(i, b1, h, damped, x1, y1, tx1 - sx1, ty1 - sy1, q, qn, vpn, w)


SLOTS = 6
"""``_row_slots1`` walks the first SLOTS contacts of a row in a loop of fixed length."""


@njit(inline="always", fastmath=False)
def _row_slots1(i, offsets, neighbors, nx, ny, a, h, q, qn, w, nt):
    """An undamped one-vector row (nb = 1, eta = 0) of a lean step: ``_row_lane1`` with the
    first ``SLOTS`` contacts in a loop of fixed length and the rest, if any, after it.

    The contact count of a row varies (3 to 8 in a jammed packing), so a loop over the
    row's own contacts ends with a mispredicted branch nearly every row; one vector is
    too little work per row to hide it. Here slots past the row's end repeat its last
    contact with the weights a and 1 + a multiplied by 0, which adds exact zeros: the
    result is the same number as ``_row_lane1``'s (tested bitwise). Measured at N = 2^16-
    2^21 (BENCHMARKS.md): 15-25 % faster. Damped rows have twice the arithmetic per
    contact, and there the extra slots cost more than the branch: they keep
    ``_row_lane1``. q is the [n, 2, 1] array (gathered from flat q the loop was measured
    4-6 % slower); q_next and w come flat (``_flat``), written by ``_finish_flat1``."""
    x0 = q[i, 0, 0]
    y0 = q[i, 1, 0]
    sx0 = 0.0
    sy0 = 0.0
    tx0 = 0.0
    ty0 = 0.0
    lo = np.uint64(offsets[i])
    hi = np.uint64(offsets[i + 1])
    if hi > lo:
        for k in range(SLOTS):
            e = min(lo + np.uint64(k), hi - np.uint64(1))
            m = 1.0 if lo + np.uint64(k) < hi else 0.0
            j = np.uint32(neighbors[e])
            ae = a[e]
            sx0, sy0, tx0, ty0 = _acc(nx[e], ny[e], ae * m, (1.0 + ae) * m, x0 - q[j, 0, 0],
                                      y0 - q[j, 1, 0], sx0, sy0, tx0, ty0)
    for e in range(min(hi, lo + np.uint64(SLOTS)), hi):
        j = np.uint32(neighbors[e])
        ae = a[e]
        ce = 1.0 + ae
        sx0, sy0, tx0, ty0 = _acc(nx[e], ny[e], ae, ce, x0 - q[j, 0, 0],
                                  y0 - q[j, 1, 0], sx0, sy0, tx0, ty0)
    _finish_flat1(i, h, False, x0, y0, tx0 - sx0, ty0 - sy0, qn, qn, w, nt)


@njit(inline="always", fastmath=False)
def _row_damped1(i, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w, part, c, nt):
    """A damped one-vector row (nb = 1): ``_row_lane1`` on the flat state arrays
    (``_flat``), where row j is at 2 j: the gathers need no multiply by a row stride that
    the compiler cannot know."""
    x0 = q[2 * i]
    y0 = q[2 * i + 1]
    u0 = vp[2 * i]
    v0 = vp[2 * i + 1]
    sx0 = 0.0
    sy0 = 0.0
    tx0 = 0.0
    ty0 = 0.0
    pw0 = 0.0
    for e in range(np.uint64(offsets[i]), np.uint64(offsets[i + 1])):
        j = np.uint32(neighbors[e])
        ae = a[e]
        ce = 1.0 + ae
        sx0, sy0, tx0, ty0, pw0 = _acc_damped(
            nx[e], ny[e], ae, ce, eta, x0 - q[2 * j], y0 - q[2 * j + 1],
            u0 - vp[2 * j], v0 - vp[2 * j + 1], sx0, sy0, tx0, ty0, pw0)
    part[c, _P_POW, 0] += 0.5 * pw0
    _finish_flat1(i, h, True, x0, y0, tx0 - sx0, ty0 - sy0, qn, vpn, w, nt)


@njit(inline="always", fastmath=False)
def _finish_flat1(i, h, damped, qx, qy, fx, fy, qn, vpn, w, nt):
    """``_finish_lane`` for one vector on flat state arrays (row i at 2 i)."""
    hh = 0.5 * h
    wx = fma(h, fx, w[2 * i])
    wy = fma(h, fy, w[2 * i + 1])
    w[2 * i] = wx
    w[2 * i + 1] = wy
    if nt:
        store_nt2(qn, 2 * i, fma(h, wx, qx), fma(h, wy, qy))
        if damped:
            store_nt2(vpn, 2 * i, fma(hh, fx, wx), fma(hh, fy, wy))
    else:
        qn[2 * i] = fma(h, wx, qx)
        qn[2 * i + 1] = fma(h, wy, qy)
        if damped:
            vpn[2 * i] = fma(hh, fx, wx)
            vpn[2 * i + 1] = fma(hh, fy, wy)


@njit(inline="always")
def _aligned16(x):
    """Whether x's data start on a 16-byte boundary, as ``store_nt2`` needs (numpy's own
    arrays always do; a view that starts at an odd element does not)."""
    return x.ctypes.data % 16 == 0


@njit(inline="always")
def _flat(x):
    """The flat (C-order) view of a C-contiguous state array [n, 2, nb]."""
    return x.reshape(x.size)


@njit(inline="always", fastmath=False)
def _lean_chunk(c, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w, part):
    """A step of ``_vv_chunk`` without record or snapshot, with the state of a row in
    scalars: one vector, when ``_vv_steps`` is given no half list (``_half_block`` does
    those steps otherwise), by ``_row_slots1`` (undamped) or ``_row_damped1``, with
    non-temporal stores of q_next and vp_next from ``NT_MIN_ROWS`` rows on; a block whose
    size is a multiple of eight in SIMD groups of eight (``_row_lane8``), any other in
    groups of four (``_row_lane4``), then a pair (``_row_lane2``), then one
    (``_row_lane1``).

    The same arithmetic in the same order per vector as ``_vv_chunk`` (so bitwise the same
    result, tested). The loop over the block of ``_vv_chunk`` loads and stores its per-row
    work arrays at every contact and is not vectorised; this is 1.5-2x faster for one
    vector and 1.5-2.5x faster per vector for blocks of four and eight
    (benchmarks/bench_dynamics.py, BENCHMARKS.md). The group loop sits inside the row
    loop, so the contacts of a row are read from memory once for the whole block.

    The state rows ``PREFETCH_BYTES`` ahead are prefetched (q, vp to be read; qn, vpn, w to
    be written): with a block of eight a row is 128 bytes in each of five arrays, more
    streams than the hardware prefetcher keeps ahead of. A hint only: no value changes.
    With the prefetch the loop for a block of eight at 2^21 runs at the speed it has in
    cache, so the arithmetic decides, and one group of eight (512-bit registers where the
    processor has AVX-512) beats two groups of four by 15-25 % (BENCHMARKS.md; without
    the prefetch the two were measured alike, and the group of eight had been dropped).
    The two cases are separate row loops: with the groups of four placed after a loop of
    groups of eight in one row loop, a block of four ran 40-50 % slower (measured at 2^18;
    the compiled loop changes, not the work).
    """
    n = q.shape[0]
    nb = q.shape[2]
    for b in range(nb):
        part[c, _P_POW, b] = 0.0
    damped = eta != 0.0
    rl = 2 * nb  # doubles per state row
    ahead = max(1, PREFETCH_BYTES // (8 * rl))  # rows
    if nb == 1:
        nt = n >= NT_MIN_ROWS and _aligned16(qn) and (not damped or _aligned16(vpn))
        q1 = _flat(q)
        qn1 = _flat(qn)
        vp1 = _flat(vp)
        vpn1 = _flat(vpn)
        w1 = _flat(w)
        for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            ip = i + ahead
            if ip < n and ip % 4 == 0:  # a cache line holds 4 rows
                prefetch(q, 2 * ip, 0)
                prefetch(w, 2 * ip, 1)
                if damped:
                    prefetch(vp, 2 * ip, 0)
            if damped:
                _row_damped1(i, offsets, neighbors, nx, ny, a, eta, h, q1, qn1, vp1, vpn1,
                             w1, part, c, nt)
            else:
                _row_slots1(i, offsets, neighbors, nx, ny, a, h, q, qn1, w1, nt)
        if nt:
            store_fence()
    elif nb % 8 == 0:
        for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            _prefetch_row(i + ahead, n, rl, damped, q, qn, vp, vpn, w)
            for b in range(0, nb, 8):
                _row_lane8(i, b, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w,
                           part, c)
    else:
        n4 = nb - nb % 4
        n2 = nb - nb % 2
        for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            _prefetch_row(i + ahead, n, rl, damped, q, qn, vp, vpn, w)
            for b in range(0, n4, 4):
                _row_lane4(i, b, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w,
                           part, c)
            if n2 > n4:
                _row_lane2(i, n4, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w,
                           part, c)
            for b in range(n2, nb):
                _row_lane1(i, b, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w,
                           part, c)


@njit(inline="always")
def _prefetch_row(ip, n, rl, damped, q, qn, vp, vpn, w):
    """Prefetch every cache line of state row ``ip`` (``rl`` doubles per row) once: the
    flat indices in the row that are multiples of 8. Nothing past the last row."""
    if ip < n:
        for o in range((ip * rl + 7) // 8 * 8, (ip + 1) * rl, 8):
            prefetch(q, o, 0)
            prefetch(w, o, 1)
            prefetch(qn, o, 1)
            if damped:
                prefetch(vp, o, 0)
                prefetch(vpn, o, 1)


def half_list(offsets, neighbors, nx, ny, a):
    """The contact list of one-vector steps (``_half_block``), from the full CSR list.

    Rows are cut into blocks of ``HALF_BLOCK``. A contact between two rows of one block is
    kept once, in the row of the smaller index; one between two blocks stays in both rows.
    Returns (offsets [n + 1] int64, neighbors int32, nx, ny, a), the kept contacts in the
    order of the full list.
    """
    n = len(offsets) - 1
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(offsets))
    cols = np.asarray(neighbors, dtype=np.int64)
    keep = (rows // HALF_BLOCK != cols // HALF_BLOCK) | (cols > rows)
    hoff = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows[keep], minlength=n), out=hoff[1:])
    return (hoff, np.ascontiguousarray(neighbors[keep], dtype=np.int32),
            np.ascontiguousarray(nx[keep]), np.ascontiguousarray(ny[keep]),
            np.ascontiguousarray(a[keep]))


NO_HALF = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int32), np.zeros(0), np.zeros(0),
           np.zeros(0))
"""The ``half`` argument of :func:`vv_steps` that passes no half list (full-list kernels)."""


def half_buffer() -> np.ndarray:
    """Work space of ``_half_block``: one row of 2 HALF_BLOCK + 2 doubles per numba thread."""
    return np.empty((numba.config.NUMBA_NUM_THREADS, 2 * HALF_BLOCK + 2))


@njit(inline="always", fastmath=False)
def _half_block(hb, hoff, hnbr, hnx, hny, ha, eta, h, q, qn, vp, vpn, w, part, buf, fout,
                finish, nt, damped):
    """Forces of Eq. (1) on the rows of block ``hb`` of a one-vector step, from the half
    list (``half_list``); all state arrays flat (row i at 2 i). ``damped`` is a literal at
    each call site, so the undamped copy compiles without the damping (vp is not touched).

    A kept contact of rows i < j of the block is evaluated once: its force g on row i is
    added to i and subtracted from j (Newton's third law; K and B are even in n, and dq,
    dv, n all change sign from the other side), through a per-thread buffer ``buf`` of the
    block's rows that row j picks up when its turn comes. A contact to another block adds to
    row i only (slot m of the buffer takes the other half and is never read). With g = a dq
    - s n and s = (1 + a) n.dq + eta n.dv this is the force of ``_acc_damped``, summed in
    another order. The dissipation power eta (n.dv)^2 of a contact counts once (half from
    each row for a contact between blocks) into ``part[c, _P_POW, 0]`` of its row's chunk
    (0 undamped).

    ``finish``: do the velocity-Verlet update of the rows (``_finish_flat1``, non-temporal
    stores if ``nt``); else write the forces to ``fout`` [2 n] for ``_vv_chunk``. Reads
    about half the contact data of ``_row_damped1`` and runs ~20 % fewer instructions per
    row (BENCHMARKS.md, eighth session).
    """
    n = q.shape[0] // 2
    bt = buf[numba.get_thread_id()]  # this thread's row
    i0 = hb * HALF_BLOCK
    i1 = min(n, i0 + HALF_BLOCK)
    m = i1 - i0
    mu = np.uint64(m)
    for k in range(2 * m + 2):
        bt[k] = 0.0
    for c in range(i0 // CHUNK, (i1 + CHUNK - 1) // CHUNK):
        part[c, _P_POW, 0] = 0.0
    ahead = PREFETCH_BYTES // 16
    for i in range(i0, i1):
        ip = i + ahead
        if finish and ip < n and ip % 4 == 0:  # a cache line holds 4 rows
            prefetch(q, 2 * ip, 0)
            prefetch(w, 2 * ip, 1)
            if damped:
                prefetch(vp, 2 * ip, 0)
        li = np.uint64(i - i0)
        x0 = q[2 * i]
        y0 = q[2 * i + 1]
        u0 = vp[2 * i] if damped else 0.0
        v0 = vp[2 * i + 1] if damped else 0.0
        fx = bt[2 * li]
        fy = bt[2 * li + 1]
        pw = 0.0
        for e in range(np.uint64(hoff[i]), np.uint64(hoff[i + 1])):
            j = np.uint32(hnbr[e])
            ex = hnx[e]
            ey = hny[e]
            ae = ha[e]
            dqx = x0 - q[2 * j]
            dqy = y0 - q[2 * j + 1]
            if damped:
                dvn = fma(u0 - vp[2 * j], ex, (v0 - vp[2 * j + 1]) * ey)
                edv = eta * dvn
                sn = fma(1.0 + ae, fma(dqx, ex, dqy * ey), edv)
            else:
                sn = (1.0 + ae) * fma(dqx, ex, dqy * ey)
            gx = fma(ae, dqx, -(sn * ex))
            gy = fma(ae, dqy, -(sn * ey))
            fx += gx
            fy += gy
            sl = min(np.uint64(np.int64(j) - i0), mu)  # slot m: a row of another block
            bt[2 * sl] -= gx
            bt[2 * sl + 1] -= gy
            if damped:
                pw = fma((1.0 if sl < mu else 0.5) * edv, dvn, pw)
        part[i // CHUNK, _P_POW, 0] += pw
        if finish:
            _finish_flat1(i, h, damped, x0, y0, fx, fy, qn, vpn, w, nt)
        else:
            fout[2 * i] = fx
            fout[2 * i + 1] = fy


@njit(parallel=True, cache=True, fastmath=False)
def _vv_steps(offsets, neighbors, nx, ny, a, eta, h, step0, n_steps, sample_every, rec_offset,
             ph_c, ph_s, kx, ky, fixed, qa, qb, pa, pb, w, diss, pow_prev, records, part,
             snap_step, snap_q, snap_v, parallel, half, hbuf, hforce):
    """Advance Eq. (1), m q'' = -D q - B q', by ``n_steps`` steps of size ``h`` (t0).

    The scheme is velocity Verlet with the damping force evaluated at the predicted
    velocity vp_{p} = v_{p-1} + h a_{p-1} (see ``dynamics.py``), stored in the equivalent
    half-step form that needs one pass over the contacts per step and keeps no
    acceleration array:

        a_p       = -D q_p - B vp_p                (one contact pass, whole block)
        v_p       = w_{p-1/2} + h/2 a_p            (synchronised velocity, for the records)
        w_{p+1/2} = w_{p-1/2} + h a_p
        q_{p+1}   = q_p + h w_{p+1/2}
        vp_{p+1}  = w_{p+1/2} + h/2 a_p  (= v_p + h a_p)

    On entry step ``step0`` is done and (qa, pa, w) hold (q_p, vp_p, w_{p-1/2}) for
    p = step0 + 1; (qb, pb) are the spare buffers. The buffers swap every step, so on exit
    the state is in (qa, pa) if ``n_steps`` is even, else in (qb, pb). All arrays [n, 2, nb].
    At eta = 0 the vp arrays are neither read nor written.

    Every step p with p % sample_every == 0 writes ``records[p // sample_every -
    rec_offset, :, b]`` (fields ``REC_FIELDS``): L and T parts of u_dot(k_b, t_p) (Eq. (5),
    positions r0 + q_p unless ``fixed``; ph_c, ph_s [n, nb] = cos, sin(k_b . r0_i) from
    :func:`phase_table`), kinetic energy |v_p|^2/2, potential energy
    q_p.D q_p/2, |D q_p|^2, and the dissipated energy W_p = int_0^t vp.B vp dt (trapezoid;
    ``diss``, ``pow_prev`` [nb] carry it between calls). At step ``snap_step`` (q_p, v_p)
    are copied to (snap_q, snap_v). ``part`` [n_chunks, 8, nb] is work space. ``parallel``
    chooses a parallel loop over the chunks (see :func:`use_parallel`); the results are
    bitwise the same either way.

    ``half`` = (offsets, neighbors, nx, ny, a) of :func:`half_list`, or arrays of length 0:
    if given, one-vector steps (nb = 1) take their forces from it
    (``_half_block``, with ``hbuf`` from :func:`half_buffer` and ``hforce`` [2 n] the
    forces of record steps); lean and record steps stay bitwise alike.
    """
    n = qa.shape[0]
    nb = qa.shape[2]
    nchunk = (n + CHUNK - 1) // CHUNK
    damped = eta != 0.0
    hh = 0.5 * h
    hoff, hnbr, hnx, hny, ha = half
    use_half = nb == 1 and hoff.shape[0] == n + 1
    nhb = (n + HALF_BLOCK - 1) // HALF_BLOCK
    for s in range(n_steps):
        p = step0 + s + 1
        if s % 2 == 0:
            q, qn, vp, vpn = qa, qb, pa, pb
        else:
            q, qn, vp, vpn = qb, qa, pb, pa
        rec = p % sample_every == 0
        snap = p == snap_step
        lean = not (rec or snap)  # the row-in-registers kernel
        if use_half:
            nt = (lean and n >= NT_MIN_ROWS and _aligned16(qn)
                  and (not damped or _aligned16(vpn)))
            q1 = _flat(q)
            qn1 = _flat(qn)
            vp1 = _flat(vp)
            vpn1 = _flat(vpn)
            w1 = _flat(w)
            if parallel and damped:
                for hb in prange(nhb):
                    _half_block(hb, hoff, hnbr, hnx, hny, ha, eta, h, q1, qn1, vp1, vpn1, w1,
                                part, hbuf, hforce, lean, nt, True)
            elif parallel:
                for hb in prange(nhb):
                    _half_block(hb, hoff, hnbr, hnx, hny, ha, eta, h, q1, qn1, vp1, vpn1, w1,
                                part, hbuf, hforce, lean, nt, False)
            elif damped:
                for hb in range(nhb):
                    _half_block(hb, hoff, hnbr, hnx, hny, ha, eta, h, q1, qn1, vp1, vpn1, w1,
                                part, hbuf, hforce, lean, nt, True)
            else:
                for hb in range(nhb):
                    _half_block(hb, hoff, hnbr, hnx, hny, ha, eta, h, q1, qn1, vp1, vpn1, w1,
                                part, hbuf, hforce, lean, nt, False)
            if nt:
                store_fence()
        if use_half and lean:
            pass
        elif parallel and lean:
            for c in prange(nchunk):
                _lean_chunk(c, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w, part)
        elif parallel:
            for c in prange(nchunk):
                _vv_chunk(c, offsets, neighbors, nx, ny, a, eta, h, ph_c, ph_s, kx, ky, fixed,
                          q, qn, vp, vpn, w, part, rec, snap, snap_q, snap_v, use_half,
                          hforce)
        elif lean:
            for c in range(nchunk):
                _lean_chunk(c, offsets, neighbors, nx, ny, a, eta, h, q, qn, vp, vpn, w, part)
        else:
            for c in range(nchunk):
                _vv_chunk(c, offsets, neighbors, nx, ny, a, eta, h, ph_c, ph_s, kx, ky, fixed,
                          q, qn, vp, vpn, w, part, rec, snap, snap_q, snap_v, use_half,
                          hforce)
        if damped:
            for b in range(nb):
                pw = 0.0
                for c in range(nchunk):
                    pw += part[c, _P_POW, b]
                diss[b] += hh * (pow_prev[b] + pw)
                pow_prev[b] = pw
        if rec:
            r = p // sample_every - rec_offset
            for b in range(nb):
                uxr = 0.0
                uxi = 0.0
                uyr = 0.0
                uyi = 0.0
                ke = 0.0
                pe = 0.0
                f2 = 0.0
                for c in range(nchunk):
                    uxr += part[c, _P_UXR, b]
                    uxi += part[c, _P_UXI, b]
                    uyr += part[c, _P_UYR, b]
                    uyi += part[c, _P_UYI, b]
                    ke += part[c, _P_KE, b]
                    pe += part[c, _P_PE, b]
                    f2 += part[c, _P_F2, b]
                kn = math.sqrt(kx[b] * kx[b] + ky[b] * ky[b])
                khx = kx[b] / kn
                khy = ky[b] / kn
                records[r, REC_UL_RE, b] = uxr * khx + uyr * khy
                records[r, REC_UL_IM, b] = uxi * khx + uyi * khy
                records[r, REC_UT_RE, b] = -uxr * khy + uyr * khx
                records[r, REC_UT_IM, b] = -uxi * khy + uyi * khx
                records[r, REC_KE, b] = ke
                records[r, REC_PE, b] = pe
                records[r, REC_F2, b] = f2
                records[r, REC_W, b] = diss[b]


def vv_steps(*args):
    """``_vv_steps`` (the docstring there) compiled with the SLP vectoriser (``simd.py``),
    which packs the four lanes of ``_row_lane4`` into SIMD registers."""
    with slp_vectorize():
        return _vv_steps(*args)


@njit(inline="always", fastmath=False)
def _dot_chunk(c, x, y, part):
    n = x.shape[0]
    nb = x.shape[2]
    for b in range(nb):
        part[c, 0, b] = 0.0
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        for b in range(nb):
            part[c, 0, b] += x[i, 0, b] * y[i, 0, b] + x[i, 1, b] * y[i, 1, b]


@njit(parallel=True, cache=True, fastmath=False)
def block_dot(x, y, part, out):
    """out[b] = sum_i x_i . y_i per column b for x, y [n, 2, nb] (deterministic order)."""
    n = x.shape[0]
    nb = x.shape[2]
    nchunk = (n + CHUNK - 1) // CHUNK
    if nchunk >= PARALLEL_MIN_CHUNKS:
        for c in prange(nchunk):
            _dot_chunk(c, x, y, part)
    else:
        for c in range(nchunk):
            _dot_chunk(c, x, y, part)
    for b in range(nb):
        s = 0.0
        for c in range(nchunk):
            s += part[c, 0, b]
        out[b] = s
