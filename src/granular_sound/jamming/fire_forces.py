"""FIRE's force pass: the harmonic contact forces (paper Sec. II A, eq. A2; the law is
``forces.harmonic_pair``) fused with the sums FIRE needs, over the Verlet list in groups of
four rows, computed four rows at a time in SIMD registers.

The force loop of one disk is short (~6 pairs) and bound by scalar instruction throughput
and the per-row loop exit, not by memory. So consecutive rows go in groups of four
(``group_layout``): the neighbours of the group's rows are stored slot by slot, [slot,
lane] (an ELLPACK layout), each row padded to the group's longest with a pad neighbour
that is out of contact. ``force_chunk`` then walks the slots of the four rows together,
one lane per row in scalars side by side, and LLVM's SLP vectoriser packs the four lanes
(``accel.flags.slp_vectorize``: the kernels must compile inside it). At N = 2^16-2^21
the force pass is 1.25-1.8x faster than row by row (BENCHMARKS.md, "Packings").

Exactness: a pad j of row i is a particle that is not i and not in i's Verlet list, so
r_ij >= s_ij + skin when the list was built and r_ij >= s_ij for as long as the list is
valid (no disk moved more than skin/2): its overlap max(s - r, 0) is exactly 0 and it adds
exactly +-0.0 to i's sums. Each row's pairs are summed in its own list order, pads last,
and the per-disk sums are added in disk order, so every force and every sum is bitwise
equal to the row-by-row pass (``forces.row_force``), which tests/test_fire_forces.py checks.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from granular_sound.accel.intrinsics import prefetch
from granular_sound.jamming.forces import (
    displacement,
    harmonic_pair,
    particle_force,
    particle_force_nowrap,
)
from granular_sound.jamming.jit import serial_and_parallel

# Modes of a group: no pair of its rows crosses the boundary / some pair does (minimum image)
# / row by row, for a group that padding would more than double (e.g. one disk of a dense
# random start with many more neighbours than the other three).
NOWRAP, WRAP, ROWS = 0, 1, 2

PREFETCH_GROUPS = 256
"""How many groups (of four disks) ahead ``force_chunk`` prefetches the disks' rows
(positions, velocities, forces, reference positions, diameters: 16 KB of positions) and
the group's first two cache lines of the grouped list. With it the force pass at N = 2^21
is 20-26 % faster (2 threads 25 -> 20 ms, 1 thread 53 -> 39 ms; 64 groups alike), and
2^14-2^18 unchanged: there the chunk is shorter than the distance, or its data sits in
cache (benchmarks/bench_fire_kernels.py; BENCHMARKS.md, "Packings")."""


@njit(cache=True)
def _chunk_bounds(c, n, nc):
    return c * n // nc, (c + 1) * n // nc


@njit(cache=True)
def _group_widths(offsets, nc, gfirst, gbase):
    """gbase[g + 1] = 4 x the longest row of group g (the cumulative sum comes after)."""
    n = offsets.shape[0] - 1
    for c in range(nc):
        lo, _ = _chunk_bounds(c, n, nc)
        for g in range(gfirst[c], gfirst[c + 1]):
            i0 = lo + 4 * (g - gfirst[c])
            m = 0
            for lane in range(4):
                m = max(m, offsets[i0 + lane + 1] - offsets[i0 + lane])
            gbase[g + 1] = 4 * m


@njit(cache=True)
def _listed(j, nbr, a, e):
    for p in range(a, e):
        if np.int64(nbr[p]) == j:
            return True
    return False


@njit(cache=True)
def _pad_for(i, i0, offsets, nbr):
    """A pad for row i of the group starting at i0: a particle that is neither i nor in
    i's list. Looked for first among the group's other rows and their neighbours (close in
    memory); else the first such particle by index (one always exists: row i is shorter
    than another row of the group, and that row's entries are n - 1 particles at most)."""
    a = offsets[i]
    e = offsets[i + 1]
    for i2 in range(i0, i0 + 4):
        if i2 == i:
            continue
        for q in range(offsets[i2] - 1, offsets[i2 + 1]):
            cand = i2 if q < offsets[i2] else np.int64(nbr[q])
            if cand != i and not _listed(cand, nbr, a, e):
                return cand
    for cand in range(offsets.shape[0] - 1):
        if cand != i and not _listed(cand, nbr, a, e):
            return cand
    return -1  # unreachable


@njit(cache=True)
def _fill_chunk(c, n, nc, offsets, nbr, wrap, gfirst, gbase, gmode, ell):
    lo, _ = _chunk_bounds(c, n, nc)
    for g in range(gfirst[c], gfirst[c + 1]):
        i0 = lo + 4 * (g - gfirst[c])
        b = gbase[g]
        m = (gbase[g + 1] - b) // 4
        mode = NOWRAP
        total = offsets[i0 + 4] - offsets[i0]
        if 4 * m > 2 * total:
            mode = ROWS
        for lane in range(4):
            i = i0 + lane
            if wrap[i] and mode == NOWRAP:
                mode = WRAP
            a = offsets[i]
            k = offsets[i + 1] - a
            for s in range(k):
                ell[b + 4 * s + lane] = nbr[a + s]
            if k < m:
                pad = _pad_for(i, i0, offsets, nbr)
                for s in range(k, m):
                    ell[b + 4 * s + lane] = pad
        gmode[g] = mode


def _fill(n, nc, offsets, nbr, wrap, gfirst, gbase, gmode, ell):
    """The grouped list of every chunk (``_fill_chunk``), chunk by chunk."""
    for c in prange(nc):
        _fill_chunk(c, n, nc, offsets, nbr, wrap, gfirst, gbase, gmode, ell)


# one body, its prange a range in the serial kernel: the same layout either way
_fill_ser, _fill_par = serial_and_parallel(_fill)


def group_layout(offsets: np.ndarray, nbr: np.ndarray, wrap: np.ndarray, n_chunks: int,
                 parallel: bool = False):
    """The Verlet list (CSR ``offsets`` [n+1], ``nbr``; ``wrap`` [n] from
    ``neighbors.build_neighbor_list(..., return_wrap=True)``) in groups of four rows.

    Chunk c holds disks c n / n_chunks .. (c + 1) n / n_chunks - 1 (the reduction chunks of
    fire.py); its groups are the disks lo + 4 k .. lo + 4 k + 3, and the last (hi - lo) % 4
    disks of a chunk stay in the CSR list. Returns ``(gfirst, gbase, gmode, ell)``:
    the groups of chunk c are gfirst[c] .. gfirst[c + 1] - 1 (int64 [n_chunks + 1]); group
    g's slots are ell[gbase[g]:gbase[g + 1]] (uint64 [G + 1]), slot s of lane l at
    gbase[g] + 4 s + l (``nbr``'s dtype); gmode[g] (uint8 [G]) is NOWRAP, WRAP or ROWS.
    """
    n = offsets.shape[0] - 1
    nc = int(n_chunks)
    sizes = np.array([(hi - lo) // 4 for lo, hi in
                      ((c * n // nc, (c + 1) * n // nc) for c in range(nc))], dtype=np.int64)
    gfirst = np.zeros(nc + 1, dtype=np.int64)
    np.cumsum(sizes, out=gfirst[1:])
    n_groups = int(gfirst[-1])
    gbase = np.zeros(n_groups + 1, dtype=np.uint64)
    _group_widths(offsets, nc, gfirst, gbase)
    np.cumsum(gbase, out=gbase)
    gmode = np.zeros(n_groups, dtype=np.uint8)
    ell = np.empty(int(gbase[-1]), dtype=nbr.dtype)
    (_fill_par if parallel else _fill_ser)(n, nc, offsets, nbr, wrap, gfirst, gbase, gmode, ell)
    return gfirst, gbase, gmode, ell


@njit(cache=True, inline="always")
def _add_disk(i, e, force, vel, pos, ref, pw, v2, f2, en, fm, dm):
    """Add disk i (its force already in ``force``, its energy e) to FIRE's sums."""
    fx = force[i, 0]
    fy = force[i, 1]
    vx = vel[i, 0]
    vy = vel[i, 1]
    pw += fx * vx + fy * vy
    v2 += vx * vx + vy * vy
    ff = fx * fx + fy * fy
    f2 += ff
    en += e
    if ff > fm:
        fm = ff
    dx = pos[i, 0] - ref[i, 0]
    dy = pos[i, 1] - ref[i, 1]
    d2 = dx * dx + dy * dy
    if d2 > dm:
        dm = d2
    return pw, v2, f2, en, fm, dm


@njit(cache=True, inline="always")
def _row(i, pos, diam, offsets, nbr, wrap, lx, ly, inv_lx, inv_ly, force):
    """Force of disk i row by row (``forces.row_force``) into ``force``; returns its energy.
    The two calls stay apart, each with a constant ``periodic``: one call with
    ``periodic=wrap[i]`` would test the flag in the pair loop (1.7x slower)."""
    if wrap[i]:
        fx, fy, e = particle_force(i, pos, diam, offsets, nbr, lx, ly, inv_lx, inv_ly)
    else:
        fx, fy, e = particle_force_nowrap(i, pos, diam, offsets, nbr, lx, ly, inv_lx, inv_ly)
    force[i, 0] = fx
    force[i, 1] = fy
    return e


@njit(cache=True, inline="always")
def _lane(periodic, x, y, d, j, pos, diam, lx, ly, inv_lx, inv_ly, fx, fy, e):
    """One lane of a slot: the pair of a row (at x, y, of diameter d; d0) and its
    neighbour j added to the row's sums (force fx, fy in k_n d0, energy e in k_n d0^2)."""
    dx, dy = displacement(periodic, x, y, pos[j, 0], pos[j, 1], lx, ly, inv_lx, inv_ly)
    pfx, pfy, pe = harmonic_pair(dx, dy, 0.5 * (d + diam[j]))
    return fx + pfx, fy + pfy, e + pe


@njit(cache=True, inline="always")
def _group_slots(periodic, i, b, bend, ell, pos, diam, lx, ly, inv_lx, inv_ly):
    """Forces and energies of rows i..i+3 over their slots ell[b:bend] (4 per slot):
    (fx0, fy0, e0, ..., fx3, fy3, e3). The four lanes are scalars side by side, for the SLP
    vectoriser to pack."""
    x0 = pos[i, 0]
    y0 = pos[i, 1]
    d0 = diam[i]
    x1 = pos[i + 1, 0]
    y1 = pos[i + 1, 1]
    d1 = diam[i + 1]
    x2 = pos[i + 2, 0]
    y2 = pos[i + 2, 1]
    d2 = diam[i + 2]
    x3 = pos[i + 3, 0]
    y3 = pos[i + 3, 1]
    d3 = diam[i + 3]
    fx0 = fy0 = e0 = 0.0
    fx1 = fy1 = e1 = 0.0
    fx2 = fy2 = e2 = 0.0
    fx3 = fy3 = e3 = 0.0
    for k in range(b, bend, 4):
        fx0, fy0, e0 = _lane(periodic, x0, y0, d0, ell[k], pos, diam, lx, ly, inv_lx, inv_ly,
                             fx0, fy0, e0)
        fx1, fy1, e1 = _lane(periodic, x1, y1, d1, ell[k + 1], pos, diam, lx, ly, inv_lx,
                             inv_ly, fx1, fy1, e1)
        fx2, fy2, e2 = _lane(periodic, x2, y2, d2, ell[k + 2], pos, diam, lx, ly, inv_lx,
                             inv_ly, fx2, fy2, e2)
        fx3, fy3, e3 = _lane(periodic, x3, y3, d3, ell[k + 3], pos, diam, lx, ly, inv_lx,
                             inv_ly, fx3, fy3, e3)
    return fx0, fy0, e0, fx1, fy1, e1, fx2, fy2, e2, fx3, fy3, e3


@njit(cache=True, error_model="numpy")
def force_chunk(pos, vel, force, ref, diam, offsets, nbr, wrap, lx, ly, lo, hi, part, c,
                gfirst, gbase, gmode, ell):
    """Forces [n, 2] of disks lo..hi-1 (chunk c) and the chunk's partial sums into part[c]:
    F.v, |v|^2, |F|^2, energy (k_n d0^2), max |F_i|^2, max squared displacement since
    ``ref``. Groups of four rows from ``group_layout``; the chunk's last rows row by row.

    NOTE: the code's shape is measured, not incidental; after any change check the
    timing (benchmarks/bench_fire_kernels.py) and ``inspect_asm()`` (packed vsqrtpd and
    vdivpd in the two slot loops). The four lanes are scalars side by side
    (``_group_slots``, one ``_lane`` per row: spliced in, so LLVM sees four independent
    straight-line chains; a loop over the lanes is not vectorised, 1.1-2.0 ms against
    0.6 ms at N = 2^16, two threads). The two slot loops (without / with the minimum image)
    stay apart, each with a constant ``periodic``, and the per-disk sums come once, after
    the branches: summing inside each branch, or no row-by-row branch, makes LLVM compile
    the loop into AVX gathers, 1.4x slower (1.55 against 1.11 ms serial at 2^16). The rows
    ``PREFETCH_GROUPS`` groups ahead are prefetched (20-26 % at 2^21).
    """
    inv_lx = 1.0 / lx
    inv_ly = 1.0 / ly
    pw = 0.0
    v2 = 0.0
    f2 = 0.0
    en = 0.0
    fm = 0.0
    dm = 0.0
    g0 = gfirst[c]
    g1 = gfirst[c + 1]
    for g in range(g0, g1):
        i = lo + 4 * (g - g0)
        gp = g + PREFETCH_GROUPS
        if gp < g1:  # a hint only: no value changes
            ip = lo + 4 * (gp - g0)
            prefetch(pos, 2 * ip, 0)
            prefetch(vel, 2 * ip, 0)
            prefetch(ref, 2 * ip, 0)
            prefetch(force, 2 * ip, 1)
            prefetch(diam, ip, 0)
            kb = gbase[gp]
            prefetch(ell, kb, 0)
            prefetch(ell, kb + 16, 0)
        mode = gmode[g]
        e0 = e1 = e2 = e3 = 0.0
        if mode == ROWS:
            for lane in range(4):
                e = _row(i + lane, pos, diam, offsets, nbr, wrap, lx, ly, inv_lx, inv_ly, force)
                if lane == 0:
                    e0 = e
                elif lane == 1:
                    e1 = e
                elif lane == 2:
                    e2 = e
                else:
                    e3 = e
        else:
            b = gbase[g]
            bend = gbase[g + 1]
            if mode == NOWRAP:
                fx0, fy0, e0, fx1, fy1, e1, fx2, fy2, e2, fx3, fy3, e3 = _group_slots(
                    False, i, b, bend, ell, pos, diam, lx, ly, inv_lx, inv_ly)
            else:
                fx0, fy0, e0, fx1, fy1, e1, fx2, fy2, e2, fx3, fy3, e3 = _group_slots(
                    True, i, b, bend, ell, pos, diam, lx, ly, inv_lx, inv_ly)
            force[i, 0] = fx0
            force[i, 1] = fy0
            force[i + 1, 0] = fx1
            force[i + 1, 1] = fy1
            force[i + 2, 0] = fx2
            force[i + 2, 1] = fy2
            force[i + 3, 0] = fx3
            force[i + 3, 1] = fy3
        pw, v2, f2, en, fm, dm = _add_disk(i, e0, force, vel, pos, ref, pw, v2, f2, en, fm, dm)
        pw, v2, f2, en, fm, dm = _add_disk(i + 1, e1, force, vel, pos, ref, pw, v2, f2, en, fm,
                                           dm)
        pw, v2, f2, en, fm, dm = _add_disk(i + 2, e2, force, vel, pos, ref, pw, v2, f2, en, fm,
                                           dm)
        pw, v2, f2, en, fm, dm = _add_disk(i + 3, e3, force, vel, pos, ref, pw, v2, f2, en, fm,
                                           dm)
    for ii in range(lo + 4 * (g1 - g0), hi):
        e = _row(ii, pos, diam, offsets, nbr, wrap, lx, ly, inv_lx, inv_ly, force)
        pw, v2, f2, en, fm, dm = _add_disk(ii, e, force, vel, pos, ref, pw, v2, f2, en, fm, dm)
    part[c, 0] = pw
    part[c, 1] = v2
    part[c, 2] = f2
    part[c, 3] = en
    part[c, 4] = fm
    part[c, 5] = dm
