"""The numba kernels against naive dense references built in the test from the contacts."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

from granular_sound.dynamics import kernels
from granular_sound.dynamics.backends import NumbaBackend, get_backend
from granular_sound.errors import InputError
from granular_sound.operators import products
from granular_sound.operators.contact_operator import build_operator

# the benchmarks' own kernels (benchmarks/probes.py), checked here so their figures mean something
_spec = importlib.util.spec_from_file_location(
    "probes", Path(__file__).resolve().parents[1] / "benchmarks" / "probes.py")
probes = importlib.util.module_from_spec(_spec)
# registered first: numba caches a kernel of a module it cannot find under "<dynamic>", and
# such a cache entry fails to load in the next run (here and in the benchmarks)
sys.modules.setdefault("probes", probes)
_spec.loader.exec_module(probes)


def dense_d_b(packing, state, active):
    """Dense D and B/eta_n [2n, 2n] over ``active`` from the packing's contact list."""
    c = state.contacts
    index = -np.ones(packing.n, dtype=np.int64)
    index[active] = np.arange(len(active))
    n = len(active)
    d = np.zeros((2 * n, 2 * n))
    b = np.zeros((2 * n, 2 * n))
    for i, j, nrm, dist, xi in zip(c.i, c.j, c.normal, c.distance, c.overlap, strict=True):
        ii, jj = index[i], index[j]
        if ii < 0 or jj < 0:
            continue
        a = xi / dist
        nn = np.outer(nrm, nrm)
        k = (1 + a) * nn - a * np.eye(2)
        for blk, m in ((d, k), (b, nn)):
            blk[2 * ii:2 * ii + 2, 2 * ii:2 * ii + 2] += m
            blk[2 * jj:2 * jj + 2, 2 * jj:2 * jj + 2] += m
            blk[2 * ii:2 * ii + 2, 2 * jj:2 * jj + 2] -= m
            blk[2 * jj:2 * jj + 2, 2 * ii:2 * ii + 2] -= m
    return d, b


@pytest.fixture(scope="module")
def system(ref1024_dir):
    from granular_sound.io.loading import load_packing

    packing, state = load_packing(ref1024_dir / "packing.xyz")
    assert state.n_rattlers >= 1  # the reference packing has a rattler to exclude
    return packing, state


@pytest.mark.parametrize("exclude", [True, False])
def test_force_block_matches_dense(system, exclude):
    packing, state = system
    op = build_operator(packing, state, exclude_rattlers=exclude)
    d, b = dense_d_b(packing, state, op.active)
    rng = np.random.default_rng(1)
    nb, eta = 3, 0.37
    q = rng.standard_normal((op.n, 2, nb))
    v = rng.standard_normal((op.n, 2, nb))
    out = np.empty_like(q)
    products.force_block(op.offsets, op.neighbors, op.nx, op.ny, op.a, eta, q, v, out)
    expect = -(d @ q.reshape(2 * op.n, nb)) - eta * (b @ v.reshape(2 * op.n, nb))
    scale = np.abs(expect).max()
    np.testing.assert_allclose(out.reshape(2 * op.n, nb), expect, atol=1e-13 * scale, rtol=0)
    # the stored-K layout of the benchmark gives the same forces
    kxx = op.nx**2 - op.a * op.ny**2
    kyy = op.ny**2 - op.a * op.nx**2
    kxy = (1 + op.a) * op.nx * op.ny
    out_k = np.empty_like(q)
    probes.force_block_k(op.offsets, op.neighbors, kxx, kxy, kyy, op.nx, op.ny, eta, q, v,
                         out_k)
    np.testing.assert_allclose(out_k, out, atol=1e-13 * scale, rtol=0)
    # the dense reference itself: symmetric, rows sum to zero (translations cost nothing)
    assert np.abs(d - d.T).max() < 1e-14
    assert np.abs(d.reshape(op.n, 2, op.n, 2).sum(axis=2)).max() < 1e-12


