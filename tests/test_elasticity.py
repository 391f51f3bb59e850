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
