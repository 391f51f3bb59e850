"""The bidisperse mixture and its box (paper Sec. II A): pure arithmetic, no kernels.

Half the disks large and half small, d_L = 1.4 d_S, mean diameter (d_L + d_S)/2 = d0 = 1;
the box holds them at the area fraction phi = pi sum_i d_i^2 / (4 Lx Ly).
"""

from __future__ import annotations

import math

import numpy as np

from granular_sound.geometry.box import Box


def bidisperse_diameters(n: int, size_ratio: float, fraction_large: float) -> np.ndarray:
    """Diameters [n]: round(n f) large disks d_L = r d_S, the rest small, (d_L + d_S)/2 = 1."""
    d_small = 2.0 / (1.0 + size_ratio)
    n_large = int(round(n * fraction_large))
    return np.concatenate([np.full(n - n_large, d_small), np.full(n_large, size_ratio * d_small)])


def box_for(diameters: np.ndarray, phi: float, aspect_ratio: float = 1.0) -> Box:
    """The box Lx x Ly with Ly = aspect_ratio Lx that holds ``diameters`` at area fraction phi."""
    area = np.pi * np.sum(diameters**2) / (4.0 * phi)
    lx = math.sqrt(area / aspect_ratio)
    return Box(lx, aspect_ratio * lx)
