"""Kernels that only the benchmarks use: the STREAM probes of the memory-bandwidth floor and
a stored-K variant of the matrix-free product (to show that it does not pay); and the
timing loop of the per-step benchmarks."""

from __future__ import annotations

import time

import numpy as np
from numba import njit, prange

from granular_sound.operators.products import CHUNK


@njit(parallel=True, cache=True, fastmath=False)
def force_block_k(offsets, neighbors, kxx, kxy, kyy, nx, ny, eta, q, v, out):
    """As :func:`force_block` but with the K components stored per contact.

    Fewer flops (no K assembly in the loop) for 16 more bytes per directed contact; kept
    for the benchmark, which measures that the stored-K layout does not pay (the pass is
    bound by memory traffic, see benchmarks/bench_dynamics.py).
    """
    n = q.shape[0]
    nb = q.shape[2]
    nchunk = (n + CHUNK - 1) // CHUNK
    for c in prange(nchunk):
        fx = np.empty(nb)
        fy = np.empty(nb)
        for i in range(c * CHUNK, min(n, (c + 1) * CHUNK)):
            for b in range(nb):
                fx[b] = 0.0
                fy[b] = 0.0
            for p in range(offsets[i], offsets[i + 1]):
                j = neighbors[p]
                ex = nx[p]
                ey = ny[p]
                cxx = kxx[p]
                cxy = kxy[p]
                cyy = kyy[p]
                for b in range(nb):
                    dqx = q[i, 0, b] - q[j, 0, b]
                    dqy = q[i, 1, b] - q[j, 1, b]
                    dvn = (v[i, 0, b] - v[j, 0, b]) * ex + (v[i, 1, b] - v[j, 1, b]) * ey
                    fx[b] -= cxx * dqx + cxy * dqy + eta * dvn * ex
                    fy[b] -= cxy * dqx + cyy * dqy + eta * dvn * ey
            for b in range(nb):
                out[i, 0, b] = fx[b]
                out[i, 1, b] = fy[b]


@njit(parallel=True, cache=True, fastmath=False)
def stream_triad(a, b, c, s):
    """a = b + s c (the STREAM triad: 24 bytes per element, write-allocate not counted)."""
    for i in prange(a.shape[0]):
        a[i] = b[i] + s * c[i]


@njit(parallel=True, cache=True, fastmath=False)
def stream_copy(a, b):
    """a = b (the STREAM copy: 16 bytes per element)."""
    for i in prange(a.shape[0]):
        a[i] = b[i]


def calibrate(advance, min_time: float, repeats: int) -> tuple[int, float]:
    """(n, seconds per step of that timing): after two warm-up steps, n grows from 4 until
    one call ``advance(n)`` takes min_time / repeats seconds."""
    advance(2)
    n = 4
    while True:
        t0 = time.perf_counter()
        advance(n)
        wall = time.perf_counter() - t0
        if wall >= min_time / repeats:
            return n, wall / n
        n = int(n * max(2.0, 1.2 * min_time / repeats / max(wall, 1e-6)))


def best_seconds_per_step(advance, min_time: float, repeats: int = 3) -> float:
    """Best of ``repeats`` wall seconds per step of ``advance(n)`` (n steps, no records),
    each timing ~min_time/repeats seconds (:func:`calibrate`); best of several, as the
    machine may be shared."""
    n, best = calibrate(advance, min_time, repeats)
    for _ in range(repeats - 1):
        t0 = time.perf_counter()
        advance(n)
        best = min(best, (time.perf_counter() - t0) / n)
    return best
