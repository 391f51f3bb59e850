"""The periodic simulation box: minimum image, wrapping, allowed wave vectors.

Written once and used by contact detection, matrix assembly and wave vectors alike.
Lengths in d0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from granular_sound.errors import InputError


@dataclass(frozen=True)
class Box:
    """A rectangular periodic box ``[0, lx) x [0, ly)`` (d0)."""

    lx: float
    ly: float

    def __post_init__(self) -> None:
        # plain floats, so that repr() and file headers never show numpy scalar types
        for name in ("lx", "ly"):
            try:
                object.__setattr__(self, name, float(getattr(self, name)))
            except (TypeError, ValueError):
                raise InputError(f"box length {name} = {getattr(self, name)!r}: must be a "
                                 "positive number") from None
        for name, value in (("lx", self.lx), ("ly", self.ly)):
            if not np.isfinite(value) or value <= 0:
                raise InputError(f"box length {name} = {value!r}: must be a positive number")

    @property
    def lengths(self) -> np.ndarray:
        """``[lx, ly]`` as a float64 array of shape (2,)."""
        return np.array([self.lx, self.ly], dtype=np.float64)

    @property
    def area(self) -> float:
        return float(self.lx * self.ly)

    def wrap(self, positions: np.ndarray) -> np.ndarray:
        """Positions of shape [n, 2] mapped into ``[0, L)`` (a new array)."""
        out = np.mod(positions, self.lengths)
        # np.mod can return L itself for tiny negative inputs; fold those to 0.
        out[out >= self.lengths] = 0.0
        return out

    def minimum_image(self, dr: np.ndarray) -> np.ndarray:
        """Separation vectors [..., 2] folded to the nearest periodic image."""
        lengths = self.lengths
        return dr - lengths * np.floor(dr / lengths + 0.5)

    def wave_vector(self, n_x: int, n_y: int) -> np.ndarray:
        """The allowed wave vector ``k = 2 pi (n_x/lx, n_y/ly)`` (1/d0)."""
        return 2.0 * np.pi * np.array([n_x / self.lx, n_y / self.ly])

    def to_array(self) -> np.ndarray:
        return self.lengths
