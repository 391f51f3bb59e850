"""Static elastic response of a packing: the displacement-gradient tensor and sound speeds.

A homogeneous displacement gradient H (u_i = H r_i, the periodic box deformed alike) changes
the energy by ``E(H) - E(0) = V sigma_ab H_ab + V A_abcd H_ab H_cd / 2`` once the disks
have relaxed non-affinely (docs/PHYSICS.md). Expanding the pair energy
phi(|r_ij + H r_ij + u_i - u_j|) to second order, with phi' = -xi, phi'' = k_n = 1:

    sigma_bd        = (1/V) sum_contacts phi' r_b n_d = -(1/V) sum xi r n_b n_d
    A^aff_abcd      = (1/V) sum_contacts [(phi'' - phi'/r) n_a r_b n_c r_d + (phi'/r) d_ac r_b r_d]
                    = (1/V) sum r^2 [(1 + a) n_a n_b n_c n_d - a d_ac n_b n_d],  a = xi/r
    Xi_(i a),(c d)  = d^2 E / d u_ia d H_cd = sum_j K_ij,ac r_ij,d    (forces of a unit H_cd)
    A_abcd          = A^aff_abcd - [Xi^T D^+ Xi]_(ab),(cd) / V

with K_ij the 2x2 contact block of the Hessian D (eqs. A3-A6) and D^+ its pseudo-inverse
on the complement of the two translations. Because H is a displacement gradient and not a
symmetric strain, A carries the pre-stress (A = C + d_ac sigma_bd, C the stress-strain
stiffness), and a long wave u = e exp(i k.r) obeys rho omega^2 e_a = A_abcd k_b k_d e_c:
rho v_L^2 = A_xxxx, rho v_T^2 = A_yxyx for k along x; A_yyyy, A_xyxy along y.
Units: k_n = m = d0 = 1, so A, moduli and stress are in k_n (2D: energy per area),
speeds in d0/t0, the density rho = N_active m / V in m/d0^2 (rattlers excluded).

With rotations (``kt`` = k_t / k_n > 0; docs/PHYSICS.md, "Frictional disks with rotations")
every contact also carries k_t delta_t^2 / 2 with delta_t = t.u_ij - (l_i theta_i +
l_j theta_j). H acts on the translations only, u_ij = H r_ij + u~_i - u~_j, and both u~ and
theta relax. The tangential forces vanish in the reference state, so delta_t is needed to
first order only and the tangential energy k_t (r t.H n + g_i.q_i + g_j.q_j)^2 / 2 adds

    A^aff,t_abcd   = (k_t/V) sum_contacts r^2 t_a n_b t_c n_d
    Xi^t_(i,.),(cd) = k_t sum_j g_i t_c r_ij,d,   g_i = (t_x, t_y, -l_i)     (3 dofs per disk)

(no pre-stress term: the tangential force is zero), and A = A^aff - Xi^T D^+ Xi / V with
the 3n x 3n D. The torque rows -k_t l_i sum_j t_c r_ij,d do not vanish, even in a perfect
crystal: sum_j t_c n_d is antisymmetric there, so the antisymmetric part of H (a rotation
w = (H_yx - H_xy)/2) makes every disk turn. In the triangular crystal (spacing a_l, contact
lever l = a_l/2) the translational rows vanish by inversion symmetry, theta = w exactly,
and the tangential springs add

    A^t_abcd = (sqrt(3)/4) k_t (d_ac d_bd + R_ad R_cb - R_ab R_cd),   R = [[0, -1], [1, 0]],

to v_L^2 and v_T^2 alike (rho v^2 += sqrt(3) k_t / 4), to the shear modulus as much, and
nothing to the bulk modulus; a rigid rotation H = w R costs nothing. At k_t = 0 the
rotations are free and do not couple, and the frictionless tensor above is returned.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from granular_sound.errors import InputError
from granular_sound.jamming.packing import Packing, PackingState, analyse
from granular_sound.operators.contact_operator import build_operator, local_contacts
from granular_sound.operators.frictional import (
    _check_lever,
    check_friction,
    frictional_matrices,
    rotational_operator,
)
from granular_sound.operators.matrices import hessian_matrix
from granular_sound.resources import check_memory, moduli_bytes

AXES = "xy"
DIRECT_MAX_PARTICLES = 100_000  # "auto" switches to AMG-preconditioned CG above this


def _contact_geometry(packing: Packing, state: PackingState, active: np.ndarray):
    """Operator indices i, j [m], normals n_ij [m, 2], distances r [m], overlaps xi [m]
    of the contacts among the active particles."""
    c = state.contacts
    keep, i, j = local_contacts(active, packing.n, c)
    return i, j, c.normal[keep], c.distance[keep], c.overlap[keep]


def stress_tensor(normal: np.ndarray, distance: np.ndarray, overlap: np.ndarray,
                  volume: float) -> np.ndarray:
    """sigma_bd = -(1/V) sum xi r n_b n_d, [2, 2] (k_n/d0 in 2D; pressure = -tr/2)."""
    w = overlap * distance
    return -np.einsum("k,kb,kd->bd", w, normal, normal) / volume


def affine_tensor(normal: np.ndarray, distance: np.ndarray, overlap: np.ndarray,
                  volume: float) -> np.ndarray:
    """A^aff_abcd [2, 2, 2, 2] of the contacts (each once), pre-stress term included."""
    n = normal
    r2 = distance**2
    a = overlap / distance
    born = np.einsum("k,ka,kb,kc,kd->abcd", r2 * (1.0 + a), n, n, n, n)
    tension = np.einsum("ac,bd->abcd", np.eye(2), np.einsum("k,kb,kd->bd", r2 * a, n, n))
    return (born - tension) / volume


def nonaffine_forces(i: np.ndarray, j: np.ndarray, normal: np.ndarray, distance: np.ndarray,
                     overlap: np.ndarray, n: int) -> np.ndarray:
    """Xi [2n, 4]: row 2p + a, column 2c + d holds d^2 E / d u_pa d H_cd.

    Each column sums to zero over particles (no net force), so it is orthogonal to the
    two translations, the null space of D.
    """
    nx, ny = normal[:, 0], normal[:, 1]
    a = overlap / distance
    k = np.array([[nx * nx - a * ny * ny, (1.0 + a) * nx * ny],
                  [(1.0 + a) * nx * ny, ny * ny - a * nx * nx]])  # K_ac [2, 2, m]
    rn = distance * normal.T  # r_d [2, m]
    xi = np.zeros((n, 2, 2, 2))
    for ia in range(2):
        for ic in range(2):
            for idd in range(2):
                w = k[ia, ic] * rn[idd]
                xi[:, ia, ic, idd] = (np.bincount(i, weights=w, minlength=n)
                                      - np.bincount(j, weights=w, minlength=n))
    return xi.reshape(2 * n, 4)


def tangential_affine_tensor(normal: np.ndarray, distance: np.ndarray, kt: float,
                             volume: float) -> np.ndarray:
    """A^aff,t_abcd = (k_t/V) sum_contacts r^2 t_a n_b t_c n_d [2, 2, 2, 2] (each contact
    once, t = (-n_y, n_x))."""
    t = np.column_stack([-normal[:, 1], normal[:, 0]])
    return kt * np.einsum("k,ka,kb,kc,kd->abcd", distance**2, t, normal, t, normal) / volume


def rotational_nonaffine_forces(i: np.ndarray, j: np.ndarray, normal: np.ndarray,
                                distance: np.ndarray, lever_i: np.ndarray,
                                lever_j: np.ndarray, kt: float, n: int) -> np.ndarray:
    """The tangential part of Xi with rotations, [3n, 4]: row 3p + a (a = x, y, theta),
    column 2c + d holds d^2 E_t / d q_pa d H_cd = k_t sum_contacts g_p t_c r_d.

    Contacts once each (normal from j to i, r = r_i - r_j), lever arms l_i, l_j [m];
    g_i = (t_x, t_y, -l_i), g_j = (-t_x, -t_y, -l_j). The translational rows sum to zero
    over particles; the torque rows need not.
    """
    t = np.column_stack([-normal[:, 1], normal[:, 0]])
    w = kt * distance[:, None, None] * t[:, :, None] * normal[:, None, :]  # [m, c, d]
    gi = np.column_stack([t, -lever_i])
    gj = np.column_stack([-t, -lever_j])
    out = np.zeros((n, 3, 2, 2))
    for a in range(3):
        for c in range(2):
            for d in range(2):
                out[:, a, c, d] = (np.bincount(i, weights=gi[:, a] * w[:, c, d], minlength=n)
                                   + np.bincount(j, weights=gj[:, a] * w[:, c, d], minlength=n))
    return out.reshape(3 * n, 4)


def _contact_levers(packing: Packing, op, i: np.ndarray, j: np.ndarray, overlap: np.ndarray,
                    lever: str) -> tuple[np.ndarray, np.ndarray]:
    """Lever arms l_i, l_j [m] of the contacts (i, j operator indices): a - xi/2 or a."""
    rad = 0.5 * packing.diameters[op.active]
    if lever == "radius":
        return rad[i], rad[j]
    return rad[i] - 0.5 * overlap, rad[j] - 0.5 * overlap


def _uncancelled_norm(normal: np.ndarray, distance: np.ndarray, overlap: np.ndarray) -> float:
    """sqrt(2 sum_contacts |K r|^2 summed over the four H_cd): the norm of Xi were no
    contributions to cancel, a scale for its round-off."""
    a = overlap / distance
    # |K r_d|^2 summed over d equals r^2 (|K|_F^2) with |K|_F^2 = 1 + a^2 (eigenvalues 1, -a)
    return float(np.sqrt(2.0 * np.sum(distance**2 * (1.0 + a * a))))


def _project_translations(x: np.ndarray, dof: int = 2) -> np.ndarray:
    """Remove the mean x- and y-components (the two translations) from columns of x
    [dof n, k]; ``dof`` = 3 leaves the rotations (every third row) alone."""
    y = x.reshape(-1, dof, x.shape[1]).copy()
    y[:, :2] -= y[:, :2].mean(axis=0, keepdims=True)
    return y.reshape(x.shape)


def solve_direct(D: sp.spmatrix, rhs: np.ndarray, dof: int = 2) -> tuple[np.ndarray, dict]:
    """D^+ rhs for rhs [dof n, k] orthogonal to translations: sparse LU with the
    translations of particle 0 (rows 0 and 1) pinned.

    With the translational rows of rhs summing to zero over particles, the two pinned
    equations hold automatically, so the pinned solution solves D x = rhs exactly;
    translations are then projected out. ``dof`` = 3: (u_x, u_y, theta) per particle.
    """
    Dr = sp.csc_matrix(D[2:, 2:])
    try:
        lu = spla.splu(Dr)
    except RuntimeError as exc:  # "Factor is exactly singular"
        raise InputError("the Hessian has zero modes besides the two translations (is the "
                         f"packing jammed? rattlers removed?): {exc}") from exc
    x = np.zeros_like(rhs)
    x[2:] = lu.solve(np.ascontiguousarray(rhs[2:]))
    return _project_translations(x, dof), {"iterations": 0}


def solve_amg(D: sp.spmatrix, rhs: np.ndarray, rtol: float = 1e-8,
              maxiter: int = 5000, dof: int = 2) -> tuple[np.ndarray, dict]:
    """D^+ rhs by CG preconditioned with smoothed-aggregation AMG (pyamg), to a relative
    residual ``rtol`` per column.

    The two translations are the near null space; rhs must be orthogonal to them (CG then
    stays in the range of D). Energy-minimising prolongation smoothing and symmetric
    Gauss-Seidel were the fastest of the pyamg settings tried on jammed packings
    (N = 2^14-2^16: ~60-100 iterations to 1e-8). A column equal to an earlier one within
    rtol/10 (Xi_yx = Xi_xy in force balance) reuses its solution.
    """
    import pyamg

    n2 = D.shape[0]
    nullspace = np.zeros((n2, 2))
    nullspace[0::dof, 0] = 1.0
    nullspace[1::dof, 1] = 1.0
    gs = ("gauss_seidel", {"sweep": "symmetric"})
    ml = pyamg.smoothed_aggregation_solver(
        sp.csr_matrix(D), B=nullspace, symmetry="hermitian", smooth="energy",
        presmoother=gs, postsmoother=gs, max_coarse=500,
    )
    x = np.zeros_like(rhs)
    iterations = []
    for col in range(rhs.shape[1]):
        b = rhs[:, col]
        if not np.any(b):
            iterations.append(0)
            continue
        # Xi_xy = Xi_yx up to the residual forces: reuse a solution within rtol
        same = [k for k in range(col)
                if np.linalg.norm(b - rhs[:, k]) <= 0.1 * rtol * np.linalg.norm(b)]
        if same:
            x[:, col] = x[:, same[0]]
            iterations.append(0)
            continue
        res: list[float] = []
        x[:, col] = ml.solve(b, tol=rtol, accel="cg", maxiter=maxiter, residuals=res)
        iterations.append(len(res) - 1)
    return _project_translations(x, dof), {"iterations": iterations,
                                           "levels": len(ml.levels)}


def displacement_gradient_tensor(
    packing: Packing,
    state: PackingState | None = None,
    method: str = "auto",
    rtol: float = 1e-8,
    kt: float = 0.0,
    lever: str = "contact",
) -> dict:
    """A_abcd [2, 2, 2, 2] with its affine part, the stress and the solve's report.

    ``method``: "direct" (sparse LU), "iterative" (AMG-CG to relative residual ``rtol``)
    or "auto" (direct up to DIRECT_MAX_PARTICLES active particles; the LU's fill grows
    faster than N). Rattlers and their contacts are excluded. ``kt`` = k_t / k_n > 0: with
    tangential springs and rotations (module docstring; ``lever`` "contact" or "radius" as
    in ``operators.frictional``), the 3n x 3n solve relaxing u and theta; ``kt`` = 0 is the
    frictionless tensor.
    Returns a dict with ``A``, ``A_affine``, ``sigma`` (arrays), ``residual`` (max over
    the four columns of |D x - Xi| / |Xi|), ``method``, ``iterations``, ``solve_time`` (s),
    ``n_active``, ``n_rattlers``, ``volume``; with rotations also ``relaxation`` [3n, 4]:
    the non-affine response q = -D^+ Xi of a unit H_cd (column 2c + d), rows (u_x, u_y,
    theta) per active disk in operator order, and ``active`` (their packing indices).
    """
    if method not in ("auto", "direct", "iterative"):
        raise InputError(f"method {method!r}: accepted methods are auto, direct, iterative")
    check_friction(kt, 0.0)
    _check_lever(lever)
    rotations = kt > 0
    dof = 3 if rotations else 2
    st = state if state is not None else analyse(packing)
    op = build_operator(packing, st, exclude_rattlers=True, reorder=True)
    n = op.n
    if n < 3:
        raise InputError(f"only {n} non-rattler disks: need at least 3 for an elastic response")
    volume = packing.box.area
    i, j, nrm, r, xi_ov = _contact_geometry(packing, st, op.active)
    a_aff = affine_tensor(nrm, r, xi_ov, volume)
    sigma = stress_tensor(nrm, r, xi_ov, volume)
    rhs = nonaffine_forces(i, j, nrm, r, xi_ov, n)
    chosen = method if method != "auto" else ("direct" if n <= DIRECT_MAX_PARTICLES
                                              else "iterative")
    # NOTE: with rotations 9/4 the nonzeros of the 2n x 2n Hessian: sized as 2.25 n disks
    check_memory(moduli_bytes(2.25 * n if rotations else n, chosen == "direct"),
                 f"the elastic response of {n} disks ({chosen} solve"
                 f"{', with rotations' if rotations else ''})")
    scale = _uncancelled_norm(nrm, r, xi_ov)
    if rotations:
        li, lj = _contact_levers(packing, op, i, j, xi_ov, lever)
        a_aff = a_aff + tangential_affine_tensor(nrm, r, kt, volume)
        rhs3 = rotational_nonaffine_forces(i, j, nrm, r, li, lj, kt, n).reshape(n, 3, 4)
        rhs3[:, :2] += rhs.reshape(n, 2, 4)
        rhs = rhs3.reshape(3 * n, 4)
        rop = rotational_operator(op, 0.5 * packing.diameters[op.active], lever)
        D = frictional_matrices(rop, kt)[0]
        # |k_t g t_c r_d|^2 over the four H_cd is k_t^2 r^2 |g|^2, |g|^2 = 1 + l^2
        scale = float(np.sqrt(scale**2 + kt**2 * np.sum(r**2 * (2.0 + li**2 + lj**2))))
    else:
        D = hessian_matrix(op)
    t0 = time.perf_counter()
    if chosen == "direct":
        u, info = solve_direct(D, rhs, dof)
    else:
        u, info = solve_amg(D, rhs, rtol=rtol, dof=dof)
    solve_time = time.perf_counter() - t0
    du = D @ u
    # relative to |Xi|, floored by the size its contacts would give without cancelling
    # (by symmetry Xi vanishes in a crystal, leaving round-off only)
    floor = 1e-8 * scale
    norms = np.maximum(np.linalg.norm(rhs, axis=0), floor)
    residual = float(np.max(np.linalg.norm(du - rhs, axis=0) / norms))
    if not np.isfinite(residual) or residual > max(1e-6, 100.0 * rtol):
        raise InputError(f"the non-affine solve ({chosen}) reached a relative residual of "
                         f"{residual:.3e} only: the Hessian may have zero modes besides the "
                         "two translations (packing not jammed?)")
    # variational form 2 Xi^T u - u^T D u: its error is quadratic in that of u
    a_na = 2.0 * (rhs.T @ u) - u.T @ du
    a_na = (0.5 * (a_na + a_na.T)).reshape(2, 2, 2, 2) / volume
    extra = {"relaxation": -u, "active": op.active} if rotations else {}
    return {
        "A": a_aff - a_na,
        "A_affine": a_aff,
        "sigma": sigma,
        "residual": residual,
        "method": chosen,
        "iterations": info["iterations"],
        "solve_time": solve_time,
        "n_active": n,
        "n_rattlers": int(packing.n - n),
        "volume": volume,
        **extra,
    }


def moduli(packing: Packing, state: PackingState | None = None, method: str = "auto",
           rtol: float = 1e-8, kt: float = 0.0, lever: str = "contact") -> dict:
    """Elastic moduli and continuum sound speeds of a packing (plain floats, JSON-ready).

    ``kt`` = k_t / k_n > 0: with tangential springs and rotations relaxing (``lever`` of
    the tangential springs as in ``operators.frictional``); the keys ``kt`` and ``lever``
    are then added. ``kt`` = 0 returns the frictionless moduli.

    Keys: ``bulk_modulus`` K = (A_xxxx + A_yyyy + 2 A_xxyy)/4 + p/2 (so that
    K = -V dp/dV under an isotropic compression u = eps r); ``bulk`` = sum_ac A_aacc / 4
    = K - p/2 (the curvature (1/4V) d^2E/d eps^2 of u = eps r: the "bulk" of
    tests/data/ref1024/reference.json); ``shear_modulus`` G: the
    rotational average (C_xxxx + C_yyyy - 2 C_xxyy)/8 + C_xyxy/2 of the stress-strain
    stiffness C_abcd = A_abcd - d_ac sigma_bd; ``density`` rho = N_active m / V,
    ``density_all`` = N m / V; ``pressure`` p = -(sigma_xx + sigma_yy)/2 and ``sigma_xx,
    sigma_xy, sigma_yy``; ``v_l_x = sqrt(A_xxxx/rho)``, ``v_t_x = sqrt(A_yxyx/rho)``,
    ``v_l_y = sqrt(A_yyyy/rho)``, ``v_t_y = sqrt(A_xyxy/rho)`` (NaN where A < 0), ``v_l``,
    ``v_t`` (means over x and y); all 16 ``A_abcd`` and ``A_affine_abcd``; and the solve's
    ``residual``, ``method``, ``iterations``, ``solve_time``, ``n``, ``n_active``,
    ``n_rattlers``.
    """
    res = displacement_gradient_tensor(packing, state, method, rtol, kt, lever)
    A, sig = res["A"], res["sigma"]
    rho = res["n_active"] / res["volume"]
    p = -0.5 * (sig[0, 0] + sig[1, 1])
    C = A - np.einsum("ac,bd->abcd", np.eye(2), sig)
    bulk = 0.25 * (A[0, 0, 0, 0] + A[1, 1, 1, 1] + 2.0 * A[0, 0, 1, 1]) + 0.5 * p
    shear = (0.125 * (C[0, 0, 0, 0] + C[1, 1, 1, 1] - 2.0 * C[0, 0, 1, 1])
             + 0.25 * (C[0, 1, 0, 1] + C[1, 0, 1, 0]))

    def speed(m: float) -> float:
        return float(np.sqrt(m / rho)) if m >= 0 else float("nan")

    out = {
        "n": packing.n,
        "n_active": res["n_active"],
        "n_rattlers": res["n_rattlers"],
        "bulk_modulus": float(bulk),
        "bulk": float(bulk - 0.5 * p),
        "shear_modulus": float(shear),
        "density": float(rho),
        "density_all": float(packing.n / res["volume"]),
        "pressure": float(p),
        "sigma_xx": float(sig[0, 0]),
        "sigma_xy": float(0.5 * (sig[0, 1] + sig[1, 0])),
        "sigma_yy": float(sig[1, 1]),
        "v_l_x": speed(A[0, 0, 0, 0]),
        "v_t_x": speed(A[1, 0, 1, 0]),
        "v_l_y": speed(A[1, 1, 1, 1]),
        "v_t_y": speed(A[0, 1, 0, 1]),
    }
    out["v_l"] = 0.5 * (out["v_l_x"] + out["v_l_y"])
    out["v_t"] = 0.5 * (out["v_t_x"] + out["v_t_y"])
    for name, t in (("A", A), ("A_affine", res["A_affine"])):
        for idx in np.ndindex(2, 2, 2, 2):
            out[f"{name}_{''.join(AXES[k] for k in idx)}"] = float(t[idx])
    if kt > 0:
        out.update(kt=float(kt), lever=lever)
    it = res["iterations"]
    out.update(residual=res["residual"], method=res["method"],
               iterations=it if isinstance(it, int) else [int(x) for x in it],
               solve_time=float(res["solve_time"]))
    return out
