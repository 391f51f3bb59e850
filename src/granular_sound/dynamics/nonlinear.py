"""Nonlinear standing waves: the full contact law on the actual positions, contacts that open
and close (beyond the paper's linear Eq. (1); docs/PHYSICS.md, "Nonlinear standing waves").

The disks move under the force law the packing was made with, evaluated at the actual
positions r_i(t) = r_i(0) + u_i(t) (units d0 = m = k_n = 1, t0 = 1, eps = eta_n):

    F_i = sum_j [ xi_ij n_ij - eta_n (v_ij . n_ij) n_ij ] H(xi_ij)

with overlap xi_ij = (d_i + d_j)/2 - r_ij, n_ij = (r_i - r_j)/r_ij, v_ij = v_i - v_j and
H the step function: the harmonic normal overlap of eq. A2 (``jamming.forces.harmonic_pair``
over ``jamming.forces.displacement``, the one source of the law) and the paper's normal
dashpot (Eq. 2, A8), both acting only while the disks touch. About the relaxed packing
(F_i(r(0)) = 0) the law linearises exactly to Eq. (1): d F_i / d u_j is -D_ij (A3-A6, the
-a t t^T term is the turning of the bond) and d F_i / d v_j at u = 0 is -B_ij (A9-A12), so
F = -D q - B q' + O(|q|^2, |q| |q'|) and a run approaches the linear one as |A| -> 0.

Reference state and rattlers
----------------------------
A relaxed packing is in equilibrium only to its tolerance (max_i |F_i| < 1e-9): the
residual forces F_i(r(0)) drive a motion that does not scale with |A|, whose share of the
VAF grows as 1/|A| (2e-4 at |A| = 1e-6 on an N = 1024 packing). By default the constant
force -F_i(r(0)) is added to every disk (``residual="subtract"``), so that r(0) is an exact
equilibrium, as Eq. (1) assumes; ``residual="keep"`` leaves the bare law. Rattlers are
excluded as in the linear runs (``exclude_rattlers``): taken out of the system, neither
seen nor touched by the other disks; kept, they move as every other disk.

Integrator
----------
The velocity Verlet of ``dynamics.simulation`` with the damping force at the predicted
velocity vp_{p} = v_{p-1} + h a_{p-1}, in the same half-step form (arrays [n, 2]):

    a_p       = F(r_p, vp_p)                  (one pass over the neighbour list)
    v_p       = w_{p-1/2} + h/2 a_p           (the synchronised velocity of the records)
    w_{p+1/2} = w_{p-1/2} + h a_p
    r_{p+1}   = r_p + h w_{p+1/2}
    vp_{p+1}  = w_{p+1/2} + h/2 a_p

started from r_0 = r(0), v_0 = A sin(k . r_i(0)) (Eq. 3), a_0 = F(r_0, v_0). The dissipated
work W = int vp.B(r) vp dt, B(r) eta_n n n^T over the pairs in contact at r, is summed by
the trapezoid rule as in the linear runs, so E(0) - E(t) - W(t) = O(h^2).

Neighbour list
--------------
A Verlet list (``jamming.neighbors.build_neighbor_list``: a cell list, pairs closer than
(d_i + d_j)/2 + skin) is built at the start and rebuilt, at the wrapped positions, as soon as
a disk has moved more than skin/2 from where it was at the last build: then no pair outside
the list can touch. A disk that has moved further than the whole skin before the check
caught it (more than skin/2 in one step) stops the run with ``IntegrationDiverged``. Rows
whose pairs do not cross the periodic boundary skip the minimum image (the wrap flags of
the list, as FIRE uses them). A list is a function of the positions it was built at, which
a checkpoint stores, so a resumed run rebuilds the same list and repeats the same sums.

Records
-------
Those of the linear run file (``kernels.REC_FIELDS``), one per ``sample_every`` steps:
u_L, u_T of Eq. (5) with r_i(t) (the wrapped positions: k is a wave vector of the box, so
exp(-i k . r) does not see the wrapping), the kinetic energy |v|^2/2, the potential energy
sum_contacts xi^2/2 - E_c(0) (E_c(0) the contact energy of the packing at t = 0, so the
record starts at 0 and equals q.D q/2 + O(q^3)), |F_el|^2 of the elastic forces, the
dissipated work (with a subtracted residual the potential energy also holds the work of
that constant force, -sum_i F_ext,i . u_i, so that E = KE + PE is the conserved energy at
eps = 0); and, per record, the number of pairs in contact, the contacts of t = 0
that are open (``contacts_opened``) and the pairs in contact that were not at t = 0
(``contacts_closed``).

Modes
-----
Superposition does not hold, so each mode of a block is its own trajectory, with its own
neighbour list; all of a block's trajectories advance in step, and their records share one
time grid and one run file.
"""

from __future__ import annotations

import json
import math
import numbers
import os
from collections.abc import Callable, Iterable
from pathlib import Path

import h5py
import numpy as np
import xarray as xr
from numba import njit, prange

from granular_sound.dynamics import kernels
from granular_sound.dynamics.driver import RunBuffers, drive
from granular_sound.dynamics.implicit import carried_frequency
from granular_sound.dynamics.simulation import (
    VERLET_STEPS_PER_PERIOD,
    _fingerprint,
    _run_dataset,
    _write_run,
    accurate_verlet_timestep,
    default_sample_every,
    estimate_bounds,
    fitted_timestep,
    open_run,
    plan_outputs,
    record_count,
    stability_fraction,
    validate_run_parameters,
)
from granular_sound.dynamics.waves import (
    DEFAULT_AMPLITUDE,
    as_modes,
    check_mode,
    initial_velocities,
    mode_block,
)
from granular_sound.errors import InputError, IntegrationDiverged, NotInEquilibrium
from granular_sound.geometry.box import Box
from granular_sound.io.atomic import atomic_path
from granular_sound.jamming.forces import displacement, harmonic_pair
from granular_sound.jamming.jit import serial_and_parallel
from granular_sound.jamming.neighbors import build_neighbor_list, fitted_skin
from granular_sound.jamming.packing import Packing, PackingState, analyse
from granular_sound.operators.contact_operator import build_operator
from granular_sound.operators.products import CHUNK
from granular_sound.resources import check_memory, run_bytes

