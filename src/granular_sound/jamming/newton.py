"""Newton's method on the sparse Hessian: the finish of a FIRE minimisation.

FIRE (``jamming/fire.py``) relaxes a random start to a loose tolerance (``handover``); from
there the energy E = sum_{i<j} xi_ij^2 / 2 (``jamming/forces.py``) is nearly quadratic and
Newton steps on the Hessian D of the non-rattlers converge quadratically. The safeguards
that make the steps reliable, in order of a step:

- The rattlers (fewer than 3 contacts after iterative removal, ``contacts.find_rattlers``)
  have no stiffness in some direction, so they are not in D. They are relaxed on their own,
  one at a time with their neighbours held (Gauss-Seidel sweeps of a 2 x 2 Gauss-Newton
  step with backtracking), down to a tenth of the tolerance.
- D of the non-rattlers (eqs. A2-A6: K_ij = (1 + a) n n^T - a I with a = xi_ij / r_ij,
  the rattlers' contacts as springs to fixed points) plus ``shift`` times the identity
  (the two translations of the periodic box are zero modes; the forces are projected
  off them) is factorised by CHOLMOD (cholespy). A failed factorisation means negative
  curvature: the packing is still near a saddle, and FIRE runs ``fallback_iterations``
  more before the next try.
- The step p = D^-1 F is scaled so that no disk moves more than the trust radius
  (a distance in d0). The energy change of the step is summed contact by contact from
  differences of distances (exact to rounding relative to the change itself, even where
  the change is 1e-20 of E), and compared with the quadratic model: the step is kept
  when the energy falls and the ratio is above ``accept_ratio``; the trust radius grows
  after good full-length steps and shrinks after poor or rejected ones. Contacts may
  open or close within a step: the energy check sees it, and the next step is taken on
  the new contact network.
- While the set of non-rattlers stays the same, the last factor is reused: the new
  system D p = F is solved by conjugate gradients preconditioned with it (a few
  iterations where only a few contacts changed), and D is factorised anew only when
  that does not converge in ``pcg_iterations``.
- When max |F| has not halved in ``stall_steps`` steps (contacts at ~zero overlap
  opening and closing), or a factorisation fails, or steps keep being rejected, FIRE
  takes over again for ``fallback_iterations``.

Lengths in d0, forces in k_n d0 (masses m = 1: forces and accelerations coincide).
"""

from __future__ import annotations

import ctypes
import math
import numbers
import os
import sys
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from granular_sound.errors import InputError
from granular_sound.geometry.box import Box
from granular_sound.jamming.contacts import Contacts, find_rattlers
from granular_sound.jamming.fire import FireParams, fire_minimize
from granular_sound.jamming.neighbors import neighbor_list
from granular_sound.resources import check_memory

if TYPE_CHECKING:  # imported where used: a packing read or made by FIRE needs none of it
    import scipy.sparse as sp


