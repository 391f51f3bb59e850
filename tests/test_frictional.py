"""D and B of frictional disks with rotations (operators/frictional.py; docs/PHYSICS.md,
"Frictional disks with rotations")."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse as sp

from granular_sound.cli.main import main
from granular_sound.errors import InputError
from granular_sound.geometry.box import Box
from granular_sound.io.formats import save_packing
from granular_sound.jamming.crystal import triangular_crystal
from granular_sound.jamming.packing import Packing, analyse, make_packing
from granular_sound.operators.frictional import (
    apply_mass_weighted_d,
    build_frictional_matrices,
    build_rotational_operator,
    force,
    frictional_matrices,
    load_frictional_matrices,
    mass_vector,
    mass_weighted,
    save_frictional_matrices,
)
from granular_sound.operators.matrices import build_matrices, load_matrices, save_matrices
from granular_sound.operators.products import force_block
from granular_sound.statics.dos import dos

KT, ETAT, ETA = 0.7, 0.4, 0.3


@pytest.fixture(scope="module")
def small():
    """N = 64 jammed packing (rattlers kept in the tests that use it)."""
    p = make_packing(64, seed=5)
    return p, analyse(p)


@pytest.fixture(scope="module")
def medium(packing256):
    return packing256


@pytest.fixture(scope="module")
def ref1024(ref1024_dir):
    from granular_sound.io.loading import load_packing

    return load_packing(ref1024_dir / "packing.xyz")


def _translational_dofs(n: int) -> np.ndarray:
    return np.stack([3 * np.arange(n), 3 * np.arange(n) + 1], axis=1).reshape(-1)


def _pair(d1: float = 1.0, d2: float = 1.4 / 1.2, overlap: float = 0.03, angle: float = 0.7):
    """Two touching disks, centre line at ``angle``, in a large box."""
    r = 0.5 * (d1 + d2) - overlap
    x1 = np.array([5.0, 5.0])
    x2 = x1 - r * np.array([np.cos(angle), np.sin(angle)])  # n_12 along angle
    return Packing(np.stack([x1, x2]), np.array([d1, d2]), Box(12.0, 12.0))


# --------------------------------------------------------------- the frictionless limit
def test_zero_friction_is_todays_matrices_bit_for_bit(ref1024):
    p, st = ref1024
    m3 = build_frictional_matrices(p, st, kt=0.0, etat=0.0, eta=ETA)
    m2 = build_matrices(p, st, eta=ETA)
    assert np.array_equal(m3.active, m2.active) and m3.D.shape == (3 * m2.n, 3 * m2.n)
    tr = _translational_dofs(m3.n)
    for a3, a2 in ((m3.D, m2.D), (m3.B, m2.B)):
        sub = a3[tr][:, tr]
        assert sub.nnz == a2.nnz and np.array_equal(sub.toarray(), a2.toarray())
        assert abs(a3[2::3]).max() == 0.0 and abs(a3[:, 2::3]).max() == 0.0


def test_zero_friction_kernel_is_todays_kernel_bit_for_bit(ref1024):
    p, st = ref1024
    rop = build_rotational_operator(p, st)
    op = rop.op
    rng = np.random.default_rng(2)
    q, v = rng.standard_normal((2, op.n, 3, 2))
    out3 = force(rop, q, v, 0.0, 0.0, ETA)
    out2 = np.empty((op.n, 2, 2))
    force_block(op.offsets, op.neighbors, op.nx, op.ny, op.a, ETA,
                np.ascontiguousarray(q[:, :2]), np.ascontiguousarray(v[:, :2]), out2)
    assert np.array_equal(out3[:, :2], out2)
    assert np.all(out3[:, 2] == 0.0)


# ------------------------------------------------------- D from the energy, B from R
def _rotate(theta, e):
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([c * e[..., 0] - s * e[..., 1], s * e[..., 0] + c * e[..., 1]], axis=-1)


def _contact_energy(x, rij, ri, rj, li, lj, kt, lever):
    """Energy of each contact [..., m] at the displacements x [..., m, 6] =
    (u_i, theta_i, u_j, theta_j) from its reference (r_i - r_j = rij [m, 2]).

    k_n xi^2 / 2 with the exact overlap, plus k_t s^2 / 2. "contact": s is the separation
    of the two material points that touched at the middle of the overlap, along the current
    tangent (finite rotations); "radius": the linear delta_t with lever arms a_i, a_j."""
    d = rij + x[..., 0:2] - x[..., 3:5]
    r = np.sqrt((d**2).sum(-1))
    xi = ri + rj - r
    n0 = rij / np.sqrt((rij**2).sum(-1))[:, None]
    if lever == "contact":
        n = d / r[..., None]
        t = np.stack([-n[..., 1], n[..., 0]], axis=-1)
        p_i = rij + x[..., 0:2] - li[:, None] * _rotate(x[..., 2], n0)
        p_j = x[..., 3:5] + lj[:, None] * _rotate(x[..., 5], n0)
        s = ((p_i - p_j) * t).sum(-1)
    else:
        t0 = np.stack([-n0[:, 1], n0[:, 0]], axis=-1)
        s = ((x[..., 0:2] - x[..., 3:5]) * t0).sum(-1) - (ri * x[..., 2] + rj * x[..., 5])
    return 0.5 * xi**2 + 0.5 * kt * s**2


@pytest.mark.parametrize("lever", ["contact", "radius"])
def test_hessian_is_the_second_derivative_of_the_energy(small, lever):
    # the Hessian of every contact by central differences, assembled by hand
    p, st = small
    c = st.contacts
    m3 = build_frictional_matrices(p, st, kt=KT, exclude_rattlers=False, lever=lever)
    assert np.array_equal(m3.active, np.arange(p.n))
    rad = 0.5 * p.diameters
    ri, rj = rad[c.i], rad[c.j]
    rij = c.normal * c.distance[:, None]
    li, lj = ri - 0.5 * c.overlap, rj - 0.5 * c.overlap
    h = 1e-4
    hess = np.empty((len(c), 6, 6))
    for a in range(6):
        for b in range(6):
            acc = 0.0
            for sa, sb, w in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)):
                x = np.zeros((len(c), 6))
                x[:, a] += sa * h
                x[:, b] += sb * h
                acc = acc + w * _contact_energy(x, rij, ri, rj, li, lj, KT, lever)
            hess[:, a, b] = acc / (4 * h * h)
    dof = np.concatenate([3 * c.i[:, None] + np.arange(3), 3 * c.j[:, None] + np.arange(3)], 1)
    fd = np.zeros((3 * p.n, 3 * p.n))
    np.add.at(fd, (dof[:, :, None], dof[:, None, :]), hess)
    D = m3.D.toarray()
    err = np.abs(D - fd).max() / np.abs(D).max()
    assert err < 1e-6, err
    assert np.abs(D).max() > 0.5  # a real comparison, not of two zeros


def test_damping_is_the_dissipation_function(small):
    # B v = dR/dv with R = sum [eta_n (v_ij.n)^2 + eta_t delta_t'^2] / 2, contact by contact
    p, st = small
    c = st.contacts
    m3 = build_frictional_matrices(p, st, kt=KT, etat=ETAT, eta=ETA, exclude_rattlers=False)
    rng = np.random.default_rng(4)
    v = rng.standard_normal((p.n, 3))
    rad = 0.5 * p.diameters
    li, lj = rad[c.i] - 0.5 * c.overlap, rad[c.j] - 0.5 * c.overlap
    n = c.normal
    t = np.stack([-n[:, 1], n[:, 0]], axis=1)
    vij = v[c.i, :2] - v[c.j, :2]
    vn = (vij * n).sum(1)
    vt = (vij * t).sum(1) - (li * v[c.i, 2] + lj * v[c.j, 2])
    eta_t = ETAT * ETA
    f = np.zeros((p.n, 3))  # -dR/dv
    np.add.at(f, c.i, -np.column_stack([ETA * vn * n[:, 0] + eta_t * vt * t[:, 0],
                                        ETA * vn * n[:, 1] + eta_t * vt * t[:, 1],
                                        -eta_t * vt * li]))
    np.add.at(f, c.j, -np.column_stack([-ETA * vn * n[:, 0] - eta_t * vt * t[:, 0],
                                        -ETA * vn * n[:, 1] - eta_t * vt * t[:, 1],
                                        -eta_t * vt * lj]))
    bv = m3.B @ v.reshape(-1)
    assert np.abs(bv + f.reshape(-1)).max() < 1e-13 * np.abs(bv).max()
    r = 0.5 * np.sum(ETA * vn**2 + eta_t * vt**2)
    assert abs(0.5 * v.reshape(-1) @ bv - r) < 1e-13 * r


# ------------------------------------------------------- structure and spectrum
def test_symmetric_one_pattern_translations_free(medium):
    p, st = medium
    m3 = build_frictional_matrices(p, st, kt=KT, etat=ETAT, eta=ETA)
    assert np.array_equal(m3.D.indices, m3.B.indices)
    assert np.array_equal(m3.D.indptr, m3.B.indptr)
    assert m3.D.nnz == 9 * (2 * m3.metadata["n_contacts"] + m3.n)
    for mat in (m3.D, m3.B):
        assert abs(mat - mat.T).max() == 0.0
        for e in ([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]):  # rigid translations cost nothing
            x = np.tile(e, m3.n)
            assert np.abs(mat @ x).max() < 1e-13 * abs(mat).max()
    # a uniform spin w stretches every tangential spring by (l_i + l_j) w = r_ij w
    c = st.contacts
    keep = ~st.rattlers[c.i] & ~st.rattlers[c.j]
    sum_r2 = float(np.sum(c.distance[keep] ** 2))
    spin = np.tile([0.0, 0.0, 1.0], m3.n)
    assert spin @ (m3.D @ spin) == pytest.approx(KT * sum_r2, rel=1e-13)
    assert spin @ (m3.B @ spin) == pytest.approx(ETAT * ETA * sum_r2, rel=1e-13)


def test_positive_semidefinite_with_two_zero_modes(medium):
    p, st = medium
    for kt, expect in ((KT, 2), (0.0, None)):
        m3 = build_frictional_matrices(p, st, kt=kt)
        lam = np.linalg.eigvalsh(m3.D.toarray())
        assert lam[0] > -1e-12 * lam[-1]
        n_zero = int(np.sum(np.abs(lam) < 1e-10 * lam[-1]))
        # without k_t the n rotations are free: 2 + n zero modes
        assert n_zero == (expect if expect is not None else 2 + m3.n), lam[:4]
        assert lam[n_zero] > 1e-5 * lam[-1]
    # the mass-weighted form has the eigenvalues of D x = omega^2 M x
    m3 = build_frictional_matrices(p, st, kt=KT)
    lam_w = np.linalg.eigvalsh(mass_weighted(m3.D, m3.masses).toarray())
    lam_g = scipy.linalg.eigh(m3.D.toarray(), np.diag(m3.masses), eigvals_only=True)
    assert np.abs(lam_w - lam_g).max() < 1e-11 * lam_g[-1]


def test_masses_are_the_uniform_disks_of_equal_mass(medium):
    p, st = medium
    m3 = build_frictional_matrices(p, st, kt=KT)
    masses = m3.masses.reshape(-1, 3)
    a = 0.5 * p.diameters[m3.active]
    assert np.all(masses[:, :2] == 1.0)
    assert np.allclose(masses[:, 2], a**2 / 2, rtol=1e-15, atol=0)
    assert set(np.round(masses[:, 2], 12)) == {round((1 / 1.2) ** 2 / 8, 12),
                                               round((1.4 / 1.2) ** 2 / 8, 12)}


# ------------------------------------------------------------- a pair of disks
@pytest.mark.parametrize("lever", ["contact", "radius"])
def test_rolling_without_slip_is_a_zero_mode(lever):
    p = _pair()
    st = analyse(p)
    rop = build_rotational_operator(p, st, exclude_rattlers=False, lever=lever)
    D, B = frictional_matrices(rop, KT, ETAT, ETA)
    l1, l2 = rop.lever_i[0], rop.lever_j[0]  # contact 0: row 0, column 1
    xi = float(st.contacts.overlap[0])
    a1, a2 = 0.5 * p.diameters
    expect = (a1 - xi / 2, a2 - xi / 2) if lever == "contact" else (a1, a2)
    assert (l1, l2) == pytest.approx(expect, rel=1e-14)
    roll = np.array([0.0, 0.0, 1.0 / l1, 0.0, 0.0, -1.0 / l2])
    assert np.abs(D @ roll).max() < 1e-15 and np.abs(B @ roll).max() < 1e-15
    # spinning both disks the same way slips: delta_t = -(l1 + l2) w
    spin = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 1.0])
    assert spin @ D @ spin == pytest.approx(KT * (l1 + l2) ** 2, rel=1e-14)


@pytest.mark.parametrize("lever", ["contact", "radius"])
def test_rigid_rotation_of_a_pair_dissipates_only_with_the_radius_lever(lever):
    # u'_i = w z x (r_i - c), theta'_i = w: no slip at the contact point, l_1 + l_2 = r
    p = _pair()
    st = analyse(p)
    rop = build_rotational_operator(p, st, exclude_rattlers=False, lever=lever)
    _, B = frictional_matrices(rop, KT, ETAT, ETA)
    w = 0.8
    rel = p.positions - p.positions.mean(axis=0)
    v = np.column_stack([-w * rel[:, 1], w * rel[:, 0], [w, w]]).reshape(-1)
    xi = float(st.contacts.overlap[0])
    expect = 0.0 if lever == "contact" else ETAT * ETA * (xi * w) ** 2
    assert v @ B @ v == pytest.approx(expect, abs=1e-16)


# ----------------------------------------------------------------- matrix-free products
@pytest.mark.parametrize("nb", [1, 3])
def test_matrix_free_product_equals_sparse(medium, nb):
    p, st = medium
    rop = build_rotational_operator(p, st)
    D, B = frictional_matrices(rop, KT, ETAT, ETA)
    rng = np.random.default_rng(nb)
    q, v = rng.standard_normal((2, rop.n, 3, nb))
    out = force(rop, q, v, KT, ETAT, ETA)
    dw = mass_weighted(D, rop.masses)
    xw = apply_mass_weighted_d(rop, q, KT)
    for b in range(nb):
        expect = -(D @ q[:, :, b].reshape(-1) + B @ v[:, :, b].reshape(-1))
        assert np.abs(out[:, :, b].reshape(-1) - expect).max() < 1e-13 * np.abs(expect).max()
        ew = dw @ q[:, :, b].reshape(-1)
        assert np.abs(xw[:, :, b].reshape(-1) - ew).max() < 1e-13 * np.abs(ew).max()


def test_matrix_free_product_in_parallel_chunks(ref1024):
    # 9216 disks: enough chunks for the parallel branch of the kernel
    p = ref1024[0].tiled(3, 3)
    st = analyse(p)
    rop = build_rotational_operator(p, st)
    assert rop.n > 64 * 128
    D, B = frictional_matrices(rop, KT, ETAT, ETA)
    q, v = np.random.default_rng(9).standard_normal((2, rop.n, 3, 2))
    out = force(rop, q, v, KT, ETAT, ETA)
    for b in range(2):
        expect = -(D @ q[:, :, b].reshape(-1) + B @ v[:, :, b].reshape(-1))
        assert np.abs(out[:, :, b].reshape(-1) - expect).max() < 1e-13 * np.abs(expect).max()


# --------------------------------------------------------- the crystal, Bloch by hand
def _bloch(k, spacing, diameter, kt, eta_n, eta_t):
    """D(k), B(k) [3, 3] of the triangular crystal with friction (contact lever l = a_l/2):
    uu: sum (K + k_t t t^T)(1 - cos k.d), u-theta: i k_t l sum t sin k.d,
    theta-theta: k_t l^2 sum (1 + cos k.d); B alike with eta_n n n^T and eta_t."""
    a = (diameter - spacing) / spacing
    lev = spacing / 2
    out = []
    for kn, kn_geo, kt_ in ((1.0, a, kt), (eta_n, 0.0, eta_t)):
        m = np.zeros((3, 3), dtype=complex)
        for ang in np.arange(6) * np.pi / 3:
            n = np.array([np.cos(ang), np.sin(ang)])
            t = np.array([-n[1], n[0]])
            kd = spacing * (k @ n)
            m[:2, :2] += (kn * np.outer(n, n) - kn_geo * np.outer(t, t)
                          + kt_ * np.outer(t, t)) * (1 - np.cos(kd))
            m[:2, 2] += 1j * kt_ * lev * t * np.sin(kd)
            m[2, :2] += -1j * kt_ * lev * t * np.sin(kd)
            m[2, 2] += kt_ * lev**2 * (1 + np.cos(kd))
        out.append(m)
    return out


def test_crystal_equals_its_bloch_matrices():
    spacing, nx, ny = 0.95, 5, 6
    p = triangular_crystal(nx, ny, spacing=spacing)
    st = analyse(p)
    assert st.n_rattlers == 0 and len(st.contacts) == 3 * p.n
    m3 = build_frictional_matrices(p, st, kt=KT, etat=ETAT, eta=ETA)
    inertia = 0.5**2 / 2
    # the plane wave e exp(i k.r) is mapped to D(k) e exp(i k.r)
    for mode in ((1, 0), (0, 1), (2, 3), (4, 5)):
        k = p.box.wave_vector(*mode)
        dk, bk = _bloch(k, spacing, 1.0, KT, ETA, ETAT * ETA)
        phase = np.exp(1j * p.positions[m3.active] @ k)
        for e in (np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0.3, -0.5, 0.8])):
            wave = (phase[:, None] * e).reshape(-1)
            for mat, mk in ((m3.D, dk), (m3.B, bk)):
                got = (mat @ wave.real + 1j * (mat @ wave.imag)).reshape(-1, 3)
                assert np.abs(got - phase[:, None] * (mk @ e)).max() < 1e-12
    # the whole spectrum of the mass-weighted D is that of the N Bloch matrices
    s = np.diag([1.0, 1.0, 1.0 / np.sqrt(inertia)])
    bloch = []
    for i in range(nx):
        for j in range(ny):
            dk, _ = _bloch(p.box.wave_vector(i, j), spacing, 1.0, KT, ETA, 0.0)
            bloch.append(np.linalg.eigvalsh(s @ dk @ s))
    bloch = np.sort(np.concatenate(bloch))
    lam = np.linalg.eigvalsh(mass_weighted(m3.D, mass_vector(np.full(p.n, 0.5))).toarray())
    assert np.abs(lam - bloch).max() < 1e-12 * lam[-1]
    # the optical rotation at k = 0: omega_R^2 = 12 k_t l^2 / I
    assert bloch[-1] >= 12 * KT * (spacing / 2) ** 2 / inertia - 1e-12
    assert np.min(np.abs(lam - 12 * KT * (spacing / 2) ** 2 / inertia)) < 1e-12


# ------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("kw", [dict(kt=-0.1), dict(kt=float("nan")), dict(etat=float("inf")),
                                dict(etat=-1.0), dict(eta=-0.5), dict(lever="centre")])
def test_bad_parameters_are_refused(small, kw):
    p, st = small
    with pytest.raises(InputError) as err:
        build_frictional_matrices(p, st, **kw)
    assert ("lever" in str(err.value)) or (">= 0" in str(err.value))


def test_sparse_matrices_are_csr(small):
    p, st = small
    m3 = build_frictional_matrices(p, st, kt=KT)
    assert isinstance(m3.D, sp.csr_matrix) and m3.D.has_sorted_indices


# ----------------------------------------------------------------- files, command line
def test_save_and_load_round_trip(tmp_path, small):
    p, st = small
    m3 = build_frictional_matrices(p, st, kt=KT, etat=ETAT, eta=ETA)
    path = tmp_path / "m.npz"
    save_frictional_matrices(path, m3)
    assert abs(sp.load_npz(path) - m3.D).max() == 0.0  # D under scipy's own keys
    back = load_frictional_matrices(path)
    assert abs(back.D - m3.D).max() == 0.0 and abs(back.B - m3.B).max() == 0.0
    assert (back.kt, back.etat, back.eta, back.lever) == (KT, ETAT, ETA, "contact")
    assert np.array_equal(back.masses, m3.masses) and np.array_equal(back.active, m3.active)
    assert back.metadata["rotations"] is True and "theta_1" in back.metadata["dof_order"]
    m2 = build_matrices(p, st)
    save_matrices(tmp_path / "plain.npz", m2.D, m2.B, m2.active, m2.eta)
    with pytest.raises(InputError, match="without rotations"):
        load_frictional_matrices(tmp_path / "plain.npz")


def test_cli_matrices_with_rotations(tmp_path, small, capsys):
    p, st = small
    src = tmp_path / "p.h5"
    save_packing(src, p, st)
    out = tmp_path / "m.npz"
    assert main(["matrices", str(src), "--out", str(out), "--eta", "0.3", "--kt", "0.7",
                 "--etat", "0.4"]) == 0
    back = load_frictional_matrices(out)
    ref = build_frictional_matrices(p, st, kt=0.7, etat=0.4, eta=0.3)
    assert abs(back.D - ref.D).max() == 0.0 and abs(back.B - ref.B).max() == 0.0
    assert back.D.shape == (3 * ref.n, 3 * ref.n) and back.metadata["relaxed"] is False
    assert "k_t/k_n = 0.7" in capsys.readouterr().out
    # --etat alone: rotations with k_t = 0; no option: today's 2n x 2n matrices
    assert main(["matrices", str(src), "--out", str(out), "--etat", "1", "--overwrite"]) == 0
    assert load_frictional_matrices(out).kt == 0.0
    assert main(["matrices", str(src), "--out", str(out), "--overwrite"]) == 0
    assert load_matrices(out).D.shape == (2 * ref.n, 2 * ref.n)


@pytest.mark.parametrize("args", [["--kt", "-0.5"], ["--etat", "nan"], ["--kt", "inf"]])
def test_cli_matrices_refuses_bad_friction(tmp_path, small, capsys, args):
    p, st = small
    src = tmp_path / "p.h5"
    save_packing(src, p, st)
    out = tmp_path / "m.npz"
    assert main(["matrices", str(src), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "\n" not in err and args[0] in err
    assert not out.exists()


# ----------------------------------------------------------- density of states, rotations
@pytest.fixture(scope="module")
def dos_exact(small):
    return dos(*small, method="exact", kt=KT)


def test_exact_dos_with_rotations(small, dos_exact):
    p, st = small
    m3 = build_frictional_matrices(p, st, kt=KT, reorder=True)
    n = m3.n
    assert dos_exact.n_modes == 3 * n - 2 == len(dos_exact.eigenfrequencies)
    assert dos_exact.metadata["n_zero_modes"] == 2 and dos_exact.kt == KT
    lam = scipy.linalg.eigh(m3.D.toarray(), np.diag(m3.masses), eigvals_only=True)
    assert np.abs(dos_exact.eigenfrequencies - np.sqrt(lam[2:])).max() < 1e-10
    width = np.diff(dos_exact.omega)[0]
    assert np.sum(dos_exact.density) * width == pytest.approx(1.0, abs=1e-12)
    # the rotations add n modes, most of them above the frictionless band
    plain = dos(p, st, method="exact")
    assert plain.n_modes == 2 * n - 2
    assert dos_exact.eigenfrequencies[-1] > plain.eigenfrequencies[-1]


def test_kpm_dos_with_rotations_has_the_exact_moments(small, dos_exact):
    k = dos(*small, method="kpm", moments=128, vectors=64, seed=3, kt=KT)
    lo, hi = k.bounds
    assert hi > dos_exact.eigenfrequencies[-1] ** 2 > 0.98 * hi
    x = (dos_exact.eigenfrequencies**2 - 0.5 * (hi + lo)) / (0.5 * (hi - lo))
    ref = np.cos(np.arange(12)[:, None] * np.arccos(x)[None, :]).mean(axis=1)
    z = (k.moments[1:12] - ref[1:]) / k.moments_stderr[1:12]
    assert np.all(np.abs(z) < 5), z
    total = np.trapezoid(k.density, k.omega) + k.mass_below_zero + k.mass_above_grid
    assert total == pytest.approx(1.0, abs=1e-3)


def test_crystal_dos_with_rotations_is_its_bloch_spectrum():
    spacing, nx, ny = 0.95, 5, 6
    p = triangular_crystal(nx, ny, spacing=spacing)
    res = dos(p, method="exact", kt=KT)
    s = np.diag([1.0, 1.0, 1.0 / np.sqrt(0.5**2 / 2)])
    lam = np.sort(np.concatenate([
        np.linalg.eigvalsh(s @ _bloch(p.box.wave_vector(i, j), spacing, 1.0, KT, 0, 0)[0] @ s)
        for i in range(nx) for j in range(ny)]))
    assert np.abs(res.eigenfrequencies - np.sqrt(np.clip(lam[2:], 0, None))).max() < 1e-10


@pytest.mark.parametrize("kt", [0.0, -1.0, float("nan")])
def test_dos_with_rotations_refuses_bad_kt(medium, kt):
    with pytest.raises(InputError, match="k_t / k_n"):
        dos(*medium, method="exact", kt=kt)


def test_cli_dos_with_rotations(tmp_path, small, capsys):
    p, st = small
    src = tmp_path / "p.h5"
    save_packing(src, p, st)
    out = tmp_path / "dos.csv"
    assert main(["dos", str(src), "--out", str(out), "--method", "exact", "--kt", "0.7"]) == 0
    text = out.read_text()
    assert "kt = 0.7" in text and "3n-2 (rotations)" in text
    ref = dos(p, st, method="exact", kt=0.7)
    lines = [ln for ln in text.splitlines() if not ln.startswith("#")]
    assert lines[0] == "omega,dos,dos_over_omega"
    data = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
    assert np.allclose(data[:, 1], ref.density, rtol=1e-9)
    assert main(["dos", str(src), "--out", str(out), "--kt", "0", "--overwrite"]) == 2
    assert "--kt" in capsys.readouterr().err


@pytest.mark.parametrize("k", [(0.3, 0.0), (0.0, 1.1), (0.7, -0.4), (3.0, 2.0)])
def test_library_bloch_matrices_are_the_hand_derivation(k):
    from granular_sound.jamming.crystal import crystal_branches, crystal_frictional_matrices

    k = np.array(k)
    dk, bk = crystal_frictional_matrices(k, KT, ETA, ETAT * ETA, 0.95, 1.0)
    hd, hb = _bloch(k, 0.95, 1.0, KT, ETA, ETAT * ETA)
    assert np.abs(dk - hd).max() < 1e-14 and np.abs(bk - hb).max() < 1e-14
    inertia = 0.5**2 / 2
    s = np.diag([1.0, 1.0, 1.0 / np.sqrt(inertia)])
    omega = crystal_branches(k, KT)
    assert np.allclose(omega**2, np.linalg.eigvalsh(s @ hd @ s), rtol=0, atol=1e-13)
    assert np.all(np.diff(omega) >= 0)


def test_crystal_rotational_branch_at_zero_k():
    from granular_sound.jamming.crystal import crystal_branches

    omega = crystal_branches(np.zeros(2), KT)
    inertia = 0.5**2 / 2
    assert omega[0] == 0 and omega[1] == 0
    assert abs(omega[2] - np.sqrt(12 * KT * 0.475**2 / inertia)) < 1e-13
