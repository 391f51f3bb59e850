"""Harmonic contact energy and forces of frictionless disks (paper Sec. II A, eq. A2).

E = sum_{i<j} k_n xi_ij^2 / 2 with overlap xi_ij = (d_i + d_j)/2 - r_ij > 0, k_n = 1.
Forces in k_n d0, energies in k_n d0^2.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from granular_sound.geometry.box import Box


@njit(cache=True, error_model="numpy")
def particle_force(i, pos, diam, offsets, neighbors, lx, ly, inv_lx, inv_ly):
    """Force (fx, fy) on disk ``i`` and half its pair energies, over its neighbour list.

    The one place the contact law is written (with ``particle_force_nowrap``): the public
    kernel below and FIRE's step (fire.py) call these, so they cannot drift apart.
    ``inv_lx = 1/lx`` (a multiply in the minimum image instead of a divide). Coincident
    disks (r = 0) give NaN forces (numpy error model: no exception check in the loop).
    """
    xi_ = pos[i, 0]
    yi_ = pos[i, 1]
    di = diam[i]
    fx = 0.0
    fy = 0.0
    e = 0.0
    for p in range(offsets[i], offsets[i + 1]):
        j = neighbors[p]
        dx = xi_ - pos[j, 0]
        dy = yi_ - pos[j, 1]
        dx -= lx * np.floor(dx * inv_lx + 0.5)
        dy -= ly * np.floor(dy * inv_ly + 0.5)
        s = 0.5 * (di + diam[j])
        r = np.sqrt(dx * dx + dy * dy)
        # Branch-free: pairs in the list but out of contact add exactly +-0.0. A branch
        # on r < s is mispredicted for ~half the pairs of a random start (2x slower).
        xi = max(s - r, 0.0)
        c = xi / r
        fx += c * dx
        fy += c * dy
        e += 0.25 * xi * xi
    return fx, fy, e


@njit(cache=True, error_model="numpy")
def particle_force_nowrap(i, pos, diam, offsets, neighbors):
    """``particle_force`` without the minimum image, for a disk whose pairs all have
    x_i - x_j as their nearest image (``neighbors.build_neighbor_list(...,
    return_wrap=True)`` says which): the same result to the last bit, a third cheaper.
    (One function with a flag instead of two was measured 1.7x slower: keep them apart.)
    """
    xi_ = pos[i, 0]
    yi_ = pos[i, 1]
    di = diam[i]
    fx = 0.0
    fy = 0.0
    e = 0.0
    for p in range(offsets[i], offsets[i + 1]):
        j = neighbors[p]
        dx = xi_ - pos[j, 0]
        dy = yi_ - pos[j, 1]
        s = 0.5 * (di + diam[j])
        r = np.sqrt(dx * dx + dy * dy)
        xi = max(s - r, 0.0)
        c = xi / r
        fx += c * dx
        fy += c * dy
        e += 0.25 * xi * xi
    return fx, fy, e


@njit(parallel=True, cache=True)
def harmonic_forces_kernel(pos, diam, offsets, neighbors, lx, ly, forces, energy_i):
    """Forces [n, 2] and per-particle energies [n] over a full neighbour list.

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
    """Forces [n, 2] and total energy of a configuration (builds its own neighbour list)."""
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
