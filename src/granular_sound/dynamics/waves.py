"""Standing waves: allowed wave vectors, polarisations, initial velocities (Eq. (3)) and the
Fourier transform of the velocities (Eq. (5)) split into L and T parts (paper Sec. II C,
III A 1).

Units: lengths in d0, wave vectors in 1/d0, velocities in d0/t0.

- A mode is a wave vector along a box axis, k = 2 pi (n/Lx, 0) ("x") or (0, 2 pi n/Ly)
  ("y"), with integer index n >= 1, and a polarisation: L, A parallel to k, or T, A along
  t_hat = (-k_hat_y, k_hat_x).
- **Nyquist limit.** A packing of N disks in a box of area A samples a wave on particles
  spaced l = sqrt(A/N) apart (l ~ 0.95 d0 at phi = 0.9), so along an axis of length L the
  box holds N_side = L/l particle rows. A wave vector beyond pi/l (less than two particles
  per wavelength) aliases onto a smaller one, so the index is limited to
  1 <= n <= n_max = floor(N_side/2) = floor(L / (2 l)). For N = 2^21 at phi = 0.9 that is
  n_max = 724 (k up to 3.32/d0, above the paper's largest k ~ 2.93/d0).
"""

from __future__ import annotations

import numbers
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from granular_sound.dynamics.backends import get_backend
from granular_sound.errors import InputError
from granular_sound.geometry.box import Box

POLARISATIONS = ("L", "T")
DIRECTIONS = ("x", "y")
DEFAULT_AMPLITUDE = 1e-3  # |A| in d0/t0, the paper's Sec. II C


@dataclass(frozen=True)
class Mode:
    """One excited standing wave: k index n >= 1, polarisation "L"|"T", axis "x"|"y"."""

    k_index: int
    pol: str
    direction: str

    def __post_init__(self) -> None:
        if (isinstance(self.k_index, bool) or not isinstance(self.k_index, numbers.Integral)
                or self.k_index < 1):
            shown = self.k_index.item() if isinstance(self.k_index, np.generic) else \
                self.k_index
            raise InputError(f"k index {shown!r}: must be an integer >= 1 "
                             "(k = 2 pi n / L; n = 0 is a uniform translation)")
        if self.pol not in POLARISATIONS:
            raise InputError(f"polarisation {self.pol!r}: accepted values are L and T")
        if self.direction not in DIRECTIONS:
            raise InputError(f"direction {self.direction!r}: accepted values are x and y")
        object.__setattr__(self, "k_index", int(self.k_index))

    @property
    def label(self) -> str:
        return f"{self.pol}{self.direction}{self.k_index}"


def as_modes(modes: Iterable) -> list[Mode]:
    """Modes from ``Mode`` objects or (k_index, pol, direction) tuples; InputError if empty
    or if a mode is given twice (its run would hold the same wave twice, which an analysis
    must refuse as a duplicate member)."""
    out = [m if isinstance(m, Mode) else Mode(*m) for m in modes]
    if not out:
        raise InputError("no modes given: need at least one (k index, polarisation, direction)")
    seen: set[Mode] = set()
    for m in out:
        if m in seen:
            raise InputError(f"mode (k index {m.k_index}, polarisation {m.pol}, direction "
                             f"{m.direction}) is given twice: give each mode once")
        seen.add(m)
    return out


def mode_product(k_indices: Sequence[int], pols: Sequence[str], directions: Sequence[str]
                 ) -> list[Mode]:
    """The block k x pol x dir (k slowest, direction fastest); InputError for a value
    given twice in one of the lists."""
    for name, values in (("k index", k_indices), ("polarisation", pols),
                         ("direction", directions)):
        twice = sorted({v for v in values if list(values).count(v) > 1}, key=str)
        if twice:
            raise InputError(f"{name} {twice[0]!r} is given twice: give each value once")
    return as_modes([Mode(n, p, d) for n in k_indices for p in pols for d in directions])


def max_k_index(box: Box, n_particles: int, direction: str) -> int:
    """n_max = floor(L / (2 l)), l = sqrt(A / N): the Nyquist limit of the module docstring."""
    spacing = np.sqrt(box.area / max(int(n_particles), 1))
    length = box.lx if direction == "x" else box.ly
    return int(np.floor(length / (2.0 * spacing) + 1e-9))