@dataclass(frozen=True)
class NewtonParams:
    """Parameters of the Newton finish (lengths in d0, forces in k_n d0).

    ``handover``: FIRE's tolerance before the first Newton step (max |F_i|). From 1e-5 on
    the Hessian of the non-rattlers of FIRE packings at phi = 0.9 was positive definite
    in every case measured; above it FIRE is often still near a saddle.
    ``max_steps``: Newton steps in all (kept and rejected). ``trust_radius``: the first
    cap on a disk's displacement in a step, at most ``max_trust_radius``.
    ``shift``: mu of D + mu I (k_n). ``accept_ratio``: smallest (actual / predicted)
    energy change of a kept step. ``fallback_iterations``: FIRE iterations after a step
    that failed (negative curvature, or ``max_rejections`` rejected steps in a row), at
    most ``max_fallbacks`` times. ``pcg_iterations``, ``pcg_tolerance``: the solve with
    a reused factor (relative residual); beyond them the Hessian is factorised anew.
    ``rattler_sweeps``: Gauss-Seidel sweeps over the rattlers per step. ``stall_steps``:
    when max |F| has not halved over this many steps, FIRE takes over (a fallback).
    """

    handover: float = 1e-5
    max_steps: int = 60
    trust_radius: float = 0.02
    max_trust_radius: float = 0.2
    shift: float = 1e-10
    accept_ratio: float = 1e-4
    max_rejections: int = 6
    fallback_iterations: int = 2000
    max_fallbacks: int = 20
    pcg_iterations: int = 12
    pcg_tolerance: float = 1e-4
    rattler_sweeps: int = 200
    stall_steps: int = 5

    def check(self) -> None:
        """InputError naming the first parameter out of range."""
        for name in ("handover", "trust_radius", "max_trust_radius", "shift", "pcg_tolerance"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) \
                    or not v > 0:
                raise InputError(f"Newton parameter {name} = {v!r}: must be a finite number > 0")
        if not 0.0 <= self.accept_ratio < 1.0:
            raise InputError(f"Newton parameter accept_ratio = {self.accept_ratio!r}: must "
                             "lie in [0, 1)")
        if self.trust_radius > self.max_trust_radius:
            raise InputError(f"Newton parameter trust_radius = {self.trust_radius!r}: must "
                             f"not exceed max_trust_radius = {self.max_trust_radius!r}")
        for name in ("max_steps", "max_rejections", "fallback_iterations", "max_fallbacks",
                     "pcg_iterations", "rattler_sweeps", "stall_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0:
                raise InputError(f"Newton parameter {name} = {v!r}: must be an integer >= 0")
        if self.max_steps < 1 or self.max_rejections < 1:
            raise InputError("Newton parameters max_steps and max_rejections must be >= 1")


@dataclass
class NewtonStep:
    """What an observer is told after each Newton step (kept or not)."""

    step: int
    max_force: float
    energy_change: float
    trust_radius: float
    kept: bool
    factorised: bool
    n_rattlers: int
    wall_time: float
    ratio: float = math.nan  # actual / predicted energy change of the step
    newton_length: float = math.nan  # largest displacement of the full Newton step (d0)


@dataclass
class NewtonResult:
    """The relaxed positions (wrapped into the box) and what it took."""

    positions: np.ndarray
    converged: bool
    max_force: float
    fire_iterations: int
    fire_fallbacks: int
    newton_steps: int
    rejected_steps: int
    factorizations: int
    failed_factorizations: int
    pcg_iterations: int
    neighbor_builds: int
    wall_time: float
    reason: str = ""
    history: list = field(default_factory=list)


def factor_bytes(n_active: int) -> float:
    """Memory of the Cholesky factor of D for ``n_active`` disks (an estimate): nested
    dissection of a planar contact network fills L to ~10 n2 log2 n2 entries (n2 = 2
    n_active unknowns), 12 bytes each with the indices, plus CHOLMOD's workspace."""
    n2 = 2.0 * max(int(n_active), 2)
    return 12.0 * 10.0 * n2 * math.log2(n2) + 64.0 * n2


# ------------------------------------------------------------------ pairs and forces
def _pairs(pos, diam, box: Box, skin: float):
    """Pairs i < j closer than (d_i + d_j)/2 + skin: i, j (int64 [m]), their contact
    distances s = (d_i + d_j)/2, and the full neighbour list (offsets, neighbours)."""
    offsets, nbr = neighbor_list(pos, diam, box, skin)
    i = np.repeat(np.arange(len(pos), dtype=np.int64), np.diff(offsets))
    half = i < nbr
    i, j = i[half], nbr[half]
    return i, j, 0.5 * (diam[i] + diam[j]), offsets, nbr


def _geometry(pos, box: Box, i, j):
    """r_i - r_j (minimum image, [m, 2]) and r_ij [m]."""
    dr = box.minimum_image(pos[i] - pos[j])
    return dr, np.sqrt(np.einsum("ij,ij->i", dr, dr))


def _forces(n, i, j, dr, r, s):
    """Net contact forces [n, 2] (k_n d0) over the pairs; the pairs in contact (bool)."""
    xi = s - r
    touch = xi > 0
    c = np.where(touch, xi / r, 0.0)
    f = np.empty((n, 2))
    for a in range(2):
        w = c * dr[:, a]
        f[:, a] = np.bincount(i, weights=w, minlength=n) - np.bincount(j, weights=w,
                                                                       minlength=n)
    return f, touch


def energy_change(dr, r, s, ds) -> float:
    """E(after) - E(before) (k_n d0^2) over pairs at displacements ``dr`` [m, 2], distances
    ``r`` and contact distances ``s``, when r_i - r_j changes by ``ds`` [m, 2].

    Per pair, xi^2 / 2 changes by (xi' - xi)(xi' + xi) / 2, and for a pair in contact
    before and after xi' - xi = r - r' = -(2 dr.ds + ds.ds) / (r + r'): no difference of
    large numbers, so the sum is exact to rounding relative to the change (the change of
    a step near 1e-9 in max |F| is ~1e-20 of E, which E(after) - E(before) cannot see)."""
    d2 = dr + ds
    r2 = np.sqrt(np.einsum("ij,ij->i", d2, d2))
    xo = np.maximum(s - r, 0.0)
    xn = np.maximum(s - r2, 0.0)
    dd = (2.0 * np.einsum("ij,ij->i", dr, ds) + np.einsum("ij,ij->i", ds, ds)) / (r + r2)
    dx = np.where((xo > 0) & (xn > 0), -dd, xn - xo)
    return float(np.sum(0.5 * dx * (xn + xo)))


# ------------------------------------------------------------------ the Hessian
@njit(cache=True)
def _assemble(n_act, ia, ja, nx, ny, a, indptr, indices, data):
    """CSR D [2 n_act, 2 n_act] over contacts between active disks ``ia``, ``ja`` (active
    indices, -1 for a disk held fixed), blocks K = (1 + a) n n^T - a I (eqs. A3-A5).

    Block row u holds its diagonal block first, then one block per contact with an
    active partner (CHOLMOD does not need sorted columns; scipy is told they are not)."""
    m = ia.shape[0]
    deg = np.zeros(n_act, dtype=np.int64)
    for p in range(m):
        u = ia[p]
        v = ja[p]
        if u >= 0 and v >= 0:
            deg[u] += 1
            deg[v] += 1
    start = np.empty(n_act + 1, dtype=np.int64)  # first entry of row 2u
    start[0] = 0
    for u in range(n_act):
        start[u + 1] = start[u] + 4 * (deg[u] + 1)
    fill = np.ones(n_act, dtype=np.int64)  # next free block slot in row u (0: diagonal)
    for u in range(n_act):
        w = 2 * (deg[u] + 1)
        indptr[2 * u] = start[u]
        indptr[2 * u + 1] = start[u] + w
        b = start[u]
        indices[b] = 2 * u
        indices[b + 1] = 2 * u + 1
        indices[b + w] = 2 * u
        indices[b + w + 1] = 2 * u + 1
        data[b] = 0.0
        data[b + 1] = 0.0
        data[b + w] = 0.0
        data[b + w + 1] = 0.0
    indptr[2 * n_act] = start[n_act]
    for p in range(m):
        kxx = nx[p] * nx[p] - a[p] * ny[p] * ny[p]
        kxy = (1.0 + a[p]) * nx[p] * ny[p]
        kyy = ny[p] * ny[p] - a[p] * nx[p] * nx[p]
        for side in range(2):
            u = ia[p] if side == 0 else ja[p]
            v = ja[p] if side == 0 else ia[p]
            if u < 0:
                continue
            w = 2 * (deg[u] + 1)
            b = start[u]
            data[b] += kxx
            data[b + 1] += kxy
            data[b + w] += kxy
            data[b + w + 1] += kyy
            if v >= 0:
                q = b + 2 * fill[u]
                fill[u] += 1
                indices[q] = 2 * v
                indices[q + 1] = 2 * v + 1
                indices[q + w] = 2 * v
                indices[q + w + 1] = 2 * v + 1
                data[q] = -kxx
                data[q + 1] = -kxy
                data[q + w] = -kxy
                data[q + w + 1] = -kyy


def hessian(n: int, contacts: Contacts, active: np.ndarray, shift: float = 0.0) -> sp.csr_matrix:
    """D + shift I over the ``active`` disks (bool [n]), CSR [2 n_a, 2 n_a] in k_n, unknowns
    ordered (u_1x, u_1y, u_2x, ...) over the active disks in index order (eqs. A1-A6).

    A contact between an active and an inactive disk is a spring to a fixed point: it adds
    its block to the active disk's diagonal only. D of every disk (``active`` all True) is
    the Hessian of the energy; its blocks equal those of ``operators.matrices``."""
    active = np.asarray(active, dtype=bool)
    index = np.full(n, -1, dtype=np.int64)
    index[active] = np.arange(int(active.sum()))
    ia, ja = index[contacts.i], index[contacts.j]
    keep = (ia >= 0) | (ja >= 0)
    ia, ja = ia[keep], ja[keep]
    nrm = contacts.normal[keep]
    a = contacts.overlap[keep] / contacts.distance[keep]
    n_act = int(active.sum())
    nnz = int(4 * (2 * int(((ia >= 0) & (ja >= 0)).sum()) + n_act))
    idx = np.int32 if nnz < np.iinfo(np.int32).max else np.int64
    indptr = np.empty(2 * n_act + 1, dtype=np.int64)
    indices = np.empty(nnz, dtype=np.int64)
    data = np.empty(nnz)
    _assemble(n_act, ia, ja, np.ascontiguousarray(nrm[:, 0]), np.ascontiguousarray(nrm[:, 1]),
              a, indptr, indices, data)
    if shift:
        diag = indptr[:-1].copy()  # (2u, 2u) opens row 2u; (2u+1, 2u+1) is second in 2u+1
        diag[1::2] += 1
        data[diag] += shift
    import scipy.sparse as sp

    out = sp.csr_matrix((data, indices.astype(idx), indptr.astype(idx)),
                        shape=(2 * n_act, 2 * n_act))
    out.has_sorted_indices = False
    return out


@contextmanager
def _quiet_stderr():
    """CHOLMOD prints a warning (through C's stdout) for a matrix that is not positive
    definite, which here is an expected outcome reported by the exception: hide it."""
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:
        yield
        return
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            yield
    finally:
        _c_flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved:
            os.close(fd)


def _c_flush() -> None:
    """Flush the C library's stdio buffers (CHOLMOD writes through printf)."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


class _Factor:
    """The Cholesky factor of a positive definite CSR matrix (CHOLMOD through cholespy);
    ValueError when it is not positive definite."""

    def __init__(self, a: sp.csr_matrix):
        import cholespy

        with _quiet_stderr():
            self._f = cholespy.CholeskySolverD(
                a.shape[0], a.indptr.astype(np.int32), a.indices.astype(np.int32),
                np.ascontiguousarray(a.data), cholespy.MatrixType.CSR)

    def solve(self, b: np.ndarray) -> np.ndarray:
        b = np.ascontiguousarray(b, dtype=np.float64)
        x = np.empty_like(b)
        self._f.solve(b, x)
        return x


def _pcg(a: sp.csr_matrix, b: np.ndarray, factor: _Factor, tol: float, maxiter: int):
    """Conjugate gradients on a x = b preconditioned by ``factor`` (of a nearby matrix):
    (x, iterations, converged). Stops at negative curvature (not converged)."""
    x = factor.solve(b)
    r = b - a @ x
    bn = float(np.linalg.norm(b))
    if bn == 0.0:
        return x, 0, True
    z = factor.solve(r)
    p = z.copy()
    rz = float(r @ z)
    for k in range(1, maxiter + 1):
        if float(np.linalg.norm(r)) <= tol * bn:
            return x, k - 1, True
        q = a @ p
        pq = float(p @ q)
        if not pq > 0:
            return x, k, False
        alpha = rz / pq
        x += alpha * p
        r -= alpha * q
        z = factor.solve(r)
        rz_new = float(r @ z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, maxiter, float(np.linalg.norm(r)) <= tol * bn


# ------------------------------------------------------------------ rattlers
@njit(cache=True)
def _relax_rattlers(pos, diam, lx, ly, offsets, nbr, which, sweeps, tol):
    """Gauss-Seidel over the disks ``which``: each moves by the Gauss-Newton step of its own
    contacts (2 x 2 system sum n n^T, its neighbours held), halved until its energy falls.
    Returns the largest remaining force on them (k_n d0)."""
    worst = 0.0
    for _ in range(sweeps):
        worst = 0.0
        for q in range(which.shape[0]):
            i = which[q]
            fx = 0.0
            fy = 0.0
            bxx = 1e-12
            bxy = 0.0
            byy = 1e-12
            e0 = 0.0
            for p in range(offsets[i], offsets[i + 1]):
                j = nbr[p]
                dx = pos[i, 0] - pos[j, 0]
                dy = pos[i, 1] - pos[j, 1]
                dx -= lx * np.floor(dx / lx + 0.5)
                dy -= ly * np.floor(dy / ly + 0.5)
                r = np.sqrt(dx * dx + dy * dy)
                xi = 0.5 * (diam[i] + diam[j]) - r
                if xi > 0:
                    ux = dx / r
                    uy = dy / r
                    fx += xi * ux
                    fy += xi * uy
                    bxx += ux * ux
                    bxy += ux * uy
                    byy += uy * uy
                    e0 += 0.5 * xi * xi
            fm = np.sqrt(fx * fx + fy * fy)
            worst = max(worst, fm)
            if fm < tol:
                continue
            det = bxx * byy - bxy * bxy
            sx = (byy * fx - bxy * fy) / det
            sy = (bxx * fy - bxy * fx) / det
            if sx * fx + sy * fy <= 0.0:  # not a descent direction: move along F
                sx = fx
                sy = fy
            cap = 0.25 * diam[i]
            sn = np.sqrt(sx * sx + sy * sy)
            if sn > cap:
                sx *= cap / sn
                sy *= cap / sn
            x0 = pos[i, 0]
            y0 = pos[i, 1]
            for _h in range(40):
                pos[i, 0] = x0 + sx
                pos[i, 1] = y0 + sy
                e1 = 0.0
                for p in range(offsets[i], offsets[i + 1]):
                    j = nbr[p]
                    dx = pos[i, 0] - pos[j, 0]
                    dy = pos[i, 1] - pos[j, 1]
                    dx -= lx * np.floor(dx / lx + 0.5)
                    dy -= ly * np.floor(dy / ly + 0.5)
                    xi = 0.5 * (diam[i] + diam[j]) - np.sqrt(dx * dx + dy * dy)
                    if xi > 0:
                        e1 += 0.5 * xi * xi
                if e1 < e0:
                    break
                sx *= 0.5
                sy *= 0.5
            else:
                pos[i, 0] = x0
                pos[i, 1] = y0
        if worst < tol:
            break
    return worst


def _carry_rattlers(u, rattlers, i, j) -> None:
    """Give each rattler the mean step of the active disks of its cage (its pairs), in
    place: a rattler held still while its cage moves collectively by more than its gaps
    would be run into (a step of the long-wavelength modes moves whole regions by ~1e-3
    d0), and the energy check would reject a good step for it."""
    n = len(rattlers)
    cage_i = rattlers[i] & ~rattlers[j]
    cage_j = rattlers[j] & ~rattlers[i]
    who = np.concatenate([i[cage_i], j[cage_j]])
    src = np.concatenate([j[cage_i], i[cage_j]])
    count = np.bincount(who, minlength=n)
    has = rattlers & (count > 0)
    for a in range(2):
        mean = np.bincount(who, weights=u[src, a], minlength=n)
        u[has, a] = mean[has] / count[has]


# ------------------------------------------------------------------ the minimiser
def _contacts(i, j, dr, r, s, touch) -> Contacts:
    return Contacts(i[touch], j[touch], dr[touch] / r[touch, None], r[touch], (s - r)[touch])


def _max_force(f) -> float:
    return float(np.sqrt(np.einsum("ij,ij->i", f, f)).max()) if len(f) else 0.0


def newton_minimize(
    positions: np.ndarray,
    diameters: np.ndarray,
    box: Box,
    tolerance: float = 1e-9,
    params: NewtonParams | None = None,
    fire_params: FireParams | None = None,
    max_fire_iterations: int = 2_000_000,
    fire_observer: Callable | None = None,
    observer: Callable[[NewtonStep], None] | None = None,
    observe_every: int = 1000,
) -> NewtonResult:
    """Minimise the harmonic energy until max_i |F_i| < ``tolerance`` (k_n d0): FIRE to
    ``params.handover``, then Newton steps (module docstring). ``positions`` [n, 2] (d0) is
    not changed. ``fire_observer`` is passed to FIRE (``fire_minimize``'s observer);
    ``observer`` is called with a ``NewtonStep`` after each Newton step.

    ``converged`` is False when the step or FIRE budgets ran out first (``reason``
    says which); InputError for bad parameters or a factor that would not fit in memory."""
    p = params or NewtonParams()
    p.check()
    if isinstance(tolerance, bool) or not isinstance(tolerance, numbers.Real) or \
            not math.isfinite(tolerance) or not tolerance > 0:
        raise InputError(f"tolerance = {tolerance!r}: must be a finite number > 0")
    pos = np.array(positions, dtype=np.float64)
    diam = np.ascontiguousarray(diameters, dtype=np.float64)
    n = pos.shape[0]
    if pos.ndim != 2 or pos.shape[1] != 2 or diam.shape != (n,):
        raise InputError(f"positions {pos.shape} and diameters {diam.shape}: need [n, 2] "
                         "and [n]")
    check_memory(factor_bytes(n), f"the Cholesky factor of the Hessian of {n} disks")
    t0 = time.perf_counter()
    res = NewtonResult(pos, False, math.inf, 0, 0, 0, 0, 0, 0, 0, 0, 0.0)
    budget = int(max_fire_iterations)

    def fire(x, tol, iterations):
        r = fire_minimize(x, diam, box, tol, min(iterations, budget - res.fire_iterations),
                          fire_params, observer=fire_observer, observe_every=observe_every)
        res.fire_iterations += r.iterations
        res.neighbor_builds += r.neighbor_builds
        return np.array(r.positions), r.max_force

    def fallback(tol) -> bool:
        nonlocal pos, fmax, factor
        if res.fire_fallbacks >= p.max_fallbacks or res.fire_iterations >= budget:
            res.reason = (f"{res.fire_fallbacks} FIRE fallbacks and "
                          f"{res.fire_iterations} FIRE iterations spent")
            return False
        res.fire_fallbacks += 1
        factor = None
        recent.clear()
        pos, fmax = fire(pos, tol, p.fallback_iterations)
        return True

    pos, fmax = fire(pos, max(p.handover, tolerance), budget)
    delta = p.trust_radius
    factor = None
    factor_network = None
    rejections = 0
    last = (0.0, False, False, math.nan, math.nan)
    observed = 0
    recent: list[float] = []
    while True:
        if fmax < tolerance:
            res.converged = True
            break
        if res.newton_steps >= p.max_steps:
            res.reason = f"{p.max_steps} Newton steps"
            break
        skin = 2.0 * delta + 1e-3
        i, j, s, offsets, nbr = _pairs(pos, diam, box, skin)
        res.neighbor_builds += 1
        dr, r = _geometry(pos, box, i, j)
        f, touch = _forces(n, i, j, dr, r, s)
        c = _contacts(i, j, dr, r, s, touch)
        rattlers = find_rattlers(n, c)
        which = np.flatnonzero(rattlers).astype(np.int64)
        if rattlers.any():
            _relax_rattlers(pos, diam, box.lx, box.ly, offsets, nbr, which, p.rattler_sweeps,
                            0.1 * tolerance)
            dr, r = _geometry(pos, box, i, j)
            f, touch = _forces(n, i, j, dr, r, s)
            c = _contacts(i, j, dr, r, s, touch)
            rattlers = find_rattlers(n, c)
            which = np.flatnonzero(rattlers).astype(np.int64)
        fmax = _max_force(f)
        if observer is not None and res.newton_steps > observed:
            observed = res.newton_steps
            observer(NewtonStep(res.newton_steps, fmax, last[0], delta, last[1], last[2],
                                int(rattlers.sum()), time.perf_counter() - t0, *last[3:]))
        if fmax < tolerance:
            res.converged = True
            break
        recent.append(fmax)
        if len(recent) > p.stall_steps and fmax > 0.5 * recent[-1 - p.stall_steps]:
            # max |F| has not halved in stall_steps steps (contacts near zero overlap
            # opening and closing): FIRE finishes
            if not fallback(tolerance):
                break
            continue
        active = ~rattlers
        n_act = int(active.sum())
        if n_act < 3:  # no rigid network (below jamming): nothing for Newton, FIRE finishes
            if res.fire_iterations >= budget:
                res.reason = f"only {n_act} disks are not rattlers and no FIRE budget is left"
                break
            pos, fmax = fire(pos, tolerance, budget)
            continue
        g = f[active]
        g -= g.mean(axis=0)  # off the translations
        g = g.reshape(-1)
        d = hessian(n, c, active, p.shift)
        network = active.tobytes()
        step = None
        factorised = False
        if factor is not None and network == factor_network:
            x, k, ok = _pcg(d, g, factor, p.pcg_tolerance, p.pcg_iterations)
            res.pcg_iterations += k
            if ok:
                step = x
        if step is None:
            res.factorizations += 1
            factorised = True
            try:
                factor = _Factor(d)
                factor_network = network
                step = factor.solve(g)
            except ValueError:
                res.failed_factorizations += 1
                factor = None
        if step is None:  # negative curvature: FIRE moves off the saddle
            if not fallback(tolerance):
                break
            continue
        u = np.zeros((n, 2))
        u[active] = step.reshape(-1, 2)
        u -= u[active].mean(axis=0) * active[:, None]
        if rattlers.any():
            _carry_rattlers(u, rattlers, i, j)
        umax = float(np.sqrt(np.einsum("ij,ij->i", u, u)).max())
        scale = min(1.0, delta / umax) if umax > 0 else 1.0
        u *= scale
        if rattlers.any():  # the rattlers settle in their moved cages before the check
            trial = pos + u
            _relax_rattlers(trial, diam, box.lx, box.ly, offsets, nbr, which,
                            p.rattler_sweeps, 0.1 * tolerance)
            u[rattlers] = trial[rattlers] - pos[rattlers]
        ds = u[i] - u[j]
        de = energy_change(dr, r, s, ds)
        uv = u[active].reshape(-1)
        predicted = -scale * float(g @ step) + 0.5 * float(uv @ (d @ uv)) - \
            0.5 * p.shift * float(uv @ uv)
        ratio = de / predicted if predicted < 0 else -1.0
        kept = de <= 0.0 and ratio > p.accept_ratio
        res.newton_steps += 1
        if kept:
            pos = box.wrap(pos + u)
            rejections = 0
            if ratio > 0.75 and scale < 1.0:
                delta = min(2.0 * delta, p.max_trust_radius)
            elif ratio < 0.25:
                delta = 0.5 * scale * umax
            fmax = math.inf  # recomputed on the new network
        else:
            res.rejected_steps += 1
            rejections += 1
            delta = 0.25 * scale * umax
            factor = None if factorised else factor
        last = (de, kept, factorised, ratio, umax)
        res.history.append((res.newton_steps, de, delta, kept, factorised))
        if rejections >= p.max_rejections:
            rejections = 0
            delta = p.trust_radius
            if not fallback(tolerance):
                break
    res.positions = box.wrap(pos)
    res.max_force = float(fmax)
    res.wall_time = time.perf_counter() - t0
    return res