def test_apply_d_and_b_shapes(system):
    packing, state = system
    op = build_operator(packing, state)
    d, b = dense_d_b(packing, state, op.active)
    rng = np.random.default_rng(2)
    q = rng.standard_normal((op.n, 2))
    np.testing.assert_allclose(products.apply_d(op, q).ravel(), d @ q.ravel(), atol=1e-12)
    np.testing.assert_allclose(products.apply_b(op, q, 0.5).ravel(), 0.5 * b @ q.ravel(),
                               atol=1e-12)


def naive_steps(d, b, eta, h, v0, n_steps):
    """The textbook scheme: velocity Verlet with the damping at v_n + h a_n (dense)."""
    q = np.zeros_like(v0)
    v = v0.copy()
    a = -eta * (b @ v)
    out = []
    for _ in range(n_steps):
        q = q + h * v + 0.5 * h * h * a
        vp = v + h * a
        a_new = -(d @ q) - eta * (b @ vp)
        v = v + 0.5 * h * (a + a_new)
        a = a_new
        out.append((q.copy(), v.copy(), vp.copy()))
    return out


@pytest.mark.parametrize("eta", [0.0, 0.3])
def test_fused_steps_match_textbook_scheme(system, eta):
    """vv_steps (half-step storage) = velocity Verlet with predicted-velocity damping."""
    packing, state = system
    op = build_operator(packing, state)
    d, b = dense_d_b(packing, state, op.active)
    from granular_sound.dynamics.simulation import Integrator
    from granular_sound.dynamics.waves import initial_velocities, mode_block, mode_product

    modes = mode_product([1, 3], ["L", "T"], ["x"])
    k, e = mode_block(packing.box, modes)
    r0 = packing.positions[op.active]
    v0 = initial_velocities(r0, k, e)
    h, n = 0.07, 12
    integ = Integrator(op, r0, eta, h, k, fixed_positions=False)
    st, rec0 = integ.start(v0)
    recs, first, snap = integ.advance(st, n, 3, snap_step=n)
    assert first == 1 and len(recs) == n // 3
    ref = naive_steps(d, b, eta, h, v0.reshape(2 * op.n, -1), n)
    q_ref, v_ref, _ = ref[-1]
    scale = np.abs(v_ref).max()
    np.testing.assert_allclose(snap[1].reshape(2 * op.n, -1), v_ref, atol=1e-13 * scale, rtol=0)
    np.testing.assert_allclose(snap[0].reshape(2 * op.n, -1), q_ref, atol=1e-13 * h * scale,
                               rtol=0)
    # records of step 12: energies and the Fourier transform at r0 + u
    ke = 0.5 * (v_ref**2).sum(0)
    pe = 0.5 * np.einsum("ib,ij,jb->b", q_ref, d, q_ref)
    np.testing.assert_allclose(recs[-1, kernels.REC_KE], ke, rtol=1e-12)
    np.testing.assert_allclose(recs[-1, kernels.REC_PE], pe, rtol=1e-10)
    pos = r0[:, :, None] + q_ref.reshape(op.n, 2, -1)
    phase = np.exp(-1j * np.einsum("ixb,bx->ib", pos, k))
    u = np.einsum("ixb,ib->xb", v_ref.reshape(op.n, 2, -1), phase)
    khat = k / np.linalg.norm(k, axis=1)[:, None]
    u_l = u[0] * khat[:, 0] + u[1] * khat[:, 1]
    u_t = -u[0] * khat[:, 1] + u[1] * khat[:, 0]
    tol = 1e-12 * np.abs(u).max()
    np.testing.assert_allclose(recs[-1, kernels.REC_UL_RE], u_l.real, atol=tol, rtol=0)
    np.testing.assert_allclose(recs[-1, kernels.REC_UL_IM], u_l.imag, atol=tol, rtol=0)
    np.testing.assert_allclose(recs[-1, kernels.REC_UT_RE], u_t.real, atol=tol, rtol=0)
    np.testing.assert_allclose(recs[-1, kernels.REC_UT_IM], u_t.imag, atol=tol, rtol=0)
    # dissipated energy: trapezoid of vp.B vp over the steps (vp_0 = v_0)
    powers = [eta * np.einsum("ib,ij,jb->b", v0.reshape(2 * op.n, -1), b,
                              v0.reshape(2 * op.n, -1))]
    powers += [eta * np.einsum("ib,ij,jb->b", vp, b, vp) for _, _, vp in ref]
    w = 0.5 * h * (np.array(powers[:-1]) + np.array(powers[1:])).sum(0)
    np.testing.assert_allclose(recs[-1, kernels.REC_W], w, rtol=1e-12, atol=1e-30)


