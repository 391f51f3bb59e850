"""O(N) neighbour search: a cell list that builds a Verlet list with a skin.

The list is "full" (each pair appears as i->j and j->i) in compressed-sparse-row form,
so force loops run in parallel over particles without write conflicts. The minimum
image convention requires each box length to exceed twice the largest cutoff; smaller
boxes are refused with a clear message.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

from granular_sound.errors import InputError
from granular_sound.geometry.box import Box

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


# Neighbours written straight into a per-particle row of the scratch table in the first
# scan; particles with more (rare: dense random starts) are scanned again into the list.
_ROW = 16


@njit(cache=True)
def _sorted_copies(pos, diam, members, lx, ly):
    """Positions wrapped into the box and diameters in cell order, so the candidate loops
    read contiguously, and the place of each particle in that order."""
    n = members.shape[0]
    xs = np.empty(n)
    ys = np.empty(n)
    ds = np.empty(n)
    slot = np.empty(n, dtype=np.int64)
    for p in range(n):
        j = members[p]
        xs[p] = _wrap1(pos[j, 0], lx)
        ys[p] = _wrap1(pos[j, 1], ly)
        ds[p] = diam[j]
        slot[j] = p
    return xs, ys, ds, slot


@njit(cache=True, inline="always")
def _scan_inner(p0, p1, xi, yi, di, me, xs, ys, ds, skin, buf, base, cnt, last):
    """Candidates p0..p1-1 (places in cell order) that need no minimum image: each is
    written at the next free slot of ``buf`` and kept if within the cutoff (branch-free;
    see ``_scan_one``). Returns the new count."""
    for p in range(p0, p1):
        dx = xi - xs[p]
        dy = yi - ys[p]
        rc = 0.5 * (di + ds[p]) + skin
        ok = np.int64((dx * dx + dy * dy < rc * rc) & (p != me))
        buf[min(base + cnt, last)] = p
        cnt += ok
    return cnt


@njit(cache=True, inline="always")
def _scan_one(i, pos, diam, skin, lx, ly, ncx, ncy, start, slot, cell_of, xs, ys, ds,
              buf, base, limit):
    """Neighbours of particle ``i``, as places in cell order (``members`` maps them to
    particles): the first ``limit`` go to buf[base:base + limit].

    Returns (count, wrapped): the number of neighbours (all of them, also past
    ``limit``; only the first ``limit - 1`` are kept whole: the last slot also takes the
    writes of rejected candidates) and wrapped = 1 when one was found through the
    periodic boundary (a stencil cell index that wrapped around). Branch-free inner
    loop: every candidate is written at the next free slot and kept only if it passes
    (2x faster than branching). Coordinates are the wrapped copies ``xs``, ``ys``, so
    the minimum image is needed only for stencil cells across the boundary: in a box of
    at least 3 cells a pair of inner cells closer than the cutoff is its nearest image.
    """
    c = cell_of[i]
    cx = c % ncx
    cy = c // ncx
    me = slot[i]
    xi = xs[me]
    yi = ys[me]
    di = diam[i]
    inv_lx = 1.0 / lx
    inv_ly = 1.0 / ly
    cnt = 0
    wrapped = 0
    last = base + limit - 1
    inner_x = cx >= 1 and cx + 1 < ncx
    for ddy in range(-1, 2):
        yy = cy + ddy
        wy = 0
        if yy < 0:
            yy += ncy
            wy = 1
        elif yy >= ncy:
            yy -= ncy
            wy = 1
        if inner_x and not wy:
            # the three cells of this stencil row are contiguous in cell order: one loop
            # over them (the same candidates in the same order as cell by cell, so the
            # same list; one loop exit instead of three)
            r0 = yy * ncx + cx - 1
            cnt = _scan_inner(start[r0], start[r0 + 3], xi, yi, di, me, xs, ys, ds, skin,
                              buf, base, cnt, last)
            continue
        for ddx in range(-1, 2):
            xx = cx + ddx
            w = wy
            if xx < 0:
                xx += ncx
                w = 1
            elif xx >= ncx:
                xx -= ncx
                w = 1
            cc = yy * ncx + xx
            if w:  # a stencil cell across the boundary: minimum image per candidate
                for p in range(start[cc], start[cc + 1]):
                    dx = xi - xs[p]
                    dy = yi - ys[p]
                    dx -= lx * np.floor(dx * inv_lx + 0.5)
                    dy -= ly * np.floor(dy * inv_ly + 0.5)
                    rc = 0.5 * (di + ds[p]) + skin
                    ok = np.int64((dx * dx + dy * dy < rc * rc) & (p != me))
                    buf[min(base + cnt, last)] = p
                    cnt += ok
                    wrapped |= ok
            else:  # an inner cell: x_i - x_j is the nearest image (box >= 3 cells wide)
                cnt = _scan_inner(start[cc], start[cc + 1], xi, yi, di, me, xs, ys, ds, skin,
                                  buf, base, cnt, last)
    return cnt, wrapped


@njit(cache=True)
def _scan_rows(lo, hi, pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of, xs, ys,
               ds, slot, rows, counts, wrap):
    """First scan of particles lo..hi-1: counts, wrap flags, and the rows that fit."""
    for i in range(lo, hi):
        cnt, w = _scan_one(i, pos, diam, skin, lx, ly, ncx, ncy, start, slot, cell_of,
                           xs, ys, ds, rows, i * (_ROW + 1), _ROW + 1)
        counts[i + 1] = cnt
        wrap[i] = w


@njit(cache=True)
def _fill_rows(lo, hi, pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of, xs, ys,
               ds, slot, rows, offsets, out):
    """Copy the rows of lo..hi-1 into the CSR list (rescanning the particles that overflowed)."""
    for i in range(lo, hi):
        k = offsets[i]
        cnt = offsets[i + 1] - k
        if cnt <= _ROW:
            r = i * (_ROW + 1)
            for m in range(cnt):
                out[k + m] = members[rows[r + m]]
        else:  # one spare slot at the end takes the writes of rejected candidates
            tmp = np.empty(cnt + 1, dtype=rows.dtype)
            _scan_one(i, pos, diam, skin, lx, ly, ncx, ncy, start, slot, cell_of, xs, ys,
                      ds, tmp, 0, cnt + 1)
            for m in range(cnt):
                out[k + m] = members[tmp[m]]


@njit(parallel=True, cache=True)
def _scan_cells(pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of, xs, ys, ds, slot,
                rows, counts, wrap, nchunk):
    n = pos.shape[0]
    for c in prange(nchunk):
        _scan_rows(c * n // nchunk, (c + 1) * n // nchunk, pos, diam, skin, lx, ly, ncx, ncy,
                   start, members, cell_of, xs, ys, ds, slot, rows, counts, wrap)


@njit(parallel=True, cache=True)
def _fill_cells(pos, diam, skin, lx, ly, ncx, ncy, start, members, cell_of, xs, ys, ds, slot,
                rows, offsets, out, nchunk):
    n = pos.shape[0]
    for c in prange(nchunk):
        _fill_rows(c * n // nchunk, (c + 1) * n // nchunk, pos, diam, skin, lx, ly, ncx, ncy,
                   start, members, cell_of, xs, ys, ds, slot, rows, offsets, out)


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


def fitted_skin(skin: float, box: Box, diameters: np.ndarray) -> float:
    """The Verlet skin to use in ``box``: ``skin``, or, where the box is too small for it
    (a handful of disks), half the largest skin the minimum image allows,
    (min(L_x, L_y) / 2 - d_max) / 2. Refuses (``check_box_for_cutoff``) a box too small
    for any skin. The skin sets how often the list is rebuilt; results depend on it only at
    round-off (the order of a row's pairs in the list). A skin that is negative or not
    finite is refused (0 is allowed: the list is then rebuilt at every step)."""
    if not (np.isfinite(skin) and skin >= 0):
        raise InputError(f"Verlet skin {skin!r} is not accepted: it must be a finite "
                         "number >= 0 (in d0)")
    check_box_for_cutoff(box, diameters)
    limit = 0.5 * min(box.lx, box.ly) - float(np.max(diameters))
    return float(skin) if skin < limit else 0.5 * limit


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
        xs, ys, ds, slot = _sorted_copies(pos, diam, members, box.lx, box.ly)
        if parallel is None:
            parallel = n >= PARALLEL_MIN_N
        args = (pos, diam, skin, box.lx, box.ly, ncx, ncy, start, members, cell_of, xs, ys, ds,
                slot)
        rows = np.empty(n * (_ROW + 1), dtype=np.uint32 if n < 2**32 else np.int64)
        if parallel:
            nchunk = min(n, 64 * max(1, numba.get_num_threads()))
            _scan_cells(*args, rows, offsets, wrap, nchunk)
        else:
            _scan_rows(0, n, *args, rows, offsets, wrap)
        np.cumsum(offsets, out=offsets)
        out = np.empty(offsets[-1], dtype=index_dtype)
        if parallel:
            _fill_cells(*args, rows, offsets, out, nchunk)
        else:
            _fill_rows(0, n, *args, rows, offsets, out)
        del rows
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
