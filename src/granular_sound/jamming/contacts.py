"""The contact network of a packing: pairs, normals, overlaps, rattlers, Z and pressure.

A contact is a pair with overlap xi_ij = (d_i + d_j)/2 - r_ij > 0 (paper Sec. II A).
Rattlers: disks with fewer than d + 1 = 3 contacts, removed iteratively (docs/PHYSICS.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from granular_sound.errors import InputError
from granular_sound.geometry.box import Box
from granular_sound.geometry.ordering import pair_order
from granular_sound.jamming.neighbors import neighbor_list


@dataclass(frozen=True)
class Contacts:
    """Contact pairs i < j (int64 [m]), unit normals n_ij = (r_i - r_j)/r_ij ([m, 2],
    minimum image), distances r_ij [m] and overlaps xi_ij > 0 [m] (d0)."""

    i: np.ndarray
    j: np.ndarray
    normal: np.ndarray
    distance: np.ndarray
    overlap: np.ndarray

    def __len__(self) -> int:
        return len(self.i)

    def subset(self, keep: np.ndarray) -> Contacts:
        """The contacts selected by a boolean mask or index array over contacts."""
        return Contacts(
            self.i[keep], self.j[keep], self.normal[keep], self.distance[keep], self.overlap[keep]
        )

    def counts(self, n: int) -> np.ndarray:
        """Number of contacts of each of ``n`` particles (int64 [n])."""
        return np.bincount(self.i, minlength=n) + np.bincount(self.j, minlength=n)


#: Two disks closer than this (times the mean diameter d0) are refused as coincident: their
#: contact normal (r_i - r_j)/r_ij is undefined at r_ij = 0 and meaningless near it (the
#: force balance, the Hessian and the dynamics would hold NaN or a random direction). Real
#: overlaps are ~1e-3 d0 deep at phi = 0.9, so centres never come within 1e-6 d0; GSD's
#: float32 positions move a disk by ~1e-7 d0, which stays far above it as a distance.
COINCIDENT_DISTANCE = 1e-6


def _candidate_pairs(pos, diam, box):
    offsets, nbr = neighbor_list(pos, diam, box, 0.0)
    i = np.repeat(np.arange(len(pos), dtype=np.int64), np.diff(offsets))
    j = nbr
    half = i < j
    i, j = i[half], j[half]
    order = pair_order(i, j, len(pos))
    i, j = i[order], j[order]
    dr = box.minimum_image(pos[i] - pos[j])
    r = np.sqrt(np.einsum("ij,ij->i", dr, dr))
    return i, j, dr, r


def _refuse_coincident(i, j, r, diam, where: str = "") -> None:
    limit = COINCIDENT_DISTANCE * float(np.mean(diam))
    close = ~(r >= limit)  # NaN counts as coincident
    if close.any():
        k = int(np.flatnonzero(close)[np.argmin(np.where(np.isnan(r[close]), -1.0, r[close]))])
        raise InputError(
            f"{where}disks {int(i[k])} and {int(j[k])} are at distance {float(r[k]):.3g} "
            f"(< {COINCIDENT_DISTANCE:g} d0: coincident; {int(close.sum())} pair(s) in all): "
            "their contact normal is undefined; remove or move one disk of each pair")


def check_separation(positions: np.ndarray, diameters: np.ndarray, box: Box,
                     where: str = "") -> None:
    """InputError naming the closest pair of disks (indices, distance) when two are closer
    than COINCIDENT_DISTANCE d0 (``where`` prefixes the message, e.g. the file)."""
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    diam = np.ascontiguousarray(diameters, dtype=np.float64)
    offsets, nbr = neighbor_list(pos, diam, box, 0.0)
    limit = COINCIDENT_DISTANCE * float(np.mean(diam)) if len(diam) else 0.0
    if _all_apart(pos, offsets, nbr, box.lx, box.ly, limit):
        return  # else the pairs, to name the closest in the error
    i, j, _, r = _candidate_pairs(pos, diam, box)
    _refuse_coincident(i, j, r, diam, where)


@njit(cache=True)
def _all_apart(pos, offsets, nbr, lx, ly, limit):
    """Whether every pair of the list is at least ``limit`` apart, in one pass without the
    pair arrays of ``_candidate_pairs``: its minimum image and distance, the same
    arithmetic, so the same decision as ``_refuse_coincident`` (a NaN distance fails)."""
    for i in range(pos.shape[0]):
        for p in range(offsets[i], offsets[i + 1]):
            j = nbr[p]
            dx = pos[i, 0] - pos[j, 0]
            dy = pos[i, 1] - pos[j, 1]
            dx = dx - lx * math.floor(dx / lx + 0.5)
            dy = dy - ly * math.floor(dy / ly + 0.5)
            if not math.sqrt(dx * dx + dy * dy) >= limit:
                return False
    return True


def find_contacts(positions: np.ndarray, diameters: np.ndarray, box: Box) -> Contacts:
    """All overlapping pairs, found in O(N) with the cell list (each pair once, i < j).

    Coincident disks (closer than COINCIDENT_DISTANCE d0) are refused (InputError)."""
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    diam = np.ascontiguousarray(diameters, dtype=np.float64)
    i, j, dr, r = _candidate_pairs(pos, diam, box)
    _refuse_coincident(i, j, r, diam)
    xi = 0.5 * (diam[i] + diam[j]) - r
    keep = xi > 0
    return Contacts(i[keep], j[keep], dr[keep] / r[keep, None], r[keep], xi[keep])


def find_rattlers(n: int, contacts: Contacts, min_contacts: int = 3) -> np.ndarray:
    """Boolean mask [n]: disks left with fewer than ``min_contacts`` contacts after
    repeatedly removing such disks and their contacts."""
    rattler = np.zeros(n, dtype=bool)
    i, j = contacts.i, contacts.j
    while True:
        live = ~(rattler[i] | rattler[j])
        count = np.bincount(i[live], minlength=n) + np.bincount(j[live], minlength=n)
        new = (count < min_contacts) & ~rattler
        if not new.any():
            return rattler
        rattler |= new


def coordination(contacts: Contacts, rattlers: np.ndarray) -> float:
    """Mean contact number Z of the non-rattlers (contacts among non-rattlers only)."""
    live = ~(rattlers[contacts.i] | rattlers[contacts.j])
    n_live = int((~rattlers).sum())
    return 2.0 * float(live.sum()) / n_live if n_live else 0.0


def pressure(contacts: Contacts, box: Box) -> float:
    """Virial pressure p = sum_{i<j} f_ij r_ij / (2 A) (k_n/d0 in 2D), f_ij = k_n xi_ij."""
    return float(np.sum(contacts.overlap * contacts.distance) / (2.0 * box.area))


def contact_forces(n: int, contacts: Contacts) -> np.ndarray:
    """Net contact force on each disk, [n, 2] (k_n d0), from the pair list alone."""
    f = contacts.overlap[:, None] * contacts.normal
    out = np.zeros((n, 2))
    _scatter_pairs(out, np.ascontiguousarray(contacts.i, dtype=np.int64),
                   np.ascontiguousarray(contacts.j, dtype=np.int64), np.ascontiguousarray(f))
    return out


@njit(cache=True)
def _scatter_pairs(out, i, j, f):
    """out[i_k] += f_k for every k in order, then out[j_k] -= f_k: ``np.add.at`` twice, the
    same sums in the same order (so the same bits), without its per-element overhead."""
    for k in range(i.shape[0]):
        out[i[k], 0] += f[k, 0]
        out[i[k], 1] += f[k, 1]
    for k in range(j.shape[0]):
        out[j[k], 0] += -f[k, 0]
        out[j[k], 1] += -f[k, 1]
