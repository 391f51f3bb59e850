"""The compressed triangular crystal: an exact check of the whole pipeline (docs/PHYSICS.md).

Equal disks of diameter d on a triangular lattice of spacing a_l < d in a box
n_x a_l by n_y a_l sqrt(3)/2 (n_y even) are in mechanical equilibrium. Its dynamical
matrix is D(k) = sum_delta K_delta (1 - cos k.delta) and B(k) = eta sum_delta n n^T
(1 - cos k.delta) over the six nearest-neighbour vectors delta; along a symmetry
direction the L and T modes decouple and each VAF is an exact damped oscillator.
"""

from __future__ import annotations

import numpy as np

from granular_sound.errors import InputError
from granular_sound.geometry.box import Box
from granular_sound.jamming.packing import Packing


def triangular_crystal(nx: int, ny: int, spacing: float = 0.95, diameter: float = 1.0) -> Packing:
    """A triangular lattice of ``nx * ny`` disks (ny even), rows along x."""
    if nx < 3 or ny < 4 or ny % 2:
        raise InputError(f"crystal nx = {nx}, ny = {ny}: need nx >= 3 and an even ny >= 4")
    if not 0 < spacing < diameter:
        raise InputError(f"spacing = {spacing!r}: must lie in (0, diameter = {diameter!r}) "
                         "for a compressed crystal")
    if diameter >= np.sqrt(3) * spacing:
        raise InputError("diameter >= sqrt(3) spacing: second neighbours would touch")
    h = spacing * np.sqrt(3) / 2
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="xy")
    x = (ix + 0.5 * (iy % 2)) * spacing
    y = iy * h
    pos = np.column_stack([x.ravel(), y.ravel()]) + np.array([0.25 * spacing, 0.5 * h])
    box = Box(nx * spacing, ny * h)
    meta = {"crystal": "triangular", "spacing": spacing, "crystal_diameter": diameter,
            "nx": nx, "ny": ny, "seed": -1}
    return Packing(box.wrap(pos), np.full(nx * ny, float(diameter)), box, meta)


def neighbour_vectors(spacing: float) -> np.ndarray:
    """The six nearest-neighbour vectors delta of the triangular lattice, [6, 2]."""
    ang = np.arange(6) * np.pi / 3
    return spacing * np.column_stack([np.cos(ang), np.sin(ang)])


def crystal_matrices(k: np.ndarray, spacing: float = 0.95, diameter: float = 1.0):
    """Analytic D(k) and B(k)/eta_n (2x2 each, k_n = m = 1) of the compressed crystal."""
    k = np.asarray(k, dtype=np.float64)
    a = (diameter - spacing) / spacing
    dmat = np.zeros((2, 2))
    bmat = np.zeros((2, 2))
    for delta in neighbour_vectors(spacing):
        n = delta / spacing
        t = np.array([-n[1], n[0]])
        w = 1.0 - np.cos(k @ delta)
        dmat += (np.outer(n, n) - a * np.outer(t, t)) * w
        bmat += np.outer(n, n) * w
    return dmat, bmat


def crystal_mode(k: np.ndarray, pol: str, eps: float, spacing: float = 0.95,
                 diameter: float = 1.0) -> tuple[float, float]:
    """Exact (Omega, Gamma) of the L or T mode at wave vector k along a symmetry axis.

    lambda, beta are the eigenvalues of D(k), eps * B(k)/eta for the polarisation
    (parallel or perpendicular to k); Gamma = beta/2, Omega = sqrt(lambda - Gamma^2).
    """
    dmat, bmat = crystal_matrices(k, spacing, diameter)
    khat = np.asarray(k, dtype=np.float64) / np.linalg.norm(k)
    e = khat if pol == "L" else np.array([-khat[1], khat[0]])
    lam = float(e @ dmat @ e)
    beta = float(eps * (e @ bmat @ e))
    gamma = beta / 2.0
    return float(np.sqrt(lam - gamma**2)), gamma