def _assert_lean_equals_recording(packing, op, modes, eta, steps, then=0):
    """Run the same modes twice: every step a record step (the block kernel ``_vv_chunk``)
    and no record step (the lean kernels), ``steps`` steps and, if ``then``, ``then`` more
    ending in one record. State, dissipated energy and record must be bitwise equal."""
    from granular_sound.dynamics.simulation import Integrator
    from granular_sound.dynamics.waves import initial_velocities, mode_block

    k, e = mode_block(packing.box, modes)
    r0 = packing.positions[op.active]
    out = []
    for every in (1, 10_000):
        integ = Integrator(op, r0, eta, 0.05, k)
        st, _ = integ.start(initial_velocities(r0, k, e))
        integ.advance(st, steps, every)
        recs = integ.advance(st, then, steps + then)[0] if then else None
        # at eta = 0 vp is never written: it holds whatever np.empty gave
        vp = st.vp.copy() if eta > 0 else None
        out.append((st.q.copy(), st.w.copy(), vp, st.diss.copy(), recs))
    for x, y in zip(out[0], out[1], strict=True):
        np.testing.assert_array_equal(x, y)
    assert np.abs(out[0][0]).max() > 0 and (eta == 0) == (out[0][3][0] == 0)
    return st


@pytest.mark.parametrize("nb", [1, 3, 4, 6, 8, 15, 16])
@pytest.mark.parametrize("eta", [0.0, 0.3])
def test_lean_steps_bitwise_equal_to_recording_steps(packing1024, nb, eta):
    """Steps without a record (the row-in-registers kernel ``_lean_chunk``) must give
    bitwise the state and dissipated energy of steps that record (the block kernel
    ``_vv_chunk``, which also computes energies and Fourier sums). nb = 1 takes
    ``_row_slots1`` (undamped) or ``_row_damped1``, nb = 3 single lanes only, nb = 4 one
    SIMD group of four (``_row_lane4``, compiled with the SLP vectoriser), nb = 6 a group
    of four and a pair (``_row_lane2``), nb = 15 three groups of four, a pair and a lane;
    nb = 8 and 16 take groups of eight (``_row_lane8``)."""
    packing, state = packing1024  # made here, so this runs without the reference data
    from granular_sound.dynamics.waves import mode_product

    modes = mode_product([1, 2, 3, 4], ["L", "T"], ["x", "y"])[:nb]
    _assert_lean_equals_recording(packing, build_operator(packing, state), modes, eta,
                                  37, then=10_000 - 37)


@pytest.mark.parametrize("eta", [0.0, 0.2])
def test_non_temporal_one_vector_steps_bitwise_equal(eta):
    """From ``kernels.NT_MIN_ROWS`` particles on, an undamped lean step of one vector writes
    q_next with non-temporal stores (``intrinsics.store_nt2``; damped steps store normally
    there); either must give bitwise the state of recording steps, like the cached path
    below that size. A 512 x 1024
    crystal (2^19 disks, in a disordered order so that rows gather far away), an odd
    number of steps (the state ends in the spare buffers)."""
    from granular_sound.dynamics.waves import mode_product
    from granular_sound.jamming.crystal import triangular_crystal

    packing = triangular_crystal(512, 1024, spacing=0.95)
    perm = np.random.default_rng(3).permutation(packing.n)
    packing = type(packing)(packing.positions[perm], packing.diameters[perm], packing.box,
                            packing.metadata)
    op = build_operator(packing)
    assert op.n >= kernels.NT_MIN_ROWS
    st = _assert_lean_equals_recording(packing, op, mode_product([3], ["T"], ["x"]), eta, 5)
    assert st.q.ctypes.data % 16 == 0  # so the non-temporal path was the one taken


