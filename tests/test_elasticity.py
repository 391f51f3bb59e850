"""Static elasticity: the displacement-gradient tensor A, moduli and continuum sound speeds."""

from __future__ import annotations

import json

import numpy as np
import pytest

from granular_sound.cli.main import main
from granular_sound.geometry.box import Box
from granular_sound.io.formats import load_configuration, write_xyz
from granular_sound.jamming.crystal import crystal_mode, neighbour_vectors, triangular_crystal
from granular_sound.jamming.fire import fire_minimize
from granular_sound.jamming.forces import harmonic_forces
from granular_sound.jamming.packing import Packing, analyse, make_packing
from granular_sound.statics.elasticity import displacement_gradient_tensor, moduli

SPACING = 0.95


@pytest.fixture(scope="module")
def crystal():
    p = triangular_crystal(6, 6, spacing=SPACING)
    return p, moduli(p)


@pytest.fixture(scope="module")
def disordered():
    """N = 256 packing relaxed to max |F| < 1e-12, so that finite deformations compare."""
    p = make_packing(256, seed=2, tolerance=1e-12)
    st = analyse(p)
    return p, st, moduli(p, st, method="direct")


@pytest.fixture(scope="module")
def ref1024(ref1024_dir):
    """The reference packing of tests/data/ref1024 and its exact answers."""
    ref = json.loads((ref1024_dir / "reference.json").read_text())
    return load_configuration(ref1024_dir / "packing.xyz"), ref


def _tensor(m: dict, name: str = "A") -> np.ndarray:
    out = np.empty((2, 2, 2, 2))
    for idx in np.ndindex(2, 2, 2, 2):
        out[idx] = m[f"{name}_{''.join('xy'[k] for k in idx)}"]
    return out


def test_crystal_tensor_equals_its_six_bonds(crystal):
    p, m = crystal
    a = (1.0 - SPACING) / SPACING  # xi / r of every bond
    cell = SPACING**2 * np.sqrt(3) / 2  # area per disk
    # from the six bonds, each shared by two disks: (1/2 V_c) sum_delta K_ac delta_b delta_d
    bonds = np.zeros((2, 2, 2, 2))
    for delta in neighbour_vectors(SPACING):
        n = delta / SPACING
        k = (1 + a) * np.outer(n, n) - a * np.eye(2)
        bonds += np.einsum("ac,b,d->abcd", k, delta, delta) / (2 * cell)
    # closed form: sum_6 n n n n = 3/4 (dd + dd + dd), sum_6 n n = 3 d
    d = np.eye(2)
    iso = (np.einsum("ab,cd->abcd", d, d) + np.einsum("ac,bd->abcd", d, d)
           + np.einsum("ad,bc->abcd", d, d))
    closed = ((1 + a) * 0.75 * iso - 3 * a * np.einsum("ac,bd->abcd", d, d)) / np.sqrt(3)
    assert np.abs(bonds - closed).max() < 1e-14
    assert np.abs(_tensor(m, "A_affine") - closed).max() < 1e-10
    # every disk is a centre of inversion: the non-affine part vanishes
    assert np.abs(_tensor(m) - closed).max() < 1e-10
    assert m["density"] == pytest.approx(1.0 / cell, rel=1e-14)
    assert m["pressure"] == pytest.approx(3 * a / np.sqrt(3), rel=1e-12)


def test_crystal_speeds_equal_the_dispersion_slope(crystal):
    _, m = crystal
    k = 1e-3
    for axis, kv in (("x", np.array([k, 0.0])), ("y", np.array([0.0, k]))):
        for pol in ("L", "T"):
            omega, gamma = crystal_mode(kv, pol, 0.0, spacing=SPACING)
            assert gamma == 0.0
            # omega/k = v (1 - O(k^2)): 1e-6 is far above k^2
            assert m[f"v_{pol.lower()}_{axis}"] == pytest.approx(omega / k, rel=1e-6)


