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
already sorted by (row, column): the 2x2 blocks are written straight into a block-sparse
(BSR) array with the diagonal block slotted in, and converted to CSR once.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from . import __version__
from .errors import InputError
from .files import atomic_path
from .operators import ContactOperator, build_operator
from .packing import Packing, PackingState, analyse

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


def _block_matrix(op: ContactOperator, bxx: np.ndarray, bxy: np.ndarray, byy: np.ndarray):
    """CSR matrix with off-diagonal blocks -b_p and diagonal blocks sum_p b_p per row.

    ``bxx, bxy, byy`` [2m]: the symmetric 2x2 block of each directed contact p of ``op``.
    """
    n = op.n
    deg = np.diff(op.offsets)
    rows = np.repeat(np.arange(n, dtype=np.int64), deg)
    cols = op.neighbors.astype(np.int64)
    # blocks of row i: its neighbours (sorted by column) with the diagonal slotted in
    n_below = np.bincount(rows[cols < rows], minlength=n)
    pos_off = np.arange(len(cols), dtype=np.int64) + rows + (cols > rows)
    pos_diag = op.offsets[:-1] + np.arange(n, dtype=np.int64) + n_below
    nnzb = len(cols) + n
    index_dtype = np.int32 if 4 * nnzb < np.iinfo(np.int32).max else np.int64
    indices = np.empty(nnzb, dtype=index_dtype)
    indices[pos_off] = cols
    indices[pos_diag] = np.arange(n)
    del cols
    indptr = (op.offsets + np.arange(n + 1)).astype(index_dtype)
    data = np.empty((nnzb, 2, 2))
    for (r, c), b in (((0, 0), bxx), ((0, 1), bxy), ((1, 0), bxy), ((1, 1), byy)):
        data[pos_off, r, c] = -b
        data[pos_diag, r, c] = np.bincount(rows, weights=b, minlength=n)
    del rows, pos_off, pos_diag
    bsr = sp.bsr_matrix((data, indices, indptr), shape=(2 * n, 2 * n), blocksize=(2, 2))
    out = bsr.tocsr()
    out.has_sorted_indices = True
    return out


def stiffness_blocks(op: ContactOperator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K_xx, K_xy, K_yy [2m] of every directed contact: K = (1 + a) n n^T - a I (eqs. A3-A5)."""
    nx, ny, a = op.nx, op.ny, op.a
    return nx * nx - a * ny * ny, (1.0 + a) * nx * ny, ny * ny - a * nx * nx


def hessian_matrix(op: ContactOperator) -> sp.csr_matrix:
    """The Hessian D (eqs. A1-A6), CSR [2n, 2n] in k_n, over the operator's particles."""
    return _block_matrix(op, *stiffness_blocks(op))


def damping_matrix(op: ContactOperator, eta: float = 1.0) -> sp.csr_matrix:
    """The damping matrix B (eqs. A7-A12), CSR [2n, 2n], viscosity ``eta`` = eta_n.

    Same sparsity pattern as D (even for eta = 0, when all its values are zero).
    """
    _check_eta(eta)
    nx, ny = op.nx, op.ny
    return _block_matrix(op, eta * nx * nx, eta * nx * ny, eta * ny * ny)


def _check_eta(eta: float) -> None:
    if not np.isfinite(eta) or eta < 0:
        raise InputError(f"viscosity eta_n = {eta!r}: must be a finite number >= 0")


def build_matrices(
    packing: Packing,
    state: PackingState | None = None,
    eta: float = 1.0,
    exclude_rattlers: bool = True,
    reorder: bool = False,
) -> Matrices:
    """D and B of a packing (rattlers excluded by default), with the active-particle index."""
    _check_eta(eta)
    st = state if state is not None else analyse(packing)
    op = build_operator(packing, st, exclude_rattlers=exclude_rattlers, reorder=reorder)
    meta = {
        "rattlers_excluded": bool(exclude_rattlers),
        "n_rattlers": int(st.n_rattlers),
        "n_contacts": op.n_contacts,
        "packing_id": packing.identity,
        "box": [packing.box.lx, packing.box.ly],
    }
    return Matrices(hessian_matrix(op), damping_matrix(op, eta), float(eta), op.active,
                    op.n_total, meta)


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
) -> None:
    """Write D and B to one ``.npz`` file (atomic).

    D is stored under scipy's own keys (``data, indices, indptr, shape, format``), so
    ``scipy.sparse.load_npz(path)`` returns D; B under ``B_data, B_indices, B_indptr,
    B_shape``; also ``active`` (packing index of each operator particle, int64 [n]),
    ``eta``, ``n_total``, ``dof_order`` and a JSON ``metadata`` string. Read it back
    with ``load_matrices``.
    """
    import json

    D = sp.csr_matrix(D)
    B = sp.csr_matrix(B)
    active = np.asarray(active, dtype=np.int64)
    if D.shape != (2 * len(active),) * 2 or B.shape != D.shape:
        raise ValueError(f"D {D.shape}, B {B.shape} and {len(active)} active particles disagree")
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