__all__ = [
    "NONLINEAR_INTEGRATOR",
    "DEFAULT_SKIN",
    "EQUILIBRIUM_TOLERANCE",
    "REC_OPENED",
    "REC_CLOSED",
    "REC_CONTACTS",
    "N_NL_FIELDS",
    "NonlinearTrajectory",
    "nonlinear_forces",
    "validate_amplitude",
    "simulate_nonlinear",
]

NONLINEAR_INTEGRATOR = ("velocity Verlet on the full contact law (harmonic overlap and normal "
                        "dashpot at the actual positions, contacts open and close), damping "
                        "force at the predicted velocity v_n + dt a_n")
NONLINEAR_CHECKPOINT_FORMAT = "granular-sound nonlinear checkpoint"
DEFAULT_SKIN = 0.1
"""Verlet skin (d0). A standing wave of amplitude |A| displaces disks by ~|A|/Omega: below
|A| ~ 1e-3 the list of the start serves the whole run; at |A| = 1e-2 on the longest waves
it is rebuilt every few hundred steps."""
RESIDUAL_MODES = ("subtract", "keep")
EQUILIBRIUM_TOLERANCE = 1e-9
"""A packing whose largest force on an active disk, max_i |F_i(r(0))|, is not below this
(k_n d0, the relaxation's tolerance) is refused: Eq. (1) and its limit assume equilibrium."""

# Fields of one record: kernels.REC_FIELDS, then the contact counts.
REC_OPENED, REC_CLOSED, REC_CONTACTS = 8, 9, 10
N_NL_FIELDS = 11

# Partial sums per chunk of rows.
_KE, _PE, _POW, _F2, _UXR, _UXI, _UYR, _UYI, _D2, _TOUCH, _TINIT = range(11)
_N_PART = 11
# Why a block of steps stopped.
_DONE, _REBUILD, _NONFINITE = 0, 1, 2


# ------------------------------------------------------------------ kernels
@njit(cache=True, inline="always")
def _row(periodic, damped, rec, i, pos, vp, diam, offsets, nbr, init, lx, ly, ilx, ily, eta):
    """The contact forces on disk i over its row of the neighbour list (k_n d0).

    Returns (fx, fy) elastic (``harmonic_pair``), (gx, gy) the dashpot -eta (v_ij.n) n of
    the pairs in contact (``damped``), and on record steps (``rec``) half the row's pair
    energies (xi^2/4 per pair: a full list sees each pair from both ends), half its
    dissipated power eta (v_ij.n)^2 / 2, the pairs in contact and those among them flagged
    in ``init`` (contacts of t = 0). The power is summed on every damped step.
    """
    xi_ = pos[i, 0]
    yi_ = pos[i, 1]
    di = diam[i]
    vxi = 0.0
    vyi = 0.0
    if damped:
        vxi = vp[i, 0]
        vyi = vp[i, 1]
    fx = 0.0
    fy = 0.0
    gx = 0.0
    gy = 0.0
    e = 0.0
    pw = 0.0
    nt = 0.0
    ni = 0.0
    for p in range(offsets[i], offsets[i + 1]):
        j = nbr[p]
        dx, dy = displacement(periodic, xi_, yi_, pos[j, 0], pos[j, 1], lx, ly, ilx, ily)
        s = 0.5 * (di + diam[j])
        pfx, pfy, pe = harmonic_pair(dx, dy, s)
        fx += pfx
        fy += pfy
        if damped or rec:
            r2 = dx * dx + dy * dy
            touch = 1.0 if np.sqrt(r2) < s else 0.0
            if damped:
                dd = (vxi - vp[j, 0]) * dx + (vyi - vp[j, 1]) * dy
                g = touch * eta * dd / r2
                gx -= g * dx
                gy -= g * dy
                pw += g * dd
            if rec:
                e += pe
                nt += touch
                ni += touch * init[p]
    return fx, fy, gx, gy, e, 0.5 * pw, nt, ni


@njit(cache=True, inline="always")
def _row_any(damped, rec, i, pos, vp, diam, offsets, nbr, wrap, init, lx, ly, ilx, ily, eta):
    if wrap[i]:
        return _row(True, damped, rec, i, pos, vp, diam, offsets, nbr, init, lx, ly, ilx, ily,
                    eta)
    return _row(False, damped, rec, i, pos, vp, diam, offsets, nbr, init, lx, ly, ilx, ily, eta)


