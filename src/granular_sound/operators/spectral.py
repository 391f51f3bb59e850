"""The largest eigenvalue of a symmetric operator by the Lanczos iteration (matrix-free).

Used for the integrator's stability limit (lambda_max of D and of B/eta_n,
``dynamics.simulation.estimate_bounds``) and for the spectral interval of the density of
states (``statics.dos``). No reorthogonalisation: loss of orthogonality only duplicates
Ritz values ("ghosts"); it does not move the extreme one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from granular_sound.errors import ComputationError

__all__ = ["RitzEstimate", "lanczos_largest"]


@dataclass(frozen=True)
class RitzEstimate:
    """The largest Ritz value ``theta`` (<= lambda_max) and its residual |beta_m s_m|
    (an eigenvalue of the operator lies within it of theta); ``steps`` Lanczos steps."""

    theta: float
    residual: float
    steps: int

    @property
    def upper_bound(self) -> float:
        return self.theta + self.residual


def lanczos_largest(apply: Callable[[np.ndarray], np.ndarray], start: np.ndarray,
                    dot: Callable[[np.ndarray, np.ndarray], float],
                    steps: int) -> RitzEstimate:
    """``steps`` Lanczos steps of the symmetric ``apply`` from the vector ``start``.

    ``apply`` maps an array of start's shape to one of the same shape; ``dot(x, y)`` is the
    inner product (a deterministic kernel makes the estimate independent of the thread
    count). Stops early on an invariant subspace. ComputationError on NaN or inf products.
    """
    v = np.array(start, dtype=np.float64)
    v /= math.sqrt(dot(v, v))
    v_prev = np.zeros_like(v)
    tmp = np.empty_like(v)
    alphas, betas = [], []
    beta = 0.0
    for _ in range(int(steps)):
        # w = A v - beta v_prev; w -= alpha v; v <- w / beta, in place: the same operations
        # as with temporaries (so the same bits), without a fresh array per operation
        # (each a first touch of 32 MiB at N = 2^21; the stage, BENCHMARKS.md 4d)
        w = np.asarray(apply(v), dtype=np.float64)
        if not w.flags.writeable or np.shares_memory(w, v):
            w = w.copy()
        np.multiply(v_prev, beta, out=tmp)
        np.subtract(w, tmp, out=w)
        alpha = dot(w, v)
        np.multiply(v, alpha, out=tmp)
        np.subtract(w, tmp, out=w)
        beta = math.sqrt(max(dot(w, w), 0.0))
        alphas.append(alpha)
        betas.append(beta)
        if beta <= 1e-14 * max(abs(alpha), 1.0):
            break
        np.divide(w, beta, out=v_prev)
        v_prev, v = v, v_prev
    if not (np.isfinite(alphas).all() and np.isfinite(betas).all()):
        raise ComputationError("the operator gives NaN or infinite products (a packing with "
                               "NaN positions or coincident disks?): no spectral bound")
    m = len(alphas)
    t = np.diag(alphas) + np.diag(betas[: m - 1], 1) + np.diag(betas[: m - 1], -1)
    theta, s = np.linalg.eigh(t)
    return RitzEstimate(float(theta[-1]), float(abs(betas[m - 1] * s[-1, -1])), m)
