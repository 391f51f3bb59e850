"""The row passes of a Crank-Nicolson step (``dynamics.implicit``): one contact pass per step.

A step p -> p + 1 of the trapezoidal rule is

    S v_{p+1} = rhs_p,   rhs_p = v_p - h D q_p - (h^2/4) D v_p - (h/2) B v_p,
    v_m = (v_p + v_{p+1}) / 2,   q_{p+1} = q_p + h v_m,
    W_{p+1} = W_p + (h/2) v_m.(B v_p + B v_{p+1})            (E_p - E_{p+1} = h v_m.B v_m)

with S = I + (h/2) B + (h^2/4) D (the solve is CHOLMOD's or SuperLU's, outside these
kernels). Around the solve there are two passes over the rows:

- ``cn_update``: v_m, q_{p+1}, and the first half of the dissipated work, v_m.B v_p (no
  contacts read);
- ``cn_products``: one pass over the contacts of the new state that gives D q_{p+1},
  D v_{p+1} and B v_{p+1} row by row, and from them the next right side rhs_{p+1}, the
  second half of the work, v_m.B v_{p+1}, and, at a record step, the record's sums
  (u(k, t) of Eq. (5), |v|^2/2, q.D q/2, |D q + B v|^2).

The products of a state are a function of the state alone, so the pass that starts a call
(``CrankNicolson.advance`` after a resume) gives the same bits as the one that ended the
previous step. The contact law is ``contact_law._contact`` / ``_pair_force``, the one the
explicit kernels use: (D x)_i = -sum_j g(x_i - x_j) with g = a dx - ((1 + a) n.dx) n, and
(B v)_i = eta sum_j n (n.(v_i - v_j)) (paper eqs. A3-A6, A9-A12, A15-A16). Units d0 = m =
k_n = 1; state arrays [n, 2, nb] (d0, d0/t0), block index innermost; sums are per chunk of
``CHUNK`` rows in a fixed order, so serial and parallel runs give the same bits.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from granular_sound.accel.flags import slp_vectorize
from granular_sound.dynamics._lanes import _cn_lane1, _cn_lane4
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
)
from granular_sound.dynamics.kernels import _rotate
from granular_sound.operators.products import CHUNK


@njit(inline="always", fastmath=False)
def _update_chunk(c, h, q, v, x, bv, part, damped):
    n = q.shape[0]
    nb = q.shape[2]
    for b in range(nb):
        part[c, _P_POW, b] = 0.0
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        for b in range(nb):
            mx = 0.5 * (v[i, 0, b] + x[i, 0, b])
            my = 0.5 * (v[i, 1, b] + x[i, 1, b])
            q[i, 0, b] += h * mx
            q[i, 1, b] += h * my
            v[i, 0, b] = mx
            v[i, 1, b] = my
            if damped:
                part[c, _P_POW, b] += mx * bv[i, 0, b] + my * bv[i, 1, b]


@njit(parallel=True, cache=True, fastmath=False)
def cn_update(h, q, v, x, bv, damped, parallel, part, out):
    """After the solve x = v_{p+1}: q += h v_m and v := v_m = (v + x)/2 in place; out [nb]
    = v_m.B v_p (``bv`` = B v_p; 0 if not ``damped``). ``part`` [n_chunks, 8, nb] is work
    space; ``parallel`` chooses a parallel loop over the chunks (same bits either way)."""
    n = q.shape[0]
    nb = q.shape[2]
    nchunk = (n + CHUNK - 1) // CHUNK
    if parallel:
        for c in prange(nchunk):
            _update_chunk(c, h, q, v, x, bv, part, damped)
    else:
        for c in range(nchunk):
            _update_chunk(c, h, q, v, x, bv, part, damped)
    for b in range(nb):
        s = 0.0
        for c in range(nchunk):
            s += part[c, _P_POW, b]
        out[b] = s


@njit(inline="always", fastmath=False)
def _products_chunk(c, offsets, neighbors, nx, ny, a, eta, h, q, v, vm, rhs, bv, ph_c, ph_s,
                    kx, ky, fixed, part, with_work, rec, damped):
    """The rows of chunk c: their contacts for every lane in SIMD groups of four
    (``_lanes._cn_lane4``), then single lanes, then per lane the work and record sums."""
    n = q.shape[0]
    nb = q.shape[2]
    n4 = nb - nb % 4
    for f in range(N_PART_FIELDS):
        for b in range(nb):
            part[c, f, b] = 0.0
    fr = np.empty((4, nb))
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        for b in range(0, n4, 4):
            _cn_lane4(i, b, offsets, neighbors, nx, ny, a, eta, h, q, v, rhs, bv, fr, damped)
        for b in range(n4, nb):
            _cn_lane1(i, b, offsets, neighbors, nx, ny, a, eta, h, q, v, rhs, bv, fr, damped)
        for b in range(nb):
            bvx = fr[2, b]
            bvy = fr[3, b]
            if damped and with_work:
                part[c, _P_POW, b] += vm[i, 0, b] * bvx + vm[i, 1, b] * bvy
            if rec:
                qx = q[i, 0, b]
                qy = q[i, 1, b]
                vx = v[i, 0, b]
                vy = v[i, 1, b]
                dqx = fr[0, b]
                dqy = fr[1, b]
                part[c, _P_KE, b] += 0.5 * (vx * vx + vy * vy)
                part[c, _P_PE, b] += 0.5 * (qx * dqx + qy * dqy)
                fx = dqx + bvx
                fy = dqy + bvy
                part[c, _P_F2, b] += fx * fx + fy * fy
                cs = ph_c[i, b]
                sn = ph_s[i, b]
                if not fixed:
                    cs, sn = _rotate(cs, sn, kx[b] * qx + ky[b] * qy)
                part[c, _P_UXR, b] += vx * cs
                part[c, _P_UXI, b] -= vx * sn
                part[c, _P_UYR, b] += vy * cs
                part[c, _P_UYI, b] -= vy * sn


@njit(inline="always", fastmath=False)
def _products_any(c, offsets, neighbors, nx, ny, a, eta, h, q, v, vm, rhs, bv, ph_c, ph_s, kx,
                  ky, fixed, part, with_work, rec, damped):
    """``_products_chunk`` with ``damped`` made a literal (the undamped copy compiles
    without the damping arithmetic)."""
    if damped:
        _products_chunk(c, offsets, neighbors, nx, ny, a, eta, h, q, v, vm, rhs, bv, ph_c,
                        ph_s, kx, ky, fixed, part, with_work, rec, True)
    else:
        _products_chunk(c, offsets, neighbors, nx, ny, a, eta, h, q, v, vm, rhs, bv, ph_c,
                        ph_s, kx, ky, fixed, part, with_work, rec, False)


@njit(parallel=True, cache=True, fastmath=False)
def _cn_products(offsets, neighbors, nx, ny, a, eta, h, q, v, vm, rhs, bv, ph_c, ph_s, kx, ky,
                fixed, with_work, rec, parallel, part, out):
    """One pass over the contacts of the state (q, v) [n, 2, nb]: rhs = v - h D q -
    (h^2/4) D v - (h/2) B v and bv = B v written ([n, 2, nb]); out [8, nb] the sums over
    the rows of the fields of ``contact_law`` (``_P_*``): if ``with_work``, out[_P_POW] =
    vm.B v (``vm`` [n, 2, nb] the step's mean velocity); if ``rec``, the record's sums:
    Re/Im of sum_i v_i exp(-I k_b . r_i) for x and y (r_i = r0_i + q_i unless ``fixed``;
    ph_c, ph_s [n, nb] = cos, sin(k_b . r0_i), ``kernels.phase_table``), |v|^2/2,
    q.D q/2 and |D q + B v|^2. ``eta`` = eta_n (0: undamped, bv is not written)."""
    n = q.shape[0]
    nb = q.shape[2]
    nchunk = (n + CHUNK - 1) // CHUNK
    damped = eta != 0.0
    if parallel:
        for c in prange(nchunk):
            _products_any(c, offsets, neighbors, nx, ny, a, eta, h, q, v, vm, rhs, bv, ph_c,
                          ph_s, kx, ky, fixed, part, with_work, rec, damped)
    else:
        for c in range(nchunk):
            _products_any(c, offsets, neighbors, nx, ny, a, eta, h, q, v, vm, rhs, bv, ph_c,
                          ph_s, kx, ky, fixed, part, with_work, rec, damped)
    for f in range(N_PART_FIELDS):
        for b in range(nb):
            s = 0.0
            for c in range(nchunk):
                s += part[c, f, b]
            out[f, b] = s


def cn_products(*args):
    """``_cn_products`` (the docstring there) compiled with the SLP vectoriser
    (``accel.flags.slp_vectorize``), which packs the four lanes of ``_lanes._cn_lane4``
    into SIMD registers."""
    with slp_vectorize():
        return _cn_products(*args)


__all__ = ["cn_products", "cn_update"]