@njit(cache=True, inline="always")
def _step_chunk(c, pos, posn, vp, vpn, w, ref, origin, diam, fext, offsets, nbr, wrap, init,
                lx, ly, eta, h, kx, ky, damped, rec, part):
    """One velocity-Verlet step of rows c*CHUNK.. of the chunk (module docstring): the
    forces at (pos, vp), then w, posn, vpn of the row; partial sums into part[c]."""
    n = pos.shape[0]
    ilx = 1.0 / lx
    ily = 1.0 / ly
    hh = 0.5 * h
    for f in range(_N_PART):
        part[c, f] = 0.0
    d2max = 0.0
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        fx, fy, gx, gy, e, pw, nt, ni = _row_any(damped, rec, i, pos, vp, diam, offsets, nbr,
                                                 wrap, init, lx, ly, ilx, ily, eta)
        ex = fx + fext[i, 0]
        ey = fy + fext[i, 1]
        ax = ex + gx
        ay = ey + gy
        if rec:
            vx = w[i, 0] + hh * ax
            vy = w[i, 1] + hh * ay
            part[c, _KE] += 0.5 * (vx * vx + vy * vy)
            part[c, _PE] += e - (fext[i, 0] * (pos[i, 0] - origin[i, 0])
                                 + fext[i, 1] * (pos[i, 1] - origin[i, 1]))
            part[c, _F2] += ex * ex + ey * ey
            part[c, _TOUCH] += nt
            part[c, _TINIT] += ni
            ph = kx * pos[i, 0] + ky * pos[i, 1]
            cs = math.cos(ph)
            sn = math.sin(ph)
            part[c, _UXR] += vx * cs
            part[c, _UXI] -= vx * sn
            part[c, _UYR] += vy * cs
            part[c, _UYI] -= vy * sn
        if damped:
            part[c, _POW] += pw
        wx = w[i, 0] + h * ax
        wy = w[i, 1] + h * ay
        w[i, 0] = wx
        w[i, 1] = wy
        px = pos[i, 0] + h * wx
        py = pos[i, 1] + h * wy
        posn[i, 0] = px
        posn[i, 1] = py
        if damped:
            vpn[i, 0] = wx + hh * ax
            vpn[i, 1] = wy + hh * ay
        ddx = px - ref[i, 0]
        ddy = py - ref[i, 1]
        d2 = ddx * ddx + ddy * ddy
        # NOTE: "not (d2 <= d2max)" so that a NaN displacement reaches the check
        if not d2 <= d2max:
            d2max = d2
    part[c, _D2] = d2max


def _steps_impl(pa, pb, va, vb, w, ref, origin, diam, fext, offsets, nbr, wrap, init, lx, ly,
                eta, h, kx, ky, step0, n_steps, sample_every, records, diss, e0, n_init, d2_limit,
                part):
    """Up to ``n_steps`` steps from step ``step0`` (done): (pa, va, w) hold (r_p, vp_p,
    w_{p-1/2}) for p = step0 + 1, (pb, vb) the spare buffers; they swap every step, so after
    an odd number of steps the state is in (pb, vb). Stops after a step whose new positions
    are more than sqrt(d2_limit) from ``ref`` (the list must be rebuilt) or not finite.
    Records of steps p % sample_every == 0 go to records[p // sample_every] (fields of the
    module: ``kernels.REC_FIELDS`` then REC_OPENED, REC_CLOSED, REC_CONTACTS); ``diss`` [2]
    carries (W, the power of the last step). Returns (steps done, status, largest squared
    displacement from ``ref``)."""
    n = pa.shape[0]
    nchunk = (n + CHUNK - 1) // CHUNK
    damped = eta != 0.0
    hh = 0.5 * h
    kn = math.sqrt(kx * kx + ky * ky)
    khx = kx / kn
    khy = ky / kn
    d2max = 0.0
    for s in range(n_steps):
        p = step0 + s + 1
        if s % 2 == 0:
            pos, posn, vp, vpn = pa, pb, va, vb
        else:
            pos, posn, vp, vpn = pb, pa, vb, va
        rec = p % sample_every == 0
        for c in prange(nchunk):
            _step_chunk(c, pos, posn, vp, vpn, w, ref, origin, diam, fext, offsets, nbr, wrap,
                        init, lx, ly, eta, h, kx, ky, damped, rec, part)
        d2max = 0.0
        pw = 0.0
        for c in range(nchunk):
            pw += part[c, _POW]
            if not part[c, _D2] <= d2max:
                d2max = part[c, _D2]
        if damped:
            diss[0] += hh * (diss[1] + pw)
            diss[1] = pw
        if rec:
            r = p // sample_every
            sums = np.zeros(_N_PART)
            for c in range(nchunk):
                for f in range(_N_PART):
                    sums[f] += part[c, f]
            records[r, kernels.REC_UL_RE] = sums[_UXR] * khx + sums[_UYR] * khy
            records[r, kernels.REC_UL_IM] = sums[_UXI] * khx + sums[_UYI] * khy
            records[r, kernels.REC_UT_RE] = -sums[_UXR] * khy + sums[_UYR] * khx
            records[r, kernels.REC_UT_IM] = -sums[_UXI] * khy + sums[_UYI] * khx
            records[r, kernels.REC_KE] = sums[_KE]
            records[r, kernels.REC_PE] = sums[_PE] - e0
            records[r, kernels.REC_F2] = sums[_F2]
            records[r, kernels.REC_W] = diss[0]
            records[r, REC_OPENED] = n_init - 0.5 * sums[_TINIT]
            records[r, REC_CLOSED] = 0.5 * (sums[_TOUCH] - sums[_TINIT])
            records[r, REC_CONTACTS] = 0.5 * sums[_TOUCH]
            if not abs(sums[_KE]) <= 1e300:
                return s + 1, _NONFINITE, d2max
        if not d2max <= 1e300:
            return s + 1, _NONFINITE, d2max
        if d2max > d2_limit:
            return s + 1, _REBUILD, d2max
    return n_steps, _DONE, d2max


_steps_serial, _steps_parallel = serial_and_parallel(_steps_impl, error_model="numpy")


