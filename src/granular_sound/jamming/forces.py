"""Harmonic contact energy and forces of frictionless disks (paper Sec. II A, eq. A2).

E = sum_{i<j} k_n xi_ij^2 / 2 with overlap xi_ij = (d_i + d_j)/2 - r_ij > 0, k_n = 1.
Lengths in d0, forces in k_n d0, energies in k_n d0^2.

The one place the contact law is written: ``harmonic_pair`` (the law, over a displacement)
and ``displacement`` (periodic minimum image or free). Every force loop is built from the
two: ``row_force`` (one disk over its neighbour list; compiled on its own, with and without
the minimum image, as ``particle_force`` and ``particle_force_nowrap``), the public kernel
below, and FIRE's SIMD pass (``fire_forces.force_chunk``, four rows at a time). The
helpers are ``inline="always"``: numba splices them into the caller before typing, so a
constant ``periodic`` removes its branch and each loop compiles as if written out by hand.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from granular_sound.geometry.box import Box


@njit(cache=True, inline="always")
def displacement(periodic, xi, yi, xj, yj, lx, ly, inv_lx, inv_ly):
    """r_i - r_j (d0): its minimum image in the periodic box lx x ly when ``periodic``
    (``inv_lx = 1/lx``: a multiply instead of a divide), else as it is (for pairs whose
    difference is already the nearest image: ``neighbors.build_neighbor_list(...,
    return_wrap=True)`` says which rows have only such pairs; the same bits, a third
    cheaper)."""
    dx = xi - xj
    dy = yi - yj
    if periodic:
        dx -= lx * np.floor(dx * inv_lx + 0.5)
        dy -= ly * np.floor(dy * inv_ly + 0.5)
    return dx, dy


@njit(cache=True, inline="always")
def harmonic_pair(dx, dy, s):
    """The harmonic contact law (eq. A2) of a pair at displacement (dx, dy) = r_i - r_j
    (d0) with contact distance s = (d_i + d_j)/2: returns the force on i, xi n with overlap
    xi = s - r and n = (dx, dy)/r (k_n d0), and half the pair energy, xi^2/4 (k_n d0^2;
    a full neighbour list visits each pair from both ends).

    Branch-free: a pair out of contact (r >= s) gives exactly +-0.0 (xi = max(s - r, 0)).
    A branch on r < s is mispredicted for ~half the pairs of a random start (2x slower).
    Coincident disks (r = 0) give NaN (callers use numpy's error model: no check in the
    loop).
    """
    r = np.sqrt(dx * dx + dy * dy)
    xi = max(s - r, 0.0)
    c = xi / r
    return c * dx, c * dy, 0.25 * xi * xi


@njit(cache=True, inline="always")
def row_force(periodic, i, pos, diam, offsets, neighbors, lx, ly, inv_lx, inv_ly):
    """Force (fx, fy) on disk ``i`` (k_n d0) and half its pair energies (k_n d0^2), over its
    row of the CSR neighbour list (``offsets`` [n+1], ``neighbors``); ``pos`` [n, 2],
    ``diam`` [n] in d0. ``periodic``: the minimum image of each pair (``displacement``).
    """
    xi_ = pos[i, 0]
    yi_ = pos[i, 1]
    di = diam[i]
    fx = 0.0
    fy = 0.0
    e = 0.0
    for p in range(offsets[i], offsets[i + 1]):
        j = neighbors[p]
        dx, dy = displacement(periodic, xi_, yi_, pos[j, 0], pos[j, 1], lx, ly, inv_lx, inv_ly)
        pfx, pfy, pe = harmonic_pair(dx, dy, 0.5 * (di + diam[j]))
        fx += pfx
        fy += pfy
        e += pe
    return fx, fy, e


@njit(cache=True, error_model="numpy")
def particle_force(i, pos, diam, offsets, neighbors, lx, ly, inv_lx, inv_ly):
    """``row_force`` with the minimum image, as a kernel of its own (called by
    ``harmonic_forces_kernel`` and the row-by-row path of ``fire_forces.force_chunk``).
    Not spliced into its callers on purpose: LLVM optimises the loop once by itself
    (unrolled by two) and again where it is inlined, and that second pass packs the two
    pairs into one vsqrtpd / vdivpd; spliced in, they stay scalar (vsqrtsd, vdivsd)."""
    return row_force(True, i, pos, diam, offsets, neighbors, lx, ly, inv_lx, inv_ly)


@njit(cache=True, error_model="numpy")
def particle_force_nowrap(i, pos, diam, offsets, neighbors, lx, ly, inv_lx, inv_ly):
    """``particle_force`` without the minimum image (``lx`` .. ``inv_ly`` unused)."""
    return row_force(False, i, pos, diam, offsets, neighbors, lx, ly, inv_lx, inv_ly)


@njit(parallel=True, cache=True)
def harmonic_forces_kernel(pos, diam, offsets, neighbors, lx, ly, forces, energy_i):
    """Forces [n, 2] (k_n d0) and per-particle energies [n] (k_n d0^2) of disks at ``pos``
    [n, 2] with ``diam`` [n] (d0) in the periodic box lx x ly, over a full neighbour list.

    Each pair is visited from both ends, so every particle sums only its own force
    (no write conflicts) and gets half of each pair energy.
    """
    n = pos.shape[0]
    inv_lx = 1.0 / lx
    inv_ly = 1.0 / ly
    for i in prange(n):
        fx, fy, e = particle_force(i, pos, diam, offsets, neighbors, lx, ly, inv_lx, inv_ly)
        forces[i, 0] = fx
        forces[i, 1] = fy
        energy_i[i] = e


def harmonic_forces(positions: np.ndarray, diameters: np.ndarray, box: Box):
    """Forces [n, 2] (k_n d0) and total energy (k_n d0^2) of a configuration (builds its own
    neighbour list)."""
    from granular_sound.jamming.neighbors import neighbor_list

    pos = np.ascontiguousarray(positions, dtype=np.float64)
    diam = np.ascontiguousarray(diameters, dtype=np.float64)
    offsets, nbr = neighbor_list(pos, diam, box, 0.0)
    forces = np.empty_like(pos)
    e_i = np.empty(pos.shape[0])
    harmonic_forces_kernel(pos, diam, offsets, nbr, box.lx, box.ly, forces, e_i)
    return forces, float(e_i.sum())


def harmonic_energy_naive(positions: np.ndarray, diameters: np.ndarray, box: Box) -> float:
    """O(N^2) reference energy in plain numpy (for tests)."""
    pos = np.asarray(positions, dtype=np.float64)
    d = np.asarray(diameters, dtype=np.float64)
    dr = box.minimum_image(pos[:, None, :] - pos[None, :, :])
    r = np.sqrt((dr**2).sum(-1))
    s = 0.5 * (d[:, None] + d[None, :])
    iu = np.triu_indices(len(d), 1)
    xi = (s - r)[iu]
    return float(0.5 * np.sum(np.where(xi > 0, xi, 0.0) ** 2))