def check_mode(mode: Mode, box: Box, n_particles: int) -> None:
    """InputError for a k index beyond the Nyquist limit of the box."""
    n_max = max_k_index(box, n_particles, mode.direction)
    if mode.k_index > n_max:
        length = box.lx if mode.direction == "x" else box.ly
        raise InputError(
            f"k index {mode.k_index} along {mode.direction}: beyond the Nyquist limit of this "
            f"box (L = {length:.6g}, N = {n_particles}): accepted 1..{n_max}, i.e. k <= "
            f"{2 * np.pi * n_max / length:.4g}/d0")


def mode_wave_vector(box: Box, mode: Mode) -> np.ndarray:
    """k of a mode, shape (2,) (1/d0)."""
    return box.wave_vector(mode.k_index, 0) if mode.direction == "x" else \
        box.wave_vector(0, mode.k_index)


def unit_vectors(k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k_hat, t_hat) with t_hat = (-k_hat_y, k_hat_x); k of shape (2,) or (nb, 2)."""
    k = np.asarray(k, dtype=np.float64)
    khat = k / np.linalg.norm(k, axis=-1, keepdims=True)
    that = np.stack([-khat[..., 1], khat[..., 0]], axis=-1)
    return khat, that


def polarisation_vector(k: np.ndarray, pol: str) -> np.ndarray:
    """Unit vector of A: k_hat for "L", t_hat for "T"."""
    if pol not in POLARISATIONS:
        raise InputError(f"polarisation {pol!r}: accepted values are L and T")
    khat, that = unit_vectors(k)
    return khat if pol == "L" else that


def initial_velocities(positions: np.ndarray, k: np.ndarray, polarisation: np.ndarray,
                       amplitude: float = DEFAULT_AMPLITUDE) -> np.ndarray:
    """u_dot_i(0) = A sin(k . r_i(0)), A = amplitude * polarisation (Eq. (3)).

    positions [n, 2] (d0); k, polarisation (2,) for one mode or (nb, 2) for a block.
    Returns [n, 2] or [n, 2, nb] (C order, block innermost) in d0/t0.
    """
    r = np.asarray(positions, dtype=np.float64)
    k = np.asarray(k, dtype=np.float64)
    e = np.asarray(polarisation, dtype=np.float64)
    if k.ndim == 1:
        return amplitude * np.sin(r @ k)[:, None] * e[None, :]
    s = np.sin(r @ k.T)  # [n, nb]
    return np.ascontiguousarray(amplitude * s[:, None, :] * e.T[None, :, :])


def mode_block(box: Box, modes: Sequence[Mode]) -> tuple[np.ndarray, np.ndarray]:
    """(k [nb, 2], polarisation vectors [nb, 2]) of a block of modes."""
    k = np.array([mode_wave_vector(box, m) for m in modes])
    e = np.array([polarisation_vector(kk, m.pol) for kk, m in zip(k, modes, strict=True)])
    return k, e


def fourier_velocities(positions: np.ndarray, velocities: np.ndarray, k: np.ndarray,
                       displacements: np.ndarray | None = None, backend="numba"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """u_L(k_b, t), u_T(k_b, t) of u_dot(k, t) = sum_i u_dot_i(t) e^{-I k.r_i(t)} (Eq. (5)).

    positions [n, 2]: r_i(0); velocities [n, 2, nb]; k [nb, 2] (one wave vector per column);
    r_i(t) = r_i(0) + u_i(t) with ``displacements`` u [n, 2, nb], or r_i(0) if None (fixed
    positions). Returns two complex arrays [nb]: u_dot . k_hat and u_dot . t_hat (d0/t0).
    One pass of a numba kernel over the particles for the whole block.
    """
    be = get_backend(backend)
    v = be.asarray(velocities)
    if v.ndim == 2:
        v = v[..., None]
    k = np.atleast_2d(np.asarray(k, dtype=np.float64))
    fixed = displacements is None
    q = be.asarray(displacements if displacements is not None else np.zeros_like(v))
    if q.ndim == 2:
        q = q[..., None]
    u = be.fourier(be.asarray(positions), q, v, k, fixed)  # [2, nb] (x, y)
    khat, that = unit_vectors(k)
    u_l = u[0] * khat[:, 0] + u[1] * khat[:, 1]
    u_t = u[0] * that[:, 0] + u[1] * that[:, 1]
    return u_l, u_t