def _raw_steps(data, eta, h, q, vp, w, steps, sample_every, half):
    """``steps`` steps of one vector through kernels.vv_steps, with the half contact list
    (``half`` True) or the full one; returns (q, vp, w, diss, records)."""
    n = data.n
    q, vp, w = q.copy(), vp.copy(), w.copy()
    qs, vps = np.empty_like(q), np.empty_like(vp)
    hl = kernels.half_list(data.offsets, data.neighbors, data.nx, data.ny, data.a)
    diss, pp = np.zeros(1), np.zeros(1)
    kx, ky = np.array([0.02]), np.array([0.01])
    ph = np.zeros((n, 1)), np.ones((n, 1))
    first = 1
    records = np.zeros((steps // sample_every, kernels.N_REC_FIELDS, 1))
    part = np.empty((kernels.n_chunks(n), kernels.N_PART_FIELDS, 1))
    kernels.vv_steps(data.offsets, data.neighbors, data.nx, data.ny, data.a, eta, h, 0,
                     steps, sample_every, first, ph[0], ph[1], kx, ky, False, q, qs, vp, vps,
                     w, diss, pp, records, part, -1, np.zeros((1, 2, 1)), np.zeros((1, 2, 1)),
                     True, hl if half else kernels.NO_HALF, kernels.half_buffer(), np.empty(2 * n))
    if steps % 2:
        q, vp = qs, vps
    return q, vp, w, diss, records


def test_generated_lanes_are_current():
    """``dynamics/_lanes.py`` (the row kernels of the lean step, unrolled per lane width) is
    exactly what its generator writes from the one template: regenerated here in memory.
    After a change of the template run ``python -m granular_sound.dynamics._generate_lanes``."""
    from granular_sound.dynamics import _generate_lanes, _lanes

    assert Path(_lanes.__file__).read_text() == _generate_lanes.render()
    assert _generate_lanes.main(["--check"]) == 0


def test_tiled_packing_stays_in_equilibrium(packing1024):
    """Packing.tiled: tx * ty copies, the same contacts per disk and the same (tiny)
    largest force, Morton order (neighbours near in index); bad tile counts refused."""
    from granular_sound.jamming.packing import analyse

    packing, state = packing1024
    big = packing.tiled(2, 3)
    st = analyse(big)
    assert big.n == 6 * packing.n and big.box.lx == 2 * packing.box.lx
    assert big.phi == pytest.approx(packing.phi, rel=1e-12)
    assert len(st.contacts.i) == 6 * len(state.contacts.i)
    assert st.max_force < 1e-8 and st.max_force == pytest.approx(state.max_force, rel=1e-3)
    with pytest.raises(InputError, match="tiles 0 x 2"):
        packing.tiled(0, 2)


def test_half_list_keeps_each_block_pair_once(packing1024):
    """``half_list``: a contact inside a block of HALF_BLOCK rows once (in the row of the
    smaller index), one between blocks in both rows, data unchanged."""
    packing, state = packing1024
    op = build_operator(packing.tiled(2, 2), reorder=False)
    hoff, hnbr, hnx, hny, ha = kernels.half_list(op.offsets, op.neighbors, op.nx, op.ny, op.a)
    rows = np.repeat(np.arange(op.n), np.diff(op.offsets))
    hrows = np.repeat(np.arange(op.n), np.diff(hoff))
    full = {(i, j): (x, y, a)
            for i, j, x, y, a in zip(rows, op.neighbors, op.nx, op.ny, op.a, strict=True)}
    kept = list(zip(hrows, hnbr, strict=True))
    assert len(set(kept)) == len(kept)
    for (i, j), x, y, a in zip(kept, hnx, hny, ha, strict=True):
        assert full[(i, j)] == (x, y, a)
    bi, bj = hrows // kernels.HALF_BLOCK, hnbr // kernels.HALF_BLOCK
    assert np.all((bi != bj) | (hnbr > hrows))
    cross = sum(1 for i, j in full if i // kernels.HALF_BLOCK != j // kernels.HALF_BLOCK)
    assert 0 < cross < 0.2 * len(full)  # 4 blocks, so some contacts cross
    assert len(kept) == (len(full) + cross) // 2


@pytest.mark.parametrize("every", [10_000, 3])
@pytest.mark.parametrize("eta", [0.0, 0.4])
def test_half_list_steps_equal_full_list_steps(packing1024, every, eta):
    """A one-vector step takes its forces from the half list, Newton's third law through a
    per-block buffer; on a packing of four blocks (some contacts cross them) it must give
    the state, the dissipated energy and the records of the full-list kernels
    (``_row_slots1``, ``_row_damped1``, ``_vv_chunk``) to round-off (the contacts of a row
    are summed in another order), lean steps and record steps alike."""
    packing, state = packing1024
    big = packing.tiled(2, 2)
    op = build_operator(big, reorder=False)
    assert op.n > 3 * kernels.HALF_BLOCK
    data = NumbaBackend().prepare(op, big.positions[op.active])
    rng = np.random.default_rng(5)
    q, vp, w = (1e-3 * rng.standard_normal((op.n, 2, 1)) for _ in range(3))
    a = _raw_steps(data, eta, 0.05, q, vp, w, 9, every, True)
    b = _raw_steps(data, eta, 0.05, q, vp, w, 9, every, False)
    if eta == 0:  # vp is neither read nor written
        a, b = (a[0], a[2], a[3], a[4]), (b[0], b[2], b[3], b[4])
    scale = [np.abs(x).max() if x.size else 1.0 for x in b]
    for x, y, s in zip(a, b, scale, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-11, atol=1e-13 * max(s, 1e-300))
    assert not np.array_equal(a[0], b[0])  # really another summation: not the same bits
    assert (a[-2][0] > 0) == (eta > 0)


def test_serial_and_parallel_bitwise_equal(system):
    packing, state = system
    op = build_operator(packing, state)
    from granular_sound.dynamics.simulation import Integrator
    from granular_sound.dynamics.waves import initial_velocities, mode_block, mode_product

    modes = mode_product([2], ["L", "T"], ["x", "y"])
    k, e = mode_block(packing.box, modes)
    r0 = packing.positions[op.active]
    out = []
    for parallel in (False, True):
        integ = Integrator(op, r0, 0.2, 0.05, k, backend=NumbaBackend(parallel=parallel))
        st, _ = integ.start(initial_velocities(r0, k, e))
        recs, _, _ = integ.advance(st, 40, 4)
        out.append((recs, st.q.copy(), st.w.copy()))
    for x, y in zip(out[0], out[1], strict=True):
        np.testing.assert_array_equal(x, y)


def test_fourier_block_and_dot_match_numpy():
    rng = np.random.default_rng(3)
    n, nb = 1000, 3
    r0 = rng.random((n, 2)) * 20
    q = 1e-3 * rng.standard_normal((n, 2, nb))
    v = rng.standard_normal((n, 2, nb))
    k = rng.standard_normal((nb, 2))
    be = get_backend("numba")
    for fixed in (True, False):
        u = be.fourier(r0, q, v, k, fixed)
        pos = r0[:, :, None] + (0 if fixed else q)
        phase = np.exp(-1j * np.einsum("ixb,bx->ib", pos, k))
        expect = np.einsum("ixb,ib->xb", v, phase)
        np.testing.assert_allclose(u, expect, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(be.dot(q, v), np.einsum("ixb,ixb->b", q, v), rtol=1e-12)


def test_stream_kernels():
    a = np.zeros(10)
    probes.stream_triad(a, np.ones(10), np.full(10, 2.0), 3.0)
    assert np.all(a == 7.0)
    probes.stream_copy(a, np.ones(10))
    assert np.all(a == 1.0)


def test_unknown_backend_is_an_input_error():
    with pytest.raises(InputError, match="available backends are numba"):
        get_backend("cuda-magic")


def test_non_temporal_stores_only_on_aligned_arrays():
    """``store_nt2`` (movntpd) faults on data not 16-byte aligned: the lean step checks."""
    from numba import njit

    @njit(cache=False)
    def aligned(x):
        return kernels._aligned16(x)

    buf = np.zeros(2 * 64 + 1)
    assert aligned(buf) and aligned(np.zeros((5, 2, 1)))
    assert not aligned(buf[1:])
    assert aligned(buf[2:])
