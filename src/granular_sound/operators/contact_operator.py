"""The contact operator: the data that the Hessian D and the damping matrix B share.

For a contact ij with unit normal n = r_ij / r_ij, t perpendicular to n and scaled
overlap a = xi_ij / r_ij, the paper's appendix (eqs. A3-A6, A8-A11) gives the 2x2 blocks

    K_ij = k_n [(1 + a) n n^T - a I] = k_n [n n^T - a t t^T],   D_ii = sum_j K_ij, D_ij = -K_ij
    B_ii = eta_n sum_j n n^T,                                    B_ij = -eta_n n n^T

The operator stores every contact twice (i->j and j->i) in CSR order over the *active*
particles (non-rattlers by default), so that a parallel loop over particles computes
(D q)_i and (B v)_i without write conflicts, and B needs only the scalar eta_n on top of
the contact data of D. Degrees of freedom are ordered particle-major:
``q = (u_1x, u_1y, u_2x, u_2y, ...)``, i.e. the 2N vector is ``u.reshape(-1)`` of ``u[n, 2]``.
Active particles keep the packing's order by default (packings made here are already in
Morton order); ``reorder=True`` sorts them along the Morton curve when they are not, so the
gathers of the kernels stay local in memory. Either way ``active[k]`` is the packing index
of operator particle ``k``: map every per-particle array through it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from granular_sound.geometry.ordering import morton_keys, pair_order
from granular_sound.jamming.contacts import Contacts
from granular_sound.jamming.packing import Packing, PackingState, analyse


@dataclass(frozen=True)
class ContactOperator:
    """CSR contact data over ``n`` active particles.

    offsets [n+1] int64; neighbors [2m] int32 (active-particle indices); nx, ny, a [2m]
    float64 (normal from j to i, scaled overlap xi/r); active [n] int64 (indices of the
    active particles in the packing); n_total = packing size.
    """

    offsets: np.ndarray
    neighbors: np.ndarray
    nx: np.ndarray
    ny: np.ndarray
    a: np.ndarray
    active: np.ndarray
    n_total: int

    @property
    def n(self) -> int:
        return int(len(self.active))

    @property
    def n_contacts(self) -> int:
        return int(len(self.neighbors) // 2)

    @property
    def nbytes(self) -> int:
        """Bytes of contact data one matrix-free pass reads."""
        return int(sum(x.nbytes for x in (self.offsets, self.neighbors, self.nx, self.ny, self.a)))


def active_particles(
    packing: Packing, state: PackingState, exclude_rattlers: bool = True, reorder: bool = False
) -> np.ndarray:
    """Packing indices of the active particles (int64 [n]), in operator order.

    Non-rattlers (all particles with ``exclude_rattlers=False``) in packing order, or, with
    ``reorder``, sorted along the Morton curve unless already sorted (stable sort).
    """
    keep = ~state.rattlers if exclude_rattlers else np.ones(packing.n, dtype=bool)
    active = np.flatnonzero(keep).astype(np.int64)
    if reorder and len(active) > 1:
        keys = morton_keys(packing.positions[active], packing.box)
        if np.any(keys[1:] < keys[:-1]):
            active = active[np.argsort(keys, kind="stable")]
    return active


def local_contacts(
    active: np.ndarray, n_total: int, contacts: Contacts
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The contacts among active particles, in operator indices.

    Returns ``(keep, i, j)``: a boolean mask [m] over ``contacts`` and the operator indices
    (int64 [m_kept]) of both ends; the normal of contact k points from j[k] to i[k].
    """
    new_index = np.full(n_total, -1, dtype=np.int64)
    new_index[active] = np.arange(len(active))
    keep = (new_index[contacts.i] >= 0) & (new_index[contacts.j] >= 0)
    return keep, new_index[contacts.i[keep]], new_index[contacts.j[keep]]


def build_operator(
    packing: Packing,
    state: PackingState | None = None,
    exclude_rattlers: bool = True,
    reorder: bool = False,
) -> ContactOperator:
    """The contact operator of a packing (rattlers and their contacts removed by default).

    ``reorder``: put the active particles in Morton order (see ``active_particles``).
    """
    st = state if state is not None else analyse(packing)
    c = st.contacts
    n_total = packing.n
    active = active_particles(packing, st, exclude_rattlers, reorder)
    keep_c, i, j = local_contacts(active, n_total, c)
    nrm = c.normal[keep_c]
    a = c.overlap[keep_c] / c.distance[keep_c]
    # both directions: row i sees n_ij, row j sees n_ji = -n_ij (K and B are even in n)
    rows = np.concatenate([i, j])
    cols = np.concatenate([j, i])
    nx = np.concatenate([nrm[:, 0], -nrm[:, 0]])
    ny = np.concatenate([nrm[:, 1], -nrm[:, 1]])
    aa = np.concatenate([a, a])
    order = pair_order(rows, cols, len(active))
    rows, cols, nx, ny, aa = rows[order], cols[order], nx[order], ny[order], aa[order]
    offsets = np.zeros(len(active) + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=len(active)), out=offsets[1:])
    return ContactOperator(
        offsets=offsets,
        neighbors=cols.astype(np.int32),
        nx=np.ascontiguousarray(nx),
        ny=np.ascontiguousarray(ny),
        a=np.ascontiguousarray(aa),
        active=active,
        n_total=n_total,
    )
