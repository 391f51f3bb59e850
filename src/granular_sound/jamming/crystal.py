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


def crystal_frictional_matrices(k: np.ndarray, kt: float, eta_n: float = 0.0,
                                eta_t: float = 0.0, spacing: float = 0.95,
                                diameter: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Analytic Bloch matrices D(k), B(k) [3, 3] (complex; components u_x, u_y, theta) of the
    compressed crystal with tangential springs k_t = kt and dashpots (k_n = m = 1, contact
    lever l = spacing / 2, docs/PHYSICS.md "Frictional disks with rotations").

    Over the six neighbour vectors d = a_l n: uu = sum (n n^T - a t t^T + k_t t t^T)
    (1 - cos k.d), u-theta = i k_t l sum t sin k.d (theta-u its conjugate), theta-theta =
    k_t l^2 sum (1 + cos k.d), with a = (d - a_l)/a_l; B alike with eta_n n n^T and eta_t
    in place of the springs and no geometric term."""
    k = np.asarray(k, dtype=np.float64)
    a = (diameter - spacing) / spacing
    lev = spacing / 2
    out = []
    for normal, geometric, tangential in ((1.0, a, kt), (eta_n, 0.0, eta_t)):
        m = np.zeros((3, 3), dtype=complex)
        for delta in neighbour_vectors(spacing):
            n = delta / spacing
            t = np.array([-n[1], n[0]])
            c, s = np.cos(k @ delta), np.sin(k @ delta)
            m[:2, :2] += (normal * np.outer(n, n) + (tangential - geometric)
                          * np.outer(t, t)) * (1 - c)
            m[:2, 2] += 1j * tangential * lev * s * t
            m[2, 2] += tangential * lev**2 * (1 + c)
        m[2, :2] = np.conj(m[:2, 2])
        out.append(m)
    return out[0], out[1]


def crystal_branches(k: np.ndarray, kt: float, spacing: float = 0.95,
                     diameter: float = 1.0) -> np.ndarray:
    """The three undamped frequencies [3] (1/t0, ascending) of the crystal with rotations at
    wave vector k: the square roots of the eigenvalues of M^-1/2 D(k) M^-1/2 with
    M = diag(1, 1, I), I = (diameter/2)^2 / 2. Along a symmetry axis at small k they are
    the T and L acoustic branches and the rotational branch, whose k = 0 value is
    sqrt(12 k_t l^2 / I)."""
    d, _ = crystal_frictional_matrices(k, kt, spacing=spacing, diameter=diameter)
    s = np.diag([1.0, 1.0, 1.0 / np.sqrt((diameter / 2) ** 2 / 2)])
    lam = np.linalg.eigvalsh(s @ d @ s)
    return np.sqrt(np.clip(lam, 0.0, None))