def test_ref1024_matches_the_reference(ref1024):
    p, ref = ref1024
    m = moduli(p, method="direct")
    r = ref["moduli"]
    assert m["n_rattlers"] == r["rattlers"] == ref["rattlers"]
    assert m["density"] == pytest.approx(r["rho"], rel=1e-12)
    assert m["density_all"] == pytest.approx(r["rho_all"], rel=1e-12)
    for key in ("v_l_x", "v_t_x", "v_l_y", "v_t_y", "v_l", "v_t", "A_xxxx", "A_yxyx",
                "A_affine_xxxx", "bulk"):
        assert m[key] == pytest.approx(r[key], rel=1e-9), key
    assert m["residual"] < 1e-12
    # the reference's 'bulk' is sum_ac A_aacc / 4; -V dp/dV adds p/2 (the pre-stress)
    assert m["bulk_modulus"] == pytest.approx(r["bulk"] + 0.5 * m["pressure"], rel=1e-12)
    # C = A - d_ac sigma_bd has the minor symmetries only because the forces balance
    s = np.array([[m["sigma_xx"], m["sigma_xy"]], [m["sigma_xy"], m["sigma_yy"]]])
    c = _tensor(m) - np.einsum("ac,bd->abcd", np.eye(2), s)
    assert np.abs(c - c.transpose(1, 0, 2, 3)).max() < 1e-10
    assert np.abs(c - c.transpose(2, 3, 0, 1)).max() < 1e-12


def test_iterative_and_direct_solvers_agree(ref1024):
    p, _ = ref1024
    st = analyse(p)
    direct = displacement_gradient_tensor(p, st, method="direct")
    amg = displacement_gradient_tensor(p, st, method="iterative", rtol=1e-8)
    assert amg["method"] == "iterative" and amg["residual"] < 1e-8
    assert max(amg["iterations"]) > 0
    scale = np.abs(direct["A"]).max()
    assert np.abs(direct["A"] - amg["A"]).max() < 1e-9 * scale


def _deformed_energy(p: Packing, h: np.ndarray) -> tuple[float, float]:
    """Energy and pressure after u = H r (box deformed alike) and re-minimisation."""
    box = Box(p.box.lx * (1 + h[0, 0]), p.box.ly * (1 + h[1, 1]))
    res = fire_minimize(p.positions @ (np.eye(2) + h).T, p.diameters, box, 1e-12, 10**6)
    assert res.converged
    q = Packing(res.positions, p.diameters, box)
    return res.energy, analyse(q).pressure


def test_pure_shear_and_compression_energies(disordered):
    p, st, m = disordered
    a = _tensor(m)
    _, e0 = harmonic_forces(p.positions, p.diameters, p.box)
    vol = p.box.area
    g = 1e-5
    # pure shear diag(1 + g, 1/(1 + g)): H_xx = g, H_yy = -g + g^2 - ..., so
    # E(g) + E(-g) - 2 E0 = V g^2 [A_xxxx + A_yyyy - 2 A_xxyy + 2 sigma_yy] + O(g^4)
    e_shear = [_deformed_energy(p, np.diag([s, 1 / (1 + s) - 1]))[0] for s in (g, -g)]
    shear = (sum(e_shear) - 2 * e0) / (vol * g**2)
    expect = a[0, 0, 0, 0] + a[1, 1, 1, 1] - 2 * a[0, 0, 1, 1] + 2 * m["sigma_yy"]
    assert shear == pytest.approx(expect, rel=1e-3)
    # the non-affine relaxation matters: the affine prediction is far off
    aff = _tensor(m, "A_affine")
    assert abs(aff[0, 0, 0, 0] + aff[1, 1, 1, 1] - 2 * aff[0, 0, 1, 1] + 2 * m["sigma_yy"]
               - shear) > 0.5 * shear
    # isotropic compression H = g I: curvature sum_ac A_aacc, and K = -V dp/dV
    comp = [_deformed_energy(p, g * s * np.eye(2)) for s in (1, -1)]
    curv = (comp[0][0] + comp[1][0] - 2 * e0) / (vol * g**2)
    assert curv == pytest.approx(a[0, 0, 0, 0] + a[1, 1, 1, 1] + 2 * a[0, 0, 1, 1], rel=1e-4)
    bulk = -(comp[0][1] - comp[1][1]) / (4 * g)  # V = V0 (1 + g)^2
    assert bulk == pytest.approx(m["bulk_modulus"], rel=1e-4)
    assert m["shear_modulus"] > 0 and m["pressure"] == pytest.approx(st.pressure, rel=1e-9)


