"""The arithmetic of one contact and of one lane, written once for every integrator kernel.

Every kernel variant of ``kernels.py`` (record or lean step, block or one vector, full or
half contact list, serial or parallel) and every row of ``_lanes.py`` (generated per lane
width by ``_generate_lanes.py``) evaluates a contact with ``_contact`` and finishes a lane
with ``_vv_update``; they differ only in how they walk the contacts and sum the results.

Units d0 = m = k_n = 1 (force = acceleration). A contact of row i with row j has the unit
normal n (from j to i), the scaled overlap a = xi/r, dq = q_i - q_j and dv = vp_i - vp_j.
Its stiffness block (paper eqs. A3-A6) is K = n n^T - a t t^T = (1 + a) n n^T - a 1 (n, t
orthonormal) and its damping block (eqs. A9-A12) eta n n^T, so the force on row i (eqs.
A16-A17) is

    g = -K dq - eta n (n.dv) = a dq - s n,   s = (1 + a) n.dq + eta n.dv.

Products and sums are fused (``intrinsics.fma``, one rounding) in a fixed order, so every
variant gives the same bits per contact; ``damped`` is a literal at every call site
(the undamped code has no damping arithmetic and reads no velocity).

numba caches a kernel by its own source file only: after editing this module delete the
caches (``find src -name "*.nb[ic]" -delete``), or ``kernels.py`` runs the old code.
"""

from __future__ import annotations

from numba import njit

from granular_sound.accel.intrinsics import fma, store_nt2

# Fields of the per-chunk partial sums ``part[c, field, b]`` of the kernels.
_P_UXR, _P_UXI, _P_UYR, _P_UYI, _P_KE, _P_PE, _P_F2, _P_POW = range(8)
N_PART_FIELDS = 8


@njit(inline="always", fastmath=False)
def _contact(ex, ey, ce, eta, dqx, dqy, dvx, dvy, damped):
    """The contact law: (s, eta n.dv, n.dv) with s = ce n.dq + eta n.dv, n = (ex, ey).

    ``ce`` is 1 + a (times 0 for an empty slot of ``_lanes._row_slots1``). Undamped
    (``damped`` False) s = ce n.dq and dv is not used; the other two are 0."""
    ndq = fma(dqx, ex, dqy * ey)
    if damped:
        dvn = fma(dvx, ex, dvy * ey)
        edv = eta * dvn
        return fma(ce, ndq, edv), edv, dvn
    return ce * ndq, 0.0, 0.0


@njit(inline="always", fastmath=False)
def _acc(ex, ey, ae, ce, eta, dqx, dqy, dvx, dvy, sx, sy, tx, ty, pw, damped):
    """Add one contact of a row to the sums of one lane: (sx, sy) = sum_j s_j n_j, (tx, ty)
    = sum_j a_j dq_j and, if ``damped``, pw = sum_j eta (n_j.dv_j)^2 (the contacts'
    dissipated power, counted from both rows). The row's force -(D q + B vp)_i is then
    (tx - sx, ty - sy): 10 operations per contact and lane undamped, 16 damped, against 17
    and 27 for the product written with the tangent. Returns the new (sx, sy, tx, ty, pw)
    (pw unchanged undamped)."""
    sn, edv, dvn = _contact(ex, ey, ce, eta, dqx, dqy, dvx, dvy, damped)
    return (fma(sn, ex, sx), fma(sn, ey, sy), fma(ae, dqx, tx), fma(ae, dqy, ty),
            fma(edv, dvn, pw) if damped else pw)


@njit(inline="always", fastmath=False)
def _pair_force(ex, ey, ae, sn, dqx, dqy):
    """The force g = a dq - s n of one contact on row i, from s of ``_contact`` (row j
    gets -g: K and B are even in n, and dq, dv, n all change sign from its side)."""
    return fma(ae, dqx, -(sn * ex)), fma(ae, dqy, -(sn * ey))


@njit(inline="always", fastmath=False)
def _energy(ex, ey, ae, dqx, dqy):
    """dq.K dq = (n.dq)^2 - a (t.dq)^2 of one contact (twice its potential energy counted
    from one row; the record steps sum it over both rows and take a quarter)."""
    ndq = ex * dqx + ey * dqy
    tdq = ex * dqy - ey * dqx
    return ndq * ndq - ae * tdq * tdq


@njit(inline="always", fastmath=False)
def _vv_update(h, fx, fy, wx, wy, qx, qy):
    """The velocity-Verlet update of one lane (``kernels._vv_steps``) from a_p = (fx, fy),
    w_{p-1/2} = (wx, wy) and q_p = (qx, qy): returns w_{p+1/2} = w_{p-1/2} + h a_p,
    q_{p+1} = q_p + h w_{p+1/2} and vp_{p+1} = w_{p+1/2} + h/2 a_p, x and y each."""
    hh = 0.5 * h
    wx = fma(h, fx, wx)
    wy = fma(h, fy, wy)
    return wx, wy, fma(h, wx, qx), fma(h, wy, qy), fma(hh, fx, wx), fma(hh, fy, wy)


@njit(inline="always", fastmath=False)
def _finish_lane(i, b, h, damped, qx, qy, fx, fy, q, qn, vpn, w):
    """``_vv_update`` of lane b of row i on state arrays [n, 2, nb]: w, q_next and, if
    ``damped``, vp_next written."""
    wx, wy, qnx, qny, vx, vy = _vv_update(h, fx, fy, w[i, 0, b], w[i, 1, b], qx, qy)
    w[i, 0, b] = wx
    w[i, 1, b] = wy
    qn[i, 0, b] = qnx
    qn[i, 1, b] = qny
    if damped:
        vpn[i, 0, b] = vx
        vpn[i, 1, b] = vy


@njit(inline="always", fastmath=False)
def _finish_flat1(i, h, damped, qx, qy, fx, fy, qn, vpn, w, nt):
    """``_finish_lane`` for one vector on flat state arrays (row i at 2 i); q_next and
    vp_next with non-temporal stores if ``nt`` (``intrinsics.store_nt2``: the caller checks
    16-byte alignment)."""
    wx, wy, qnx, qny, vx, vy = _vv_update(h, fx, fy, w[2 * i], w[2 * i + 1], qx, qy)
    w[2 * i] = wx
    w[2 * i + 1] = wy
    if nt:
        store_nt2(qn, 2 * i, qnx, qny)
        if damped:
            store_nt2(vpn, 2 * i, vx, vy)
    else:
        qn[2 * i] = qnx
        qn[2 * i + 1] = qny
        if damped:
            vpn[2 * i] = vx
            vpn[2 * i + 1] = vy
