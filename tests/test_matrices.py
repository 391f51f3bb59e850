"""The sparse Hessian D and damping matrix B (paper appendix, eqs. A1-A17)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from granular_sound.cli.main import main
from granular_sound.geometry.box import Box
from granular_sound.io.formats import save_packing, write_xyz
from granular_sound.jamming.crystal import crystal_matrices, triangular_crystal
from granular_sound.jamming.forces import harmonic_forces, harmonic_forces_kernel
from granular_sound.jamming.neighbors import neighbor_list
from granular_sound.jamming.packing import Packing, analyse, make_packing
from granular_sound.operators.contact_operator import build_operator
from granular_sound.operators.matrices import (
    build_matrices,
    damping_matrix,
    hessian_matrix,
    load_matrices,
    save_matrices,
)
from granular_sound.operators.products import apply_b, apply_d


@pytest.fixture(scope="module")
def small():
    """N = 128 jammed packing (with its rattlers)."""
    p = make_packing(128, seed=3)
    return p, analyse(p)


@pytest.fixture(scope="module")
def medium(packing256):
    """N = 256 jammed packing (conftest's, shared by the session)."""
    return packing256


def test_hessian_equals_finite_difference_of_forces(small):
    # all particles (rattlers too): D is then the full Hessian of E = sum xi^2 / 2
    p, st = small
    op = build_operator(p, st, exclude_rattlers=False)
    assert np.array_equal(op.active, np.arange(p.n))
    D = hessian_matrix(op).toarray()
    h = 1e-6
    fd = np.empty_like(D)
    # one Verlet list with a skin far beyond h serves every displaced configuration
    offsets, nbr = neighbor_list(p.positions, p.diameters, p.box, 0.1)
    fp, fm, e_i = np.empty((p.n, 2)), np.empty((p.n, 2)), np.empty(p.n)
    lx, ly = p.box.lx, p.box.ly
    for col in range(2 * p.n):
        xp, xm = p.positions.copy(), p.positions.copy()
        xp.reshape(-1)[col] += h
        xm.reshape(-1)[col] -= h
        harmonic_forces_kernel(xp, p.diameters, offsets, nbr, lx, ly, fp, e_i)
        harmonic_forces_kernel(xm, p.diameters, offsets, nbr, lx, ly, fm, e_i)
        fd[:, col] = -(fp - fm).reshape(-1) / (2 * h)
    f0, _ = harmonic_forces(p.positions, p.diameters, p.box)  # same forces as the list
    harmonic_forces_kernel(p.positions, p.diameters, offsets, nbr, lx, ly, fp, e_i)
    assert np.abs(f0 - fp).max() < 1e-15
    err = np.abs(D - fd).max() / np.abs(D).max()
    assert err < 1e-6, err


def test_symmetric_with_zero_row_sums(medium):
    p, st = medium
    m = build_matrices(p, st, eta=0.7)
    for mat in (m.D, m.B):
        assert mat.shape == (2 * m.n, 2 * m.n)
        assert abs(mat - mat.T).max() == 0.0  # every contact is stored twice, exactly
        scale = abs(mat).max()
        assert np.abs(np.asarray(mat.sum(axis=1))).max() < 1e-13 * scale
    # same sparsity pattern, and B scales with eta
    assert np.array_equal(m.D.indices, m.B.indices) and np.array_equal(m.D.indptr, m.B.indptr)
    op = build_operator(p, st)
    assert abs(damping_matrix(op, 0.7) - 0.7 * damping_matrix(op, 1.0)).max() < 1e-15


def test_exactly_two_zero_modes(medium):
    p, st = medium
    D = build_matrices(p, st).D.toarray()
    lam = np.linalg.eigvalsh(D)
    zero = np.abs(lam) < 1e-10 * lam[-1]
    assert zero.sum() == 2, lam[:4]
    assert lam[2] > 1e-5 * lam[-1]  # the lowest vibration is well separated from zero


def test_damping_equals_pairwise_viscous_forces(small):
    # eqs. A16-A17: F_i = -eta sum_j (u_dot_ij . n_ij) n_ij, written contact by contact
    p, st = small
    eta = 0.37
    op = build_operator(p, st)
    B = damping_matrix(op, eta)
    rng = np.random.default_rng(1)
    v = rng.standard_normal((op.n, 2))
    local = {int(k): idx for idx, k in enumerate(op.active)}
    f = np.zeros((op.n, 2))
    c = st.contacts
    for i, j, n in zip(c.i, c.j, c.normal, strict=True):
        if int(i) not in local or int(j) not in local:
            continue
        a, b = local[int(i)], local[int(j)]
        w = eta * np.dot(v[a] - v[b], n)
        f[a] -= w * n
        f[b] += w * n
    assert np.abs(-(B @ v.reshape(-1)) - f.reshape(-1)).max() < 1e-13


@pytest.mark.parametrize("nb", [1, 3])
def test_matrix_free_kernels_equal_sparse_products(medium, nb):
    p, st = medium
    op = build_operator(p, st)
    eta = 0.2
    D, B = hessian_matrix(op), damping_matrix(op, eta)
    rng = np.random.default_rng(nb)
    q = rng.standard_normal((op.n, 2, nb))
    dq = apply_d(op, q if nb > 1 else q[..., 0])
    bq = apply_b(op, q if nb > 1 else q[..., 0], eta)
    dq, bq = dq.reshape(op.n, 2, nb), bq.reshape(op.n, 2, nb)
    for b in range(nb):
        x = q[:, :, b].reshape(-1)
        assert np.abs(dq[:, :, b].reshape(-1) - D @ x).max() < 1e-13 * np.abs(D @ x).max()
        assert np.abs(bq[:, :, b].reshape(-1) - B @ x).max() < 1e-13 * np.abs(B @ x).max()


@pytest.mark.parametrize("n", [(1, 0), (0, 1), (2, 1), (3, 2)])
def test_crystal_plane_wave_dispersion(n):
    # D acting on e exp(i k.r) is D(k) e exp(i k.r) on the compressed triangular crystal
    spacing = 0.95
    p = triangular_crystal(8, 8, spacing=spacing)
    st = analyse(p)
    assert st.n_rattlers == 0 and len(st.contacts) == 3 * p.n
    D = hessian_matrix(build_operator(p, st))
    k = p.box.wave_vector(*n)
    dk, _ = crystal_matrices(k, spacing)
    phase = np.exp(1j * p.positions @ k)
    for e in (np.array([1.0, 0.0]), np.array([0.0, 1.0]), np.array([0.6, -0.8])):
        wave = phase[:, None] * e
        out = (D @ wave.real.reshape(-1) + 1j * (D @ wave.imag.reshape(-1))).reshape(-1, 2)
        expect = phase[:, None] * (dk @ e)
        assert np.abs(out - expect).max() < 1e-12


def test_reorder_keeps_the_active_mapping(medium):
    p, st = medium
    perm = np.random.default_rng(5).permutation(p.n)  # a packing not in Morton order
    q = p.reordered(perm)
    sq = analyse(q)
    plain = build_operator(q, sq)
    morton = build_operator(q, sq, reorder=True)
    assert not np.array_equal(plain.active, morton.active)
    assert np.array_equal(np.sort(plain.active), np.sort(morton.active))
    d_plain, d_morton = hessian_matrix(plain), hessian_matrix(morton)
    # dof of morton particle k is the dof of the packing particle active[k]
    where = {int(a): k for k, a in enumerate(plain.active)}
    idx = np.array([where[int(a)] for a in morton.active])
    dof = np.stack([2 * idx, 2 * idx + 1], axis=1).reshape(-1)
    assert abs(d_plain[dof][:, dof] - d_morton).max() < 1e-15


def test_save_and_load_round_trip(tmp_path, medium):
    p, st = medium
    m = build_matrices(p, st, eta=0.25)
    path = tmp_path / "m.npz"
    save_matrices(path, m.D, m.B, m.active, m.eta, m.n_total, m.metadata)
    assert abs(sp.load_npz(path) - m.D).max() == 0.0  # D under scipy's own keys
    back = load_matrices(path)
    assert abs(back.D - m.D).max() == 0.0 and abs(back.B - m.B).max() == 0.0
    assert back.eta == 0.25 and back.n_total == p.n
    assert np.array_equal(back.active, np.flatnonzero(~st.rattlers))
    assert back.metadata["n_rattlers"] == st.n_rattlers
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left


# --------------------------------------------------------------------------- command line
def test_cli_matrices_writes_the_matrices(tmp_path, small, capsys):
    p, st = small
    src = tmp_path / "p.h5"
    save_packing(src, p, st)
    out = tmp_path / "m.npz"
    assert main(["matrices", str(src), "--out", str(out), "--eta", "0.5"]) == 0
    back = load_matrices(out)
    ref = build_matrices(p, st, eta=0.5)
    assert abs(back.D - ref.D).max() == 0.0 and abs(back.B - ref.B).max() == 0.0
    assert back.n == p.n - st.n_rattlers
    assert back.metadata["relaxed"] is False
    out2 = tmp_path / "all.npz"
    assert main(["matrices", str(src), "--out", str(out2), "--keep-rattlers", "--relax"]) == 0
    assert load_matrices(out2).n == p.n
    assert load_matrices(out2).metadata["relaxed"] is False  # balanced: nothing to relax
    assert "wrote" in capsys.readouterr().out


def _unbalanced(p: Packing) -> Packing:
    pos = p.positions.copy()
    pos[0] += 0.01
    return Packing(pos, p.diameters.copy(), p.box)


@pytest.mark.parametrize("case", ["not_a_packing", "unbalanced", "negative_eta",
                                  "no_contacts", "missing"])
def test_cli_matrices_refuses_bad_input(tmp_path, small, capsys, case):
    p, _ = small
    src = tmp_path / "p.xyz"
    args = []
    if case == "not_a_packing":
        src.write_text("hello\nthis is not a packing\n")
    elif case == "unbalanced":
        write_xyz(src, _unbalanced(p))
    elif case == "negative_eta":
        write_xyz(src, p)
        args = ["--eta", "-0.1"]
    elif case == "no_contacts":  # 16 disks on a sparse grid: all rattlers
        g = np.arange(4) * 2.0 + 1.0
        pos = np.array([(x, y) for x in g for y in g])
        write_xyz(src, Packing(pos, np.ones(16), Box(8.0, 8.0)))
    out = tmp_path / "m.npz"
    assert main(["matrices", str(src), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err
    if case == "unbalanced":
        assert "max |F|" in err and "--relax" in err
    assert not out.exists()
    assert sorted(x.name for x in tmp_path.iterdir()) == (["p.xyz"] if case != "missing" else [])


def test_cli_matrices_relaxes_on_request(tmp_path, small):
    p, _ = small
    src = tmp_path / "p.xyz"
    write_xyz(src, _unbalanced(p))
    out = tmp_path / "m.npz"
    assert main(["matrices", str(src), "--out", str(out), "--relax"]) == 0
    assert load_matrices(out).metadata["relaxed"] is True
