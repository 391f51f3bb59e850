"""O(N) neighbour search: a cell list that builds a Verlet list with a skin.

The list is "full" (each pair appears as i->j and j->i) in compressed-sparse-row form,
so force loops run in parallel over particles without write conflicts. The minimum
image convention requires each box length to exceed twice the largest cutoff; smaller
boxes are refused with a clear message.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from .box import Box
from .errors import InputError

# Below this N the scans run on one thread (fire.py uses the same threshold): launching a
# parallel region costs 10 us to 10 ms on a loaded 2-core machine, more than a whole scan
# of a few thousand particles. Serial and parallel scans give the same lists.
PARALLEL_MIN_N = 16384


@njit(cache=True)
def _wrap1(x, length):
    return x - length * np.floor(x / length)


@njit(cache=True)
def _cell_sort(pos, lx, ly, ncx, ncy):
    """Counting sort of particles into an ncx x ncy grid of cells."""
    n = pos.shape[0]
    cell_of = np.empty(n, dtype=np.int64)
    counts = np.zeros(ncx * ncy + 1, dtype=np.int64)
    for i in range(n):
        cx = int(_wrap1(pos[i, 0], lx) / lx * ncx)
        cy = int(_wrap1(pos[i, 1], ly) / ly * ncy)
        cx = min(max(cx, 0), ncx - 1)
        cy = min(max(cy, 0), ncy - 1)
        c = cy * ncx + cx
        cell_of[i] = c
        counts[c + 1] += 1
    for c in range(ncx * ncy):
        counts[c + 1] += counts[c]
    fill = counts[:-1].copy()
    members = np.empty(n, dtype=np.int64)
    for i in range(n):
        c = cell_of[i]
        members[fill[c]] = i
        fill[c] += 1
    return counts, members, cell_of


@njit(cache=True)
def _scan_one(i, pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of, offsets, out,
              fill):
    """Count (fill=False) or write (fill=True) the neighbours of particle ``i``."""
    c = cell_of[i]
    cx = c % ncx
    cy = c // ncx
    k = 0
    if fill:
        k = offsets[i]
    cnt = 0
    xi = pos[i, 0]
    yi = pos[i, 1]
    for ddy in range(-1, 2):
        yy = (cy + ddy) % ncy
        for ddx in range(-1, 2):
            xx = (cx + ddx) % ncx
            cc = yy * ncx + xx
            for p in range(start[cc], start[cc + 1]):
                j = members[p]
                if j == i:
                    continue
                dx = xi - pos[j, 0]
                dy = yi - pos[j, 1]
                dx -= lx * np.floor(dx / lx + 0.5)
                dy -= ly * np.floor(dy / ly + 0.5)
                rc = 0.5 * (diam[i] + diam[j]) + skin
                if dx * dx + dy * dy < rc * rc:
                    if fill:
                        out[k] = j
                        k += 1
                    else:
                        cnt += 1
    return cnt


@njit(parallel=True, cache=True)
def _scan_cells(pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of, offsets, out, fill):
    """Count (fill=False: into offsets[i + 1]) or write (fill=True) every neighbour list."""
    n = pos.shape[0]
    for i in prange(n):
        cnt = _scan_one(i, pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of,
                        offsets, out, fill)
        if not fill:
            offsets[i + 1] = cnt


@njit(cache=True)
def _scan_cells_serial(pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of, offsets,
                       out, fill):
    """Serial twin of ``_scan_cells`` (same lists): a parallel region costs more than the
    whole scan at small N."""
    n = pos.shape[0]
    for i in range(n):
        cnt = _scan_one(i, pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of,
                        offsets, out, fill)
        if not fill:
            offsets[i + 1] = cnt


@njit(cache=True)
def _scan_all(pos, diam, skin, lx, ly, offsets, out, fill):
    """Brute-force O(N^2) version of ``_scan_cells`` for boxes under three cells wide
    (serial: such boxes hold few particles)."""
    n = pos.shape[0]
    for i in range(n):
        k = 0
        if fill:
            k = offsets[i]
        cnt = 0
        for j in range(n):
            if j == i:
                continue
            dx = pos[i, 0] - pos[j, 0]
            dy = pos[i, 1] - pos[j, 1]
            dx -= lx * np.floor(dx / lx + 0.5)
            dy -= ly * np.floor(dy / ly + 0.5)
            rc = 0.5 * (diam[i] + diam[j]) + skin
            if dx * dx + dy * dy < rc * rc:
                if fill:
                    out[k] = j
                    k += 1
                else:
                    cnt += 1
        if not fill:
            offsets[i + 1] = cnt


def check_box_for_cutoff(box: Box, diameters: np.ndarray, skin: float = 0.0) -> None:
    """Refuse boxes in which a disk could touch two images of another."""
    cutoff = float(np.max(diameters)) + skin
    if min(box.lx, box.ly) <= 2.0 * cutoff:
        raise InputError(
            f"box {box.lx:.6g} x {box.ly:.6g} is too small for disks of diameter up to "
            f"{np.max(diameters):.6g}: each box length must exceed {2 * cutoff:.6g} "
            "(twice the contact cutoff) for the minimum image convention; use more disks"
        )


def neighbor_list(
    positions: np.ndarray, diameters: np.ndarray, box: Box, skin: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Full Verlet list of pairs with ``r_ij < (d_i + d_j)/2 + skin``.

    Returns ``(offsets, neighbors)``: the neighbours of particle ``i`` are
    ``neighbors[offsets[i]:offsets[i + 1]]`` (int64, CSR form, both directions stored).
    Cost O(N) through a cell list of cell size >= the largest cutoff.
    """
    return build_neighbor_list(positions, diameters, box, skin, np.int64)


def build_neighbor_list(
    positions: np.ndarray, diameters: np.ndarray, box: Box, skin: float = 0.0,
    index_dtype=np.int64,
) -> tuple[np.ndarray, np.ndarray]:
    """``neighbor_list`` with a choice of index type for ``neighbors`` (offsets stay int64).

    FIRE asks for int32 indices (when N < 2^31): the list is the largest array its force
    pass streams every iteration, so halving it saves memory traffic and memory.
    """
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    diam = np.ascontiguousarray(diameters, dtype=np.float64)
    n = pos.shape[0]
    if np.dtype(index_dtype) == np.int32 and n >= 2**31 - 1:
        index_dtype = np.int64
    check_box_for_cutoff(box, diam, skin)
    rc_max = float(np.max(diam)) + skin
    ncx = int(box.lx // rc_max)
    ncy = int(box.ly // rc_max)
    offsets = np.zeros(n + 1, dtype=np.int64)
    dummy = np.empty(0, dtype=index_dtype)
    if ncx >= 3 and ncy >= 3:
        start, members, cell_of = _cell_sort(pos, box.lx, box.ly, ncx, ncy)
        args = (pos, diam, skin, box.lx, box.ly, ncx, ncy, start, members, cell_of)
        scan = _scan_cells if n >= PARALLEL_MIN_N else _scan_cells_serial
        scan(*args, offsets, dummy, False)
        np.cumsum(offsets, out=offsets)
        out = np.empty(offsets[-1], dtype=index_dtype)
        scan(*args, offsets, out, True)
    else:
        _scan_all(pos, diam, skin, box.lx, box.ly, offsets, dummy, False)
        np.cumsum(offsets, out=offsets)
        out = np.empty(offsets[-1], dtype=index_dtype)
        _scan_all(pos, diam, skin, box.lx, box.ly, offsets, out, True)
    return offsets, out