def _evaluate_impl(pos, v, origin, diam, fext, offsets, nbr, wrap, init, lx, ly, eta, kx, ky,
                   force, part):
    """The full force F(pos, v) [n, 2] into ``force`` and every record sum into part
    [n_chunks, 11] (with v as the synchronised velocity): the start of a run and the tests."""
    n = pos.shape[0]
    nchunk = (n + CHUNK - 1) // CHUNK
    damped = eta != 0.0
    ilx = 1.0 / lx
    ily = 1.0 / ly
    for c in prange(nchunk):
        for f in range(_N_PART):
            part[c, f] = 0.0
        for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            fx, fy, gx, gy, e, pw, nt, ni = _row_any(damped, True, i, pos, v, diam, offsets,
                                                     nbr, wrap, init, lx, ly, ilx, ily, eta)
            ex = fx + fext[i, 0]
            ey = fy + fext[i, 1]
            force[i, 0] = ex + gx
            force[i, 1] = ey + gy
            vx = v[i, 0]
            vy = v[i, 1]
            part[c, _KE] += 0.5 * (vx * vx + vy * vy)
            part[c, _PE] += e - (fext[i, 0] * (pos[i, 0] - origin[i, 0])
                                 + fext[i, 1] * (pos[i, 1] - origin[i, 1]))
            part[c, _POW] += pw
            part[c, _F2] += ex * ex + ey * ey
            part[c, _TOUCH] += nt
            part[c, _TINIT] += ni
            ph = kx * pos[i, 0] + ky * pos[i, 1]
            cs = math.cos(ph)
            sn = math.sin(ph)
            part[c, _UXR] += vx * cs
            part[c, _UXI] -= vx * sn
            part[c, _UYR] += vy * cs
            part[c, _UYI] -= vy * sn


_evaluate_serial, _evaluate_parallel = serial_and_parallel(_evaluate_impl, error_model="numpy")


@njit(cache=True, error_model="numpy")
def _touching(pos, diam, offsets, nbr, wrap, lx, ly, out):
    """out[p] = 1 where the pair of list entry p is in contact (r < (d_i + d_j)/2, the test
    of ``_row``), else 0."""
    ilx = 1.0 / lx
    ily = 1.0 / ly
    for i in range(pos.shape[0]):
        for p in range(offsets[i], offsets[i + 1]):
            j = nbr[p]
            if wrap[i]:
                dx, dy = displacement(True, pos[i, 0], pos[i, 1], pos[j, 0], pos[j, 1], lx,
                                      ly, ilx, ily)
            else:
                dx, dy = displacement(False, pos[i, 0], pos[i, 1], pos[j, 0], pos[j, 1], lx,
                                      ly, ilx, ily)
            out[p] = 1.0 if np.sqrt(dx * dx + dy * dy) < 0.5 * (diam[i] + diam[j]) else 0.0


@njit(cache=True)
def _wrap_inplace(pos, origin, lx, ly):
    """Positions [n, 2] folded into [0, lx) x [0, ly) in place; ``origin`` [n, 2] moved by
    the same multiples of the box lengths, so that pos - origin (the displacement u_i)
    is unchanged."""
    for i in range(pos.shape[0]):
        for a in range(2):
            length = lx if a == 0 else ly
            shift = length * np.floor(pos[i, a] / length)
            m = pos[i, a] - shift
            if m >= length:
                m -= length
                shift += length
            if m < 0.0:
                m = 0.0
            pos[i, a] = m
            origin[i, a] -= shift


