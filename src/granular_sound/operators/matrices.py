"""The Hessian D and the damping matrix B as sparse matrices (paper appendix, eqs. A1-A12).

For a contact ij with unit normal n = (r_i - r_j)/r_ij, tangent t perpendicular to n and
scaled overlap a = xi_ij / r_ij, the second derivatives of e_ij = k_n xi_ij^2 / 2
(eqs. A2-A6) and of w_ij = eta_n (u_dot_ij . n)^2 / 2 (eqs. A8-A12) give the 2x2 blocks

    D_ij = -K_ij,  D_ii = sum_j K_ij,   K_ij = k_n [n n^T - a t t^T] = k_n [(1 + a) n n^T - a I]
    B_ij = -eta_n n n^T,  B_ii = eta_n sum_j n n^T

Both are 2n x 2n scipy CSR matrices over the n active particles (non-rattlers by default),
degrees of freedom ordered particle-major ``(u_1x, u_1y, u_2x, u_2y, ...)``: the vector of
``u[n, 2]`` is ``u.reshape(-1)`` (the order of ``operators.ContactOperator``). Units:
D in k_n (k_n = 1), B in eta_n (so ``B = eta_n * B_unit``); both exactly symmetric, with
zero row sums. Assembly is vectorised over the CSR contact data of the operator, which is
already sorted by (row, column): each 2x2 block is scattered straight to its place in the
final CSR arrays (the diagonal block slotted in among the neighbours), with no sort.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from granular_sound.errors import InputError
from granular_sound.io.atomic import atomic_path, check_output
from granular_sound.jamming.packing import Packing, PackingState, analyse
from granular_sound.operators.contact_operator import ContactOperator, build_operator
from granular_sound.resources import check_memory, matrices_bytes
from granular_sound.version import __version__

MATRIX_FORMAT = "granular-sound matrices"
MATRIX_FORMAT_VERSION = 1


@dataclass
class Matrices:
    """D [2n, 2n] (k_n), B [2n, 2n] (for viscosity ``eta``), the active particles
    (packing indices, int64 [n]) and the packing size."""

    D: sp.csr_matrix
    B: sp.csr_matrix
    eta: float
    active: np.ndarray
    n_total: int
    metadata: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(len(self.active))


@dataclass(frozen=True)
class BlockPattern:
    """Sparsity pattern shared by D and B, with where each 2x2 block goes.

    Block row i holds c_i = deg_i + 1 blocks (neighbours sorted by column, the diagonal
    slotted in), starting at block O_i = offsets[i] + i. Its two CSR rows 2i, 2i + 1 have
    2 c_i entries each, so entry (r, c) of block b of row i sits at 2 O_i + 2 b + r 2 c_i + c.
    ``off_base``, ``off_width`` [2m]: position of entry (0, 0) and row width 2 c_i of the
    block of each directed contact; ``diag_base``, ``diag_width`` [n]: same for the
    diagonal blocks; ``rows`` [2m]: block row of each directed contact.
    """

    n: int
    indptr: np.ndarray
    indices: np.ndarray
    rows: np.ndarray
    off_base: np.ndarray
    off_width: np.ndarray
    diag_base: np.ndarray
    diag_width: np.ndarray

    @classmethod
    def of(cls, op: ContactOperator) -> BlockPattern:
        n = op.n
        deg = np.diff(op.offsets)
        nnz = 4 * (len(op.neighbors) + n)
        idx = np.int32 if nnz < np.iinfo(np.int32).max else np.int64
        first = op.offsets[:-1] + np.arange(n, dtype=np.int64)  # O_i
        width = (2 * (deg + 1)).astype(idx)  # 2 c_i
        indptr = np.empty(2 * n + 1, dtype=idx)
        indptr[0:-1:2] = 4 * first
        indptr[1::2] = 4 * first + width
        indptr[-1] = nnz
        rows = np.repeat(np.arange(n, dtype=idx), deg)
        cols = op.neighbors
        same_row = rows[1:] == rows[:-1]
        if np.any(cols[1:][same_row] <= cols[:-1][same_row]):
            raise InputError("the operator's neighbours must be sorted by column within each "
                             "row, without repeats (as build_operator makes them)")
        del same_row
        # block of directed contact p: p + (diagonal blocks before row i) + (1 if right of i)
        off_base = first[rows] + rows
        off_base += np.arange(len(cols), dtype=np.int64)
        off_base += cols > rows
        off_base *= 2
        diag_base = 2 * (2 * first + np.bincount(rows[cols < rows], minlength=n))
        pattern = cls(n, indptr, np.empty(nnz, dtype=idx), rows, off_base, width[rows],
                      diag_base, width)
        for diagonal, col in ((False, cols), (True, np.arange(n, dtype=idx))):
            even, odd = 2 * col, 2 * col + 1
            pattern.scatter(pattern.indices, diagonal, even, odd, even, odd)
        return pattern

    def scatter(self, out: np.ndarray, diagonal: bool, v00, v01, v10, v11) -> None:
        """Write entries (0,0), (0,1), (1,0), (1,1) of the off-diagonal blocks (arrays
        [2m], one per directed contact) or of the diagonal blocks ([n]) into ``out``."""
        base = (self.diag_base if diagonal else self.off_base).copy()
        width = self.diag_width if diagonal else self.off_width
        out[base] = v00
        base += 1
        out[base] = v01
        base += width
        out[base] = v11
        base -= 1
        out[base] = v10

    def matrix(self, bxx: np.ndarray, bxy: np.ndarray, byy: np.ndarray) -> sp.csr_matrix:
        """CSR matrix with off-diagonal blocks -b_p and diagonal blocks sum_p b_p per row
        (``bxx, bxy, byy`` [2m]: the symmetric block of each directed contact)."""
        n = self.n
        data = np.empty(len(self.indices))
        self.scatter(data, False, -bxx, -bxy, -bxy, -byy)
        dxx, dxy, dyy = (np.bincount(self.rows, weights=b, minlength=n) for b in (bxx, bxy, byy))
        self.scatter(data, True, dxx, dxy, dxy, dyy)
        # NOTE: own copies of the index arrays, so that in-place scipy operations on one
        # matrix (eliminate_zeros on B at eta = 0) cannot corrupt the other
        out = sp.csr_matrix((data, self.indices.copy(), self.indptr.copy()),
                            shape=(2 * n, 2 * n), copy=False)
        out.has_sorted_indices = True
        return out


def stiffness_blocks(op: ContactOperator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K_xx, K_xy, K_yy [2m] of every directed contact: K = (1 + a) n n^T - a I (eqs. A3-A5)."""
    nx, ny, a = op.nx, op.ny, op.a
    return nx * nx - a * ny * ny, (1.0 + a) * nx * ny, ny * ny - a * nx * nx


