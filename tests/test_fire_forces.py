"""FIRE's SIMD force pass over groups of four rows (fire_forces.py) against the row-by-row
contact law (forces.row_force): the same bits, also after the disks moved, across the
periodic boundary, in the chunk tails, and in row-by-row groups. The serial and parallel
drivers (one body, jit.serial_and_parallel) agree bitwise and are cached apart."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from granular_sound.accel.flags import slp_vectorize
from granular_sound.geometry.box import Box
from granular_sound.jamming import fire, fire_forces
from granular_sound.jamming.fire_forces import NOWRAP, ROWS, WRAP, force_chunk, group_layout
from granular_sound.jamming.forces import displacement, harmonic_forces_kernel, harmonic_pair
from granular_sound.jamming.neighbors import build_neighbor_list
from granular_sound.jamming.packing import bidisperse_diameters, box_for

SKIN = 0.3


def _system(n, seed, phi=0.9, aspect=1.0):
    d = bidisperse_diameters(n, 1.4, 0.5)
    box = box_for(d, phi, aspect)
    pos = np.random.default_rng(seed).random((n, 2)) * box.lengths
    return pos, d, box


def _row_by_row(pos, d, box, offsets, nbr):
    """Forces and per-disk energies over the same list, one row at a time."""
    f = np.empty_like(pos)
    e = np.empty(len(d))
    harmonic_forces_kernel(pos, d, offsets, nbr, box.lx, box.ly, f, e)
    return f, e


def _sums_in_order(force, vel, e, pos, ref, n, nc):
    """FIRE's chunk sums, disk by disk in plain Python (the order the kernel promises)."""
    part = np.zeros((nc, 6))
    for c in range(nc):
        pw = v2 = f2 = en = fm = dm = 0.0
        for i in range(c * n // nc, (c + 1) * n // nc):
            fx, fy = force[i]
            vx, vy = vel[i]
            pw += fx * vx + fy * vy
            v2 += vx * vx + vy * vy
            ff = fx * fx + fy * fy
            f2 += ff
            en += e[i]
            fm = max(fm, ff)
            dx, dy = pos[i] - ref[i]
            dm = max(dm, dx * dx + dy * dy)
        part[c] = pw, v2, f2, en, fm, dm
    return part


def _grouped(pos, vel, ref, d, box, offsets, nbr, wrap, nc, groups):
    n = len(d)
    force = np.full_like(pos, np.nan)
    part = np.zeros((nc, 6))
    with slp_vectorize():
        for c in range(nc):
            force_chunk(pos, vel, force, ref, d, offsets, nbr, wrap, box.lx, box.ly,
                        c * n // nc, (c + 1) * n // nc, part, c, *groups)
    return force, part


def test_layout_keeps_each_row_and_pads_with_non_neighbours():
    pos, d, box = _system(3001, seed=4)
    offsets, nbr, wrap = build_neighbor_list(pos, d, box, SKIN, np.uint32, return_wrap=True)
    nc = 3
    gfirst, gbase, gmode, ell = group_layout(offsets, nbr, wrap, nc)
    n = len(d)
    assert gfirst[-1] == sum(((c + 1) * n // nc - c * n // nc) // 4 for c in range(nc))
    for c in range(nc):
        lo = c * n // nc
        for g in range(gfirst[c], gfirst[c + 1]):
            rows = range(lo + 4 * (g - gfirst[c]), lo + 4 * (g - gfirst[c]) + 4)
            lengths = [offsets[i + 1] - offsets[i] for i in rows]
            m = max(lengths)
            assert gbase[g + 1] - gbase[g] == 4 * m
            slots = ell[gbase[g]:gbase[g + 1]].reshape(m, 4)
            for lane, i in enumerate(rows):
                own = nbr[offsets[i]:offsets[i + 1]]
                np.testing.assert_array_equal(slots[:lengths[lane], lane], own)
                pads = slots[lengths[lane]:, lane]
                assert len(set(pads.tolist())) <= 1  # one pad, repeated
                for p in pads:
                    assert p != i and p not in own
            expect = ROWS if 4 * m > 2 * sum(lengths) else (
                WRAP if any(wrap[i] for i in rows) else NOWRAP)
            assert gmode[g] == expect
    # a random start at phi = 0.9 has groups of every mode
    assert set(np.unique(gmode).tolist()) == {NOWRAP, WRAP, ROWS}


@pytest.mark.parametrize("n, nc, aspect", [(4099, 1, 1.0), (3001, 3, 1.5), (2050, 2, 1.0)])
def test_grouped_pass_is_bitwise_the_row_by_row_pass(n, nc, aspect):
    """Random starts (big overlaps, every group mode), chunk sizes that are not multiples
    of four (tails), and rectangular boxes. Then every disk moves by up to skin/2: the
    pads must stay out of contact, so the forces still equal those of a fresh list's
    row-by-row pass (to round-off: a fresh list sums in another order)."""
    pos, d, box = _system(n, seed=n, aspect=aspect)
    rng = np.random.default_rng(1)
    vel = rng.normal(0.0, 0.1, pos.shape)
    offsets, nbr, wrap = build_neighbor_list(pos, d, box, SKIN, np.uint32, return_wrap=True)
    groups = group_layout(offsets, nbr, wrap, nc)
    ref = pos.copy()
    for _ in range(3):
        force, part = _grouped(pos, vel, ref, d, box, offsets, nbr, wrap, nc, groups)
        f_rows, e_rows = _row_by_row(pos, d, box, offsets, nbr)
        np.testing.assert_array_equal(force, f_rows)
        np.testing.assert_array_equal(part, _sums_in_order(force, vel, e_rows, pos, ref, n, nc))
        # the same forces as a fresh list (round-off only)
        o2, n2 = build_neighbor_list(pos, d, box, 0.0)
        f_fresh, _ = _row_by_row(pos, d, box, o2, n2)
        np.testing.assert_allclose(force, f_fresh, rtol=0, atol=1e-12)
        # move every disk by just under skin/2, in a random direction
        ang = rng.random(n) * 2 * np.pi
        step_len = 0.5 * SKIN * (1 - 1e-9) * rng.random(n) ** 0.25
        pos = ref + step_len[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])


def test_grouped_pass_wraps_across_the_boundary():
    """A disk pressed into one across the corner of the box: the minimum image is taken."""
    box = Box(6.0, 6.0)
    pos = np.array([[0.05, 0.05], [5.95, 5.95], [3.0, 3.0], [3.0, 4.1], [1.5, 4.5]])
    d = np.array([1.0, 1.4, 1.0, 1.4, 1.0])
    offsets, nbr, wrap = build_neighbor_list(pos, d, box, SKIN, np.uint32, return_wrap=True)
    groups = group_layout(offsets, nbr, wrap, 1)
    vel = np.zeros_like(pos)
    force, part = _grouped(pos, vel, pos.copy(), d, box, offsets, nbr, wrap, 1, groups)
    r = np.hypot(0.1, 0.1)
    xi = 1.2 - r
    np.testing.assert_allclose(force[0], xi * np.array([0.1, 0.1]) / r, rtol=1e-14)
    np.testing.assert_allclose(force[1], -force[0], rtol=1e-14)
    np.testing.assert_allclose(force[2], [0.0, -(1.2 - 1.1)], atol=1e-15)
    np.testing.assert_array_equal(force[4], [0.0, 0.0])
    overlap_23 = 1.2 - 1.1
    assert part[0, 3] == pytest.approx(0.5 * (xi**2 + overlap_23**2), rel=1e-14)


def test_fire_engine_serial_and_parallel_agree_bitwise():
    """The engine's two drivers (same chunks, same groups) give the same trajectory."""
    pos, d, box = _system(2048, seed=9)
    runs = []
    for mode in (0, 1):
        eng = fire._Engine(pos, d, box, fire.FireParams())
        eng.auto = False
        eng.mode = mode
        eng.advance(150, -1.0)
        runs.append((eng.pos.copy(), eng.st.copy(), eng.builds))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert runs[0][2] == runs[1][2] > 1


def test_pair_law_and_displacement():
    """eq. A2 for one pair: force xi n, half the energy xi^2/2 per end; exactly zero out of
    contact; the minimum image only when asked for."""
    dx, dy = 0.6, 0.8  # r = 1
    fx, fy, e = harmonic_pair(dx, dy, 1.2)
    assert (fx, fy) == pytest.approx((0.2 * 0.6, 0.2 * 0.8), rel=1e-15)
    assert e == pytest.approx(0.5 * 0.2**2 / 2, rel=1e-15)
    fx, fy, e = harmonic_pair(-dx, dy, 0.9)
    assert (fx, fy, e) == (0.0, 0.0, 0.0)
    lx, ly = 10.0, 8.0
    assert displacement(True, 0.5, 7.5, 9.5, 0.5, lx, ly, 1 / lx, 1 / ly) == \
        pytest.approx((1.0, -1.0), abs=1e-14)
    assert displacement(False, 0.5, 7.5, 9.5, 0.5, lx, ly, 1 / lx, 1 / ly) == (-9.0, 7.0)


_TWINS = (("fire", "_forces"), ("fire", "_steps"), ("fire_forces", "_fill"))

_LOAD_TWINS = """
import json, numpy as np
from granular_sound.jamming import fire, fire_forces
from granular_sound.jamming.packing import bidisperse_diameters, box_for
d = bidisperse_diameters(512, 1.4, 0.5)
box = box_for(d, 0.9)
pos = np.random.default_rng(0).random((512, 2)) * box.lengths
eng = fire._Engine(pos, d, box, fire.FireParams())
for mode in (0, 1):
    eng.mode = mode
    eng.rebuild()
    eng.evaluate()
    eng.advance(5, -1.0)
out = {}
for mod, name in TWINS:
    for kind in ("ser", "par"):
        st = getattr(globals()[mod], f"{name}_{kind}").stats
        out[f"{name}_{kind}"] = [sum(st.cache_hits.values()), sum(st.cache_misses.values())]
print(json.dumps(out))
"""


def test_serial_and_parallel_twins_are_cached_apart():
    """Each serial/parallel pair is one Python function compiled twice: numba's cache files
    them under different names (one name would make the second load the first's code), the
    parallel file holds the threaded loop and the serial one does not, and a fresh process
    loads both from the cache."""
    pos, d, box = _system(512, seed=0)
    eng = fire._Engine(pos, d, box, fire.FireParams())
    for mode in (0, 1):  # compile (or load) both kinds here first
        eng.mode = mode
        eng.rebuild()
        eng.evaluate()
        eng.advance(5, -1.0)
    mods = {"fire": fire, "fire_forces": fire_forces}
    for mod, name in _TWINS:
        ser = getattr(mods[mod], f"{name}_ser")
        par = getattr(mods[mod], f"{name}_par")
        files = []
        for disp in (ser, par):
            if not hasattr(disp._cache, "_cache_file"):
                pytest.skip("numba's on-disk cache is off")
            index = Path(disp._cache._cache_file._index_path)
            data = sorted(index.parent.glob(index.name.removesuffix(".nbi") + ".*.nbc"))
            assert data, f"{name}: no cache file"
            files.append(b"".join(f.read_bytes() for f in data))
        assert ser._cache._cache_file._index_path != par._cache._cache_file._index_path
        assert b"parfor_gufunc" not in files[0] and b"parfor_gufunc" in files[1], name
    code = f"TWINS = {_TWINS!r}\n" + textwrap.dedent(_LOAD_TWINS)
    run = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True)
    stats = json.loads(run.stdout.strip().splitlines()[-1])
    for key, (hits, misses) in stats.items():
        assert hits >= 1 and misses == 0, (key, hits, misses)