# --------------------------------------------------------------------------- command line
def test_cli_moduli_json(tmp_path, disordered, capsys):
    p, _, m = disordered
    src = tmp_path / "p.xyz"
    write_xyz(src, p)
    assert main(["moduli", str(src), "--json", "--method", "iterative"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("bulk_modulus", "shear_modulus", "density", "pressure", "v_l", "v_t", "v_l_x",
                "v_l_y", "v_t_x", "v_t_y", "A_xxxx", "A_yxyx", "A_xyxy", "A_xxyy"):
        assert out[key] == pytest.approx(m[key], rel=1e-9), key  # iterative vs direct
    assert out["method"] == "iterative" and out["relaxed"] is False
    assert 0 < out["residual"] < 1e-8 and m["residual"] < 1e-12


@pytest.mark.parametrize("args", [["--method", "cholesky"], ["--tolerance", "-1"]])
def test_cli_moduli_refuses_bad_options(tmp_path, disordered, capsys, args):
    p, _, _ = disordered
    src = tmp_path / "p.xyz"
    write_xyz(src, p)
    assert main(["moduli", str(src), "--json", *args]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith("error:")


def test_cli_moduli_refuses_unbalanced_packing(tmp_path, disordered, capsys):
    p, _, _ = disordered
    pos = p.positions.copy()
    pos[3] += 0.02
    src = tmp_path / "p.xyz"
    write_xyz(src, Packing(pos, p.diameters, p.box))
    assert main(["moduli", str(src), "--json"]) == 2
    err = capsys.readouterr().err
    assert "max |F|/m = " in err and err.count("\n") == 1
    assert main(["moduli", str(src), "--json", "--relax"]) == 0
    assert json.loads(capsys.readouterr().out)["relaxed"] is True


# ------------------------------------------------------------- tangential springs, rotations
KT = 0.7


def test_zero_kt_is_the_frictionless_moduli_and_small_kt_is_continuous(disordered):
    p, st, m = disordered
    m0 = moduli(p, st, method="direct", kt=0.0)
    assert m0.keys() == m.keys()
    assert all(m0[k] == m[k] for k in m if k != "solve_time")
    # the 3n x 3n solve (rotations relaxing, D_theta,theta ~ k_t) joins k_t = 0 smoothly
    tiny = moduli(p, st, method="direct", kt=1e-10)
    assert tiny["kt"] == 1e-10 and tiny["lever"] == "contact" and tiny["residual"] < 1e-10
    a0, a1 = _tensor(m), _tensor(tiny)
    assert np.abs(a1 - a0).max() < 1e-7 * np.abs(a0).max()
    assert 0 < tiny["shear_modulus"] - m["shear_modulus"] < 1e-7


def test_crystal_with_rotations_against_its_closed_form(crystal):
    p, m0 = crystal
    res = displacement_gradient_tensor(p, kt=KT)
    plain = displacement_gradient_tensor(p)
    # tangential springs add (sqrt(3)/4) k_t (d_ac d_bd + R_ad R_cb - R_ab R_cd)
    d, rot = np.eye(2), np.array([[0.0, -1.0], [1.0, 0.0]])
    extra = np.sqrt(3) / 4 * KT * (np.einsum("ac,bd->abcd", d, d)
                                   + np.einsum("ad,cb->abcd", rot, rot)
                                   - np.einsum("ab,cd->abcd", rot, rot))
    assert np.abs(res["A"] - plain["A"] - extra).max() < 1e-12
    assert np.einsum("ab,abcd,cd", rot, extra, rot) == 0.0  # a rigid rotation costs nothing
    # the relaxation: no translation (inversion symmetry), every disk turns by
    # w = (H_yx - H_xy)/2 (columns H_xx, H_xy, H_yx, H_yy)
    q = res["relaxation"].reshape(p.n, 3, 4)
    assert np.abs(q[:, :2]).max() < 1e-12
    assert np.abs(q[:, 2] - np.array([0.0, -0.5, 0.5, 0.0])).max() < 1e-12
    m = moduli(p, kt=KT)
    assert m["shear_modulus"] - m0["shear_modulus"] == pytest.approx(np.sqrt(3) / 4 * KT,
                                                                     rel=1e-12)
    assert m["bulk_modulus"] == pytest.approx(m0["bulk_modulus"], rel=1e-13)
    for pol in ("l", "t"):
        for axis in ("x", "y"):
            v2 = m0[f"v_{pol}_{axis}"] ** 2 + np.sqrt(3) / 4 * KT / m["density"]
            assert m[f"v_{pol}_{axis}"] ** 2 == pytest.approx(v2, rel=1e-12)


def test_crystal_speeds_with_rotations_equal_the_bloch_slopes(crystal):
    # the acoustic branches of the 3x3 Bloch matrix M^-1/2 D(k) M^-1/2 at small k
    from test_frictional import _bloch

    p, _ = crystal
    m = moduli(p, kt=KT)
    s = np.diag([1.0, 1.0, 1.0 / np.sqrt(1.0 / 8)])  # I = m (d/2)^2 / 2, d = 1
    k = 1e-3
    for axis, kv in (("x", np.array([k, 0.0])), ("y", np.array([0.0, k]))):
        dk, _ = _bloch(kv, SPACING, 1.0, KT, 0.0, 0.0)
        lam, vec = np.linalg.eigh(s @ dk @ s)
        along = 0 if axis == "x" else 1
        pol = {int(np.argmax(np.abs(vec[along, :2]))): "l",
               int(np.argmax(np.abs(vec[1 - along, :2]))): "t"}
        for col, name in pol.items():
            assert m[f"v_{name}_{axis}"] == pytest.approx(np.sqrt(lam[col]) / k, rel=1e-6)
        # the third branch is the optical rotation, omega_R^2 ~ 12 k_t l^2 / I
        assert lam[2] == pytest.approx(24 * KT * SPACING**2, rel=1e-5)


def _strained_energy(p: Packing, st, h: np.ndarray, kt: float, rotate: bool = True) -> float:
    """min over u, theta of the energy after u_i = H r_i + u~_i (periodic images deformed
    alike): the exact normal energy of the contacts plus k_t delta_t^2/2, delta_t the
    tangential displacement at the contact point (first order; the tangential forces vanish
    in the reference state). L-BFGS with the analytic gradient."""
    import scipy.optimize

    c = st.contacts
    keep = ~st.rattlers[c.i] & ~st.rattlers[c.j]
    i, j, nrm = c.i[keep], c.j[keep], c.normal[keep]
    rij = nrm * c.distance[keep][:, None]
    t = np.column_stack([-nrm[:, 1], nrm[:, 0]])
    rad = 0.5 * p.diameters
    li, lj = rad[i] - 0.5 * c.overlap[keep], rad[j] - 0.5 * c.overlap[keep]
    sig = rad[i] + rad[j]
    strained = rij @ (np.eye(2) + h).T
    n = p.n

    def energy(x):
        u = x[:2 * n].reshape(n, 2)
        th = x[2 * n:] if rotate else np.zeros(n)
        d = strained + u[i] - u[j]
        r = np.sqrt((d * d).sum(1))
        ov = sig - r
        s = ((d - rij) * t).sum(1) - li * th[i] - lj * th[j]
        g = (-ov / r)[:, None] * d + (kt * s)[:, None] * t
        gu = np.zeros((n, 2))
        np.add.at(gu, i, g)
        np.add.at(gu, j, -g)
        gt = np.zeros(n)
        if rotate:
            np.add.at(gt, i, -kt * s * li)
            np.add.at(gt, j, -kt * s * lj)
        return 0.5 * np.sum(ov**2) + 0.5 * kt * np.sum(s**2), np.concatenate([gu.ravel(), gt])

    res = scipy.optimize.minimize(energy, np.zeros(3 * n), jac=True, method="L-BFGS-B",
                                  options=dict(maxiter=10**5, maxcor=50, ftol=1e-20, gtol=1e-13))
    assert np.abs(res.jac).max() < 1e-8
    return float(res.fun)


def test_shear_modulus_with_rotations_by_finite_strains():
    p = make_packing(128, seed=3, tolerance=1e-12)
    st = analyse(p)
    m = moduli(p, st, method="direct", kt=KT)
    a = _tensor(m)
    vol = p.box.area
    e0 = _strained_energy(p, st, np.zeros((2, 2)), KT)
    g = 1e-4

    def curvature(h, rotate=True):
        e = [_strained_energy(p, st, s * g * h, KT, rotate) for s in (1, -1)]
        return (sum(e) - 2 * e0) / (vol * g**2)

    simple_xy = np.array([[0.0, 1.0], [0.0, 0.0]])
    simple_yx = simple_xy.T
    pure = np.diag([1.0, -1.0])
    rot = simple_yx - simple_xy
    fd = {}
    for name, h in (("xy", simple_xy), ("yx", simple_yx), ("pure", pure), ("rot", rot)):
        fd[name] = curvature(h)
        assert fd[name] == pytest.approx(np.einsum("ab,abcd,cd", h, a, h), rel=1e-6), name
    # G = (C_xxxx + C_yyyy - 2 C_xxyy)/8 + (C_xyxy + C_yxyx)/4, C = A - d_ac sigma_bd
    tr = m["sigma_xx"] + m["sigma_yy"]
    shear = (fd["pure"] - tr) / 8 + (fd["xy"] + fd["yx"] - tr) / 4
    assert shear == pytest.approx(m["shear_modulus"], rel=1e-6)
    # the rotations relax: with theta held at 0 simple shear is stiffer by far
    assert curvature(simple_xy, rotate=False) > 1.5 * fd["xy"]
    assert m["shear_modulus"] > 2 * moduli(p, st, method="direct")["shear_modulus"]


def test_iterative_solve_with_rotations(disordered):
    p, st, _ = disordered
    direct = moduli(p, st, method="direct", kt=KT)
    amg = moduli(p, st, method="iterative", kt=KT)
    assert amg["method"] == "iterative" and amg["residual"] < 1e-8
    for key in ("shear_modulus", "bulk_modulus", "v_l", "v_t", "A_xyxy", "A_yxyx"):
        assert amg[key] == pytest.approx(direct[key], rel=1e-9), key


def test_cli_moduli_with_rotations(tmp_path, disordered, capsys):
    p, st, _ = disordered
    src = tmp_path / "p.xyz"
    write_xyz(src, p)
    assert main(["moduli", str(src), "--json", "--method", "direct", "--kt", "0.7"]) == 0
    out = json.loads(capsys.readouterr().out)
    ref = moduli(p, st, method="direct", kt=0.7)
    assert out["kt"] == 0.7 and out["shear_modulus"] == pytest.approx(ref["shear_modulus"],
                                                                      rel=1e-12)
    for bad in ("-0.5", "nan", "inf"):
        assert main(["moduli", str(src), "--json", "--kt", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error:") and "--kt" in err and err.count("\n") == 1