def hessian_matrix(op: ContactOperator, pattern: BlockPattern | None = None) -> sp.csr_matrix:
    """The Hessian D (eqs. A1-A6), CSR [2n, 2n] in k_n, over the operator's particles."""
    return (pattern or BlockPattern.of(op)).matrix(*stiffness_blocks(op))


def damping_matrix(op: ContactOperator, eta: float = 1.0,
                   pattern: BlockPattern | None = None) -> sp.csr_matrix:
    """The damping matrix B (eqs. A7-A12), CSR [2n, 2n], viscosity ``eta`` = eta_n.

    Same sparsity pattern as D (even for eta = 0, when all its values are zero); pass
    the ``pattern`` D was made with to skip recomputing it.
    """
    _check_eta(eta)
    nx, ny = op.nx, op.ny
    return (pattern or BlockPattern.of(op)).matrix(eta * nx * nx, eta * nx * ny, eta * ny * ny)


def _check_eta(eta: float) -> None:
    if not (np.isfinite(eta) and eta >= 0):
        raise InputError(f"viscosity eta_n = {float(eta)!r}: must be a finite number >= 0")


def build_matrices(
    packing: Packing,
    state: PackingState | None = None,
    eta: float = 1.0,
    exclude_rattlers: bool = True,
    reorder: bool = False,
) -> Matrices:
    """D and B of a packing (rattlers excluded by default), with the active-particle index.

    InputError before any assembly when they would not fit in memory."""
    _check_eta(eta)
    check_memory(matrices_bytes(packing.n), f"the matrices D and B of {packing.n} disks")
    st = state if state is not None else analyse(packing)
    op = build_operator(packing, st, exclude_rattlers=exclude_rattlers, reorder=reorder)
    meta = {
        "rattlers_excluded": bool(exclude_rattlers),
        "n_rattlers": int(st.n_rattlers),
        "n_contacts": op.n_contacts,
        "packing_id": packing.identity,
        "box": [packing.box.lx, packing.box.ly],
    }
    pattern = BlockPattern.of(op)  # computed once for both
    return Matrices(hessian_matrix(op, pattern), damping_matrix(op, eta, pattern), float(eta),
                    op.active, op.n_total, meta)


def sparse_nbytes(m: sp.csr_matrix) -> int:
    """Bytes of a CSR matrix's arrays (what one product ``m @ x`` has to read)."""
    return int(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes)


def save_matrices(
    path: str | os.PathLike,
    D: sp.csr_matrix,
    B: sp.csr_matrix,
    active: np.ndarray,
    eta: float,
    n_total: int | None = None,
    metadata: dict | None = None,
    *,
    overwrite: bool = True,
) -> None:
    """Write D and B to one ``.npz`` file (atomic; the write policy of
    :func:`granular_sound.io.atomic.check_output`, extension .npz).

    D is stored under scipy's own keys (``data, indices, indptr, shape, format``), so
    ``scipy.sparse.load_npz(path)`` returns D; B under ``B_data, B_indices, B_indptr,
    B_shape``; also ``active`` (packing index of each operator particle, int64 [n]),
    ``eta``, ``n_total``, ``dof_order`` and a JSON ``metadata`` string. Read it back
    with ``load_matrices``.
    """
    import json

    check_output(path, overwrite=overwrite, kind="matrices")
    D = sp.csr_matrix(D)
    B = sp.csr_matrix(B)
    active = np.asarray(active, dtype=np.int64)
    if D.shape != (2 * len(active),) * 2 or B.shape != D.shape:
        raise InputError(f"D {D.shape}, B {B.shape} and {len(active)} active particles disagree")
    meta = dict(metadata or {})
    meta.update(format=MATRIX_FORMAT, format_version=MATRIX_FORMAT_VERSION, version=__version__)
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
        "eta": np.array(float(eta)),
        "n_total": np.array(int(n_total if n_total is not None else len(active))),
        "dof_order": np.array("particle-major (u_1x, u_1y, u_2x, u_2y, ...)"),
        "metadata": np.array(json.dumps(meta)),
    }
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)


def load_matrices(path: str | os.PathLike) -> Matrices:
    """Read a file written by ``save_matrices``."""
    import json

    with np.load(path, allow_pickle=False) as f:
        shape = tuple(int(x) for x in f["shape"])
        D = sp.csr_matrix((f["data"], f["indices"], f["indptr"]), shape=shape)
        B = sp.csr_matrix((f["B_data"], f["B_indices"], f["B_indptr"]),
                          shape=tuple(int(x) for x in f["B_shape"]))
        meta = json.loads(str(f["metadata"]))
        return Matrices(D, B, float(f["eta"]), np.array(f["active"]), int(f["n_total"]), meta)
