"""D and B of frictional disks that rotate: tangential springs and dashpots (docs/PHYSICS.md,
"Frictional disks with rotations").

Each active disk carries three degrees of freedom (u_x, u_y, theta), ordered particle-major:
``q = (u_1x, u_1y, theta_1, u_2x, ...)``, the vector of ``q[n, 3]`` is ``q.reshape(-1)``.
Units: u in d0, theta in radians; the mass matrix is diag(m, m, I_i) with m = 1 for every
disk (the package's equal masses) and I_i = m a_i^2 / 2, a_i = d_i / 2 (uniform disk).

For a contact ij (n = (r_i - r_j)/r_ij, t = (-n_y, n_x), scaled overlap a = xi/r_ij) the
pair energy, expanded to second order about the jammed frictionless packing, is

    e_ij = (1/2) u_ij^T K_ij u_ij + (k_t / 2) delta_t^2,
    K_ij = k_n [n n^T - a t t^T]                                   (eqs. A3-A6),
    delta_t = u_ij . t - (l_i theta_i + l_j theta_j),  u_ij = u_i - u_j,

with lever arms l_i = a_i - xi/2 (the contact point, default ``lever="contact"``) or
l_i = a_i (``lever="radius"``). Writing delta_t = g_i . q_i + g_j . q_j with

    g_i = (t_x, t_y, -l_i),   g_j = (-t_x, -t_y, -l_j),

the 3x3 blocks are D_ii = sum_j [K_ij (+) 0 + k_t g_i g_i^T] and
D_ij = -K_ij (+) 0 + k_t g_i g_j^T, where X (+) 0 embeds a 2x2 block into the translational
corner of a 3x3 one. The dissipation function R = sum_ij [eta_n (u'_ij . n)^2 + eta_t
delta_t'^2] / 2 gives B with the same structure (eta_n n n^T, eta_t g g^T). The translational
parts are the frictionless matrices of ``operators.matrices`` (``hessian_matrix``,
``damping_matrix``) placed into the 3x3 pattern, so k_t = eta_t = 0 reproduces them bit for
bit and leaves the rotational rows zero. Parameters: ``kt`` = k_t / k_n, ``etat`` = eta_t /
eta_n, ``eta`` = eta_n (= eps in the package's units); D is in k_n, B in the same units as
``damping_matrix`` (eta_t = etat * eta).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from numba import njit, prange

from granular_sound.errors import ComputationError, InputError
from granular_sound.io.atomic import atomic_path, check_output
from granular_sound.jamming.packing import Packing, PackingState, analyse
from granular_sound.operators.contact_operator import ContactOperator, build_operator
from granular_sound.operators.matrices import (
    MATRIX_FORMAT,
    MATRIX_FORMAT_VERSION,
    BlockPattern,
    _check_eta,
    damping_matrix,
    hessian_matrix,
)
from granular_sound.operators.products import CHUNK, PARALLEL_MIN_CHUNKS
from granular_sound.resources import check_memory, matrices_bytes
from granular_sound.version import __version__

LEVERS = ("contact", "radius")
DOF_ORDER = "particle-major (u_1x, u_1y, theta_1, u_2x, u_2y, theta_2, ...)"


# ----------------------------------------------------------------------- parameters, masses
def check_friction(kt: float, etat: float) -> None:
    """InputError unless k_t / k_n and eta_t / eta_n are finite numbers >= 0."""
    for name, v in (("k_t / k_n", kt), ("eta_t / eta_n", etat)):
        if isinstance(v, bool) or not isinstance(v, int | float | np.integer | np.floating):
            raise InputError(f"{name} = {v!r}: must be a finite number >= 0")
        if not (np.isfinite(v) and v >= 0):
            raise InputError(f"{name} = {float(v)!r}: must be a finite number >= 0")


def _check_lever(lever: str) -> None:
    if lever not in LEVERS:
        raise InputError(f"lever = {lever!r}: accepted lever arms are {', '.join(LEVERS)}")


def moments_of_inertia(radius: np.ndarray, mass: float = 1.0) -> np.ndarray:
    """I_i = m a_i^2 / 2 of uniform disks of radius a_i [n] (m d0^2)."""
    return 0.5 * mass * np.asarray(radius, dtype=np.float64) ** 2


def mass_vector(radius: np.ndarray, mass: float = 1.0) -> np.ndarray:
    """The diagonal (m, m, I_i) of the mass matrix, [3n] in the dof order of D."""
    r = np.asarray(radius, dtype=np.float64)
    out = np.empty((len(r), 3))
    out[:, :2] = mass
    out[:, 2] = moments_of_inertia(r, mass)
    return out.reshape(-1)


# ------------------------------------------------------------------------------ operator
@dataclass(frozen=True)
class RotationalOperator:
    """The contact operator with the data rotations add.

    ``op``: the frictionless ``ContactOperator`` (CSR over n active disks, normals, a = xi/r);
    ``radius`` [n] (d0) of the active disks; ``lever_i``, ``lever_j`` [2m] (d0): the lever
    arms l of the row disk and of the column disk of each directed contact; ``lever``: the
    rule that gave them ("contact": l = a - xi/2, "radius": l = a).
    """

    op: ContactOperator
    radius: np.ndarray
    lever_i: np.ndarray
    lever_j: np.ndarray
    lever: str

    @property
    def n(self) -> int:
        return self.op.n

    @property
    def masses(self) -> np.ndarray:
        """(m, m, I_i) [3n]."""
        return mass_vector(self.radius)


def lever_arms(op: ContactOperator, radius: np.ndarray,
               lever: str = "contact") -> tuple[np.ndarray, np.ndarray]:
    """(l_i, l_j) [2m] of every directed contact (row disk i, column disk j), d0.

    "contact": the distance from each centre to the middle of the overlap,
    l = a - xi/2, with xi = a (a_i + a_j)/(1 + a) recovered from a = xi/r and
    r = a_i + a_j - xi; "radius": l = a_i. Both directions of a contact get the same pair.
    """
    _check_lever(lever)
    radius = np.asarray(radius, dtype=np.float64)
    rows = np.repeat(np.arange(op.n), np.diff(op.offsets))
    ri, rj = radius[rows], radius[op.neighbors]
    if lever == "radius":
        return ri, rj
    half_xi = 0.5 * (op.a * (ri + rj) / (1.0 + op.a))
    return ri - half_xi, rj - half_xi


def rotational_operator(op: ContactOperator, radius: np.ndarray,
                        lever: str = "contact") -> RotationalOperator:
    """The RotationalOperator of ``op`` with radii [n] of its active disks (d0)."""
    radius = np.ascontiguousarray(radius, dtype=np.float64)
    if radius.shape != (op.n,):
        raise InputError(f"radius has shape {radius.shape}: need ({op.n},), one per active disk")
    if not (np.all(np.isfinite(radius)) and np.all(radius > 0)):
        raise InputError("radii must be finite and > 0")
    li, lj = lever_arms(op, radius, lever)
    return RotationalOperator(op, radius, np.ascontiguousarray(li), np.ascontiguousarray(lj),
                              lever)


def build_rotational_operator(packing: Packing, state: PackingState | None = None,
                              exclude_rattlers: bool = True, reorder: bool = False,
                              lever: str = "contact") -> RotationalOperator:
    """``build_operator`` of a packing with the radii and lever arms of its active disks."""
    _check_lever(lever)
    op = build_operator(packing, state, exclude_rattlers=exclude_rattlers, reorder=reorder)
    return rotational_operator(op, 0.5 * packing.diameters[op.active], lever)


def tangential_gradients(rop: RotationalOperator) -> tuple[np.ndarray, np.ndarray]:
    """g_i, g_j [3, 2m]: delta_t = g_i . q_i + g_j . q_j for every directed contact.

    g_i = (t_x, t_y, -l_i), g_j = (-t_x, -t_y, -l_j), t = (-n_y, n_x). The tangential
    blocks are k_t g_i g_i^T (self) and k_t g_i g_j^T (cross), and eta_t times the same in B.
    """
    tx, ty = -rop.op.ny, rop.op.nx
    gi = np.stack([tx, ty, -rop.lever_i])
    gj = np.stack([-tx, -ty, -rop.lever_j])
    return gi, gj


# ------------------------------------------------------------------------ sparse assembly
@dataclass(frozen=True)
class RotationalPattern:
    """Sparsity pattern of the 3n x 3n D and B (3x3 blocks), and where things go in it.

    Block row i holds c_i = deg_i + 1 blocks (neighbours by column, diagonal slotted in),
    from block O_i = offsets[i] + i; its CSR rows 3i + r start at 9 O_i + 3 r c_i, so entry
    (r, c) of block b sits at 9 O_i + 3 r c_i + 3 b + c. ``off_base``, ``off_width`` [2m]:
    entry (0, 0) and row width 3 c_i of each directed contact's block; ``diag_base``,
    ``diag_width`` [n]: the same for the diagonal blocks; ``rows`` [2m]: block row of each
    directed contact; ``translational`` [4(2m + n)]: where each entry of the 2n x 2n
    frictionless matrices (``BlockPattern``'s layout) lands.
    """

    n: int
    indptr: np.ndarray
    indices: np.ndarray
    rows: np.ndarray
    off_base: np.ndarray
    off_width: np.ndarray
    diag_base: np.ndarray
    diag_width: np.ndarray
    translational: np.ndarray

    @classmethod
    def of(cls, op: ContactOperator, pattern2: BlockPattern) -> RotationalPattern:
        n = op.n
        deg = np.diff(op.offsets)
        nnz = 9 * (len(op.neighbors) + n)
        idx = np.int32 if nnz < np.iinfo(np.int32).max else np.int64
        first = op.offsets[:-1] + np.arange(n, dtype=np.int64)  # O_i
        width = 3 * (deg + 1)  # 3 c_i
        indptr = np.empty(3 * n + 1, dtype=idx)
        for r in range(3):
            indptr[r:-1:3] = 9 * first + r * width
        indptr[-1] = nnz
        rows = pattern2.rows
        cols = op.neighbors
        local = np.arange(len(cols), dtype=np.int64) - op.offsets[rows]
        off_base = 9 * first[rows] + 3 * (local + (cols > rows))
        diag_base = 9 * first + 3 * np.bincount(rows[cols < rows], minlength=n)
        # entry k of the 2n matrices' row 2i + r: block (k - start) // 2, column (k - start) % 2
        indptr2 = pattern2.indptr.astype(np.int64)
        row2 = np.repeat(np.arange(2 * n, dtype=np.int64), np.diff(indptr2))
        k2 = np.arange(len(row2), dtype=np.int64) - indptr2[row2]
        trans = indptr[3 * (row2 // 2) + row2 % 2] + 3 * (k2 // 2) + k2 % 2
        del row2, k2
        pattern = cls(n, indptr, np.empty(nnz, dtype=idx), rows, off_base, width[rows],
                      diag_base, width, trans)
        for diagonal, col in ((False, cols), (True, np.arange(n, dtype=np.int64))):
            pattern.scatter(pattern.indices, diagonal,
                            [[3 * col + c for c in range(3)] for _ in range(3)])
        i2 = pattern2.indices.astype(np.int64)
        if not np.array_equal(pattern.indices[trans], 3 * (i2 // 2) + i2 % 2):
            raise ComputationError("the 2n x 2n matrices do not have BlockPattern's layout")
        return pattern

    def scatter(self, out: np.ndarray, diagonal: bool, values) -> None:
        """Write ``values[r][c]`` (arrays [2m] over directed contacts, or [n] for the
        diagonal blocks) to entry (r, c) of each block in ``out``."""
        base = self.diag_base if diagonal else self.off_base
        width = self.diag_width if diagonal else self.off_width
        for r in range(3):
            row = base + r * width
            for c in range(3):
                out[row + c] = values[r][c]

    def matrix(self, data: np.ndarray) -> sp.csr_matrix:
        """CSR [3n, 3n] on this pattern (own copies of the index arrays)."""
        out = sp.csr_matrix((data, self.indices.copy(), self.indptr.copy()),
                            shape=(3 * self.n, 3 * self.n), copy=False)
        out.has_sorted_indices = True
        return out


def tangential_data(rop: RotationalOperator, pattern: RotationalPattern) -> np.ndarray:
    """CSR data [9(2m + n)] of sum_contacts g g^T (the tangential blocks for k_t = 1):
    cross blocks g_i g_j^T, self blocks sum_j g_i g_i^T."""
    gi, gj = tangential_gradients(rop)
    data = np.zeros(len(pattern.indices))
    pattern.scatter(data, False, [[gi[r] * gj[c] for c in range(3)] for r in range(3)])
    self_blocks = [[None] * 3 for _ in range(3)]
    for r in range(3):
        for c in range(r, 3):
            s = np.bincount(pattern.rows, weights=gi[r] * gi[c], minlength=pattern.n)
            self_blocks[r][c] = self_blocks[c][r] = s
    pattern.scatter(data, True, self_blocks)
    return data


@dataclass
class FrictionalMatrices:
    """D [3n, 3n] (k_n) and B [3n, 3n] of frictional disks with rotations, with their
    parameters (``kt`` = k_t / k_n, ``etat`` = eta_t / eta_n, ``eta`` = eta_n, ``lever``),
    the mass diagonal ``masses`` [3n] = (m, m, I_i), the active disks (packing indices,
    int64 [n]) and the packing size."""

    D: sp.csr_matrix
    B: sp.csr_matrix
    kt: float
    etat: float
    eta: float
    lever: str
    masses: np.ndarray
    active: np.ndarray
    n_total: int
    metadata: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(len(self.active))

    def mass_weighted(self) -> tuple[sp.csr_matrix, sp.csr_matrix]:
        """M^-1/2 D M^-1/2 and M^-1/2 B M^-1/2 (eigenvalues omega^2 and decay rates)."""
        return mass_weighted(self.D, self.masses), mass_weighted(self.B, self.masses)


def frictional_matrices(rop: RotationalOperator, kt: float, etat: float = 0.0,
                        eta: float = 1.0) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """D and B [3n, 3n] CSR of a RotationalOperator (module docstring).

    D = embed(hessian_matrix) + kt * T, B = embed(damping_matrix(eta)) + etat * eta * T,
    T the tangential blocks of ``tangential_data``; both share one pattern of full 3x3
    blocks, exactly symmetric.
    """
    check_friction(kt, etat)
    _check_eta(eta)
    op = rop.op
    pattern2 = BlockPattern.of(op)
    pattern = RotationalPattern.of(op, pattern2)
    t = tangential_data(rop, pattern)
    out = []
    for frictionless, coef in ((hessian_matrix(op, pattern2), float(kt)),
                               (damping_matrix(op, eta, pattern2), float(etat) * float(eta))):
        data = coef * t
        data[pattern.translational] += frictionless.data
        out.append(pattern.matrix(data))
    return out[0], out[1]


def mass_weighted(mat: sp.csr_matrix, masses: np.ndarray) -> sp.csr_matrix:
    """M^-1/2 mat M^-1/2 for the diagonal mass matrix ``masses`` [3n] (same pattern;
    an exactly symmetric ``mat`` gives an exactly symmetric result)."""
    mat = sp.csr_matrix(mat)
    s = 1.0 / np.sqrt(np.asarray(masses, dtype=np.float64))
    if s.shape != (mat.shape[0],):
        raise InputError(f"masses [{len(s)}] do not match the matrix {mat.shape}")
    rows = np.repeat(np.arange(mat.shape[0]), np.diff(mat.indptr))
    out = mat.copy()
    out.data = mat.data * (s[rows] * s[mat.indices])
    return out


def build_frictional_matrices(
    packing: Packing,
    state: PackingState | None = None,
    kt: float = 0.0,
    etat: float = 0.0,
    eta: float = 1.0,
    exclude_rattlers: bool = True,
    reorder: bool = False,
    lever: str = "contact",
) -> FrictionalMatrices:
    """D and B with rotations of a packing (rattlers excluded by default).

    InputError before any assembly on a bad parameter or when they would not fit in memory.
    """
    check_friction(kt, etat)
    _check_eta(eta)
    _check_lever(lever)
    # NOTE: the 2n x 2n matrices live beside the 3n x 3n ones during assembly
    check_memory(3.25 * matrices_bytes(packing.n),
                 f"the matrices D and B with rotations of {packing.n} disks")
    st = state if state is not None else analyse(packing)
    rop = build_rotational_operator(packing, st, exclude_rattlers, reorder, lever)
    D, B = frictional_matrices(rop, kt, etat, eta)
    meta = {
        "rattlers_excluded": bool(exclude_rattlers),
        "n_rattlers": int(st.n_rattlers),
        "n_contacts": rop.op.n_contacts,
        "packing_id": packing.identity,
        "box": [packing.box.lx, packing.box.ly],
        "kt": float(kt),
        "etat": float(etat),
        "lever": lever,
        "inertia": "I_i = m a_i^2 / 2, m = 1",
        "dof_order": DOF_ORDER,
    }
    return FrictionalMatrices(D, B, float(kt), float(etat), float(eta), lever, rop.masses,
                              rop.op.active, rop.op.n_total, meta)


def save_frictional_matrices(path: str | os.PathLike, m: FrictionalMatrices, *,
                             overwrite: bool = True) -> None:
    """Write the 3n x 3n D and B to one ``.npz`` (atomic; the write policy of
    :func:`granular_sound.io.atomic.check_output`, extension .npz).

    The layout of ``matrices.save_matrices`` (D under scipy's keys, so
    ``scipy.sparse.load_npz`` returns it; B under ``B_*``; ``active``, ``eta``, ``n_total``,
    ``dof_order``, JSON ``metadata``) plus ``kt``, ``etat``, ``lever`` and ``masses`` [3n];
    ``dof_order`` names the three degrees of freedom per disk. Read it back with
    ``load_frictional_matrices``.
    """
    check_output(path, overwrite=overwrite, kind="matrices")
    D, B = sp.csr_matrix(m.D), sp.csr_matrix(m.B)
    active = np.asarray(m.active, dtype=np.int64)
    if D.shape != (3 * len(active),) * 2 or B.shape != D.shape or len(m.masses) != D.shape[0]:
        raise InputError(f"D {D.shape}, B {B.shape}, {len(m.masses)} masses and "
                         f"{len(active)} active disks disagree (need 3n x 3n and 3n)")
    meta = dict(m.metadata)
    meta.update(format=MATRIX_FORMAT, format_version=MATRIX_FORMAT_VERSION, version=__version__,
                rotations=True, kt=m.kt, etat=m.etat, lever=m.lever)
    arrays = {
        "format": np.array("csr"),
        "shape": np.array(D.shape),
        "data": D.data,
        "indices": D.indices,
        "indptr": D.indptr,
        "B_shape": np.array(B.shape),
        "B_data": B.data,
        "B_indices": B.indices,
        "B_indptr": B.indptr,
        "active": active,
        "eta": np.array(float(m.eta)),
        "kt": np.array(float(m.kt)),
        "etat": np.array(float(m.etat)),
        "lever": np.array(m.lever),
        "masses": np.asarray(m.masses, dtype=np.float64),
        "n_total": np.array(int(m.n_total)),
        "dof_order": np.array(DOF_ORDER),
        "metadata": np.array(json.dumps(meta)),
    }
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def load_frictional_matrices(path: str | os.PathLike) -> FrictionalMatrices:
    """Read a file written by ``save_frictional_matrices``; InputError on a file without
    rotations (one of ``matrices.save_matrices``: read it with ``load_matrices``)."""
    with np.load(path, allow_pickle=False) as f:
        if "kt" not in f.files:
            raise InputError(f"{os.fspath(path)}: matrices without rotations (2n x 2n); "
                             "read them with operators.matrices.load_matrices")
        D = sp.csr_matrix((f["data"], f["indices"], f["indptr"]),
                          shape=tuple(int(x) for x in f["shape"]))
        B = sp.csr_matrix((f["B_data"], f["B_indices"], f["B_indptr"]),
                          shape=tuple(int(x) for x in f["B_shape"]))
        return FrictionalMatrices(D, B, float(f["kt"]), float(f["etat"]), float(f["eta"]),
                                  str(f["lever"]), np.array(f["masses"]), np.array(f["active"]),
                                  int(f["n_total"]), json.loads(str(f["metadata"])))


# ------------------------------------------------------------------- matrix-free products
@njit(inline="always", fastmath=False)
def _frictional_chunk(c, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, q, v, out,
                      fx, fy, tq):
    n = q.shape[0]
    nb = q.shape[2]
    for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
        for b in range(nb):
            fx[b] = 0.0
            fy[b] = 0.0
            tq[b] = 0.0
        for p in range(offsets[i], offsets[i + 1]):
            j = neighbors[p]
            ex = nx[p]
            ey = ny[p]
            ap = a[p]
            l1 = li[p]
            l2 = lj[p]
            for b in range(nb):
                dqx = q[i, 0, b] - q[j, 0, b]
                dqy = q[i, 1, b] - q[j, 1, b]
                dvx = v[i, 0, b] - v[j, 0, b]
                dvy = v[i, 1, b] - v[j, 1, b]
                # normal spring, dashpot and the geometric term, as in products.force_block
                sn = ex * dqx + ey * dqy + eta * (dvx * ex + dvy * ey)
                tdq = ex * dqy - ey * dqx
                at = ap * tdq
                # tangential spring and dashpot on delta_t = t.u_ij - (l_i th_i + l_j th_j)
                dt = tdq - (l1 * q[i, 2, b] + l2 * q[j, 2, b])
                dtv = (ex * dvy - ey * dvx) - (l1 * v[i, 2, b] + l2 * v[j, 2, b])
                ft = kt * dt + etat * dtv
                st = ft - at
                fx[b] -= sn * ex - st * ey
                fy[b] -= sn * ey + st * ex
                tq[b] += ft * l1
        for b in range(nb):
            out[i, 0, b] = fx[b]
            out[i, 1, b] = fy[b]
            out[i, 2, b] = tq[b]


@njit(parallel=True, cache=True, fastmath=False)
def frictional_force_block(offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, q, v, out):
    """out = -(D q) - (B v) with rotations, for a block of state vectors.

    q, v, out: [n, 3, nb] float64 (u_x, u_y, theta: d0, rad; velocities per t0; out holds
    forces and torques, k_n d0 and k_n d0^2). Contact data of a RotationalOperator: li, lj
    [2m] the lever arms; ``kt`` = k_t, ``eta`` = eta_n, ``etat`` = eta_t (absolute, not
    ratios). Per contact: F_i = -(n.u_ij + eta_n n.u'_ij) n + a (t.u_ij) t - f_t t and
    torque l_i f_t, f_t = k_t delta_t + eta_t delta_t'. At kt = etat = 0 the translational
    rows equal ``products.force_block`` bit for bit.
    """
    n = q.shape[0]
    nb = q.shape[2]
    nchunk = (n + CHUNK - 1) // CHUNK
    if nchunk >= PARALLEL_MIN_CHUNKS:
        for c in prange(nchunk):
            fx = np.empty(nb)
            fy = np.empty(nb)
            tq = np.empty(nb)
            _frictional_chunk(c, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, q, v,
                              out, fx, fy, tq)
    else:
        fx = np.empty(nb)
        fy = np.empty(nb)
        tq = np.empty(nb)
        for c in range(nchunk):
            _frictional_chunk(c, offsets, neighbors, nx, ny, a, li, lj, kt, eta, etat, q, v,
                              out, fx, fy, tq)


def force(rop: RotationalOperator, q: np.ndarray, v: np.ndarray, kt: float, etat: float = 0.0,
          eta: float = 0.0, out: np.ndarray | None = None) -> np.ndarray:
    """-(D q) - (B v) for q, v [n, 3, nb] (ratios ``kt`` = k_t/k_n, ``etat`` = eta_t/eta_n)."""
    check_friction(kt, etat)
    _check_eta(eta)
    if q.shape != v.shape or q.ndim != 3 or q.shape[:2] != (rop.n, 3):
        raise InputError(f"q {q.shape} and v {v.shape}: need both [{rop.n}, 3, nb]")
    if out is None:
        out = np.empty(q.shape)
    op = rop.op
    frictional_force_block(op.offsets, op.neighbors, op.nx, op.ny, op.a, rop.lever_i,
                           rop.lever_j, float(kt), float(eta), float(etat) * float(eta),
                           np.ascontiguousarray(q, dtype=np.float64),
                           np.ascontiguousarray(v, dtype=np.float64), out)
    return out


def _as_block(x: np.ndarray) -> np.ndarray:
    xb = x[..., None] if x.ndim == 2 else x
    return np.ascontiguousarray(xb, dtype=np.float64)


def apply_d(rop: RotationalOperator, q: np.ndarray, kt: float) -> np.ndarray:
    """D q for q [n, 3] or [n, 3, nb] (a new array of the same shape)."""
    qb = _as_block(q)
    out = -force(rop, qb, np.zeros_like(qb), kt)
    return out[..., 0] if q.ndim == 2 else out


def apply_b(rop: RotationalOperator, v: np.ndarray, etat: float, eta: float) -> np.ndarray:
    """B v for v [n, 3] or [n, 3, nb] (eta_n = ``eta``, eta_t = ``etat * eta``)."""
    vb = _as_block(v)
    out = -force(rop, np.zeros_like(vb), vb, 0.0, etat, eta)
    return out[..., 0] if v.ndim == 2 else out


def apply_mass_weighted_d(rop: RotationalOperator, x: np.ndarray, kt: float) -> np.ndarray:
    """M^-1/2 D M^-1/2 x for x [n, 3] or [n, 3, nb] (eigenvalues omega^2, 1/t0^2)."""
    s = (1.0 / np.sqrt(rop.masses)).reshape(rop.n, 3)
    if x.ndim == 3:
        s = s[..., None]
    return s * apply_d(rop, s * x, kt)
