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
    """Count (fill=False) or write (fill=True) the neighbours of particle ``i``.

    Returns (count, wrapped): wrapped = 1 when a neighbour was found through the periodic
    boundary (a stencil cell index that wrapped around), else 0.
    """
    c = cell_of[i]
    cx = c % ncx
    cy = c // ncx
    k = 0
    if fill:
        k = offsets[i]
    cnt = 0
    wrapped = 0
    xi = pos[i, 0]
    yi = pos[i, 1]
    di = diam[i]
    inv_lx = 1.0 / lx
    inv_ly = 1.0 / ly
    for ddy in range(-1, 2):
        yy = cy + ddy
        wy = yy < 0 or yy >= ncy
        yy = yy % ncy
        for ddx in range(-1, 2):
            xx = cx + ddx
            wx = xx < 0 or xx >= ncx
            xx = xx % ncx
            cc = yy * ncx + xx
            for p in range(start[cc], start[cc + 1]):
                j = members[p]
                if j == i:
                    continue
                dx = xi - pos[j, 0]
                dy = yi - pos[j, 1]
                dx -= lx * np.floor(dx * inv_lx + 0.5)
                dy -= ly * np.floor(dy * inv_ly + 0.5)
                rc = 0.5 * (di + diam[j]) + skin
                if dx * dx + dy * dy < rc * rc:
                    if wx or wy:
                        wrapped = 1
                    if fill:
                        out[k] = j
                        k += 1
                    else:
                        cnt += 1
    return cnt, wrapped


@njit(parallel=True, cache=True)
def _scan_cells(pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of, offsets, out, fill,
                wrap):
    """Count (fill=False: into offsets[i + 1]) or write (fill=True, and the per-particle
    wrap flags) every neighbour list."""
    n = pos.shape[0]
    for i in prange(n):
        cnt, w = _scan_one(i, pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of,
                           offsets, out, fill)
        if fill:
            wrap[i] = w
        else:
            offsets[i + 1] = cnt


@njit(cache=True)
def _scan_cells_serial(pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of, offsets,
                       out, fill, wrap):
    """Serial twin of ``_scan_cells`` (same lists): a parallel region costs more than the
    whole scan at small N."""
    n = pos.shape[0]
    for i in range(n):
        cnt, w = _scan_one(i, pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of,
                           offsets, out, fill)
        if fill:
            wrap[i] = w
        else:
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
    index_dtype=np.int64, return_wrap: bool = False, parallel: bool | None = None,
):
    """``neighbor_list`` with a choice of index type for ``neighbors`` (offsets stay int64).

    FIRE asks for uint32 indices (when N < 2^32): the list is the largest array its force
    pass streams every iteration, so halving it saves memory and memory traffic, and
    unsigned indices spare numba's negative-index fix-up in the gathers.

    With ``return_wrap`` a third array ``wrap`` [n] (uint8) comes back: 0 means every
    neighbour of i was found without crossing the periodic boundary. For positions
    wrapped into the box that makes the raw difference x_i - x_j the minimum image for
    all of i's pairs, for as long as no disk moves more than ``skin``: the caller may then
    skip the minimum-image arithmetic (a third of the force cost). It is only set to 0 when
    the box is at least 4 cells wide and longer than 2 (d_max + 2 skin), which is what that
    guarantee needs. ``parallel`` forces the parallel or the serial scan (the same lists);
    by default it is parallel from PARALLEL_MIN_N disks on.
    """
    pos = np.ascontiguousarray(positions, dtype=np.float64)
    diam = np.ascontiguousarray(diameters, dtype=np.float64)
    n = pos.shape[0]
    if np.dtype(index_dtype).itemsize == 4 and n >= 2**31 - 1:
        index_dtype = np.int64
    check_box_for_cutoff(box, diam, skin)
    rc_max = float(np.max(diam)) + skin
    ncx = int(box.lx // rc_max)
    ncy = int(box.ly // rc_max)
    offsets = np.zeros(n + 1, dtype=np.int64)
    dummy = np.empty(0, dtype=index_dtype)
    wrap = np.ones(n, dtype=np.uint8)
    if ncx >= 3 and ncy >= 3:
        start, members, cell_of = _cell_sort(pos, box.lx, box.ly, ncx, ncy)
        args = (pos, diam, skin, box.lx, box.ly, ncx, ncy, start, members, cell_of)
        if parallel is None:
            parallel = n >= PARALLEL_MIN_N
        scan = _scan_cells if parallel else _scan_cells_serial
        scan(*args, offsets, dummy, False, wrap)
        np.cumsum(offsets, out=offsets)
        out = np.empty(offsets[-1], dtype=index_dtype)
        scan(*args, offsets, out, True, wrap)
        safe = min(ncx, ncy) >= 4 and min(box.lx, box.ly) > 2.0 * (rc_max + skin)
        if not safe:
            wrap[:] = 1
    else:
        _scan_all(pos, diam, skin, box.lx, box.ly, offsets, dummy, False)
        np.cumsum(offsets, out=offsets)
        out = np.empty(offsets[-1], dtype=index_dtype)
        _scan_all(pos, diam, skin, box.lx, box.ly, offsets, out, True)
    if return_wrap:
        return offsets, out, wrap
    return offsets, out
