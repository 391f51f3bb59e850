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
  eta n n^T (eqs. A9-A12); (D q)_i = sum_j K_ij (q_i - q_j), (B v)_i = eta sum_j
  n_ij [n_ij . (v_i - v_j)] (eqs. A16-A17). Every kernel evaluates a contact by the one
  law of ``contact_law`` (K dq as (1 + a) n (n.dq) - a dq with fused multiply-adds,
  ``intrinsics.fma``) and updates a lane by its ``_vv_update``; the row kernels of the
  lean step, unrolled per lane width for the SLP vectoriser, are generated into
  ``_lanes.py`` by ``_generate_lanes.py``.
- One vector (nb = 1) takes its forces from a half contact list (``half_list``,
  ``_half_block``) when the caller passes one, as the numba backend does: a contact
  between two rows of one block of ``HALF_BLOCK`` rows is evaluated once and acts on both
  (Newton's third law), which reads half the contact data. Its sums run in another order,
  so it agrees with the full-list kernels (and with that vector in a block) to round-off,
  not bitwise. Without a half list one vector takes the full-list rows.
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
from granular_sound.accel.intrinsics import fma, prefetch, store_fence
from granular_sound.dynamics._lanes import (
    _force_lane1,
    _force_lane4,
    _row_damped1,
    _row_lane1,
    _row_lane2,
    _row_lane4,
    _row_lane8,
    _row_slots1,
)
from granular_sound.dynamics.contact_law import (
    _P_F2,
    _P_KE,
    _P_PE,
    _P_POW,
    _P_UXI,
    _P_UXR,
    _P_UYI,
    _P_UYR,
    N_PART_FIELDS,
    _contact,
    _energy,
    _finish_flat1,
    _finish_lane,
    _pair_force,
)
from granular_sound.operators.products import CHUNK, PARALLEL_MIN_CHUNKS

PREFETCH_BYTES = 16384
"""How far ahead (bytes of one state array) the lean step prefetches the state rows it will
read and write (``_lean_chunk``): 16 KB in each of up to five arrays, well inside a 256 KB
L2. Measured at N = 2^21 (BENCHMARKS.md): 4-32 KB all make blocks of four and eight 10-20 %
faster than no prefetch, 16-32 KB ~5 % faster than 4-8 KB for a block of eight; one vector
is unchanged. The contact data are not prefetched: that makes one vector ~10 % slower."""

NT_MIN_ROWS = 1 << 19
"""From this many particles on, an undamped one-vector lean step writes q_next with
non-temporal stores (no write-allocate: 16 of ~220 bytes per particle less traffic), if its
data are 16-byte aligned. Measured at 2^21 only (BENCHMARKS.md): 4-8 % faster undamped;
damped (q_next and vp_next non-temporal) within noise on one machine and 4.6x slower on
another, so damped steps store normally. Smaller states may stay in cache from step to
step, where stores that bypass it could only hurt."""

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
def _row_forces(i, offsets, neighbors, nx, ny, a, eta, q, vp, part, c, fr):
    """The forces -(D q + B vp)_i of every lane of row i into ``fr`` [2, nb], a quarter of
    the row's dq.K dq per lane into ``part[c, _P_PE]`` and, damped, half of its eta
    (n.dv)^2 into ``part[c, _P_POW]``: the record step's contacts, by the lean step's
    arithmetic per lane, in SIMD groups of four (``_force_lane4``), then single lanes."""
    nb = q.shape[2]
    n4 = nb - nb % 4
    for b in range(0, n4, 4):
        _force_lane4(i, b, offsets, neighbors, nx, ny, a, eta, q, vp, part, c, fr)
    for b in range(n4, nb):
        _force_lane1(i, b, offsets, neighbors, nx, ny, a, eta, q, vp, part, c, fr)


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

    ``pre``: the forces come from ``fpre`` [2 n] and the chunk's dissipation power and
    potential energy are already in ``part[c, _P_POW]`` and ``part[c, _P_PE]`` (a
    one-vector step, from ``_half_block``); else from ``_row_forces`` row by row."""
    n = q.shape[0]
    nb = q.shape[2]
    damped = eta != 0.0
    hh = 0.5 * h
    for f in range(N_PART_FIELDS):
        if not pre or (f != _P_POW and f != _P_PE):
            for b in range(nb):
                part[c, f, b] = 0.0
    fr = np.empty((2, nb))
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        if not pre:
            _row_forces(i, offsets, neighbors, nx, ny, a, eta, q, vp, part, c, fr)
        for b in range(nb):
            if pre:
                ax = fpre[2 * i]
                ay = fpre[2 * i + 1]
            else:
                ax = fr[0, b]
                ay = fr[1, b]
            vx = fma(hh, ax, w[i, 0, b])  # v_p, the synchronised velocity of the records
            vy = fma(hh, ay, w[i, 1, b])
            qx = q[i, 0, b]
            qy = q[i, 1, b]
            _finish_lane(i, b, h, damped, qx, qy, ax, ay, q, qn, vpn, w)
            if rec:
                part[c, _P_KE, b] += 0.5 * (vx * vx + vy * vy)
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
    non-temporal stores of q_next from ``NT_MIN_ROWS`` rows on when undamped; a block whose
    size is a multiple of eight in SIMD groups of eight (``_row_lane8``), any other in
    groups of four (``_row_lane4``), then a pair (``_row_lane2``), then one
    (``_row_lane1``).

    The same arithmetic in the same order per vector as ``_vv_chunk`` (so bitwise the same
    result, tested), which takes its forces from the force rows of the same lanes
    (``_row_forces``) and then makes the records in a loop over the block. The group loop
    sits inside the row loop, so the contacts of a row are read from memory once for the
    whole block.

    The state rows ``PREFETCH_BYTES`` ahead are prefetched (q, vp to be read; qn, vpn, w to
    be written): with a block of eight a row is 128 bytes in each of five arrays, more
    streams than the hardware prefetcher keeps ahead of. A hint only: no value changes.
    With the prefetch the loop for a block of eight at 2^21 runs at the speed it has in
    cache, so the arithmetic decides, and one group of eight (512-bit registers where the
    processor has AVX-512) beats two groups of four by 15-25 % (BENCHMARKS.md; without
    the prefetch the two measure alike).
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
        nt = n >= NT_MIN_ROWS and not damped and _aligned16(qn)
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
                finish, nt, energy):
    """Forces of Eq. (1) on the rows of block ``hb`` of a one-vector step, from the half
    list (``half_list``); all state arrays flat (row i at 2 i).

    A kept contact of rows i < j of the block is evaluated once: its force g on row i
    (``_pair_force``) is added to i and subtracted from j (Newton's third law), through a
    per-thread buffer ``buf`` of the block's rows that row j picks up when its turn comes.
    A contact to another block adds to row i only (slot m of the buffer takes the other
    half and is never read). g is the force of ``_acc``, summed in another order. The
    dissipation power eta (n.dv)^2 of a contact counts once (half from each row for a
    contact between blocks) into ``part[c, _P_POW, 0]`` of its row's chunk (0 undamped).

    ``finish``: do the velocity-Verlet update of the rows (``_finish_flat1``, non-temporal
    stores if ``nt``); else write the forces to ``fout`` [2 n] for ``_vv_chunk``.
    ``energy`` (a record step): also the potential energy q.D q / 2 of the block's contacts,
    each counted once (a quarter of dq.K dq from each side of a contact between blocks),
    into ``part[c, _P_PE, 0]``, so the record step needs no second pass over the contacts. Reads
    about half the contact data of ``_row_damped1`` and runs ~20 % fewer instructions per
    row (BENCHMARKS.md).
    """
    n = q.shape[0] // 2
    bt = buf[numba.get_thread_id()]  # this thread's row
    i0 = hb * HALF_BLOCK
    i1 = min(n, i0 + HALF_BLOCK)
    for k in range(2 * (i1 - i0) + 2):
        bt[k] = 0.0
    for c in range(i0 // CHUNK, (i1 + CHUNK - 1) // CHUNK):
        part[c, _P_POW, 0] = 0.0
        part[c, _P_PE, 0] = 0.0
    if eta != 0.0 and energy:
        _half_rows(i0, i1, hoff, hnbr, hnx, hny, ha, eta, h, q, qn, vp, vpn, w, part, bt, fout,
                   finish, nt, True, True)
    elif eta != 0.0:
        _half_rows(i0, i1, hoff, hnbr, hnx, hny, ha, eta, h, q, qn, vp, vpn, w, part, bt, fout,
                   finish, nt, True, False)
    elif energy:
        _half_rows(i0, i1, hoff, hnbr, hnx, hny, ha, eta, h, q, qn, vp, vpn, w, part, bt, fout,
                   finish, nt, False, True)
    else:
        _half_rows(i0, i1, hoff, hnbr, hnx, hny, ha, eta, h, q, qn, vp, vpn, w, part, bt, fout,
                   finish, nt, False, False)


@njit(inline="always", fastmath=False)
def _half_rows(i0, i1, hoff, hnbr, hnx, hny, ha, eta, h, q, qn, vp, vpn, w, part, bt, fout,
               finish, nt, damped, energy):
    """The rows i0..i1-1 of ``_half_block`` with its zeroed buffer row ``bt``. ``damped``
    and ``energy`` are literals at each call site, so the undamped copy compiles without the
    damping (vp is not touched) and the lean one without the energy."""
    n = q.shape[0] // 2
    mu = np.uint64(i1 - i0)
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
        pe = 0.0
        for e in range(np.uint64(hoff[i]), np.uint64(hoff[i + 1])):
            j = np.uint32(hnbr[e])
            ex = hnx[e]
            ey = hny[e]
            ae = ha[e]
            dqx = x0 - q[2 * j]
            dqy = y0 - q[2 * j + 1]
            dvx = u0 - vp[2 * j] if damped else 0.0
            dvy = v0 - vp[2 * j + 1] if damped else 0.0
            sn, edv, dvn = _contact(ex, ey, 1.0 + ae, eta, dqx, dqy, dvx, dvy, damped)
            gx, gy = _pair_force(ex, ey, ae, sn, dqx, dqy)
            fx += gx
            fy += gy
            sl = min(np.uint64(np.int64(j) - i0), mu)  # slot m: a row of another block
            bt[2 * sl] -= gx
            bt[2 * sl + 1] -= gy
            if damped:
                pw = fma((1.0 if sl < mu else 0.5) * edv, dvn, pw)
            if energy:
                pe += (0.5 if sl < mu else 0.25) * _energy(ex, ey, ae, dqx, dqy)
        part[i // CHUNK, _P_POW, 0] += pw
        if energy:
            part[i // CHUNK, _P_PE, 0] += pe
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
            nt = lean and n >= NT_MIN_ROWS and not damped and _aligned16(qn)
            q1 = _flat(q)
            qn1 = _flat(qn)
            vp1 = _flat(vp)
            vpn1 = _flat(vpn)
            w1 = _flat(w)
            if parallel:
                for hb in prange(nhb):
                    _half_block(hb, hoff, hnbr, hnx, hny, ha, eta, h, q1, qn1, vp1, vpn1, w1,
                                part, hbuf, hforce, lean, nt, rec)
            else:
                for hb in range(nhb):
                    _half_block(hb, hoff, hnbr, hnx, hny, ha, eta, h, q1, qn1, vp1, vpn1, w1,
                                part, hbuf, hforce, lean, nt, rec)
            if nt:
                store_fence()
        # Lean and record steps in loops of their own: with both in one parallel loop body
        # the lean rows compile slower (damped blocks of four at 2^18: 10-35 % per step).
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
    """``_vv_steps`` (the docstring there) compiled with the SLP vectoriser
    (``accel.flags.slp_vectorize``), which packs the lanes of the rows of ``_lanes``
    (``_row_lane2``, ``_row_lane4``, ``_row_lane8``) into SIMD registers."""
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