# ------------------------------------------------------------------ one trajectory
class NonlinearTrajectory:
    """One standing wave under the full contact law (module docstring): disks at
    ``positions`` [n, 2] (d0) with ``diameters`` [n] in ``box``, inelasticity ``eps``,
    step ``dt`` (t0), the Fourier record at wave vector ``k`` (2,) (1/d0), Verlet ``skin``
    (d0). ``external`` [n, 2]: a constant force added to every disk (default none).

    ``start(v0)`` takes step 0 and returns the record of t = 0; ``advance(n_steps,
    sample_every, records)`` runs n steps, rebuilding the list as needed, and writes the
    records of the sampled steps into ``records`` [n_records, N_NL_FIELDS].
    ``state()`` / ``restore(state)``: the arrays of a checkpoint.
    """

    def __init__(self, positions: np.ndarray, diameters: np.ndarray, box: Box, eps: float,
                 dt: float, k: np.ndarray, skin: float = DEFAULT_SKIN,
                 external: np.ndarray | None = None, parallel: bool | None = None):
        self.pos = np.array(positions, dtype=np.float64, order="C")
        n = self.pos.shape[0]
        self.diam = np.ascontiguousarray(diameters, dtype=np.float64)
        self.box = box
        self.lx, self.ly = float(box.lx), float(box.ly)
        self.eta = float(eps)
        self.h = float(dt)
        self.k = np.asarray(k, dtype=np.float64).reshape(2)
        self.skin = float(skin)
        self.d2_limit = (0.5 * self.skin) ** 2
        self.fext = (np.zeros((n, 2)) if external is None else
                     np.ascontiguousarray(external, dtype=np.float64))
        self.parallel = kernels.use_parallel(n) if parallel is None else bool(parallel)
        self.part = np.zeros((kernels.n_chunks(n), _N_PART))
        self.pos_b = np.empty_like(self.pos)
        self.vp = np.zeros((n, 2))
        self.vp_b = np.zeros((n, 2))
        self.w = np.zeros((n, 2))
        self.diss = np.zeros(2)
        self.step = 0
        self.builds = 0
        self.e0 = 0.0
        self.init_keys = np.zeros(0, dtype=np.int64)
        self.n_init = 0
        self.origin = self.pos.copy()
        self._build(wrap=True)
        flags = self.touching()
        rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(self.offsets))
        cols = self.nbr.astype(np.int64)
        touch = flags > 0
        keys = (rows * n + cols)[touch & (rows < cols)]
        self.init_keys = np.sort(keys)
        self.n_init = int(len(keys))
        self.init = flags

    # the list
    def _build(self, wrap: bool) -> None:
        if wrap:
            _wrap_inplace(self.pos, self.origin, self.lx, self.ly)
        self.ref = self.pos.copy()
        self.offsets, self.nbr, self.wrap = build_neighbor_list(
            self.ref, self.diam, self.box, self.skin, np.uint32, return_wrap=True,
            parallel=self.parallel)
        self.init = self._initial_flags()
        self.builds += 1

    def _initial_flags(self) -> np.ndarray:
        n = self.pos.shape[0]
        rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(self.offsets))
        cols = self.nbr.astype(np.int64)
        keys = np.minimum(rows, cols) * n + np.maximum(rows, cols)
        if len(self.init_keys) == 0:
            return np.zeros(len(keys))
        at = np.minimum(np.searchsorted(self.init_keys, keys), len(self.init_keys) - 1)
        return (self.init_keys[at] == keys).astype(np.float64)

    def touching(self) -> np.ndarray:
        """1.0 for each list entry whose pair is in contact now, else 0.0 [len(list)]."""
        out = np.zeros(len(self.nbr))
        _touching(self.pos, self.diam, self.offsets, self.nbr, self.wrap, self.lx, self.ly, out)
        return out

    def evaluate(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(F(r, v) [n, 2], the record sums [11]) at the current positions and velocities v."""
        force = np.empty_like(self.pos)
        fn = _evaluate_parallel if self.parallel else _evaluate_serial
        fn(self.pos, np.ascontiguousarray(v, dtype=np.float64), self.origin, self.diam,
           self.fext,
           self.offsets, self.nbr, self.wrap, self.init, self.lx, self.ly, self.eta,
           self.k[0], self.k[1], force, self.part)
        return force, self.part.sum(axis=0)

    def _record(self, sums: np.ndarray) -> np.ndarray:
        kn = np.linalg.norm(self.k)
        khx, khy = self.k / kn
        rec = np.zeros(N_NL_FIELDS)
        rec[kernels.REC_UL_RE] = sums[_UXR] * khx + sums[_UYR] * khy
        rec[kernels.REC_UL_IM] = sums[_UXI] * khx + sums[_UYI] * khy
        rec[kernels.REC_UT_RE] = -sums[_UXR] * khy + sums[_UYR] * khx
        rec[kernels.REC_UT_IM] = -sums[_UXI] * khy + sums[_UYI] * khx
        rec[kernels.REC_KE] = sums[_KE]
        rec[kernels.REC_PE] = sums[_PE] - self.e0
        rec[kernels.REC_F2] = sums[_F2]
        rec[kernels.REC_W] = self.diss[0]
        rec[REC_OPENED] = self.n_init - 0.5 * sums[_TINIT]
        rec[REC_CLOSED] = 0.5 * (sums[_TOUCH] - sums[_TINIT])
        rec[REC_CONTACTS] = 0.5 * sums[_TOUCH]
        return rec

    def residual(self) -> np.ndarray:
        """The elastic force on every disk at the current positions, plus ``external``
        [n, 2] (k_n d0): zero for a packing in equilibrium."""
        eta, self.eta = self.eta, 0.0
        try:
            return self.evaluate(np.zeros_like(self.pos))[0]
        finally:
            self.eta = eta

    def start(self, v0: np.ndarray) -> np.ndarray:
        """Step 0 from r(0) = the positions given, v(0) = v0 [n, 2]; the record of t = 0."""
        v0 = np.ascontiguousarray(v0, dtype=np.float64)
        a0, sums = self.evaluate(v0)
        self.e0 = float(sums[_PE])
        h = self.h
        self.w[:] = v0 + 0.5 * h * a0
        self.vp[:] = v0 + h * a0
        self.diss[:] = (0.0, sums[_POW])
        rec = self._record(sums)
        self.pos += h * self.w
        self.step = 0
        self._check_moved(float(np.max(np.sum((self.pos - self.ref) ** 2, axis=1))))
        return rec

    def _check_moved(self, d2max: float) -> None:
        if not math.isfinite(d2max):
            raise IntegrationDiverged(
                f"the nonlinear integration gave non-finite positions by step {self.step} "
                f"(dt = {self.h:.4g}): use a smaller dt")
        if d2max > self.skin ** 2:
            raise IntegrationDiverged(
                f"a disk moved {math.sqrt(d2max):.4g} d0 between two neighbour-list builds "
                f"(by step {self.step}), more than the skin {self.skin:.4g}: the forces would "
                "miss pairs. The step is too long for the velocities of the run "
                f"(dt = {self.h:.4g}): use a smaller dt or a larger skin")
        if d2max > self.d2_limit:
            self._build(wrap=True)

    def advance(self, n_steps: int, sample_every: int, records: np.ndarray) -> None:
        """``n_steps`` steps; records of the sampled steps into ``records`` (see class)."""
        fn = _steps_parallel if self.parallel else _steps_serial
        todo = int(n_steps)
        while todo > 0:
            done, status, d2max = fn(
                self.pos, self.pos_b, self.vp, self.vp_b, self.w, self.ref, self.origin,
                self.diam,
                self.fext, self.offsets, self.nbr, self.wrap, self.init, self.lx, self.ly,
                self.eta, self.h, self.k[0], self.k[1], self.step, todo, int(sample_every),
                records, self.diss, self.e0, float(self.n_init), self.d2_limit, self.part)
            if done % 2:
                self.pos, self.pos_b = self.pos_b, self.pos
                self.vp, self.vp_b = self.vp_b, self.vp
            self.step += done
            todo -= done
            if status == _NONFINITE:
                self._check_moved(math.inf)
            if status == _REBUILD:
                self._check_moved(d2max)

    def state(self) -> dict:
        """The arrays and numbers a checkpoint needs to continue bit for bit."""
        return {"pos": self.pos.copy(), "vp": self.vp.copy(), "w": self.w.copy(),
                "ref": self.ref.copy(), "origin": self.origin.copy(), "diss": self.diss.copy(),
                "step": int(self.step), "builds": int(self.builds), "e0": float(self.e0)}

    def restore(self, st: dict) -> None:
        """Continue from ``state()`` (same packing and parameters): the list is rebuilt at
        the stored build positions, so it is the list the run had."""
        self.pos[:] = st["pos"]
        self.vp[:] = st["vp"]
        self.w[:] = st["w"]
        self.origin[:] = st["origin"]
        self.diss[:] = st["diss"]
        self.e0 = float(st["e0"])
        self.step = int(st["step"])
        ref = np.ascontiguousarray(st["ref"], dtype=np.float64)
        self.ref = ref.copy()
        self.offsets, self.nbr, self.wrap = build_neighbor_list(
            self.ref, self.diam, self.box, self.skin, np.uint32, return_wrap=True,
            parallel=self.parallel)
        self.init = self._initial_flags()
        self.builds = int(st["builds"])


def nonlinear_forces(positions: np.ndarray, velocities: np.ndarray, diameters: np.ndarray,
                     box: Box, eps: float, skin: float = DEFAULT_SKIN) -> np.ndarray:
    """F_i = sum_j [xi n - eps (v_ij.n) n] H(xi) (module docstring) of disks at
    ``positions`` [n, 2] (d0) with ``velocities`` [n, 2] (d0/t0): [n, 2] in k_n d0."""
    tr = NonlinearTrajectory(positions, diameters, box, eps, 1.0, np.array([1.0, 0.0]),
                             fitted_skin(skin, box, np.asarray(diameters)))
    return tr.evaluate(velocities)[0]


# ------------------------------------------------------------------ validation
def validate_amplitude(amplitude) -> float:
    """|A| (d0/t0) of a nonlinear run: a finite number > 0, else InputError."""
    if isinstance(amplitude, bool) or not isinstance(amplitude, numbers.Real) \
            or not math.isfinite(amplitude) or amplitude <= 0:
        shown = amplitude.item() if isinstance(amplitude, np.generic) else amplitude
        raise InputError(f"amplitude = {shown!r}: must be a finite number > 0 (d0/t0)")
    return float(amplitude)


def _check_skin(skin) -> float:
    if isinstance(skin, bool) or not isinstance(skin, numbers.Real) \
            or not (math.isfinite(skin) and skin > 0):
        raise InputError(f"skin = {skin!r}: the Verlet skin must be a finite number > 0 (d0)")
    return float(skin)


# ------------------------------------------------------------------ checkpoints
def _save_checkpoint(path: Path, trajs, step, records, n_done, params, fingerprint) -> None:
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            f.attrs["format"] = NONLINEAR_CHECKPOINT_FORMAT
            f.attrs["fingerprint"] = fingerprint
            f.attrs["params"] = json.dumps(params, sort_keys=True)
            f.attrs["step"] = int(step)
            f.attrs["n_records"] = int(n_done)
            f.create_dataset("records", data=records[:n_done])
            for b, tr in enumerate(trajs):
                g = f.create_group(f"mode{b}")
                st = tr.state()
                for key in ("pos", "vp", "w", "ref", "origin", "diss"):
                    g.create_dataset(key, data=st[key])
                for key in ("step", "builds", "e0"):
                    g.attrs[key] = st[key]


def _read_checkpoint_params(path: Path) -> tuple[dict, str]:
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != NONLINEAR_CHECKPOINT_FORMAT:
                raise InputError(f"{str(path)!r} is not a granular-sound nonlinear checkpoint")
            return json.loads(f.attrs["params"]), str(f.attrs["fingerprint"])
    except OSError as exc:
        raise InputError(f"checkpoint {str(path)!r} cannot be read: {exc}") from exc


def _load_checkpoint(path: Path, trajs) -> tuple[int, np.ndarray]:
    with h5py.File(path, "r") as f:
        step = int(f.attrs["step"])
        records = np.array(f["records"])
        for b, tr in enumerate(trajs):
            g = f[f"mode{b}"]
            tr.restore({"pos": np.array(g["pos"]), "vp": np.array(g["vp"]),
                        "w": np.array(g["w"]), "ref": np.array(g["ref"]),
                        "origin": np.array(g["origin"]),
                        "diss": np.array(g["diss"]), "step": int(g.attrs["step"]),
                        "builds": int(g.attrs["builds"]), "e0": float(g.attrs["e0"])})
    return step, records


# ------------------------------------------------------------------ the driver
class _Block:
    """The trajectories of one nonlinear block behind ``driver.drive``'s protocol: it is the
    integrator and its own state (``step``); ``advance`` runs every trajectory and returns
    the records of the sampled steps it wrote into their arrays ``rec_b`` [b][n_rec, F]."""

    def __init__(self, trajs: list, rec_b: list, step: int):
        self.trajs, self.rec_b, self.step = trajs, rec_b, int(step)

    def advance(self, state, n_steps: int, sample_every: int, snap_step: int = -1):
        first = self.step // sample_every + 1
        for b, tr in enumerate(self.trajs):
            tr.advance(n_steps, sample_every, self.rec_b[b])
        self.step += int(n_steps)
        last = self.step // sample_every
        recs = np.stack([r[first:last + 1] for r in self.rec_b], axis=2)
        return recs, first, None


def simulate_nonlinear(
    packing: Packing,
    state: PackingState | None,
    eps: float,
    modes: Iterable,
    t_max: float,
    dt: float | None = None,
    sample_every: int | None = None,
    amplitude: float = DEFAULT_AMPLITUDE,
    exclude_rattlers: bool = True,
    out: str | os.PathLike | None = None,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    progress: bool = True,
    overwrite: bool = False,
    checkpoint_interval: float = 300.0,
    chunk_steps: int | None = None,
    observer: Callable[[dict], None] | None = None,
    packing_path: str = "",
    echo: Callable[[str], None] | None = None,
    skin: float = DEFAULT_SKIN,
    steps_per_period: float | None = None,
    equilibrium_tolerance: float = EQUILIBRIUM_TOLERANCE,
    residual: str = "subtract",
) -> xr.Dataset:
    """Standing waves (Eq. 3) of amplitude |A| = ``amplitude`` (d0/t0) under the full
    contact law (module docstring); records of Eq. (5) into the run file of docs/FORMATS.md.

    The parameters are those of ``dynamics.simulation.simulate`` (always with r_i(t) in the
    Fourier transform: ``fixed_positions`` does not apply), and:

    - ``exclude_rattlers`` (default True): the rattlers are taken out of the system, as in
      the linear runs: the other disks neither see them nor touch them. With False they
      take part as every other disk (and get the initial velocity of their position).
    - ``skin`` (d0): the Verlet skin of the neighbour list (rebuilt when a disk moved
      skin/2; fitted to boxes too small for it as FIRE does).
    - ``equilibrium_tolerance``: the packing is refused unless max_i |F_i(r(0))| over the
      disks of the dynamics is below it (k_n d0).
    - ``residual``: "subtract" (default) adds the constant force -F_i(r(0)) to every disk,
      so that r(0) is an exact equilibrium of the law, as Eq. (1) assumes; "keep" leaves
      the relaxation's residual forces (< ``equilibrium_tolerance``) in. They drive a
      motion that does not scale with |A|: its share of the VAF grows as 1/|A| (2e-4 at
      |A| = 1e-6 on a packing relaxed to 1e-9, docs/PHYSICS.md).

    The default dt and sample_every are those of the linear run of the same packing, eps
    and modes (the same rule, from the same Lanczos bounds), so that both share one time
    grid; a dt at or above the stability limit of the packing's stiffest mode,
    2/omega_max at eps = 0 (``estimate_bounds``), is refused. Every input is checked,
    and the packing's equilibrium, before the first step. Returns the run as an
    ``xarray.Dataset`` (the content of the run file).
    """
    say = echo or (lambda _msg: None)
    validate_amplitude(amplitude)
    validate_run_parameters(eps, t_max, dt, sample_every, amplitude, ())
    skin = _check_skin(skin)
    if residual not in RESIDUAL_MODES:
        raise InputError(f"residual = {residual!r}: accepted values are "
                         f"{', '.join(RESIDUAL_MODES)}")
    if isinstance(equilibrium_tolerance, bool) or not isinstance(
            equilibrium_tolerance, numbers.Real) or not (
            math.isfinite(equilibrium_tolerance) and equilibrium_tolerance > 0):
        raise InputError(f"equilibrium_tolerance = {equilibrium_tolerance!r}: must be a "
                         "finite number > 0 (k_n d0)")
    if steps_per_period is not None and not (isinstance(steps_per_period, numbers.Real)
                                             and steps_per_period >= 4):
        raise InputError(f"steps_per_period = {steps_per_period!r}: must be a number >= 4")
    modes = as_modes(modes)
    for m in modes:
        check_mode(m, packing.box, packing.n)
    prior, dt, sample_every = plan_outputs(out, checkpoint, overwrite, resume, packing_path,
                                           dt, sample_every, chunk_steps,
                                           _read_checkpoint_params)
    out_path, ckpt_path = prior.out_path, prior.ckpt_path

    st = state if state is not None else analyse(packing)
    op = build_operator(packing, st, exclude_rattlers=exclude_rattlers, reorder=True)
    active = op.active
    r0 = packing.positions[active]
    diam = packing.diameters[active]
    box = packing.box
    skin = fitted_skin(skin, box, diam)
    k, pol_vec = mode_block(box, modes)
    nb = len(modes)
    # equilibrium, on the disks of the dynamics and by the law they move with
    probe = NonlinearTrajectory(r0, diam, box, eps, 1.0, k[0], skin)
    f_res = probe.residual()
    fmax = float(np.sqrt((f_res**2).sum(axis=1)).max())
    external = -f_res if residual == "subtract" else None
    if not fmax < equilibrium_tolerance:
        msg = (f"max |F_i| = {fmax:.3e} k_n d0 on the disks of the dynamics (rattlers "
               f"{'excluded' if exclude_rattlers else 'kept'}) is not below the tolerance "
               f"{float(equilibrium_tolerance):.1e}: the packing is not in mechanical "
               "equilibrium; relax it first")
        raise (InputError(msg) if not math.isfinite(fmax) else NotInEquilibrium(msg))
    bounds = estimate_bounds(op, eps, "numba", positions=r0)
    lim = bounds.dt_limit
    omega_c = carried_frequency(op, initial_velocities(r0, k, pol_vec, 1.0))
    fit_dt = dt is None
    spp = steps_per_period or VERLET_STEPS_PER_PERIOD
    fraction = stability_fraction(eps)
    if dt is None:
        dt = accurate_verlet_timestep(lim, omega_c, spp, fraction)
    elif dt >= lim:
        raise InputError(
            f"dt = {float(dt)!r} is too large for the stiffest contacts of this packing: the "
            f"stability limit of velocity Verlet on its contact law is {lim:.5g} t0 "
            f"(omega_max = {bounds.omega_max:.5g}, 2/omega_max = {2 / bounds.omega_max:.5g}, "
            f"beta_max = {bounds.beta_max:.4g}); default dt would be "
            f"{accurate_verlet_timestep(lim, omega_c, spp, fraction):.4g}")
    dt = float(dt)
    if sample_every is None:
        sample_every = default_sample_every(dt, bounds.omega_max)
    sample_every = int(sample_every)
    interval = sample_every * dt
    need = run_bytes(packing.n, nb, t_max / interval + 1, 0) + nb * packing.n * 300.0
    check_memory(need, f"a nonlinear run of {nb} modes on {packing.n} disks to t_max = "
                 f"{float(t_max):g} ({t_max / interval + 1:.3g} records of {interval:.4g} t0)")
    if fit_dt:
        dt = fitted_timestep(t_max, dt, sample_every)
    n_records = record_count(t_max, dt, sample_every)
    n_steps = (n_records - 1) * sample_every
    params = {
        "dynamics": "nonlinear",
        "packing_id": packing.identity,
        "eps": float(eps),
        "dt": dt,
        "sample_every": sample_every,
        "n_steps": n_steps,
        "amplitude": float(amplitude),
        "modes": [[m.k_index, m.pol, m.direction] for m in modes],
        "exclude_rattlers": bool(exclude_rattlers),
        "skin": skin,
        "residual": residual,
        "integrator": NONLINEAR_INTEGRATOR,
    }
    fingerprint = _fingerprint(params)
    if prior.check(params, fingerprint, say):
        return open_run(out_path)

    trajs = [NonlinearTrajectory(r0, diam, box, eps, dt, k[b], skin, external)
             for b in range(nb)]
    n_init = trajs[0].n_init
    records = np.zeros((n_records, N_NL_FIELDS, nb))
    v0_all = initial_velocities(r0, k, pol_vec, float(amplitude))  # [n, 2, nb]
    rec_b = [np.zeros((n_records, N_NL_FIELDS)) for _ in range(nb)]
    for b, tr in enumerate(trajs):
        rec_b[b][0] = tr.start(np.ascontiguousarray(v0_all[:, :, b]))
    step = 0
    n_done = 1
    if prior.kind == "checkpoint":
        step, old = _load_checkpoint(ckpt_path, trajs)
        n_done = len(old)
        for b in range(nb):
            rec_b[b][:n_done] = old[:, :, b]
        say(f"resuming from {ckpt_path} at step {step} of {n_steps}")
    ctx = {
        "modes": modes, "k": k, "box": box, "sample_every": sample_every, "dt": dt,
        "n_steps": n_steps, "t_max": float(t_max), "eps": float(eps),
        "amplitude": float(amplitude), "n_total": packing.n, "active": active,
        "exclude_rattlers": exclude_rattlers, "n_rattlers": st.n_rattlers,
        "fixed_positions": False, "packing_path": str(packing_path),
        "packing_id": packing.identity, "packing_seed": int(packing.metadata.get("seed", -1)),
        "backend": "numba", "bounds": bounds, "fingerprint": fingerprint, "scheme": "verlet",
        "integrator": NONLINEAR_INTEGRATOR, "positions_all": packing.positions,
        "diameters": packing.diameters, "omega_c": omega_c,
        "dt_rule": (f"accuracy: {spp:g} steps per period of the carried frequency, <= "
                    f"{fraction:g} dt_limit" if fit_dt else "given"),
    }
    say(f"nonlinear, eps = {eps:g}, |A| = {float(amplitude):g}, {nb} modes, N_active = "
        f"{len(active)}, {n_init} contacts, dt = {dt:.5g} (limit {lim:.4g}), skin = "
        f"{skin:g}, {n_steps} steps, record every {sample_every}")

    def dataset(complete: bool) -> xr.Dataset:
        for b in range(nb):
            records[:n_done, :, b] = rec_b[b][:n_done]
        ds = _run_dataset(records[:, : kernels.N_REC_FIELDS], n_done, ctx, [], complete, step)
        dims = ("mode", "time")
        for name, f, what in (
                ("contacts_opened", REC_OPENED, "contacts of t = 0 open at t"),
                ("contacts_closed", REC_CLOSED, "pairs in contact at t, not at t = 0"),
                ("contacts", REC_CONTACTS, "pairs in contact at t")):
            ds[name] = (dims, np.rint(records[:n_done, f, :].T).astype(np.int64))
            ds[name].attrs["long_name"] = what
        ds["neighbor_builds"] = ("mode", np.array([tr.builds for tr in trajs], dtype=np.int64))
        ds["potential_energy"].attrs["long_name"] = (
            "sum over contacts of xi^2/2 minus its value at t = 0")
        ds.attrs.update({
            "dynamics": "nonlinear",
            "skin": float(skin),
            "n_contacts_initial": int(n_init),
            "contact_energy_initial": float(trajs[0].e0),
            "residual_force_max": fmax,
            "residual_force": "subtracted" if residual == "subtract" else "kept",
            "dt_limit_rule": "linear stability limit of the packing's stiffest mode",
        })
        ds.attrs["run_parameters"] = json.dumps(params, sort_keys=True)
        return ds

    def save_checkpoint() -> None:
        if ckpt_path is None:
            return
        for b in range(nb):
            records[:n_done, :, b] = rec_b[b][:n_done]
        _save_checkpoint(ckpt_path, trajs, step, records, n_done, params, fingerprint)
        if out_path is not None:
            _write_run(dataset(False), out_path)

    run = _Block(trajs, rec_b, step)
    buf = RunBuffers(records, n_done)

    def save_block() -> None:
        nonlocal step, n_done
        step, n_done = run.step, buf.n_done
        save_checkpoint()

    try:
        drive(run, run, buf, n_steps=n_steps, sample_every=sample_every, dt=dt,
              chunk_steps=chunk_steps, checkpoint_interval=checkpoint_interval,
              save_checkpoint=save_block if ckpt_path is not None else None,
              progress=progress, label=f"nonlinear eps={eps:g} nb={nb}", observer=observer,
              say=say)
    finally:
        step, n_done = run.step, buf.n_done
    return prior.finish(dataset(True))
